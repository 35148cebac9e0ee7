"""DeviceSet: one robot's drivers from a config of URLs, one queue, health, head commands,
recording to a log and replaying it."""
from __future__ import annotations

import time

import numpy as np
import pytest

from drivers import tag_format
from drivers.camera import FunctionCamera
from drivers.devices import DeviceSet, LogDeviceSet, record
from drivers.events import GyroYaw, HeadAngles, StereoFrame, TagRead, TagRejected, WheelTicks
from drivers.log import LogWriter, read_log
from drivers.sim.emulators.bno055 import BNO055Emulator
from drivers.sim.emulators.head import HeadEmulator
from drivers.sim.emulators.pn532 import PN532Emulator, ntag213_memory
from drivers.sim.emulators.roboclaw import RoboClawEmulator

MAP_ID = 77


@pytest.fixture
def robot():
    """Emulators for a whole robot: a different tag under each reader."""
    tags = {name: ntag213_memory(bytes([4, i, 2, 3, 4, 5, 6]), tag_format.encode_record(MAP_ID, i + 0.5, 1.0))
            for i, name in enumerate(("left", "middle", "right"))}
    emus = {f"rfid_{n}": PN532Emulator((lambda m: lambda: m)(tags[n])).start() for n in tags}
    emus["wheels"] = RoboClawEmulator(lambda: (500, 700)).start()
    emus["gyro"] = BNO055Emulator(lambda: 90.0).start()
    emus["head"] = HeadEmulator(speed=30.0).start()
    config = {"rfid": {n: emus[f"rfid_{n}"].port for n in tags} | {"map_id": MAP_ID, "map_bounds": [0, 0, 10, 10]},
              "wheels": {"url": emus["wheels"].port}, "gyro": {"url": emus["gyro"].port},
              "head": {"url": emus["head"].port}}
    yield config, emus
    for emu in emus.values():
        emu.close()


def _collect(devices, seconds):
    out = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        event = devices.get(timeout=0.05)
        if event is not None:
            out.append(event)
    return out


def test_all_devices_through_one_queue(robot):
    config, emus = robot
    camera = FunctionCamera(lambda: (np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8, 3), np.uint8)), rate_hz=20)
    with DeviceSet.from_config(config, camera=camera) as devices:
        assert devices.command_head(0.3, 0.2)
        events = _collect(devices, 1.5)
        health = devices.health()
    reads = {e.reader: (e.x, e.y) for e in events if isinstance(e, TagRead)}
    assert reads == {"left": (0.5, 1.0), "middle": (1.5, 1.0), "right": (2.5, 1.0)}
    assert any(isinstance(e, WheelTicks) and (e.left_ticks, e.right_ticks) == (500, 700) for e in events)
    assert any(isinstance(e, GyroYaw) and e.yaw == pytest.approx(-np.pi / 2) for e in events)
    assert any(isinstance(e, HeadAngles) and abs(e.pan - 0.3) < 2e-3 for e in events)
    assert any(isinstance(e, StereoFrame) for e in events)
    assert set(health) == {"rfid_left", "rfid_middle", "rfid_right", "wheels", "gyro", "head", "camera"}
    for name, h in health.items():
        assert h["frames"] > 0 and {"connected", "frames", "errors", "last_seen"} <= set(h), name
    # The three readers poll concurrently: their reads interleave in time.
    times = {r: [e.t for e in events if isinstance(e, TagRead) and e.reader == r] for r in reads}
    first_end = min(ts[-1] for ts in times.values())
    assert all(ts[0] < first_end for ts in times.values())


def test_set_map_makes_readers_reject_old_tags(robot):
    config, _ = robot
    with DeviceSet.from_config({"rfid": {"middle": config["rfid"]["middle"], "map_id": MAP_ID}}) as devices:
        _collect(devices, 0.3)
        devices.set_map(MAP_ID + 1, None)
        _collect(devices, 0.2)
        later = _collect(devices, 0.3)
    assert later and all(isinstance(e, TagRejected) and e.reason == "wrong_map" for e in later
                         if isinstance(e, (TagRead, TagRejected)))


def test_a_missing_device_is_reported_not_fatal(robot, tmp_path):
    config, _ = robot
    config = dict(config, gyro={"url": str(tmp_path / "no-such-port")})
    with DeviceSet.from_config(config) as devices:
        events = _collect(devices, 0.8)
        health = devices.health()
    assert not health["gyro"]["connected"] and "cannot open" in health["gyro"]["last_error"]
    assert any(isinstance(e, WheelTicks) for e in events)  # the others run on


