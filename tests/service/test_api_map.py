"""The map over HTTP: export/import, versions, diff, activate, tables, tags, pantry, validation,
conflicts (If-Match) and roles — every refused write leaves the stored data byte-for-byte alone."""
from __future__ import annotations

import math

import pytest

from service_support import room_map


def test_get_map_is_the_map_file_with_version_and_etag(svc):
    r = svc.client.get("/api/map")
    assert r.status_code == 200
    m = r.json()
    assert r.headers["etag"] == f'"{m["version"]}"'
    assert {"name", "sign_diameter", "tables", "tags", "pantry", "walls", "version"} <= set(m)
    assert len(m["tables"]) == 12 and m["tables"][0] == {**room_map()["tables"][0]}


def test_put_map_makes_a_new_version_and_a_stale_if_match_is_refused(svc):
    body = room_map()
    body["name"] = "renamed"
    v = svc.version()
    before = svc.snapshot()
    r = svc.client.put("/api/map", json=body, headers={**svc.auth("editor"), "If-Match": f'"{v - 1}"'})
    assert r.status_code == 409 and r.json()["current_version"] == v
    assert svc.snapshot() == before
    r = svc.client.put("/api/map", json=body, headers={**svc.auth("editor"), "If-Match": f'"{v}"'})
    assert r.status_code == 200, r.text
    assert r.json()["version"] == v + 1 and r.headers["etag"] == f'"{v + 1}"'
    assert svc.client.get("/api/map").json()["name"] == "renamed"
    # the pipelines heard of it, and the exported map reads straight back in
    assert all(p.maps[-1]["version"] == v + 1 for p in svc.fleet.pipelines.values())
    exported = svc.client.get("/api/map").json()
    r = svc.client.put("/api/map", json=exported, headers={**svc.auth("editor"), "If-Match": f'"{v + 1}"'})
    assert r.status_code == 200


def test_put_map_without_if_match_replaces_the_map_and_keeps_the_old_one_as_a_version(svc):
    # DESIGN.md's contract: "PUT /api/map replaces it as a new version" — a script written to it
    # sends no If-Match. Nothing is lost: the replaced version can be re-activated.
    old = svc.client.get("/api/map").json()
    body = room_map()
    body["name"] = "imported by a script"
    r = svc.client.put("/api/map", json=body, headers=svc.auth("editor"))
    assert r.status_code == 200, r.text
    assert r.json()["version"] == old["version"] + 1 and r.json()["name"] == "imported by a script"
    assert svc.client.get(f"/api/map/versions/{old['version']}").json()["name"] == old["name"]
    r = svc.client.post(f"/api/map/versions/{old['version']}/activate", headers=svc.auth("editor"))
    assert r.status_code == 200 and svc.client.get("/api/map").json()["name"] == old["name"]


def test_two_editors_second_gets_409_with_both_versions(svc):
    v = svc.version()
    a = svc.client.patch("/api/tables/3", json={"x": 6.0}, headers={**svc.auth("editor"), "If-Match": f'"{v}"'})
    assert a.status_code == 200
    before = svc.snapshot()
    b = svc.client.patch("/api/tables/3", json={"x": 6.4},
                         headers={"Authorization": f"Bearer {svc.tokens['editor2']}", "If-Match": f'"{v}"'})
    assert b.status_code == 409
    body = b.json()
    assert body["your_version"] == v and body["current_version"] == v + 1
    assert body["yours"]["tables"][2]["x"] == 6.2 and body["current"]["tables"][2]["x"] == 6.0
    assert "reload" in body["detail"]
    assert svc.snapshot() == before


def test_bad_if_match_is_a_clear_400(svc):
    r = svc.client.patch("/api/tables/3", json={"x": 6.0}, headers={**svc.auth("editor"), "If-Match": "yesterday"})
    assert r.status_code == 400 and "If-Match" in r.json()["detail"]


