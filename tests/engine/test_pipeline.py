"""RobotPipeline over a device set: live threads, ≥ 50 Hz poses, set pose, failed devices."""
from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import numpy as np

from backend.pipeline import Localizer, PublishSchedule, RobotPipeline
from drivers.devices import DeviceSet, LogDeviceSet
from drivers.events import DeviceFault, GyroYaw, TagRead, WheelTicks
from engine_synthetic import WHEEL_BASE, SyntheticRun

ROBOT = {"wheel_radius": 0.05, "wheel_base": WHEEL_BASE, "ticks_per_rev": 4096,
         "rfid_readers": {"left": [0.11951, 0.045], "middle": [0.14951, 0.0], "right": [0.11951, -0.045]},
         "head": {"base_to_pan": [0.0, 0.0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]}}
MAP = {"name": "m", "tables": [{"number": 1, "x": 1.0, "y": 1.0, "sign_height": 1.2}], "tags": []}
TICKS_PER_M = 4096 / (2 * math.pi * 0.05)


def synthetic_log(logdir: Path, seconds: float, seed: int = 0) -> SyntheticRun:
    """Wheels and gyro at 50 Hz from the synthetic robot, with truth, as a sensor log."""
    run = SyntheticRun(seed, slip=0.0)
    logdir.mkdir(parents=True)
    (logdir / "robot.json").write_text(json.dumps(ROBOT))
    left = right = 0.0
    with (logdir / "log.jsonl").open("w") as fh:
        for _ in range(int(seconds / 0.02)):
            inc = run.step()
            left += inc.d_left
            right += inc.d_right
            g = run.gyro()
            fh.write(json.dumps({"t": run.t, "type": "wheels", "left_ticks": int(left * TICKS_PER_M),
                                 "right_ticks": int(right * TICKS_PER_M)}) + "\n")
            fh.write(json.dumps({"t": run.t, "type": "gyro", "yaw": g.yaw}) + "\n")
            fh.write(json.dumps({"t": run.t, "type": "truth", "x": float(run.pose[0]), "y": float(run.pose[1]),
                                 "yaw": float(run.pose[2])}) + "\n")
    return run


def test_pipeline_publishes_at_50hz_after_set_pose(tmp_path):
    run = synthetic_log(tmp_path / "log", seconds=3.0)
    devices = LogDeviceSet(tmp_path / "log", realtime=True, speed=1.0, load_images=False)
    published: list[dict] = []
    events: list[tuple[str, dict]] = []
    lock = threading.Lock()

    def publish(p):
        with lock:
            published.append(p)

    pipe = RobotPipeline("r1", ROBOT, MAP, None, devices, publish, on_event=lambda k, d: events.append((k, d)))
    truth = dict((round(t, 2), p) for t, p in run.truth)
    pipe.start()
    try:
        time.sleep(0.2)
        assert pipe.pose() is None           # LOST: nothing to publish
        start = truth[round(pipe.diagnostics()["t"], 2)]
        pipe.set_pose(float(start[0]), float(start[1]), float(start[2]), np.diag([1e-4, 1e-4, 1e-4]))
        time.sleep(1.0)
        with lock:
            n = len(published)
            last = published[-1]
    finally:
        pipe.close()
    assert n >= 10      # the rate itself is the schedule's (below), not a timed test
    assert set(last) == {"robot", "stamp", "frame", "x", "y", "yaw", "cov", "mode", "sources"}
    assert last["robot"] == "r1" and last["frame"] == "map" and len(last["cov"]) == 9
    assert last["mode"] == "TRACKING" and "set_pose" in last["sources"]
    # Odometry from the staff pose follows the truth (no slip in this log). The staff pose is the
    # truth at the time the test read, and the pipeline applies it at its own time when set_pose
    # runs (a loaded machine puts 100 ms and more between them): the robot's motion since the pose
    # was applied is carried on from the staff pose.
    applied = [d for k, d in events if k == "localization" and d["event"] == "set_pose"]
    assert applied
    t_applied = applied[-1]["t"]
    a, b = truth[round(t_applied, 2)], truth[round(last["stamp"], 2)]
    dx, dy = b[0] - a[0], b[1] - a[1]
    c, s_ = math.cos(start[2] - a[2]), math.sin(start[2] - a[2])  # the truth's motion, in the staff pose's frame
    expect = (start[0] + c * dx - s_ * dy, start[1] + s_ * dx + c * dy)
    assert math.hypot(last["x"] - expect[0], last["y"] - expect[1]) < 0.05, (last, expect, t_applied)
    d = pipe.diagnostics()
    assert d["robot"] == "r1" and d["published"] >= n


