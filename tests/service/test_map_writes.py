"""Map writes found by the API hunt: a stored warning never blocks rolling back or re-saving, and a
write that changes nothing makes no version (real SQLite file, real app)."""
from __future__ import annotations

import copy

import pytest

from backend.store import maps as map_repo


def _store_with_an_overlap(svc) -> int:
    """Version with tables 1 and 2 overlapping by 10 cm: a warning a map may carry (an import accepts it)."""
    m = copy.deepcopy(svc.client.get("/api/map").json())
    m.pop("version")
    m["tables"][1]["x"] = m["tables"][0]["x"] + 0.80      # both radius 0.45: 10 cm overlap
    with svc.runtime.db.write() as conn:
        return map_repo.save_version(conn, m, author="import", message="with an overlap")


def test_a_version_with_a_warning_can_be_reactivated_and_the_map_resaved(svc):
    c, h = svc.client, svc.auth("editor")
    soft = _store_with_an_overlap(svc)
    r = c.patch("/api/tables/5", json={"x": 1.7}, headers=h)       # an unrelated edit works (it did before)
    assert r.status_code == 200, r.text
    r = c.post(f"/api/map/versions/{soft}/activate", headers=h)    # roll back to the version with the warning
    assert r.status_code == 200, r.text
    assert r.json()["tables"][4]["x"] == 1.6
    exported = c.get("/api/map").json()
    r = c.put("/api/map", json=exported, headers=h)                # the dashboard's save: the whole map, unchanged
    assert r.status_code == 200, r.text
    exported["tables"][4]["x"] = 1.7                               # ...and with a change
    r = c.put("/api/map", json=exported, headers=h)
    assert r.status_code == 200 and r.json()["tables"][4]["x"] == 1.7, r.text


def test_a_whole_map_save_still_refuses_a_new_problem(svc):
    c, h = svc.client, svc.auth("editor")
    _store_with_an_overlap(svc)
    m = c.get("/api/map").json()
    before = svc.snapshot()
    m["tables"][5]["x"] = m["tables"][4]["x"] + 0.5                # tables 5 and 6 now overlap: new
    r = c.put("/api/map", json=m, headers=h)
    assert r.status_code == 422 and "tables 5 and 6 overlap" in r.json()["detail"], r.text
    assert {p["kind"] for p in r.json()["problems"]} == {"table_overlap"}
    assert svc.snapshot() == before


def test_writes_that_change_nothing_make_no_version(svc):
    c, h = svc.client, svc.auth("editor")
    v0 = svc.version()
    t2 = c.get("/api/tables/2").json()
    for request in (lambda: c.patch("/api/tables/2", json={}, headers=h),
                    lambda: c.patch("/api/tables/2", json={"x": t2["x"], "sign_yaw": t2["sign_yaw"]}, headers=h),
                    lambda: c.post(f"/api/map/versions/{v0}/activate", headers=h),
                    lambda: c.put("/api/map", json=c.get("/api/map").json(), headers=h),
                    lambda: c.patch(f"/api/tags/{c.get('/api/tags').json()[0]['uid']}", json={}, headers=h),
                    lambda: c.put("/api/pantry", json=c.get("/api/pantry").json(), headers=h)):
        r = request()
        assert r.status_code == 200 and r.headers["etag"] == f'"{v0}"', (r.status_code, r.text)
    assert len(c.get("/api/map/versions").json()) == 1
    # another editor's pending edit, made against v0, still applies
    r = c.patch("/api/tables/3", json={"x": 6.25}, headers={**h, "If-Match": f'"{v0}"'})
    assert r.status_code == 200 and r.headers["etag"] == f'"{v0 + 1}"', r.text


def test_stacked_tags_are_refused_on_every_write_path_and_flagged_by_validate(svc):
    # Regression: two tags at one spot (or closer than a tag is wide, 28 mm) were stored, and
    # POST /api/map/validate said ok: true of a tag placed exactly on another.
    c, h = svc.client, svc.auth("editor")
    first = c.get("/api/tags").json()[0]
    before = svc.snapshot()
    for x_offset in (0.0, 0.015):
        r = c.post("/api/tags", json={"uid": "ff01", "x": first["x"] + x_offset, "y": first["y"]}, headers=h)
        assert r.status_code == 422 and "tag_overlap" in {p["kind"] for p in r.json()["problems"]}, r.text
        assert first["uid"] in r.json()["detail"] and "ff01" in r.json()["detail"]
    m = c.get("/api/map").json()
    m["tags"].append({"uid": "ff01", "x": first["x"], "y": first["y"]})
    v = c.post("/api/map/validate", json=m).json()
    assert v["ok"] is False and [p["kind"] for p in v["problems"]] == ["tag_overlap"]
    assert c.put("/api/map", json=m, headers=h).status_code == 422
    second = c.get("/api/tags").json()[1]
    r = c.patch(f"/api/tags/{second['uid']}", json={"x": first["x"] + 0.01, "y": first["y"]}, headers=h)
    assert r.status_code == 422, r.text
    # a grid laid over the existing one (10.2..10.6 × 3.8..4.0 at 0.1 m): its tags land on the old ones
    r = c.post("/api/tags/grid", json={"x0": 10.2, "y0": 3.8, "x1": 10.6, "y1": 4.0, "spacing": 0.05}, headers=h)
    assert r.status_code == 422 and "tag_overlap" in {p["kind"] for p in r.json()["problems"]}, r.text
    assert svc.snapshot() == before
    # 30 mm apart is fine: from one tag side (28 mm) on, two tags lie flat side by side
    r = c.post("/api/tags", json={"uid": "ff01", "x": first["x"] - 0.03, "y": first["y"]}, headers=h)
    assert r.status_code == 201, r.text


@pytest.mark.parametrize("change", [
    lambda t: t.update(number=True),
    lambda t: t.update(number="31"),
    lambda t: t.update(number=31.0),
    lambda t: t.update(x="5.0"),
    lambda t: t.update(radius=False),
])
def test_numbers_are_json_numbers_not_strings_or_booleans(svc, change):
    # Regression: the "Strict" schemas were lax: true became table 1, "5.0" became 5.0 m.
    table = {"number": 31, "x": 5.0, "y": 7.0, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0}
    change(table)
    before = svc.snapshot()
    r = svc.client.post("/api/tables", json=table, headers=svc.auth("editor"))
    assert r.status_code == 422, r.text
    assert svc.snapshot() == before
    m = svc.client.get("/api/map").json()
    m["tables"].append(table)
    assert svc.client.post("/api/map/validate", json=m).json()["ok"] is False


def test_an_integer_is_still_a_number_of_metres(svc):
    r = svc.client.post("/api/tables", json={"number": 31, "x": 5, "y": 7, "radius": 0.3, "sign_height": 1,
                                             "sign_yaw": 0}, headers=svc.auth("editor"))
    assert r.status_code == 201 and r.json()["x"] == 5.0, r.text


@pytest.mark.parametrize("name", ["é名🍜\u0000x", "two\nlines", "tab\there", "\u009b[31m"])
def test_a_map_name_with_control_characters_is_refused(svc, name):
    m = svc.client.get("/api/map").json()
    m["name"] = name
    before = svc.snapshot()
    r = svc.client.put("/api/map", json=m, headers=svc.auth("editor"))
    assert r.status_code == 422 and "name" in r.json()["detail"], r.text
    assert svc.snapshot() == before
    m["name"] = "é名🍜 Bistro"                       # any printable text is fine
    assert svc.client.put("/api/map", json=m, headers=svc.auth("editor")).status_code == 200