REFUSABLE_WRITES = [
    ("post", "/api/tables", {"number": 40, "x": 5.0, "y": 2.8, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0.0}),
    ("patch", "/api/tables/1", {"x": 1.7}),
    ("delete", "/api/tables/1", None),
    ("post", "/api/tags", {"uid": "beef", "x": 1.0, "y": 1.0}),
    ("patch", "/api/tags/04a10000", {"x": 10.25}),
    ("delete", "/api/tags/04a10000", None),
    ("post", "/api/tags/grid", {"x0": 0.5, "y0": 0.5, "x1": 0.7, "y1": 0.7, "spacing": 0.1}),
    ("put", "/api/pantry", {"x": 11.0, "y": 4.0, "yaw": 0.0, "width": 1.0, "depth": 0.6}),
    ("put", "/api/map", room_map()),
    ("post", "/api/map/versions/1/activate", None),
    ("post", "/api/robots/r1/set-pose", {"x": 1.0, "y": 1.0, "yaw": 0.0}),
    ("put", "/api/robots/r9", {"geometry": {}, "devices": {}}),
    ("post", "/api/users", {"name": "eve", "role": "admin"}),
    ("delete", "/api/users/admin1", None),
]


@pytest.mark.parametrize("who", [None, "viewer"])
def test_refused_writes_change_nothing(svc, who):
    """Every write route, anonymous and as a viewer: refused, and nothing stored changes."""
    before = svc.snapshot()
    for method, path, body in REFUSABLE_WRITES:
        headers = svc.auth(who) if who else {}
        if path == "/api/map":
            headers["If-Match"] = f'"{svc.version()}"'
        r = getattr(svc.client, method)(path, headers=headers, **({"json": body} if body is not None else {}))
        assert r.status_code == (401 if who is None else 403), (method, path, r.text)
        assert r.json()["detail"]
        assert svc.snapshot() == before, (method, path)
    assert not any(p.set_poses for p in svc.fleet.pipelines.values())
    # and every write route of the app is in the list above (a new route must be added to it)
    writes = {(m, path) for path, item in svc.client.get("/openapi.json").json()["paths"].items()
              for m in item if m in ("post", "put", "patch", "delete")}
    assert len(writes) >= 15
    listed = {(m, p) for m, p, _ in REFUSABLE_WRITES}
    covered = {w for w in writes if any(_matches(w, l) for l in listed)}
    # logging in/out and validating (stores nothing) are the only POSTs open to anyone
    assert writes - covered <= {("post", "/api/auth/login"), ("post", "/api/auth/logout"),
                                ("post", "/api/map/validate")}, writes - covered


def _matches(route: tuple, concrete: tuple) -> bool:
    import re
    method, template = route
    if method != concrete[0]:
        return False
    return re.fullmatch(re.sub(r"\{[^}]+\}", "[^/]+", template), concrete[1]) is not None


def test_editor_cannot_manage_users(svc):
    r = svc.client.post("/api/users", json={"name": "eve", "role": "admin"}, headers=svc.auth("editor"))
    assert r.status_code == 403 and "admin" in r.json()["detail"]


def test_tables_crud_each_write_a_version(svc):
    c = svc.client
    h = svc.auth("editor")
    v0 = svc.version()
    new = {"number": 13, "x": 5.05, "y": 2.8, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0.0,
           "sign_colour": "#00aa00"}
    r = c.post("/api/tables", json=new, headers=h)
    assert r.status_code == 201, r.text
    assert r.json()["sign_diameter"] == 0.30 and r.json()["sign_colour"] == "#00aa00"
    assert r.headers["etag"] == f'"{v0 + 1}"'
    assert c.get("/api/tables/13").json()["x"] == 5.05
    r = c.patch("/api/tables/13", json={"sign_yaw": 1.0, "sign_diameter": 0.25}, headers=h)
    assert r.status_code == 200 and r.json()["sign_yaw"] == 1.0 and r.json()["sign_diameter"] == 0.25
    r = c.patch("/api/tables/13", json={"sign_diameter": None}, headers=h)
    assert r.json()["sign_diameter"] == 0.30     # null clears back to the map's default
    r = c.delete("/api/tables/13", headers=h)
    assert r.status_code == 204 and r.headers["etag"] == f'"{v0 + 4}"'
    assert c.get("/api/tables/13").status_code == 404
    assert len(c.get("/api/tables").json()) == 12
    versions = c.get("/api/map/versions").json()
    assert [v["version"] for v in versions][-5:] == list(range(v0, v0 + 5))
    assert versions[-1]["active"] and versions[-1]["author"] == "editor1"
    assert versions[-1]["message"] == "delete table 13"