@pytest.mark.parametrize("config,needle", [
    ({"lidar": {}}, "unknown sections"),
    ({"wheels": {}}, "missing ['url']"),
    ({"wheels": {"url": "x", "speed": 3}}, "unknown keys"),
    ({"gyro": "x"}, "must be an object"),
    ({"rfid": {"left": "x", "map_bounds": [5, 0, 1, 1]}}, "map_bounds"),
    ([], "JSON object"),
    ({"rfid": {"left": "x", "map_id": "demo"}}, "map_id"),
    ({"gyro": {"url": "x", "rate_hz": 0}}, "rate_hz"),
    ({"gyro": {"url": 5}}, "non-empty string"),
    ({"rfid": {"left": 5}}, "rfid_left (pn532): a serial port URL must be a non-empty string"),
    ({"rfid": {"left": "x", "map_bounds": 5}}, "map_bounds"),
    ({"rfid": {"left": "x", "map_bounds": [0, 0, float("nan"), 9]}}, "finite metres"),
    ({"rfid": {"left": "x", "map_bounds": [0, 0, "12", 9]}}, "map_bounds"),
    ({"wheels": {"url": "x", "address": 300}}, "wheels (roboclaw): address must be an integer 128..135"),
    ({"wheels": {"url": "x", "address": 1}}, "address must be an integer 128..135"),
    ({"wheels": {"url": "x", "left": "left"}}, "left must be 'm1' or 'm2'"),
    ({"wheels": {"url": "x", "baudrate": "fast"}}, "baudrate must be an integer"),
    ({"wheels": {"url": "x", "max_ticks_per_s": -5}}, "max_ticks_per_s must be a positive number"),
    ({"wheels": {"url": "x", "invert_left": "false"}}, "wheels (roboclaw): invert_left must be true or false"),
    ({"wheels": {"url": "x", "invert_right": 1}}, "invert_right must be true or false, got 1"),
    ({"wheels": {"url": "x", "invert_right": None}}, "invert_right must be true or false"),
    ({"head": {"url": "x", "pan_id": 1, "tilt_id": 1}}, "each servo needs its own ID"),
    ({"head": {"url": "x", "tilt_id": 254}}, "tilt_id must be an integer 0..252"),
    ({"head": {"url": "x", "pan_sign": 0.5}}, "pan_sign must be 1 or -1"),
    ({"head": {"url": "x", "tilt_offset": float("inf")}}, "tilt_offset must be a finite angle"),
    ({"rfid": {"left": "/dev/ttyUSB0", "middle": "/dev/ttyUSB0"}}, "rfid_left and rfid_middle both use /dev/ttyUSB0"),
    ({"gyro": {"url": "socket://h:1"}, "head": {"url": "socket://h:1"}}, "gyro and head both use socket://h:1"),
])
def test_bad_config_is_a_clear_error(config, needle):
    with pytest.raises(ValueError) as info:
        DeviceSet.from_config(config)
    assert needle in str(info.value)


def test_slow_consumer_drops_images_not_ticks():
    devices = DeviceSet(max_pending_frames=2)
    frame = StereoFrame(0.0, np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2, 3), np.uint8))
    for i in range(5):
        devices._put(frame)
        devices._put(WheelTicks(float(i), i, i))
    got = []
    while (e := devices.get(timeout=0)) is not None:
        got.append(e)
    assert sum(isinstance(e, WheelTicks) for e in got) == 5
    assert sum(isinstance(e, StereoFrame) for e in got) == 2 and devices.dropped_frames == 3


def test_stalled_consumer_keeps_the_newest_events():
    devices = DeviceSet(max_pending_events=100)
    for i in range(250):
        devices._put(WheelTicks(float(i), i, i))
    got = []
    while (e := devices.get(timeout=0)) is not None:
        got.append(e.left_ticks)
    assert got == list(range(150, 250)) and devices.dropped_events == 150


def test_record_emulated_robot_then_replay(robot, tmp_path):
    config, _ = robot
    with DeviceSet.from_config(config) as devices, LogWriter(tmp_path / "log") as writer:
        counts = record(devices, writer, duration=0.8)
    assert {"wheels", "gyro", "head", "rfid"} <= set(counts)
    recorded = list(read_log(tmp_path / "log"))
    assert len(recorded) == sum(counts.values())
    assert all(a.t <= b.t for a, b in zip(recorded, recorded[1:]))
    replay = LogDeviceSet(tmp_path / "log")
    # Re-recording a replay gives the same log: the format loses nothing the drivers report.
    with LogWriter(tmp_path / "again") as writer:
        record(replay, writer)
    assert (tmp_path / "log/log.jsonl").read_text() == (tmp_path / "again/log.jsonl").read_text()