def test_publish_schedule_keeps_50hz_through_jitter_and_restarts_after_a_stall():
    rng = np.random.default_rng(0)
    sched = PublishSchedule(now=0.0)
    now, published = 0.0, 0
    while now < 10.0:
        # The event loop wakes at the schedule's timeout, late by up to 8 ms of jitter.
        now += sched.timeout(now) + rng.uniform(0.0, 0.008)
        published += sched.due(now)
    assert published / 10.0 >= 50.0
    # A 1 s stall gives one publish, then the fixed rate again, not a burst of 60.
    now += 1.0
    assert sched.due(now) and not sched.due(now + 0.001)


class BrokenCamera:
    """A camera that cannot be opened (unplugged)."""

    emit = None

    def start(self):
        raise OSError("camera /dev/video0 not found")

    def close(self):
        pass

    def health(self):
        return {"device": "camera", "connected": False, "frames": 0, "errors": 1, "last_seen": None}


class ListDriver:
    """Emits pre-made events from a thread, like a driver would."""

    def __init__(self, events, delay=0.001):
        self.events = events
        self.delay = delay
        self.emit = None
        self._th = None

    def start(self):
        def run():
            for e in self.events:
                self.emit(e)
                time.sleep(self.delay)
        self._th = threading.Thread(target=run, daemon=True)
        self._th.start()

    def close(self):
        if self._th:
            self._th.join(timeout=2)

    def health(self):
        return {"device": "list", "connected": True, "frames": len(self.events), "errors": 0, "last_seen": None}


def test_failed_camera_is_a_warning_not_a_crash():
    now = time.time()
    evs = [WheelTicks(now + 0.02 * k, 10 * k, 10 * k) for k in range(50)]
    evs.append(DeviceFault(now + 1.0, "camera", "frame timeout"))
    devices = DeviceSet({"wheels": ListDriver(evs)}, camera=BrokenCamera())
    faults = []
    pipe = RobotPipeline("r2", ROBOT, MAP, None, devices, lambda p: None,
                         on_event=lambda k, d: faults.append(d) if k == "device_fault" else None)
    pipe.start()
    try:
        time.sleep(0.4)
        health = pipe.device_health()
        diag = pipe.diagnostics()
    finally:
        pipe.close()
    assert any("did not start cleanly" in w for w in diag["warnings"])
    assert health["camera"]["connected"] is False and "warning" in health["camera"]
    assert diag["counters"]["faults"] >= 1 and faults and faults[0]["device"] == "camera"


class RecordingHead(ListDriver):
    def __init__(self):
        super().__init__([])
        self.commands = []

    def command(self, pan, tilt):
        self.commands.append((pan, tilt))


def test_lost_with_too_few_signs_turns_the_head():
    from drivers.events import StereoFrame
    now = time.time()
    img = np.zeros((4, 4, 3), np.uint8)
    frames = [StereoFrame(now + 0.5 * k, img, img) for k in range(16)]
    head = RecordingHead()
    # A frame every 0.1 s of wall time: vision keeps up even on a loaded machine.
    devices = DeviceSet({"camera": ListDriver(frames, delay=0.1), "head": head})
    seen = []

    def one_sign(left, right, calib):
        seen.append(1)
        return []          # nothing readable in view

    pipe = RobotPipeline("r3", ROBOT, MAP, object(), devices, lambda p: None, locate=one_sign)
    pipe.start()
    try:
        deadline = time.monotonic() + 20.0
        while len(head.commands) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        pipe.close()
    assert seen, "vision never ran"
    assert len(head.commands) >= 2
    pans = [p for p, _ in head.commands]
    assert len(set(pans)) == len(pans) and all(abs(p) <= math.radians(150) + 1e-9 for p in pans)


def test_tag_pass_becomes_one_fix_at_its_middle():
    loc = Localizer(ROBOT, MAP)
    loc.set_pose(0.0, 1.0, 2.0, 0.0, np.diag([0.02 ** 2, 0.02 ** 2, 1e-4]))
    k = TICKS_PER_M * 0.1 * 0.04    # 0.1 m/s, 40 ms per wheels line
    reader_x = 1.0 + 0.14951
    reads = 0
    for i in range(1, 30):
        t = 0.04 * i
        loc.handle(WheelTicks(t, int(k * i), int(k * i)))
        # The middle reader passes over a tag at x = reader_x + 0.5 (reached at t = 0.5 s), read for ±0.1 s.
        if abs(t - 0.5) <= 0.1:
            loc.handle(TagRead(t, "middle", "04AABBCCDDEEFF", reader_x + 0.05, 2.0))
            reads += 1
    fixes = [f for f in loc.estimator.fixes if f["source"] == "rfid"]
    assert len(fixes) == 1
    assert abs(fixes[0]["t"] - 0.5) < 0.03
    assert reads >= 5 and loc.counters["tag_reads"] == reads
    assert loc.pose()["mode"] == "PRECISE"
    # An unknown reader name is counted, not used.
    loc.handle(TagRead(1.3, "rear", "04AABBCCDDEEFF", 0.0, 0.0))
    assert loc.counters["tag_unknown_reader"] == 1