@pytest.mark.parametrize("body,kind,fragment", [
    ({"number": 1, "x": 5.05, "y": 2.8, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0.0},
     "duplicate_table", "already exists"),
    ({"number": 30, "x": 14.0, "y": 2.8, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0.0},
     "table_outside", "not inside the walls"),
    ({"number": 30, "x": 1.9, "y": 1.6, "radius": 0.4, "sign_height": 1.2, "sign_yaw": 0.0},
     "table_overlap", "overlap"),
])
def test_invalid_tables_are_422_naming_the_problem(svc, body, kind, fragment):
    before = svc.snapshot()
    r = svc.client.post("/api/tables", json=body, headers=svc.auth("editor"))
    assert r.status_code == 422, r.text
    problems = r.json()["problems"]
    assert any(p["kind"] == kind and fragment in p["message"] for p in problems), problems
    assert fragment in r.json()["detail"]
    assert svc.snapshot() == before


def test_a_sign_no_aisle_can_see_is_refused(svc):
    """A table filling a walled 2 × 2 m closet: no free floor inside, and walls block every view from outside."""
    m = room_map()
    m["walls"] += [[0, 6, 2, 6], [2, 6, 2, 8]]
    m["tables"] = [t for t in m["tables"] if t["x"] > 2.5 or t["y"] < 5.0]
    m["tables"].append({"number": 30, "x": 1.0, "y": 7.0, "radius": 0.85, "sign_height": 1.2, "sign_yaw": 0.0})
    before = svc.snapshot()
    r = svc.client.put("/api/map", json=m, headers={**svc.auth("editor"), "If-Match": f'"{svc.version()}"'})
    assert r.status_code == 422, r.text
    assert [(p["kind"], p["table"]) for p in r.json()["problems"]] == [("sign_hidden", 30)]
    assert svc.snapshot() == before
    # the same table with a door in the closet (no inner wall on the east side) is fine
    m["walls"] = m["walls"][:-1]
    assert svc.client.post("/api/map/validate", json=m).json()["ok"] is True


@pytest.mark.parametrize("body", [
    {"number": 30, "x": float("nan"), "y": 1, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0},
    {"number": 30, "x": 1, "y": 1, "radius": -0.3, "sign_height": 1.2, "sign_yaw": 0},
    {"number": 0, "x": 1, "y": 1, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0},
    {"number": 30, "x": 1, "y": 1, "radius": 0.3, "sign_height": 1.2},
    {"number": 30, "x": 1, "y": 1, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0, "colour": "red"},
    {"number": "thirty", "x": 1, "y": 1, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0},
])
def test_wrong_json_is_422_with_a_message(svc, body):
    before = svc.snapshot()
    import json
    r = svc.client.post("/api/tables", content=json.dumps(body, allow_nan=True),
                        headers={**svc.auth("editor"), "Content-Type": "application/json"})
    assert r.status_code == 422
    assert isinstance(r.json()["detail"], str) and r.json()["detail"]
    assert svc.snapshot() == before


def test_not_json_at_all(svc):
    before = svc.snapshot()
    r = svc.client.post("/api/tables", content=b"{not json", headers={**svc.auth("editor"),
                                                                        "Content-Type": "application/json"})
    assert r.status_code == 422 and svc.snapshot() == before


