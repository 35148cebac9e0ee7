"""Settings from file and environment; the lifespan: seeding, the hardware path with a dead device,
and a service that keeps running when its robots cannot start."""
from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from backend.app import create_app
from backend.settings import Settings, SettingsError
from service_support import room_map

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "hardware.yaml"


def test_env_overrides_file_and_flags_override_env(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("service:\n  port: 9100\n  db: data/t.db\n  require_login_for_reads: true\n")
    s = Settings.load(cfg, env={"TABLESIDE_PORT": "9200", "TABLESIDE_CORS_ORIGINS": "https://a.example, https://b.example"})
    assert s.port == 9200 and s.require_login_for_reads is True and s.sim is False
    assert s.db_path == tmp_path / "data" / "t.db"
    assert s.cors_origins == ["https://a.example", "https://b.example"]
    assert Settings.load(cfg, env={"TABLESIDE_PORT": "9200"}, port=9300).port == 9300


@pytest.mark.parametrize("env,match", [
    ({"TABLESIDE_PORT": "eighty"}, "port"),
    ({"TABLESIDE_VIZ_ENABLED": "maybe"}, "viz_enabled"),
    ({"TABLESIDE_PORT": "99999"}, "port must be a TCP port"),    # uvicorn served 34463 and logged 99999
    ({"TABLESIDE_PORT": "-1"}, "port must be a TCP port"),
    ({"TABLESIDE_VIZ_PORT": "0"}, "viz_port must be a TCP port"),
])
def test_bad_settings_name_the_setting(env, match):
    with pytest.raises(SettingsError, match=match):
        Settings.load(env=env)


def test_bad_config_files_are_clear(tmp_path):
    (tmp_path / "a.yaml").write_text("service: [unclosed")
    with pytest.raises(SettingsError, match="not valid YAML"):
        Settings.load(tmp_path / "a.yaml", env={})
    (tmp_path / "b.yaml").write_text("service:\n  prot: 1\n")
    with pytest.raises(SettingsError, match="unknown setting.*prot"):
        Settings.load(tmp_path / "b.yaml", env={})
    (tmp_path / "c.yaml").write_text("robots:\n  - devices: {}\n")
    with pytest.raises(SettingsError, match="name"):
        Settings.load(tmp_path / "c.yaml", env={})
    with pytest.raises(SettingsError, match="cannot read"):
        Settings.load(tmp_path / "missing.yaml", env={})
    (tmp_path / "d.yaml").write_text("servce:\n  port: 9100\n")   # a misspelt section was ignored
    with pytest.raises(SettingsError, match="unknown section.*servce"):
        Settings.load(tmp_path / "d.yaml", env={})


def test_the_hardware_example_is_a_valid_configuration():
    from drivers.devices import DeviceSet

    s = Settings.load(EXAMPLE, env={})
    assert not s.sim and [r["name"] for r in s.robots] == ["waiter-1", "waiter-2"]
    for robot in s.robots:   # builds every driver (no port is opened until start)
        devices = DeviceSet.from_config(robot["devices"])
        assert {"wheels", "gyro", "head", "camera", "rfid_left", "rfid_middle", "rfid_right"} <= set(devices.drivers)
    assert s.robots[0]["geometry"]["rfid_readers"]["middle"] == [0.14951, 0.0]


def test_empty_database_is_seeded_with_the_demo_restaurant(tmp_path):
    demo = pytest.importorskip("drivers.sim.demo")
    app = create_app(Settings(db_path=tmp_path / "s.db", sim=False, viz_enabled=False))
    with TestClient(app) as c:
        m = c.get("/api/map").json()
        assert m["tables"] == sorted(demo.demo_map()["tables"], key=lambda t: t["number"])
        assert len(m["tables"]) >= 12 and m["pantry"] and len(m["tags"]) > 0
        h = c.get("/api/health").json()
        assert h["status"] == "degraded" and "no robots" in h["problems"][-1]
    with TestClient(create_app(Settings(db_path=tmp_path / "s.db", sim=False, viz_enabled=False))) as c:
        assert len(c.get("/api/map/versions").json()) == 1      # seeded once, not on every start


def test_a_configured_map_file_is_imported_into_an_empty_database(tmp_path):
    (tmp_path / "map.json").write_text(json.dumps(room_map()))
    app = create_app(Settings(db_path=tmp_path / "m.db", sim=False, viz_enabled=False, map_file=tmp_path / "map.json"))
    with TestClient(app) as c:
        assert c.get("/api/map").json()["name"] == "test room"
        assert c.get("/api/map/versions").json()[0]["author"] == "import"


def _hardware_robot(tmp_path, **wheels) -> dict:
    """A robot geometry (the paper's reader layout, a 1.1 m head) with these wheel values, and an
    ideal stereo calibration saved beside it as calib.yaml."""
    pytest.importorskip("backend.pipeline")
    calibration = pytest.importorskip("backend.vision.calibration")
    calibration.StereoCalibration.ideal().save(tmp_path / "calib.yaml")
    return {**wheels, "rfid_readers": {"left": [0.11951, 0.045], "middle": [0.14951, 0.0], "right": [0.11951, -0.045]},
            "head": {"base_to_pan": [0, 0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]}}


def test_hardware_robot_with_a_dead_device_is_a_warning_not_a_crash(tmp_path):
    geometry = {**_hardware_robot(tmp_path, wheel_radius=0.05, wheel_base=0.3, ticks_per_rev=4096),
                "calibration": "calib.yaml"}
    robots = [{"name": "w1", "geometry": geometry, "calibration": "calib.yaml", "_base": str(tmp_path),
               "devices": {"gyro": {"url": str(tmp_path / "no-such-tty")}}},
              {"name": "w2", "geometry": geometry, "calibration": "missing.yaml", "_base": str(tmp_path),
               "devices": {}}]
    (tmp_path / "map.json").write_text(json.dumps(room_map()))
    app = create_app(Settings(db_path=tmp_path / "h.db", sim=False, viz_enabled=False, robots=robots,
                              map_file=tmp_path / "map.json"))
    with TestClient(app) as c:
        deadline = time.time() + 5
        while time.time() < deadline:
            h = c.get("/api/health").json()
            gyro = h["robots"].get("w1", {}).get("devices", {}).get("gyro", {})
            if gyro.get("connected") is False:
                break
            time.sleep(0.1)
        assert h["status"] == "degraded" and gyro.get("connected") is False
        assert any("w2" in p for p in h["problems"])               # the robot that could not start is named
        assert c.get("/api/robots/w1").json()["geometry"]["wheel_base"] == 0.3


def test_robots_waiting_for_a_map_start_when_one_is_imported(tmp_path, monkeypatch):
    """A hardware install starts with no map; the first import starts its robots, no restart."""
    import sys
    import types

    from backend.store import users as user_repo
    from backend.store.db import Database
    from service_support import FakeFleet

    started = []

    def start_sim_fleet(map_file, publish, on_event=None, robots=2, seed=0):
        started.append(map_file["version"])
        return FakeFleet()

    monkeypatch.setitem(sys.modules, "backend.pipeline", types.SimpleNamespace(start_sim_fleet=start_sim_fleet))
    db = Database(tmp_path / "w.db")
    db.migrate()
    with db.write() as conn:
        token = user_repo.add_user(conn, "ed", "editor")
    db.close()
    app = create_app(Settings(db_path=tmp_path / "w.db", sim=True, viz_enabled=False, seed_demo=False))
    with TestClient(app) as c:
        h = c.get("/api/health").json()
        assert h["status"] == "degraded" and "no map yet" in h["problems"][-1] and not started
        r = c.put("/api/map", json=room_map(), headers={"Authorization": f"Bearer {token}", "If-Match": "*"})
        assert r.status_code == 200, r.text
        deadline = time.time() + 5
        while time.time() < deadline and not c.get("/api/health").json()["robots"]:
            time.sleep(0.05)
        assert started == [r.json()["version"]]
        assert set(c.get("/api/health").json()["robots"]) == {"r1", "r2"}


def test_serve_refuses_a_broken_map_file_before_starting(tmp_path):
    import subprocess
    import sys

    bad = room_map()
    bad["tables"].append(dict(bad["tables"][0]))           # duplicate number
    (tmp_path / "map.json").write_text(json.dumps(bad))
    (tmp_path / "c.yaml").write_text(f"service:\n  db: t.db\nmap: map.json\n")
    r = subprocess.run([sys.executable, "-m", "backend.cli", "serve", "--config", str(tmp_path / "c.yaml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "table number 1 is used twice" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "map.json").write_text("{ not json")
    r = subprocess.run([sys.executable, "-m", "backend.cli", "serve", "--config", str(tmp_path / "c.yaml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "not JSON" in r.stderr
    assert not (tmp_path / "t.db").exists()                 # nothing was created


def _hardware_app(tmp_path, robot: dict):
    (tmp_path / "map.json").write_text(json.dumps(room_map()))
    return create_app(Settings(db_path=tmp_path / "hw.db", sim=False, viz_enabled=False, map_file=tmp_path / "map.json",
                               robots=[{**robot, "_base": str(tmp_path)}]))


def _robot_row(db_path, name):
    import sqlite3
    conn = sqlite3.connect(db_path)
    try:
        return conn.execute("SELECT geometry, calibration, devices FROM robots WHERE name = ?", (name,)).fetchone()
    finally:
        conn.close()


def test_a_robot_configuration_stored_over_the_api_survives_a_restart_and_is_used(tmp_path):
    # Regression: PUT /api/robots/{id} promised "used at the next start", but the next start overwrote the row
    # from the configuration file (calibration NULL, devices replaced) and nothing read what was stored.
    from backend.store import users as user_repo
    from backend.store.db import Database

    geometry = _hardware_robot(tmp_path, wheel_radius=0.0635, wheel_base=0.392, ticks_per_rev=2048)
    robot = {"name": "hw1", "geometry": geometry, "calibration": "calib.yaml", "devices": {}}
    db = Database(tmp_path / "hw.db")
    db.migrate()
    with db.write() as conn:
        token = user_repo.add_user(conn, "boss", "admin")
    db.close()
    admin = {"Authorization": f"Bearer {token}"}
    stored_calib = pytest.importorskip("backend.vision.calibration").StereoCalibration.ideal(fx=500.0)
    stored_calib.save(tmp_path / "other.yaml")
    mine = {**geometry, "wheel_radius": 0.07}
    gyro = {"gyro": {"url": str(tmp_path / "no-such-tty")}}

    with TestClient(_hardware_app(tmp_path, robot)) as c:
        first = c.get("/api/robots/hw1").json()
        assert first["running"] and first["stored"]["calibration_stored"] and first["stored"]["devices"] == {}
        r = c.put("/api/robots/hw1", headers=admin,
                  json={"geometry": mine, "devices": gyro, "calibration": (tmp_path / "other.yaml").read_text()})
        assert r.status_code == 200, r.text
        assert r.json()["stored"]["devices"] == gyro and r.json()["geometry"]["wheel_radius"] == 0.07

    # The next start, the configuration file unchanged: the admin's configuration is what the robot runs on.
    app = _hardware_app(tmp_path, robot)
    with TestClient(app) as c:
        d = c.get("/api/robots/hw1").json()
        assert d["running"] and d["geometry"]["wheel_radius"] == 0.07
        assert d["stored"] == {**d["stored"], "devices": gyro, "calibration_stored": True}
        assert "gyro" in d["devices"]                       # the stored device is the one running
        pipeline = app.state.runtime.fleet.pipelines["hw1"]
        assert pipeline.calib.fx == pytest.approx(500.0)
    geometry_json, calib_text, devices_json = _robot_row(tmp_path / "hw.db", "hw1")
    assert json.loads(geometry_json)["wheel_radius"] == 0.07 and calib_text and json.loads(devices_json) == gyro

    # The deployer edits the file's geometry: that field is the newest word and wins; the others stay the admin's.
    robot2 = {**robot, "geometry": {**geometry, "wheel_base": 0.41}}
    with TestClient(_hardware_app(tmp_path, robot2)) as c:
        d = c.get("/api/robots/hw1").json()
        assert d["geometry"]["wheel_base"] == 0.41 and d["geometry"]["wheel_radius"] == 0.0635
        assert d["stored"]["devices"] == gyro and d["stored"]["calibration_stored"]

    # A file that names no calibration never clears the stored one.
    robot3 = {k: v for k, v in robot2.items() if k != "calibration"}
    with TestClient(_hardware_app(tmp_path, robot3)) as c:
        d = c.get("/api/robots/hw1").json()
        assert d["running"] and d["stored"]["calibration_stored"]
    assert _robot_row(tmp_path / "hw.db", "hw1")[1]


def test_a_map_file_goes_through_the_apis_schema_angles_wrapped(tmp_path):
    # Regression: the start-up import checked only validate_map, so it stored what PUT /api/map refuses
    # (an unwrapped angle here; table 1500, a colour that is not one, a uid that is not hex below).
    import math

    from backend.store import users as user_repo
    from backend.store.db import Database

    m = room_map()
    m["tables"][0]["sign_yaw"] = 40.0
    (tmp_path / "map.json").write_text(json.dumps(m))
    db = Database(tmp_path / "m.db")
    db.migrate()
    with db.write() as conn:
        token = user_repo.add_user(conn, "ed", "editor")
    db.close()
    app = create_app(Settings(db_path=tmp_path / "m.db", sim=False, viz_enabled=False, seed_demo=False,
                              map_file=tmp_path / "map.json"))
    with TestClient(app) as c:
        exported = c.get("/api/map").json()
        assert -math.pi < exported["tables"][0]["sign_yaw"] <= math.pi
        assert exported["tables"][0]["sign_yaw"] == pytest.approx(math.remainder(40.0, 2 * math.pi))
        assert c.post("/api/map/validate", json=exported).json()["ok"] is True
        r = c.put("/api/map", json=exported, headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 200, r.text


@pytest.mark.parametrize("change,fragment", [
    (lambda m: m["tables"][0].update(number=1500), "tables.0.number: Input should be less than or equal to 999"),
    (lambda m: m["tables"][0].update(sign_colour="purple"), "tables.0.sign_colour: String should match pattern"),
    (lambda m: m["tags"][0].update(uid="not-hex!"), "tags.0.uid: String should match pattern"),
    (lambda m: m.update(version=3, robots=[]), "robots: Extra inputs are not permitted"),
])
def test_a_map_file_the_api_would_refuse_is_refused_at_serve_time_with_the_apis_message(tmp_path, svc, change,
                                                                                         fragment):
    from backend.app import check_map_file

    m = room_map()
    change(m)
    (tmp_path / "map.json").write_text(json.dumps(m))
    with pytest.raises(ValueError) as err:
        check_map_file(tmp_path / "map.json")
    assert fragment in str(err.value) and "cannot be imported" in str(err.value)
    # PUT /api/map answers the same body with the same words
    r = svc.client.put("/api/map", json=m, headers=svc.auth("editor"))
    assert r.status_code == 422 and fragment in r.json()["detail"], r.text


def test_serve_refuses_a_map_file_with_a_table_number_the_api_refuses(tmp_path):
    import subprocess
    import sys

    bad = room_map()
    bad["tables"][0]["number"] = 1500
    (tmp_path / "map.json").write_text(json.dumps(bad))
    (tmp_path / "c.yaml").write_text("service:\n  db: t.db\nmap: map.json\n")
    r = subprocess.run([sys.executable, "-m", "backend.cli", "serve", "--config", str(tmp_path / "c.yaml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "tables.0.number: Input should be less than or equal to 999" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "t.db").exists()
