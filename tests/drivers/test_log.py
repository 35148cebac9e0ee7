"""Sensor logs: write → read round trip, malformed lines named by number, replay as a device set."""
from __future__ import annotations


import numpy as np
import pytest

from drivers.devices import LogDeviceSet
from drivers.events import (DeviceFault, GyroYaw, HeadAngles, StereoFrame, TagRead, TagRejected, Truth,
                            WheelTicks)
from drivers.log import LogExistsError, LogFormatError, LogWriter, read_log, read_robot_file


def _pair(seed: int):
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    return left, np.roll(left, 3, axis=1)


def _events():
    left, right = _pair(1)
    return [
        WheelTicks(0.0, 0, 0),
        GyroYaw(0.01, -3.141592653589793 + 1e-9),
        HeadAngles(0.02, 0.1234567890123, -0.5),
        TagRead(0.03, "middle", "04A1B2C3D4E5F6", 4.25, 3.5),
        StereoFrame(0.04, left, right),
        Truth(0.05, 1.0 / 3.0, 2.0, 0.7),
        WheelTicks(0.06, -2**40, 2**33 + 1),
    ]


def test_round_trip_gives_the_same_events(tmp_path):
    robot = {"wheel_radius": 0.08, "wheel_base": 0.42}
    with LogWriter(tmp_path / "log", robot_file=robot) as writer:
        for event in _events():
            writer.write(event)
        writer.write(DeviceFault(0.07, "gyro", "timeout"))  # no line type: counted, not written
        writer.write(TagRejected(0.08, "left", "AA", "wrong_map"))
    assert writer.skipped == 2
    back = list(read_log(tmp_path / "log"))
    assert back == _events()
    assert back[4].source == ("frames/000000_left.png", "frames/000000_right.png")
    assert read_robot_file(tmp_path / "log") == robot


def test_writer_reorders_slightly_late_events(tmp_path):
    with LogWriter(tmp_path, reorder_s=0.5) as writer:
        for t in (0.0, 0.2, 0.1, 0.9, 0.35, 1.5):
            writer.write(GyroYaw(t, 0.0))
    assert [e.t for e in read_log(tmp_path)] == [0.0, 0.1, 0.2, 0.35, 0.9, 1.5]


