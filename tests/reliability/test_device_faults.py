"""Device faults while a robot runs: DEVICES' pty emulators inject garbage, bad checksums,
truncated replies, silence and unplug/replug into each serial device, and the camera stops
delivering frames or delivers them faster than vision keeps up. ENGINE's RobotPipeline over the
real drivers must keep publishing, show the fault (device health, the service's /api/health,
the WebSocket), recover by itself, and keep the pose bounded and honest.

The robot drives a slow circle (fault_rig.CircleWorld) so a device that stops shows in the estimate.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from fault_rig import FaultRig, as_fleet

SERIAL = ("wheels", "gyro", "head", "rfid_middle")
ROOM = (0.0, 0.0, 10.0, 8.0)   # the demo restaurant


@pytest.fixture
def rig():
    r = FaultRig(camera=True).start()
    try:
        r.wait_connected(SERIAL + ("camera",))
        yield r
    finally:
        r.close()


def assert_bounded(poses: list[dict]) -> None:
    assert poses, "nothing was published"
    for p in poses:
        vals = [p["x"], p["y"], p["yaw"], *p["cov"]]
        assert all(math.isfinite(v) for v in vals), p
        assert ROOM[0] - 1 <= p["x"] <= ROOM[2] + 1 and ROOM[1] - 1 <= p["y"] <= ROOM[3] + 1, p
        assert -math.pi < p["yaw"] <= math.pi
        cov = np.array(p["cov"]).reshape(3, 3)
        assert np.allclose(cov, cov.T, atol=1e-9) and np.all(np.linalg.eigvalsh(cov) > -1e-12), p


def position_error(rig: FaultRig, pose: dict) -> float:
    x, y, _ = rig.truth_now()
    return math.hypot(pose["x"] - x, pose["y"] - y)


def publish_rate(poses: list[dict], seconds: float) -> float:
    return len(poses) / seconds


def frames(rig: FaultRig, device: str) -> int:
    return rig.pipeline.device_health()[device]["frames"]


def errors(rig: FaultRig, device: str) -> int:
    return rig.pipeline.device_health()[device]["errors"]


def test_garbage_bad_checksums_truncation_and_silence_on_every_serial_device(rig):
    time.sleep(0.5)
    for device in SERIAL:
        emu = rig.emulators[device]
        err0 = errors(rig, device)
        mark = rig.mark()
        emu.inject("garbage", count=5)
        emu.inject("bad_checksum", count=5)
        emu.inject("truncate", count=5)
        time.sleep(0.8)
        emu.inject("silence", duration=0.6)
        time.sleep(1.0)
        f0 = frames(rig, device)
        rig.wait_for(lambda: frames(rig, device) > f0 + 3, what=f"{device} delivering frames again")
        health = rig.pipeline.device_health()[device]
        assert health["connected"], health
        assert health["errors"] > err0, f"{device}: the injected faults were not counted: {health}"
        assert health["last_error"], health
        during = rig.poses_since(mark)
        assert publish_rate(during, 1.8) > 20, f"publishing stalled while {device} misbehaved"
        assert_bounded(during)
    faults = [d["device"] for kind, d in rig.events if kind == "device_fault"]
    assert set(SERIAL) <= set(faults), faults
    # Nothing corrupt got into the estimate: still on the circle (odometry and gyro both kept). The
    # wheels' silence counts as an outage; the increment ending it is replayed under the gyro
    # readings of the gap, so its turn is applied once (tests/engine/test_outages.py).
    err = position_error(rig, rig.poses[-1])
    assert err < 0.10, f"position error {err:.3f} m after the faults"
    # The heading itself: the gyro holds it to a fraction of a degree (0.4-0.5° in three runs); a
    # turn counted twice over the wheels' ~1 s silence on this circle (0.25 rad/s) is many degrees.
    _, _, yaw_true = rig.truth_now()
    yaw_err = abs(math.remainder(rig.poses[-1]["yaw"] - yaw_true, 2 * math.pi))
    assert yaw_err < math.radians(2.0), f"heading off by {math.degrees(yaw_err):.2f} deg after the faults"


def test_wheels_unplugged_and_replugged(rig):
    time.sleep(0.5)
    rig.emulators["wheels"].inject("unplug")
    h = rig.wait_for(lambda: (not rig.pipeline.device_health()["wheels"]["connected"])
                     and rig.pipeline.device_health()["wheels"], what="wheels shown disconnected")
    assert h["last_error"] and h.get("warning"), h
    mark = rig.mark()
    time.sleep(1.5)
    during = rig.poses_since(mark)
    assert publish_rate(during, 1.5) > 20        # the robot is still published without its wheels
    assert_bounded(during)
    assert {n: d["connected"] for n, d in rig.pipeline.device_health().items() if n != "wheels"} == \
        {n: True for n in ("gyro", "head", "rfid_middle", "camera")}
    rig.emulators["wheels"].inject("replug")
    rig.wait_connected(["wheels"], timeout=10)
    f0 = frames(rig, "wheels")
    rig.wait_for(lambda: frames(rig, "wheels") > f0 + 5, what="wheel frames after replug")
    time.sleep(0.3)
    # Cumulative encoder counts: the distance driven while unplugged is recovered on replug.
    assert position_error(rig, rig.poses[-1]) < 0.10
    assert rig.pipeline.device_health()["wheels"]["counters"]["reconnects"] >= 1


def test_wheel_outage_grows_the_covariance_to_cover_the_truth(rig):
    time.sleep(0.5)
    rig.emulators["wheels"].inject("unplug")
    time.sleep(1.5)
    pose = rig.poses[-1]
    sigma = math.sqrt(max(pose["cov"][0], pose["cov"][4]))
    assert position_error(rig, pose) < 3 * sigma, (position_error(rig, pose), sigma)
    # ... and the pose says so: no odometry behind it, the mode degraded.
    assert pose["mode"] == "DEGRADED" and "odometry" not in pose["sources"], pose


def test_gyro_unplugged_yaw_uncertainty_grows_then_recovers(rig):
    time.sleep(1.0)
    # Poses published while every motion source was briefly silent carry the unknown-motion growth
    # (a loaded host can stall the emulated devices for a moment): they are not the wheels' and gyro's
    # uncertainty, so neither baseline is taken from them.
    def predicted(poses):
        return [p for p in poses if "unknown_motion" not in p["sources"]]

    before = predicted(rig.poses[-20:])
    assert before, "no pose from the wheels and gyro before the unplug"
    yaw_var_before = float(np.median([p["cov"][8] for p in before]))
    rig.emulators["gyro"].inject("unplug")
    rig.wait_for(lambda: not rig.pipeline.device_health()["gyro"]["connected"], what="gyro shown disconnected")
    mark = rig.mark()
    time.sleep(1.5)
    during = rig.poses_since(mark)
    assert_bounded(during)
    real = predicted(during)
    assert len(real) > 20, "the wheels stopped predicting"
    yaw_var = [p["cov"][8] for p in real]
    start = min(yaw_var[:5])
    assert yaw_var[-1] > 1.3 * start and yaw_var[-1] > yaw_var_before, (start, yaw_var[-1], yaw_var_before)
    # While the wheels keep predicting, the stamp moves on with the robot.
    assert during[-1]["stamp"] > during[0]["stamp"] + 1.0
    rig.emulators["gyro"].inject("replug")
    rig.wait_connected(["gyro"], timeout=10)
    peak = yaw_var[-1]
    rig.wait_for(lambda: rig.poses[-1]["cov"][8] < 0.8 * peak, what="yaw variance shrinking after the gyro is back")
    _, _, yaw_true = rig.truth_now()
    assert abs(math.remainder(rig.poses[-1]["yaw"] - yaw_true, 2 * math.pi)) < math.radians(5)


def test_rfid_reader_and_head_unplugged_are_warnings_not_failures(rig):
    time.sleep(0.3)
    for device in ("rfid_middle", "head"):
        rig.emulators[device].inject("unplug")
    rig.wait_for(lambda: not any(rig.pipeline.device_health()[d]["connected"] for d in ("rfid_middle", "head")),
                 what="rfid and head shown disconnected")
    health = rig.pipeline.device_health()
    assert "localization continues" in health["rfid_middle"]["warning"]
    mark = rig.mark()
    time.sleep(1.0)
    assert publish_rate(rig.poses_since(mark), 1.0) > 20
    assert position_error(rig, rig.poses[-1]) < 0.10          # wheels and gyro carry on
    for device in ("rfid_middle", "head"):
        rig.emulators[device].inject("replug")
    rig.wait_connected(["rfid_middle", "head"], timeout=10)
    f0 = frames(rig, "head")
    rig.wait_for(lambda: frames(rig, "head") > f0 + 3, what="head angles after replug")


def test_camera_loss_is_reported_and_recovers(rig):
    time.sleep(0.3)
    err0 = errors(rig, "camera")
    mark = rig.mark()
    rig.camera_ok.clear()           # the camera stops delivering frames
    rig.wait_for(lambda: errors(rig, "camera") >= err0 + 5, what="camera errors counted")
    health = rig.pipeline.device_health()["camera"]
    assert "frame" in health["last_error"], health
    assert health["counters"]["reconnects"] >= 1       # after max_failures it is released and reopened
    faults = [d for kind, d in rig.events if kind == "device_fault" and d["device"] == "camera"]
    assert faults, "no camera DeviceFault reached the pipeline's on_event"
    assert publish_rate(rig.poses_since(mark), 1.0) > 20
    rig.camera_ok.set()
    f0 = frames(rig, "camera")
    rig.wait_for(lambda: frames(rig, "camera") > f0 + 2, what="camera frames after recovery")
    assert_bounded(rig.poses_since(mark))


def test_slow_vision_drops_frames_without_delaying_odometry():
    """A camera at 30 Hz and a vision stage that takes far longer than a frame: stale pairs are
    dropped and counted, never queued, and odometry poses keep coming while vision is busy.

    Vision is held inside one call until the test has seen odometry go on without it, so the test
    proves the decoupling without a wall-clock bound. (A bound on the gaps between stamps measured
    the host's load instead: on a loaded machine the emulated serial devices themselves miss their
    reply timeouts now and then, vision or not.)"""
    import threading

    from backend.vision.calibration import StereoCalibration

    slow_calls = []
    release = threading.Event()

    def stuck_locate(left, right, calib):   # the vision stage's cost, without its answer
        slow_calls.append(time.monotonic())
        release.wait(30)
        return []

    r = FaultRig(camera=True, calib=StereoCalibration.ideal(), camera_rate_hz=30.0)
    r.pipeline._locate = stuck_locate
    r.start()
    try:
        r.wait_connected(SERIAL + ("camera",))
        r.wait_for(lambda: slow_calls, what="vision called")
        mark = r.mark()
        stamp0 = r.poses[-1]["stamp"] if r.poses else 0.0
        dropped0 = r.pipeline.diagnostics()["counters"]["frames_dropped"] + r.devices.dropped_frames

        def odometry_went_on():
            moved = [p for p in r.poses_since(mark) if "odometry" in p["sources"]]
            return len(moved) >= 30 and moved[-1]["stamp"] > stamp0 + 1.0

        r.wait_for(odometry_went_on, timeout=20, what="odometry poses while vision is busy")
        diag = r.pipeline.diagnostics()
        dropped = diag["counters"]["frames_dropped"] + r.devices.dropped_frames - dropped0
        assert len(slow_calls) == 1, "a second vision call started while the first was still running"
        assert dropped >= 20, diag["counters"]   # the frames that came meanwhile were dropped, not queued
        assert_bounded(r.poses_since(mark))
        release.set()
        # Once vision is free again it takes the newest pair, not a backlog: one call per pair it is
        # handed, and the frames in between keep being dropped.
        calls = len(slow_calls)
        r.wait_for(lambda: len(slow_calls) >= calls + 3, what="vision called again after it was freed")
        assert r.pipeline.diagnostics()["counters"]["frames_dropped"] + r.devices.dropped_frames - dropped0 >= dropped
        rig_error = position_error(r, r.poses[-1])
        assert rig_error < 0.10, rig_error
    finally:
        release.set()
        r.close()


def test_the_service_shows_device_faults_on_health_and_websocket(tmp_path):
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.settings import Settings

    app = create_app(Settings(db_path=tmp_path / "s.db", sim=False, viz_enabled=False))
    with TestClient(app) as client:
        runtime = app.state.runtime
        r = FaultRig(camera=True)
        r.publish_hook = runtime.bus.publish_pose
        r.event_hook = lambda kind, data: runtime._on_event(kind, data)
        r.start()
        try:
            r.wait_connected(SERIAL + ("camera",))
            runtime.fleet = as_fleet(r.pipeline)
            r.wait_for(lambda: client.get("/api/health").json()["status"] == "ok", what="health ok")
            health = client.get("/api/health").json()
            assert health["robots"]["r1"]["devices"]["wheels"]["connected"] is True
            with client.websocket_connect("/api/ws") as ws:
                r.emulators["wheels"].inject("unplug")
                device_msgs = []
                deadline = time.monotonic() + 10
                while time.monotonic() < deadline and not any(m.get("device") == "wheels" for m in device_msgs):
                    msg = ws.receive_json()
                    if msg.get("type") == "device":
                        device_msgs.append(msg)
                assert any(m.get("device") == "wheels" and m.get("robot") == "r1" and m.get("message")
                           for m in device_msgs), device_msgs
            degraded = r.wait_for(lambda: (lambda h: h if h["status"] == "degraded" else None)(
                client.get("/api/health").json()), what="health degraded")
            wheels = degraded["robots"]["r1"]["devices"]["wheels"]
            assert wheels["connected"] is False and wheels["warning"]
            assert degraded["robots"]["r1"]["mode"] in ("TRACKING", "PRECISE", "DEGRADED")
            pose = client.get("/api/robots/r1/pose")
            assert pose.status_code == 200 and len(pose.json()["cov"]) == 9
            assert client.get("/api/robots/r1/devices").json()["wheels"]["connected"] is False
            r.emulators["wheels"].inject("replug")
            r.wait_for(lambda: client.get("/api/health").json()["status"] == "ok", timeout=10,
                       what="health ok again after replug")
        finally:
            runtime.fleet = None
            r.close()


def test_pipeline_events_reach_the_bus_with_their_kind(tmp_path):
    from backend.app import Runtime
    from backend.settings import Settings

    runtime = Runtime(Settings(db_path=tmp_path / "e.db", sim=False, viz_enabled=False))
    sub = runtime.bus.subscribe()
    runtime._on_event("localization", {"robot": "r1", "t": 1.0, "event": "set_pose", "x": 1.0, "y": 2.0, "yaw": 0.0})
    runtime._on_event("device_fault", {"robot": "r1", "device": "wheels", "message": "link lost"})
    msgs = sub.drain()
    assert [m["type"] for m in msgs] == ["localization", "device"]
    assert msgs[1]["device"] == "wheels" and msgs[1]["robot"] == "r1" and msgs[1]["message"] == "link lost"