def test_tags_crud_grid_and_validation(svc):
    c, h = svc.client, svc.auth("editor")
    r = c.post("/api/tags", json={"uid": "DEADBEEF", "x": 10.0, "y": 5.0}, headers=h)
    assert r.status_code == 201
    assert c.get("/api/tags/deadbeef").json() == {"uid": "DEADBEEF", "x": 10.0, "y": 5.0}
    r = c.post("/api/tags", json={"uid": "deadbeef", "x": 10.0, "y": 5.5}, headers=h)
    assert r.status_code == 422 and r.json()["problems"][0]["kind"] == "duplicate_tag"
    r = c.post("/api/tags", json={"uid": "cafe", "x": 13.0, "y": 5.0}, headers=h)
    assert r.status_code == 422 and r.json()["problems"][0]["kind"] == "tag_outside"
    r = c.post("/api/tags", json={"uid": "not-hex!", "x": 1.0, "y": 1.0}, headers=h)
    assert r.status_code == 422
    assert c.patch("/api/tags/DEADBEEF", json={"x": 10.1}, headers=h).json()["x"] == 10.1
    assert c.delete("/api/tags/DEADBEEF", headers=h).status_code == 204
    assert c.get("/api/tags/DEADBEEF").status_code == 404
    n_before = len(c.get("/api/tags").json())
    v = svc.version()
    # local x runs out of the service face (along yaw), y along the face; clear of the room's grid
    # (x 10.2..10.6): a tag on top of another is refused (test_map_writes.py)
    r = c.post("/api/tags/grid", json={"x0": 1.4, "y0": -0.3, "x1": 2.0, "y1": 0.3, "spacing": 0.3,
                                       "relative_to_pantry": True}, headers=h)
    assert r.status_code == 201, r.text
    grid = r.json()
    assert len(grid) == 3 * 3 and svc.version() == v + 1          # one version for the whole grid
    # pantry at (11.4, 4.0) facing west (yaw π): local (1.4, -0.3) → map (11.4 - 1.4, 4.0 + 0.3)
    assert grid[0]["x"] == pytest.approx(10.0) and grid[0]["y"] == pytest.approx(4.3)
    assert grid[-1]["x"] == pytest.approx(9.4) and grid[-1]["y"] == pytest.approx(3.7)
    assert len({g["uid"] for g in grid}) == 9 and len(c.get("/api/tags").json()) == n_before + 9
    before = svc.snapshot()   # the same grid turned the wrong way lands behind the wall: refused whole
    r = c.post("/api/tags/grid", json={"x0": -0.7, "y0": -0.3, "x1": -1.3, "y1": 0.3, "spacing": 0.3,
                                       "relative_to_pantry": True}, headers=h)
    assert r.status_code == 422 and r.json()["problems"][0]["kind"] == "tag_outside"
    assert svc.snapshot() == before
    r = c.post("/api/tags/grid", json={"x0": 0, "y0": 0, "x1": 11, "y1": 7, "spacing": 0.02}, headers=h)
    assert r.status_code == 422 and "spacing" in r.json()["detail"]
    # closer than one tag's side: the tags would lie on each other, refused by the schema, not by a
    # map problem after the grid was made
    r = c.post("/api/tags/grid", json={"x0": 1, "y0": 1, "x1": 1.1, "y1": 1.1, "spacing": 0.025}, headers=h)
    assert r.status_code == 422 and "spacing" in r.json()["detail"] and "0.028" in r.json()["detail"]
    assert svc.snapshot() == before


def test_pantry_get_put(svc):
    c, h = svc.client, svc.auth("editor")
    assert c.get("/api/pantry").json()["width"] == 1.6
    r = c.put("/api/pantry", json={"x": 11.3, "y": 4.0, "yaw": math.pi, "width": 1.4, "depth": 0.8}, headers=h)
    assert r.status_code == 200 and c.get("/api/pantry").json()["width"] == 1.4
    before = svc.snapshot()
    r = c.put("/api/pantry", json={"x": 11.9, "y": 4.0, "yaw": 0.0, "width": 1.4, "depth": 0.8}, headers=h)
    assert r.status_code == 422 and r.json()["problems"][0]["kind"] == "pantry_outside"
    assert svc.snapshot() == before


