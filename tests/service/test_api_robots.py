"""Robots over HTTP and the WebSocket, fed by a real Bus the test publishes on."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from service_support import make_pose


def test_pose_404_unknown_503_not_localized_then_the_pose(svc):
    c = svc.client
    assert c.get("/api/robots/nobody/pose").status_code == 404
    r = c.get("/api/robots/r1/pose")
    assert r.status_code == 503 and "not localized" in r.json()["detail"]
    svc.bus.publish_pose(make_pose("r1", stamp=10.0, x=1.5))
    r = c.get("/api/robots/r1/pose")
    assert r.status_code == 200
    p = r.json()
    assert p["x"] == 1.5 and p["frame"] == "map" and len(p["cov"]) == 9 and p["robot"] == "r1"


def test_robot_list_and_detail(svc):
    svc.bus.publish_pose(make_pose("r2", mode="lost"))
    robots = {r["id"]: r for r in svc.client.get("/api/robots").json()}
    assert set(robots) == {"r1", "r2"}
    assert robots["r2"]["mode"] == "lost" and robots["r1"]["pose"] is None and robots["r1"]["mode"] == "starting"
    d = svc.client.get("/api/robots/r2").json()
    assert d["running"] and d["devices"]["wheels"]["connected"] is True
    assert svc.client.get("/api/robots/zz").status_code == 404


def test_diagnostics_and_devices_are_json(svc):
    d = svc.client.get("/api/robots/r1/diagnostics").json()
    assert d["residuals"] == [0.01, -0.02] and d["rejected"][0]["reason"].startswith("number")
    assert svc.client.get("/api/robots/r1/devices").json()["gyro"]["frames"] == 5
    assert svc.client.get("/api/robots/nobody/diagnostics").status_code == 404


def test_set_pose_reaches_the_pipeline_and_refuses_impossible_places(svc):
    c, h = svc.client, svc.auth("editor")
    r = c.post("/api/robots/r1/set-pose", json={"x": 2.0, "y": 3.0, "yaw": 7.0}, headers=h)
    assert r.status_code == 202
    x, y, yaw, cov = svc.fleet.pipelines["r1"].set_poses[-1]
    assert (x, y) == (2.0, 3.0) and yaw == pytest.approx(7.0 - 2 * np.pi) and cov.shape == (3, 3)
    r = c.post("/api/robots/r1/set-pose", json={"x": 20.0, "y": 3.0, "yaw": 0.0}, headers=h)
    assert r.status_code == 422 and "outside" in r.json()["detail"]
    r = c.post("/api/robots/r1/set-pose", json={"x": 2.0, "y": 3.0}, headers=h)
    assert r.status_code == 422 and "yaw" in r.json()["detail"]
    assert len(svc.fleet.pipelines["r1"].set_poses) == 1
    assert c.post("/api/robots/zz/set-pose", json={"x": 1, "y": 1, "yaw": 0}, headers=h).status_code == 404


def test_pose_history_is_downsampled_and_ranged(svc):
    recorder = svc.runtime.recorder._sub
    for i in range(50):          # 10 Hz for 5 s; the recorder keeps ~1 Hz
        svc.bus.publish_pose(make_pose("r1", stamp=1000.0 + 0.1 * i, x=1.0 + 0.01 * i))
        # The recorder's subscription coalesces like any other: were the next pose published before the
        # recorder took this one (a loaded machine), it would never see this one and keep, say, 1001.3
        # instead of 1001.0. Waiting makes the input exactly these 50 poses, so the counts below are exact.
        deadline = time.time() + 5
        while recorder.pending() and time.time() < deadline:
            time.sleep(0.001)
    deadline = time.time() + 5
    while time.time() < deadline:
        hist = svc.client.get("/api/robots/r1/poses").json()
        if hist and hist[-1]["stamp"] >= 1004.0:
            break
        time.sleep(0.05)
    stamps = [p["stamp"] for p in hist]
    assert stamps == sorted(stamps) and 4 <= len(stamps) <= 7
    assert all(b - a >= 0.99 for a, b in zip(stamps, stamps[1:]))
    ranged = svc.client.get("/api/robots/r1/poses?since=1001.5&until=1003.5").json()
    assert all(1001.5 <= p["stamp"] <= 1003.5 for p in ranged) and len(ranged) == 2
    assert svc.client.get("/api/robots/r1/poses?since=5&until=1").status_code == 422


def test_websocket_receives_poses_and_device_events(svc):
    with svc.client.websocket_connect("/api/ws") as ws:
        svc.bus.publish_pose(make_pose("r1", stamp=1.0))
        msg = ws.receive_json()
        assert msg["type"] == "pose" and msg["robot"] == "r1" and msg["stamp"] == 1.0
        svc.runtime._on_event("device_fault", {"robot": "r1", "device": "gyro", "message": "no answer"})
        msg = ws.receive_json()
        assert msg == {"type": "device", "robot": "r1", "device": "gyro", "status": "fault", "message": "no answer"}
    deadline = time.time() + 2
    while svc.bus.subscriber_count > 1 and time.time() < deadline:   # the recorder keeps one
        time.sleep(0.01)
    assert svc.bus.subscriber_count == 1


def test_a_websocket_pose_message_is_designs_pose_tagged_with_its_type(svc):
    # DESIGN.md: "REST and WebSocket: ... a pose is {robot, stamp, frame, x, y, yaw, cov, mode,
    # sources}" — a client written to it reads the same keys from either.
    with svc.client.websocket_connect("/api/ws") as ws:
        svc.bus.publish_pose(make_pose("r1", stamp=7.0))
        msg = ws.receive_json()
    rest = svc.client.get("/api/robots/r1/pose").json()
    assert msg.pop("type") == "pose"
    assert {k: msg[k] for k in rest} == rest
    assert set(rest) == {"robot", "stamp", "frame", "x", "y", "yaw", "cov", "mode", "sources"}


def test_websocket_events_0_streams_poses_only(svc):
    with svc.client.websocket_connect("/api/ws?events=0") as ws:
        svc.runtime._on_event("device_fault", {"robot": "r1", "device": "gyro", "message": "no answer"})
        svc.bus.publish_event("map", {"version": 99})
        svc.bus.publish_pose(make_pose("r1", stamp=8.0))
        msg = ws.receive_json()
        assert msg["type"] == "pose" and msg["stamp"] == 8.0   # the two events never came
    with pytest.raises(Exception):
        with svc.client.websocket_connect("/api/ws?events=maybe") as ws:
            ws.receive_json()


def test_websocket_client_that_does_not_read_costs_bounded_memory(svc):
    with svc.client.websocket_connect("/api/ws"):
        subs = [s for s in svc.bus._subs if s is not svc.runtime.recorder._sub]
        for i in range(3000):
            svc.bus.publish_pose(make_pose("r1", stamp=float(i)))
            svc.bus.publish_pose(make_pose("r2", stamp=float(i)))
        # whatever the client has not taken yet is at most one pose per robot
        assert all(s.pending() <= 2 for s in subs)


def test_camera_and_depth_images(svc):
    c = svc.client
    first = c.get("/api/robots/r1/camera.jpg")           # known robot, no frame yet
    assert first.status_code == 503 and "no camera frame yet" in first.json()["detail"]
    for path in ("/api/robots/nosuchbot/camera.jpg", "/api/robots/nosuchbot/depth.png"):
        unknown = c.get(path)                              # unknown robot: not found, not "unavailable"
        assert unknown.status_code == 404 and "nosuchbot" in unknown.json()["detail"]
    rng = np.random.default_rng(1)
    right = (rng.random((120, 160, 3)) * 255).astype(np.uint8)
    left = np.roll(right, 8, axis=1)        # a constant 8 px disparity
    svc.fleet.pipelines["r1"].frame = {"left": left, "right": right,
                                       "observations": [{"number": 4, "center_px": [80, 60], "radius_px": 20}]}
    r = c.get("/api/robots/r1/camera.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == left.shape
    ring = img[60, 99]                       # on the drawn circle (green: a number was read)
    assert ring[1] > 150 and ring[0] < 100 and ring[2] < 100
    r = c.get("/api/robots/r1/depth.png")
    assert r.status_code == 200
    depth = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert depth.shape == left.shape and depth[40:80, 60:120].any()


def test_health_reports_robots_and_degrades_on_a_dead_device(svc):
    h = svc.client.get("/api/health").json()
    assert h["status"] == "ok" and set(h["robots"]) == {"r1", "r2"} and h["version"]
    svc.fleet.pipelines["r2"].device_health = lambda: {"gyro": {"connected": False, "errors": 3}}
    h = svc.client.get("/api/health").json()
    assert h["status"] == "degraded" and h["robots"]["r2"]["devices"]["gyro"]["connected"] is False


def test_viz_url_503_when_disabled(svc):
    r = svc.client.get("/api/viz")
    assert r.status_code == 503 and "3D" in r.json()["detail"]


def test_openapi_lists_every_route(svc):
    paths = svc.client.get("/openapi.json").json()["paths"]
    for p in ("/api/map", "/api/map/versions", "/api/map/diff", "/api/map/validate", "/api/tables/{number}",
              "/api/tags/{uid}", "/api/tags/grid", "/api/pantry", "/api/robots/{robot_id}/pose",
              "/api/robots/{robot_id}/poses", "/api/robots/{robot_id}/set-pose", "/api/auth/login",
              "/api/users/{name}", "/api/signs/sheet.png", "/api/viz", "/api/health"):
        assert p in paths, p
    assert svc.client.get("/docs").status_code == 200


GEOMETRY = {"wheel_radius": 0.05, "wheel_base": 0.3, "ticks_per_rev": 4096,
            "rfid_readers": {"left": [0.11951, 0.045], "middle": [0.14951, 0.0], "right": [0.11951, -0.045]},
            "head": {"base_to_pan": [0, 0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]}, "calibration": "calib.yaml"}


def _robots_rows(svc):
    import sqlite3
    conn = sqlite3.connect(svc.db_path)
    try:
        return conn.execute("SELECT * FROM robots ORDER BY name").fetchall()
    finally:
        conn.close()


def test_admin_stores_a_robot_configuration(svc):
    c = svc.client
    body = {"geometry": GEOMETRY, "devices": {"gyro": {"url": "/dev/ttyUSB3"}}}
    assert c.put("/api/robots/w9", json=body, headers=svc.auth("editor")).status_code == 403
    r = c.put("/api/robots/w9", json=body, headers=svc.auth("admin"))
    assert r.status_code == 200, r.text
    assert r.json()["geometry"]["wheel_base"] == 0.3 and r.json()["geometry"]["calibration"] == "calib.yaml"
    assert "w9" in {x["id"] for x in c.get("/api/robots").json()}


@pytest.mark.parametrize("change,fragment", [
    (lambda b: b["geometry"].update(wheel_base=-0.3), "wheel_base"),
    (lambda b: b["geometry"]["rfid_readers"].pop("middle"), "middle"),
    (lambda b: b["geometry"]["head"].update(base_to_pan=[0, 0]), "base_to_pan"),
    (lambda b: b.update(devices={"gyro": {"port": "/dev/ttyUSB3"}}), "devices"),
    (lambda b: b.update(devices={"lidar": {}}), "devices"),
    (lambda b: b.update(calibration="%YAML:1.0\nnot: a calibration\n"), "calibration"),
])
def test_bad_robot_configuration_is_refused_and_stores_nothing(svc, change, fragment):
    import copy
    body = {"geometry": copy.deepcopy(GEOMETRY), "devices": {}}
    change(body)
    before = _robots_rows(svc)
    r = svc.client.put("/api/robots/w9", json=body, headers=svc.auth("admin"))
    assert r.status_code == 422 and fragment in r.json()["detail"], r.text
    assert _robots_rows(svc) == before


# Regression: NaN/Infinity in the free-form parts (the geometry's extra keys, the devices) got past
# allow_inf_nan and failed SQLite's json_valid() CHECK: a plain-text 500.
@pytest.mark.parametrize("body_text,fragment", [
    ('{"geometry": %s}', "geometry.note"),
    ('{"geometry": %s, "devices": {"wheels": {"url": "loop://", "baudrate": Infinity}}}', "devices.wheels.baudrate"),
    ('{"geometry": %s, "devices": {"list": [1, -Infinity]}}', "devices.list.1"),
])
def test_non_finite_numbers_in_free_form_robot_fields_are_a_422(svc, body_text, fragment):
    import json
    geometry = json.dumps({**GEOMETRY, "note": 1}).replace('"note": 1', '"note": NaN' if "geometry.note" in fragment else '"note": 1')
    before = _robots_rows(svc)
    r = svc.client.put("/api/robots/w9", content=body_text % geometry,
                       headers={**svc.auth("admin"), "content-type": "application/json"})
    assert r.status_code == 422 and fragment in r.text and "finite" in r.text, r.text
    assert _robots_rows(svc) == before


@pytest.mark.parametrize("robot_id", ["é", "robot 1", "a" * 65, "r2d2\u00b2"])
def test_robot_names_are_ascii(svc, robot_id):
    r = svc.client.put(f"/api/robots/{robot_id}", json={"geometry": GEOMETRY}, headers=svc.auth("admin"))
    assert r.status_code == 422, r.text
    assert robot_id not in {x["id"] for x in svc.client.get("/api/robots").json()}


def test_a_bad_calibration_message_does_not_show_the_servers_scratch_path(svc):
    body = {"geometry": GEOMETRY, "calibration": "%YAML:1.0\nimage_width: 5\n"}
    r = svc.client.put("/api/robots/w9", json=body, headers=svc.auth("admin"))
    assert r.status_code == 422 and "calibration" in r.json()["detail"]
    assert "/tmp" not in r.text and "calib.yaml" not in r.text, r.text


def test_a_robot_that_lost_its_pose_is_not_served_at_its_last_one(svc):
    # The estimator dropped its pose (a set pose the fixes contradicted): the pipeline reports
    # `lost`. Its last pose must not go on answering 200 as where the robot is.
    c = svc.client
    svc.bus.publish_pose(make_pose("r1", stamp=10.0, x=1.5))
    with c.websocket_connect("/api/ws") as ws:
        assert ws.receive_json()["type"] == "pose"          # the replayed latest pose
        svc.runtime._on_event("lost", {"robot": "r1", "stamp": 11.0, "message": "the estimator has no pose any more"})
        msg = ws.receive_json()
        assert msg == {"type": "lost", "robot": "r1", "stamp": 11.0, "message": "the estimator has no pose any more"}
        r = c.get("/api/robots/r1/pose")
        assert r.status_code == 503 and "lost its localization" in r.json()["detail"]
        robots = {x["id"]: x for x in c.get("/api/robots").json()}
        assert robots["r1"]["mode"] == "LOST" and robots["r1"]["pose"] is None
        assert c.get("/api/health").json()["robots"]["r1"]["mode"] == "LOST"
        # Found again: served again, and the stream carries the new pose.
        svc.bus.publish_pose(make_pose("r1", stamp=12.0, x=2.0))
        msg = ws.receive_json()
        assert msg["type"] == "pose" and msg["x"] == 2.0
    assert c.get("/api/robots/r1/pose").json()["x"] == 2.0
    assert svc.bus.lost("r1") is None


@pytest.mark.parametrize("where,value,fragment", [
    ("geometry", "[" * 500 + "]" * 500, "nested more than"),
    ("devices", '{"x": ' + "[" * 40 + "]" * 40 + "}", "nested more than"),
    ("geometry", "[" + ",".join(["1"] * 20000) + "]", "more than"),
])
def test_deep_or_huge_free_form_robot_fields_are_refused_before_anything_is_stored(svc, where, value, fragment):
    # Regression: geometry.notes nested 500 deep was committed, then the answer (and every later GET of the
    # robot, an open read) was a plain-text 500: pydantic could not serialise it.
    import json
    geometry = json.dumps(GEOMETRY)
    if where == "geometry":
        body = '{"geometry": ' + geometry[:-1] + ', "notes": ' + value + "}}"
    else:
        body = '{"geometry": ' + geometry + ', "devices": ' + value + "}"
    before = _robots_rows(svc)
    r = svc.client.put("/api/robots/deep", content=body, headers={**svc.auth("admin"), "content-type": "application/json"})
    assert r.status_code == 422 and r.headers["content-type"] == "application/json", r.text[:300]
    assert fragment in r.json()["detail"] and where in r.json()["detail"], r.text[:300]
    assert _robots_rows(svc) == before
    assert svc.client.get("/api/robots/deep").status_code == 404


def test_an_unexpected_server_error_is_json(svc):
    svc.fleet.pipelines["r1"].diagnostics = lambda: 1 / 0
    from fastapi.testclient import TestClient
    c = TestClient(svc.app, raise_server_exceptions=False)   # not entered: the running app's lifespan stays
    r = c.get("/api/robots/r1/diagnostics")
    assert r.status_code == 500 and r.headers["content-type"] == "application/json" and "internal" in r.json()["detail"]


def test_health_names_a_disconnected_device_in_its_problems(svc):
    # Regression: "degraded" with problems: [] — the dashboard showed "Live · degraded" and no reason.
    svc.fleet.pipelines["r2"].device_health = lambda: {
        "gyro": {"connected": False, "url": "/dev/ttyUSB7", "last_error": "could not open /dev/ttyUSB7"},
        "wheels": {"connected": True}}
    h = svc.client.get("/api/health").json()
    assert h["status"] == "degraded"
    mine = [p for p in h["problems"] if "r2" in p]
    assert len(mine) == 1 and "gyro" in mine[0] and "not connected" in mine[0] and "could not open" in mine[0]


def test_health_shows_anonymous_callers_only_the_status_when_reads_need_a_login(service_factory):
    svc = service_factory(require_login_for_reads=True)
    svc.fleet.pipelines["r2"].device_health = lambda: {"gyro": {"connected": False, "url": "/dev/ttyUSB7",
                                                                "last_error": "could not open /dev/ttyUSB7"}}
    r = svc.client.get("/api/health")
    assert r.status_code == 200 and r.json()["status"] == "degraded"      # the Docker healthcheck still works
    assert set(r.json()) == {"status", "version", "schema_version"} and "ttyUSB7" not in r.text
    full = svc.client.get("/api/health", headers=svc.auth("viewer")).json()
    assert full["robots"]["r2"]["devices"]["gyro"]["url"] == "/dev/ttyUSB7" and full["problems"]


def test_pose_history_limit_keeps_the_newest_and_says_it_cut(svc):
    # Regression: ?limit=3 gave the three OLDEST poses of the whole history, with nothing saying so.
    from backend.store import robots as robot_repo
    with svc.runtime.db.write() as conn:
        for i in range(10):
            robot_repo.log_pose(conn, make_pose("r1", stamp=2000.0 + i, x=float(i)))
    c = svc.client
    r = c.get("/api/robots/r1/poses?limit=3")
    assert [p["stamp"] for p in r.json()] == [2007.0, 2008.0, 2009.0]
    assert r.headers["x-truncated"] == "true" and float(r.headers["x-oldest-stamp"]) == 2007.0
    r = c.get(f"/api/robots/r1/poses?limit=3&until={2007.0 - 1e-6}")          # the page before
    assert [p["stamp"] for p in r.json()] == [2004.0, 2005.0, 2006.0]
    r = c.get("/api/robots/r1/poses?since=2003&until=2005&limit=3")
    assert [p["stamp"] for p in r.json()] == [2003.0, 2004.0, 2005.0] and r.headers["x-truncated"] == "false"
    assert c.get("/api/robots/r1/poses").headers["x-truncated"] == "false"
    spec = c.get("/openapi.json").json()["paths"]["/api/robots/{robot_id}/poses"]["get"]
    assert "X-Truncated" in spec["responses"]["200"]["headers"] and "newest" in spec["description"]


def test_robot_geometry_numbers_are_strict(svc):
    import copy
    body = {"geometry": copy.deepcopy(GEOMETRY)}
    body["geometry"]["ticks_per_rev"] = "4096"
    r = svc.client.put("/api/robots/w9", json=body, headers=svc.auth("admin"))
    assert r.status_code == 422 and "ticks_per_rev" in r.json()["detail"], r.text


def test_a_stored_robot_that_is_not_running_says_so_instead_of_asking_for_a_set_pose(svc):
    # Its /pose said "not localized yet ... POST set-pose", and that set-pose answered 503 "no running pipeline".
    r = svc.client.put("/api/robots/w9", json={"geometry": GEOMETRY}, headers=svc.auth("admin"))
    assert r.status_code == 200 and r.json()["running"] is False and r.json()["stored"]["calibration_stored"] is False
    r = svc.client.get("/api/robots/w9/pose")
    assert r.status_code == 503 and "not running" in r.json()["detail"] and "set-pose" not in r.json()["detail"]
    assert "not localized" in svc.client.get("/api/robots/r1/pose").json()["detail"]    # a running one still asks


def test_a_robot_put_without_a_calibration_keeps_the_stored_one(svc):
    from backend.vision.calibration import StereoCalibration
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as tmp:
        StereoCalibration.ideal().save(Path(tmp) / "c.yaml")
        text = (Path(tmp) / "c.yaml").read_text()
    h = svc.auth("admin")
    assert svc.client.put("/api/robots/w9", json={"geometry": GEOMETRY, "calibration": text}, headers=h).status_code == 200
    r = svc.client.put("/api/robots/w9", json={"geometry": {**GEOMETRY, "wheel_base": 0.31}}, headers=h)
    assert r.status_code == 200 and r.json()["stored"]["calibration_stored"] is True
    assert _robots_rows(svc)[0][2] == text
    r = svc.client.put("/api/robots/w9", json={"geometry": GEOMETRY, "calibration": None}, headers=h)
    assert r.json()["stored"]["calibration_stored"] is False


def test_a_robot_configuration_that_cannot_be_served_back_is_refused_before_the_write(svc, monkeypatch):
    # The second line of defence behind the depth bound: the answer is built (and serialised) before the write.
    import json

    from backend.api import schemas
    monkeypatch.setattr(schemas, "FREE_FORM_MAX_DEPTH", 10_000)
    body = '{"geometry": ' + json.dumps(GEOMETRY)[:-1] + ', "notes": ' + "[" * 500 + "]" * 500 + "}}"
    before = _robots_rows(svc)
    r = svc.client.put("/api/robots/deep", content=body, headers={**svc.auth("admin"), "content-type": "application/json"})
    assert r.status_code == 422 and "served back" in r.json()["detail"], r.text[:300]
    assert _robots_rows(svc) == before