def test_encoder_jump_is_ignored_with_a_fault():
    loc = Localizer(ROBOT, MAP)
    loc.set_pose(0.0, 1.0, 2.0, 0.0)
    loc.handle(WheelTicks(0.0, 0, 0))
    loc.handle(WheelTicks(0.02, 10_000_000, 10_000_000))    # 766 m in 20 ms: a reset, not motion
    assert loc.counters["faults"] == 1
    assert abs(loc.pose()["x"] - 1.0) < 1e-9
    loc.handle(GyroYaw(0.04, 0.3))
    assert loc.pose() is not None


def test_vision_observations_without_range_or_number_are_counted_not_used():
    from types import SimpleNamespace as NS
    two = {"tables": [{"number": 1, "x": 1.0, "y": 1.0}, {"number": 2, "x": 2.0, "y": 1.0}]}
    loc = Localizer(ROBOT, two)
    signs = [NS(number=1, position=None, cov=None, center_px=(10.0, 20.0), radius_px=5.0, score=0.9),
             NS(number=None, position=np.array([0.0, 0.0, 2.0]), cov=np.eye(3) * 1e-4, center_px=None,
                radius_px=None, score=0.2),
             NS(number=99, position=np.array([0.0, 0.0, 2.0]), cov=np.eye(3) * 1e-4, center_px=None,
                radius_px=None, score=0.9),
             NS(number=2, position=np.array([0.0, 0.0, float("nan")]), cov=np.eye(3), center_px=None,
                radius_px=None, score=0.9)]
    loc.observe(0.0, signs)
    c = loc.counters
    assert (c["signs_no_range"], c["signs_unreadable"], c["signs_unknown"]) == (1, 2, 1)
    assert loc.estimator.mode == "LOST" and sum(loc.estimator.rejected.values()) == 0
    assert len(loc.diagnostics()["observations"]) == 4


class _Sign:
    """A vision observation as VISION's locate returns it (number, score, camera-frame point)."""

    def __init__(self, number, position, score):
        self.number, self.position, self.score = number, np.asarray(position, float), score
        self.cov = np.eye(3) * 1e-6
        self.center_px, self.radius_px = (100.0, 100.0), 12.0


def test_vision_reads_only_the_map_numbers_and_diagnostics_show_the_fix_reads():
    """locate gets the map's numbers (again after a map edit); the diagnostics name each sign's number,
    score and residual, keep the estimator's events as a list and count device events separately."""
    tables = [{"number": n, "x": x, "y": y, "sign_height": 1.2}
              for n, x, y in ((4, 3.0, 0.5), (7, 3.0, 2.5), (12, 4.0, 1.5))]
    calls = []
    pose = (1.0, 1.5, 0.1)

    def locate(left, right, calib, numbers=None):
        calls.append(numbers)
        loc_ = holder["loc"]
        T = loc_.geometry.T_base_camera(0.0, 0.0)
        out = []
        for i, tb in enumerate(loc_.tables.items()):
            n, t = tb
            c, s = math.cos(pose[2]), math.sin(pose[2])
            dx, dy = t["x"] - pose[0], t["y"] - pose[1]
            p_base = np.array([c * dx + s * dy, -s * dx + c * dy, t["sign_height"]])
            out.append(_Sign(n, T.inverse().apply(p_base), 0.9 - 0.1 * i))
        return out

    holder = {}
    from drivers.events import HeadAngles, StereoFrame
    loc = Localizer(ROBOT, {"tables": tables}, calib=object(), locate=locate)
    holder["loc"] = loc
    img = np.zeros((4, 4, 3), np.uint8)
    loc.handle(HeadAngles(0.0, 0.0, 0.0))
    loc.handle(StereoFrame(0.1, img, img))
    assert calls[-1] == (4, 7, 12)
    d = loc.diagnostics()
    assert d["mode"] == "TRACKING"
    fix = d["fixes"][-1]
    assert fix["source"] == "trilateration"
    assert [s["number"] for s in fix["signs"]] == [4, 7, 12]
    assert [round(s["score"], 2) for s in fix["signs"]] == [0.9, 0.8, 0.7]
    assert len(fix["residuals"]) == 3 and max(fix["residuals"]) < 0.01
    assert len(d["point_cloud"]) == 3 and d["observations"][0]["number"] == 4
    loc.update_map({"tables": tables[:2]})
    loc.handle(StereoFrame(0.2, img, img))
    assert calls[-1] == (4, 7)
    assert loc.diagnostics()["fixes"][-1]["source"] == "landmarks"