def test_versions_diff_and_activate_roll_back(svc):
    c, h = svc.client, svc.auth("editor")
    v1 = svc.version()
    c.patch("/api/tables/5", json={"x": 1.8}, headers=h)
    c.delete("/api/tables/12", headers=h)
    v3 = svc.version()
    d = c.get(f"/api/map/diff?from={v1}&to={v3}").json()
    assert d["tables"]["changed"] == [{"number": 5, "fields": {"x": {"from": 1.6, "to": 1.8}}}]
    assert [t["number"] for t in d["tables"]["removed"]] == [12] and d["tables"]["added"] == []
    assert c.get(f"/api/map/versions/{v1}").json()["tables"][4]["x"] == 1.6
    r = c.post(f"/api/map/versions/{v1}/activate", headers=h)
    assert r.status_code == 200 and r.json()["version"] == v3 + 1
    assert len(c.get("/api/tables").json()) == 12
    assert c.get("/api/map/versions/999").status_code == 404
    assert c.get("/api/map/diff?from=1&to=999").status_code == 404


def test_validate_endpoint_reports_without_storing(svc):
    bad = room_map()
    bad["tables"].append(dict(bad["tables"][0]))
    bad["tags"].append({"uid": "ff", "x": -5.0, "y": 1.0})
    before = svc.snapshot()
    r = svc.client.post("/api/map/validate", json=bad)
    body = r.json()
    assert r.status_code == 200 and body["ok"] is False
    kinds = {p["kind"] for p in body["problems"]}
    assert {"duplicate_table", "tag_outside"} <= kinds
    assert svc.client.post("/api/map/validate", json=room_map()).json() == {"ok": True, "problems": []}
    assert svc.client.post("/api/map/validate", json=[1, 2]).json()["ok"] is False
    assert svc.snapshot() == before


def test_import_of_an_invalid_map_is_refused_whole(svc):
    bad = room_map()
    bad["tables"][1]["x"] = bad["tables"][0]["x"] + 0.2  # overlap
    before = svc.snapshot()
    r = svc.client.put("/api/map", json=bad, headers={**svc.auth("editor"), "If-Match": f'"{svc.version()}"'})
    assert r.status_code == 422 and any(p["kind"] == "table_overlap" for p in r.json()["problems"])
    assert svc.snapshot() == before


def test_map_change_reaches_pipelines_and_websocket(svc):
    with svc.client.websocket_connect("/api/ws") as ws:
        r = svc.client.patch("/api/tables/2", json={"sign_yaw": 0.2}, headers=svc.auth("editor"))
        assert r.status_code == 200
        msg = ws.receive_json()
        assert msg == {"type": "map", "version": r.json() and svc.version()}
    for p in svc.fleet.pipelines.values():
        assert p.maps[-1]["tables"][1]["sign_yaw"] == 0.2


