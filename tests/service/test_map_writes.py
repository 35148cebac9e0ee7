"""Map writes found by the API hunt: a stored warning never blocks rolling back or re-saving, and a
write that changes nothing makes no version (real SQLite file, real app)."""
from __future__ import annotations

import copy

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
