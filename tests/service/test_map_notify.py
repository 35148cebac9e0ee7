"""Concurrent map edits: the pipelines and the bus hear of versions in commit order, and a late,
older version never replaces a newer one (real store, real Bus, real apply_edit)."""
from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

from backend.api.mapedit import apply_edit
from backend.bus import Bus
from backend.store import maps as map_repo
from backend.store.db import Database
from service_support import room_map


class SlowPipeline:
    """Like RobotPipeline.update_map: waits for its lock, which a vision frame may hold. The first
    notification (version 2) arrives while a frame is being processed."""

    def __init__(self):
        self.lock = threading.Lock()
        self.version = None
        self.calls = []

    def update_map(self, m):
        self.calls.append(m["version"])
        if m["version"] == 2:
            time.sleep(0.3)
        with self.lock:
            self.version = m["version"]


def test_two_concurrent_edits_leave_the_pipelines_and_the_stream_on_the_active_version(tmp_path):
    db = Database(tmp_path / "race.db")
    db.migrate()
    with db.write() as conn:
        map_repo.save_version(conn, room_map(), author="seed")
    pipeline = SlowPipeline()
    fleet, bus = SimpleNamespace(pipelines={"r1": pipeline}), Bus()
    events = bus.subscribe()

    def edit(x):
        def move(draft):
            draft["tables"][0]["x"] = x
        apply_edit(db, fleet, bus, author="ed", message=f"x={x}", if_match=None, edit=move)

    a = threading.Thread(target=edit, args=(1.40,))
    a.start()
    time.sleep(0.05)
    b = threading.Thread(target=edit, args=(1.50,))
    b.start()
    a.join()
    b.join()
    with db.read() as conn:
        active = map_repo.active_version(conn)
        assert map_repo.load(conn)["tables"][0]["x"] == 1.50
    db.close()
    assert active == 3
    assert pipeline.version == active, pipeline.calls
    versions = [m["version"] for m in events.drain() if m.get("type") == "map"]
    assert versions == sorted(versions) and versions[-1] == active


def test_robot_pipeline_ignores_a_map_version_older_than_the_one_it_holds():
    pipeline_mod = pytest.importorskip("backend.pipeline")
    devices = pytest.importorskip("drivers.devices").DeviceSet()
    robot = {"wheel_radius": 0.05, "wheel_base": 0.3, "ticks_per_rev": 4096,
             "rfid_readers": {"left": [0.11951, 0.045], "middle": [0.14951, 0.0], "right": [0.11951, -0.045]},
             "head": {"base_to_pan": [0, 0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]}}
    v1 = {**room_map(), "version": 1}
    p = pipeline_mod.RobotPipeline("r1", robot, v1, None, devices, lambda pose: None)
    v3 = {**v1, "version": 3, "tables": v1["tables"] + [{"number": 40, "x": 5.0, "y": 7.0, "radius": 0.3,
                                                         "sign_height": 1.2, "sign_yaw": 0.0}]}
    p.update_map(v3)
    assert 40 in p.localizer.numbers
    p.update_map({**v1, "version": 2})          # arrives late: older than what the robot runs on
    assert 40 in p.localizer.numbers and 40 in p.localizer.tables
    p.update_map({**v1, "version": 4})          # a newer one (table 40 deleted) is applied
    assert 40 not in p.localizer.numbers