def test_pipeline_diagnostics_keep_the_estimator_events():
    devices = DeviceSet({})
    pipe = RobotPipeline("r9", ROBOT, MAP, None, devices, lambda p: None)
    pipe.set_pose(1.0, 1.0, 0.0)
    d = pipe.diagnostics()
    assert isinstance(d["events"], list) and d["events"][-1]["event"] == "set_pose"
    assert d["events_seen"] == 0 and "fixes" in d and "head" not in d


def test_head_search_sweeps_the_whole_pan_range_in_field_of_view_steps():
    from backend.vision.calibration import StereoCalibration
    from backend.pipeline import HEAD_SEARCH_LIMIT, HEAD_SETTLE_S

    head = RecordingHead()
    calib = StereoCalibration.ideal()
    pipe = RobotPipeline("r4", ROBOT, MAP, calib, DeviceSet({"head": head}), lambda p: None)
    hfov = 2 * math.atan(0.5 * calib.image_width / calib.fx)
    t = 0.0
    for _ in range(60):                 # a frame every 0.1 s, all LOST with nothing in view
        t += 0.1
        pipe._search_with_head(t)
    pans = [p for p, _ in head.commands]
    steps = np.abs(np.diff([0.0] + pans))
    assert np.all(steps <= hfov + 1e-9) and np.all(steps > 0.5 * hfov)   # overlapping views, no gaps
    assert max(pans) >= HEAD_SEARCH_LIMIT - hfov and min(pans) <= -(HEAD_SEARCH_LIMIT - hfov)
    assert all(abs(p) <= HEAD_SEARCH_LIMIT + 1e-9 for p in pans)
    # Never faster than one settled frame per bearing.
    assert len(pans) <= 6.0 / HEAD_SETTLE_S + 1


def test_all_devices_silent_the_published_pose_degrades_with_time(tmp_path):
    """The log ends (every device silent) while the pipeline keeps publishing: the stamps move
    on with the sensors' clock, the mode turns DEGRADED and the covariance grows — the pose does
    not keep claiming the last tracked moment."""
    run = synthetic_log(tmp_path / "log", seconds=1.0)
    devices = LogDeviceSet(tmp_path / "log", realtime=True, speed=1.0, load_images=False)
    published: list[dict] = []
    lock = threading.Lock()

    def publish(p):
        with lock:
            published.append(p)

    pipe = RobotPipeline("r1", ROBOT, MAP, None, devices, publish)
    start = run.truth[0][1]
    pipe.start()
    try:
        time.sleep(0.1)
        pipe.set_pose(float(start[0]), float(start[1]), float(start[2]), np.diag([1e-4, 1e-4, 1e-4]))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:      # until the log has ended and 1.2 s more passed
            time.sleep(0.1)
            with lock:
                if published and published[-1]["mode"] == "DEGRADED" and \
                        published[-1]["stamp"] > run.t + 1.2:
                    break
        with lock:
            poses = list(published)
    finally:
        pipe.close()
    tracked = [p for p in poses if p["mode"] == "TRACKING"]
    degraded = [p for p in poses if p["mode"] == "DEGRADED"]
    assert tracked and degraded, {p["mode"] for p in poses}
    assert max(p["stamp"] for p in tracked) <= run.t + 1e-9 < degraded[0]["stamp"]
    assert degraded[-1]["stamp"] > run.t + 1.2
    assert degraded[-1]["cov"][0] > degraded[0]["cov"][0] > tracked[-1]["cov"][0]
    assert "unknown_motion" in degraded[-1]["sources"]
    assert np.diff([p["stamp"] for p in degraded]).min() >= 0


def test_a_pose_the_estimator_drops_is_withdrawn_not_left_standing(tmp_path):
    synthetic_log(tmp_path / "log", seconds=3.0)
    devices = LogDeviceSet(tmp_path / "log", realtime=True, speed=1.0, load_images=False)
    published, events = [], []
    pipe = RobotPipeline("r1", ROBOT, MAP, None, devices, published.append, on_event=lambda k, d: events.append((k, d)))
    pipe.start()
    try:
        time.sleep(0.2)
        pipe.set_pose(1.0, 1.0, 0.0, np.diag([1e-4, 1e-4, 1e-4]))
        deadline = time.time() + 5
        while not published and time.time() < deadline:
            time.sleep(0.02)
        assert published
        with pipe._lock:   # whatever made it (contradicting fixes roll a set pose back), the estimator is LOST
            pipe.localizer.estimator.core.localized = False
        deadline = time.time() + 5
        while not any(k == "lost" for k, _ in events) and time.time() < deadline:
            time.sleep(0.02)
        n = len(published)
        time.sleep(0.2)
        assert len(published) == n          # nothing more is published while it has no pose
    finally:
        pipe.close()
    lost = [d for k, d in events if k == "lost"]
    assert len(lost) == 1 and lost[0]["robot"] == "r1" and "no pose" in lost[0]["message"]