def test_signs_render_or_say_why(svc):
    r = svc.client.get("/api/signs/7.png?size=128")
    try:
        import backend.vision.signs  # noqa: F401
    except ImportError:
        assert r.status_code == 503 and "renderer" in r.json()["detail"]
        return
    import cv2
    import numpy as np
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (128, 128, 4) and img[0, 0, 3] == 0 and img[64, 64, 3] == 255
    r = svc.client.get("/api/signs/sheet.png?tables=1,2,3&dpi=50")
    assert r.status_code == 200
    sheet = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    side = round(0.30 / 0.0254 * 50)                            # 30 cm at 50 dpi = 591 px per sign
    assert sheet.shape[0] > side and sheet.shape[1] >= 2 * side
    # the printed disk is the physical diameter: count the sign's pixels across its middle row
    row = sheet[30 + side // 2, :, :]
    inked = np.flatnonzero(np.any(row < 250, axis=1))
    assert abs((inked[inked < sheet.shape[1] // 2].max() - inked.min()) - side) <= 0.03 * side
    assert svc.client.get("/api/signs/sheet.png?tables=1,77").status_code == 404
    assert svc.client.get("/api/signs/sheet.png?tables=a,b").status_code == 422
    assert svc.client.get("/api/signs/0.png").status_code == 422


def test_simultaneous_editors_exactly_one_wins(svc):
    """Eight editors send the same If-Match at once: one edit lands, seven get 409; none is lost silently."""
    import threading

    v = svc.version()
    results = []
    barrier = threading.Barrier(8)

    def edit(i):
        barrier.wait()
        r = svc.client.patch("/api/tables/3", json={"x": 6.0 + 0.01 * i},
                             headers={**svc.auth("editor"), "If-Match": f'"{v}"'})
        results.append((r.status_code, i))

    threads = [threading.Thread(target=edit, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    codes = sorted(c for c, _ in results)
    assert codes == [200] + [409] * 7
    winner = next(i for c, i in results if c == 200)
    assert svc.version() == v + 1
    assert svc.client.get("/api/tables/3").json()["x"] == pytest.approx(6.0 + 0.01 * winner)


def test_get_map_answers_304_while_the_version_is_unchanged(svc):
    etag = svc.client.get("/api/map").headers["etag"]
    r = svc.client.get("/api/map", headers={"If-None-Match": etag})
    assert r.status_code == 304 and r.content == b""
    svc.client.patch("/api/tables/1", json={"sign_yaw": 0.1}, headers=svc.auth("editor"))
    r = svc.client.get("/api/map", headers={"If-None-Match": etag})
    assert r.status_code == 200 and r.headers["etag"] != etag


def test_sign_sheet_is_capped_to_a_print_shop_page_and_cached(svc):
    from backend.api import signs as sign_api
    try:
        import backend.vision.signs  # noqa: F401
    except ImportError:
        return
    too_many = ",".join(["1"] * (sign_api.MAX_SHEET_SIGNS + 1))
    r = svc.client.get(f"/api/signs/sheet.png?tables={too_many}&dpi=50")
    assert r.status_code == 422 and "at most 30 signs" in r.json()["detail"]
    # 30 cm signs at 600 dpi: one cell alone is bigger than an A2 page at 300 dpi -> refused before rendering
    before = sign_api._cache.misses
    r = svc.client.get("/api/signs/sheet.png?tables=1,2,3&dpi=600")
    assert r.status_code == 422 and "lower dpi" in r.json()["detail"] and r.json()["max_signs_at_this_dpi"] == 0
    assert sign_api._cache.misses == before
    # at 300 dpi only a few 30 cm signs fit; the error says how many
    fit = svc.client.get("/api/signs/sheet.png?tables=1,2,3&dpi=300").json()["max_signs_at_this_dpi"]
    assert 1 <= fit < 3
    # the same sign twice is rendered once
    assert svc.client.get("/api/signs/sheet.png?tables=2&dpi=60").status_code == 200
    hits = sign_api._cache.hits
    assert svc.client.get("/api/signs/sheet.png?tables=2&dpi=60").status_code == 200
    assert sign_api._cache.hits == hits + 1 and sign_api._cache.used <= sign_api.CACHE_BYTES


@pytest.mark.parametrize("given, stored", [(4.0, 4.0 - 2 * math.pi), (-4.0, 2 * math.pi - 4.0),
                                           (3 * math.pi / 2, -math.pi / 2), (-math.pi, math.pi),
                                           (0.5, 0.5)])
def test_angles_are_stored_wrapped_to_minus_pi_pi(svc, given, stored):
    r = svc.client.patch("/api/tables/3", json={"sign_yaw": given}, headers=svc.auth("editor"))
    assert r.status_code == 200, r.text
    assert r.json()["sign_yaw"] == pytest.approx(stored, abs=1e-12)
    # The pantry turned by a whole number of turns is the same pantry, stored the same way.
    pantry = svc.client.get("/api/map").json()["pantry"]
    turns = round((given - stored) / (2 * math.pi))
    r = svc.client.put("/api/pantry", json={**pantry, "yaw": pantry["yaw"] + 2 * math.pi * turns},
                       headers=svc.auth("editor"))
    assert r.status_code == 200, r.text
    m = svc.client.get("/api/map").json()
    assert m["pantry"]["yaw"] == pytest.approx(pantry["yaw"], abs=1e-12)
    assert next(t for t in m["tables"] if t["number"] == 3)["sign_yaw"] == pytest.approx(stored, abs=1e-12)


def test_an_unknown_table_or_tag_is_a_404_naming_it(svc):
    for path, name in [("/api/tables/77", "table 77"), ("/api/tags/ABCDEF", "tag ABCDEF")]:
        r = svc.client.patch(path, json={"x": 1.0}, headers=svc.auth("editor"))
        assert r.status_code == 404 and name in r.json()["detail"] and "None" not in r.json()["detail"], r.text


# Regression: validate ran only the geometry checks, so it said ok for maps PUT refuses (a tester's
# table 1000, tag uid "zz-not-hex", 300-character name, 3 m signs, a misspelt "tabels").
@pytest.mark.parametrize("change,fragment", [
    (lambda m: m["tables"][0].update(number=1000), "tables.0.number"),
    (lambda m: m["tags"][0].update(uid="zz-not-hex"), "tags.0.uid"),
    (lambda m: m.update(name="n" * 300), "name"),
    (lambda m: m.update(sign_diameter=3.0), "sign_diameter"),
    (lambda m: m.update(tabels=[]), "tabels"),
])
def test_validate_says_ok_exactly_when_put_would_store_the_map(svc, change, fragment):
    import copy
    good = room_map()
    assert svc.client.post("/api/map/validate", json=good).json() == {"ok": True, "problems": []}
    bad = copy.deepcopy(good)
    change(bad)
    before = svc.snapshot()
    v = svc.client.post("/api/map/validate", json=bad).json()
    assert v["ok"] is False and any(fragment in p["message"] for p in v["problems"]), v
    assert svc.client.put("/api/map", json=bad, headers=svc.auth("editor")).status_code == 422
    assert svc.snapshot() == before


def test_validate_names_the_table_and_tag_a_field_error_is_in(svc):
    # The staff know table 12, not "tables.3": a field error inside a table or tag carries its
    # number or uid (the dashboard prefixes "Table 12:" and circles it), and still says where.
    import copy
    bad = copy.deepcopy(room_map())
    t = bad["tables"][2]
    t["radius"] = -1.0
    bad["tags"][1]["x"] = "left"
    problems = svc.client.post("/api/map/validate", json=bad).json()["problems"]
    table = [p for p in problems if p.get("table") == t["number"]]
    assert table and "radius" in table[0]["message"] and "tables.2.radius" in table[0]["message"], problems
    tag = [p for p in problems if p.get("tag") == bad["tags"][1]["uid"]]
    assert tag and tag[0]["message"].startswith("x:") and "tags.1.x" in tag[0]["message"], problems
    # an item without a recognisable identity is still named by its place
    bad["tables"][2]["number"] = "twelve"
    problems = svc.client.post("/api/map/validate", json=bad).json()["problems"]
    assert any(p["message"].startswith("tables.2.") and "table" not in p for p in problems), problems


def test_sign_sheets_plan_every_table_onto_sheets_the_server_renders(svc):
    # Regression: the dashboard linked one sheet of every table, refused past two 0.30 m signs at 300 dpi.
    import urllib.parse
    tables = sorted(t["number"] for t in svc.client.get("/api/map").json()["tables"])
    assert svc.client.get("/api/signs/sheet.png").status_code == 422       # all on one sheet: too big
    plan = svc.client.get("/api/signs/sheets").json()
    groups = [s["tables"] for s in plan["sheets"]]
    assert [n for g in groups for n in g] == tables and all(len(g) == 2 for g in groups[:-1])
    low = svc.client.get("/api/signs/sheets?dpi=60").json()["sheets"]       # at 60 dpi all fit on one
    assert [s["tables"] for s in low] == [tables]
    r = svc.client.get(low[0]["url"])
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    q = urllib.parse.parse_qs(urllib.parse.urlparse(plan["sheets"][-1]["url"]).query)
    assert q["dpi"] == ["300"] and [int(n) for n in q["tables"][0].split(",")] == groups[-1]


def test_a_sign_too_large_for_a_page_gets_its_own_sheet_at_a_dpi_that_fits():
    # A reviewer's case: a 0.45 m sign alone was linked at 300 dpi, which sheet.png refuses.
    from backend.api.signs import MAX_SHEET_PIXELS, _layout, plan_sheets
    diameters = {1: 0.30, 2: 0.30, 3: 2.0, 4: 0.30, 5: 0.45}
    plan = plan_sheets([1, 2, 3, 4, 5], diameters, 300)
    assert [g for g, _ in plan] == [[1, 2], [3], [4], [5]]
    for group, dpi in plan:
        _, cell, cols, rows = _layout(group, diameters, dpi)
        assert cell * cell * cols * rows <= MAX_SHEET_PIXELS and 50 <= dpi <= 300
    assert dict((g[0], d) for g, d in plan)[3] < 100 and plan[0][1] == 300


def test_a_body_larger_than_the_limit_is_a_413_and_stores_nothing(svc):
    # uvicorn sets no limit and reads are open by default: a huge body was parsed whole.
    from backend.api.bodylimit import MAX_BODY_BYTES
    before = svc.snapshot()
    big = b'{"name": "' + b"x" * (MAX_BODY_BYTES + 1) + b'"}'
    r = svc.client.post("/api/map/validate", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "larger than" in r.json()["detail"]
    def chunks():                       # no Content-Length: counted as it arrives
        yield b'{"name": "'
        for _ in range(9):
            yield b"x" * 2 ** 20
        yield b'"}'
    r = svc.client.put("/api/map", content=chunks(), headers={**svc.auth("editor"), "content-type": "application/json"})
    assert r.status_code == 413
    assert svc.snapshot() == before
    assert svc.client.post("/api/map/validate", json={"tables": []}).status_code == 200   # small ones still pass


def _phys_px_per_metre(png: bytes) -> int | None:
    import struct
    pos = 8
    while pos + 8 <= len(png):
        length, kind = struct.unpack(">I4s", png[pos:pos + 8])
        if kind == b"pHYs":
            x, y, unit = struct.unpack(">IIB", png[pos + 8:pos + 17])
            return x if unit == 1 and x == y else None
        pos += 12 + length
    return None


def test_printable_signs_and_sheets_carry_their_physical_size(svc):
    # A tester: the PNGs had no resolution, so "at their physical size" depended on the print dialog.
    r = svc.client.get("/api/signs/sheet.png?tables=1,2&dpi=60")
    assert r.status_code == 200 and _phys_px_per_metre(r.content) == round(60 / 0.0254)
    t = svc.client.get("/api/map").json()
    diameter = t["tables"][0].get("sign_diameter") or t["sign_diameter"]
    r = svc.client.get(f"/api/signs/{t['tables'][0]['number']}.png?size=300")
    assert r.status_code == 200 and _phys_px_per_metre(r.content) == round(300 / diameter)
    import cv2
    import numpy as np
    assert cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED).shape == (300, 300, 4)


def test_the_dashboards_grid_limits_are_the_servers():
    # The editor's grid preview refuses what POST /api/tags/grid would refuse; its copy of the
    # limits must follow the server's.
    import re
    from pathlib import Path

    from backend.api import schemas, tags
    app_js = (Path(__file__).resolve().parents[2] / "frontend" / "js" / "app.js").read_text()
    spacing = re.search(r"const GRID_SPACING_M = \[([\d.]+), ([\d.]+)\];", app_js)
    max_tags = re.search(r"const GRID_MAX_TAGS = (\d+);", app_js)
    assert spacing and max_tags
    bounds = {type(m).__name__: m for m in schemas.TagGrid.model_fields["spacing"].metadata}
    assert (float(spacing[1]), float(spacing[2])) == (bounds["Ge"].ge, bounds["Le"].le)
    assert int(max_tags[1]) == tags.MAX_GRID_TAGS