@pytest.mark.parametrize("line,needle", [
    ("{not json", "not JSON"),
    ('[1, 2]', "JSON object"),
    ('{"t": 1.0}', "'type'"),
    ('{"type": "gyro", "yaw": 0.1}', "'t'"),
    ('{"t": 1.0, "type": "wheels", "left_ticks": 1.5, "right_ticks": 2}', "left_ticks"),
    ('{"t": 1.0, "type": "wheels", "left_ticks": true, "right_ticks": 2}', "left_ticks"),
    ('{"t": 1.0, "type": "gyro", "yaw": "north"}', "yaw"),
    ('{"t": 1.0, "type": "gyro", "yaw": NaN}', "finite"),
    ('{"t": 1.0, "type": "rfid", "reader": "back", "uid": "A", "x": 1, "y": 2}', "reader"),
    ('{"t": 1.0, "type": "rfid", "reader": "left", "x": 1, "y": 2}', "uid"),
    ('{"t": 1.0, "type": "stereo", "left": "../../etc/passwd", "right": "x.png"}', "leaves"),
    ('{"t": 0.5, "type": "gyro", "yaw": 0.0}', "back in time"),
])
def test_malformed_line_names_its_number(tmp_path, line, needle):
    lines = ['{"t": 0.9, "type": "gyro", "yaw": 0.0}', '{"t": 1.0, "type": "future_sensor", "v": 1}', line]
    (tmp_path / "log.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError) as info:
        list(read_log(tmp_path))
    assert info.value.line == 3 and needle in str(info.value) and ":3:" in str(info.value)


def test_binary_garbage_line_names_its_number(tmp_path):
    (tmp_path / "log.jsonl").write_bytes(b'{"t": 1, "type": "gyro", "yaw": 0}\n\xff\xfe\x00garbage\n')
    with pytest.raises(LogFormatError) as info:
        list(read_log(tmp_path))
    assert info.value.line == 2 and "UTF-8" in info.value.reason


def test_unknown_types_and_blank_lines_are_ignored(tmp_path):
    (tmp_path / "log.jsonl").write_text(
        '{"t": 0, "type": "lidar", "ranges": []}\n\n{"t": 1, "type": "head", "pan": 0.5, "tilt": 0}\n')
    assert list(read_log(tmp_path)) == [HeadAngles(1.0, 0.5, 0.0)]


def test_missing_or_corrupt_frame_is_a_device_fault_not_a_crash(tmp_path):
    left, right = _pair(2)
    with LogWriter(tmp_path) as writer:
        writer.write(StereoFrame(0.0, left, right))
        writer.write(StereoFrame(1.0, left, right))
        writer.write(GyroYaw(2.0, 0.25))
    (tmp_path / "frames/000000_right.png").unlink()
    (tmp_path / "frames/000001_left.png").write_bytes(b"\x89PNG not really")
    events = list(read_log(tmp_path))
    assert [type(e) for e in events] == [DeviceFault, DeviceFault, GyroYaw]
    assert "000000_right.png" in events[0].message and events[0].device == "camera"


def test_not_a_log(tmp_path):
    with pytest.raises(FileNotFoundError):
        list(read_log(tmp_path))
    with pytest.raises(FileNotFoundError):
        LogDeviceSet(tmp_path)


def test_log_device_set_replays_identically_twice(tmp_path):
    with LogWriter(tmp_path) as writer:
        for event in _events():
            writer.write(event)
    runs = []
    for _ in range(2):
        devices = LogDeviceSet(tmp_path)
        devices.start()
        got = []
        while (event := devices.get(timeout=0)) is not None:
            got.append(event)
        assert devices.exhausted and devices.health()["log"]["frames"] == len(_events())
        assert devices.command_head(0.1, 0.2) is False  # a recording cannot be steered
        devices.close()
        runs.append(got)
    assert runs[0] == runs[1] == _events()


def test_log_device_set_realtime_keeps_the_pace(tmp_path):
    with LogWriter(tmp_path) as writer:
        for i in range(4):
            writer.write(GyroYaw(10.0 + 0.05 * i, 0.0))
    import time

    devices = LogDeviceSet(tmp_path, realtime=True)
    devices.start()
    began = time.monotonic()
    got = [devices.get(timeout=1.0) for _ in range(4)]
    elapsed = time.monotonic() - began
    assert [e.t for e in got] == [10.0, 10.05, 10.1, 10.15]
    assert elapsed >= 0.14  # released no earlier than recorded (an ordering fact, not a speed test)
    assert devices.get(timeout=0.1) is None and devices.exhausted


def test_writer_never_mixes_two_runs(tmp_path):
    left, right = _pair(3)
    with LogWriter(tmp_path) as writer:
        writer.write(StereoFrame(0.0, left, right))
    with pytest.raises(LogExistsError):
        LogWriter(tmp_path)
    with LogWriter(tmp_path, append=True) as writer:  # explicitly continuing: new frame names
        writer.write(StereoFrame(1.0, right, left))
    frames = list(read_log(tmp_path))
    assert [f.t for f in frames] == [0.0, 1.0]
    assert np.array_equal(frames[0].left, left) and np.array_equal(frames[1].left, right)


def test_a_last_line_cut_off_by_a_power_cut_can_end_the_log_with_a_warning(tmp_path, caplog):
    good = '{"t": 1, "type": "head", "pan": 0.5, "tilt": 0}\n{"t": 2, "type": "gyro", "yaw": 0.25}\n'
    (tmp_path / "log.jsonl").write_text(good + '{"t": 3, "type": "wheels", "left_ti')
    with pytest.raises(LogFormatError) as info:  # by default the contract holds: a line-numbered error
        list(read_log(tmp_path))
    assert info.value.line == 3
    with caplog.at_level("WARNING", logger="drivers.log"):
        events = list(read_log(tmp_path, cut_tail_ok=True))
    assert events == [HeadAngles(1.0, 0.5, 0.0), GyroYaw(2.0, 0.25)]
    assert "log.jsonl:3: last line cut off" in caplog.text


def test_a_broken_line_that_was_written_whole_is_still_an_error(tmp_path):
    # With its newline the line was written completely: it is corrupt, not cut off.
    (tmp_path / "log.jsonl").write_text('{"t": 1, "type": "gyro", "yaw": 0}\n{"t": 2, "type": "gyro", "ya\n')
    with pytest.raises(LogFormatError) as info:
        list(read_log(tmp_path, cut_tail_ok=True))
    assert info.value.line == 2
    # A complete but invalid last line without a newline is no power cut either.
    (tmp_path / "log.jsonl").write_text('{"t": 1, "type": "gyro", "yaw": 0}\n{"t": 2, "type": "gyro"}')
    with pytest.raises(LogFormatError) as info:
        list(read_log(tmp_path, cut_tail_ok=True))
    assert info.value.line == 2 and "'yaw'" in str(info.value)


def test_log_device_set_can_replay_a_recording_cut_off_mid_line(tmp_path):
    (tmp_path / "log.jsonl").write_text('{"t": 1, "type": "gyro", "yaw": 0.5}\n{"t": 1.02, "type": "gy')
    assert list(LogDeviceSet(tmp_path, cut_tail_ok=True)) == [GyroYaw(1.0, 0.5)]
    with pytest.raises(LogFormatError):
        list(LogDeviceSet(tmp_path))
