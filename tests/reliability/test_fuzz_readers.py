"""Property-based fuzzing of the file readers a user hands the service: the sensor log
(`drivers/log.py`) and the stereo calibration (`backend/vision/calibration.py`).

A reader given a broken file must fail with its documented error (naming the line for a log),
never with a stray KeyError/TypeError/OverflowError or a crash of OpenCV, and never hang.
"""
from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from backend.vision.calibration import CalibrationError, StereoCalibration
from drivers import events as ev
from drivers.log import LogFormatError, LogWriter, read_log

FILE_SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# -- the sensor log ------------------------------------------------------------------------------
json_scalar = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=False),
                        st.text(max_size=8))
json_value = st.recursive(json_scalar, lambda inner: st.lists(inner, max_size=3)
                          | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=6)
TYPES = ["wheels", "gyro", "head", "rfid", "stereo", "truth", "unknown_kind", 7, None]
FIELDS = ["t", "left_ticks", "right_ticks", "yaw", "pan", "tilt", "reader", "uid", "x", "y", "left", "right"]


@st.composite
def log_line(draw) -> str:
    """A line that is usually almost right: a real type with fields of random type and presence."""
    choice = draw(st.integers(0, 9))
    if choice == 0:
        return draw(st.text(max_size=40)).replace("\n", " ")       # not JSON at all
    if choice == 1:
        return json.dumps(draw(json_value))                        # JSON, but not a line object
    obj = {"type": draw(st.sampled_from(TYPES))}
    for name in draw(st.lists(st.sampled_from(FIELDS), max_size=8, unique=True)):
        obj[name] = draw(st.one_of(json_value, st.sampled_from(["NaN", "../../etc/passwd", "frames/x.png"]),
                                   st.sampled_from(["left", "middle", "right"])))
    text = json.dumps(obj)
    if draw(st.booleans()):
        text = text.replace('"NaN"', "NaN")                        # a non-finite number, as Python writes it
    return text


def write_log(dirpath: Path, lines: list[str]) -> Path:
    (dirpath / "frames").mkdir(parents=True, exist_ok=True)
    (dirpath / "log.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return dirpath


@FILE_SETTINGS
@given(st.lists(log_line(), min_size=1, max_size=12))
@example(['{"t": 1, "type": "wheels", "left_ticks": 1.5, "right_ticks": 2}'])
@example(['{"t": NaN, "type": "gyro", "yaw": 0}'])
@example(['{"t": 1e999, "type": "gyro", "yaw": 0}'])
@example(['{"t": 1, "type": "stereo", "left": "../../../etc/passwd", "right": "frames/b.png"}'])
@example(['{"t": 2, "type": "gyro", "yaw": 0}', '{"t": 1, "type": "gyro", "yaw": 0}'])
@example(['[1, 2, 3]'])
@example(['{"t": true, "type": "truth", "x": 0, "y": 0, "yaw": 0}'])
def test_log_reader_fails_only_with_a_line_numbered_error(lines):
    with tempfile.TemporaryDirectory() as tmp:
        logdir = write_log(Path(tmp), lines)
        seen = 0
        try:
            for event in read_log(logdir):
                seen += 1
                assert isinstance(event, (ev.WheelTicks, ev.GyroYaw, ev.HeadAngles, ev.TagRead, ev.Truth,
                                          ev.StereoFrame, ev.DeviceFault))
                assert math.isfinite(event.t)
        except LogFormatError as exc:
            assert 1 <= exc.line <= len(lines)
            assert f":{exc.line}:" in str(exc) and exc.reason
            assert seen < exc.line  # events before the bad line were delivered, none after it


@FILE_SETTINGS
@given(st.lists(st.one_of(
    st.builds(ev.WheelTicks, st.floats(0, 1e6), st.integers(-2**40, 2**40), st.integers(-2**40, 2**40)),
    st.builds(ev.GyroYaw, st.floats(0, 1e6), st.floats(-math.pi, math.pi)),
    st.builds(ev.HeadAngles, st.floats(0, 1e6), st.floats(-3, 3), st.floats(-1, 1)),
    st.builds(ev.TagRead, st.floats(0, 1e6), st.sampled_from(["left", "middle", "right"]),
              st.text("0123456789ABCDEF", min_size=8, max_size=14), st.floats(-30, 30), st.floats(-30, 30)),
    st.builds(ev.Truth, st.floats(0, 1e6), st.floats(-30, 30), st.floats(-30, 30), st.floats(-math.pi, math.pi)),
    st.builds(ev.DeviceFault, st.floats(0, 1e6), st.just("gyro"), st.text(max_size=10)),
), max_size=30))
def test_log_writer_and_reader_round_trip_in_time_order(events):
    with tempfile.TemporaryDirectory() as tmp:
        with LogWriter(tmp, robot_file={"wheel_radius": 0.08}, reorder_s=1e9) as writer:
            for e in events:
                writer.write(e)
        back = list(read_log(tmp))
    loggable = sorted((e for e in events if not isinstance(e, ev.DeviceFault)), key=lambda e: e.t)
    assert [type(e) for e in back] == [type(e) for e in loggable]
    assert back == loggable


def test_log_reader_turns_a_corrupt_frame_into_a_camera_fault(tmp_path):
    write_log(tmp_path, ['{"t": 1, "type": "stereo", "left": "frames/a.png", "right": "frames/b.png"}',
                         '{"t": 2, "type": "gyro", "yaw": 0.5}'])
    (tmp_path / "frames" / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)   # truncated PNG
    (tmp_path / "frames" / "b.png").write_bytes(np.random.default_rng(0).bytes(300))
    out = list(read_log(tmp_path))
    assert isinstance(out[0], ev.DeviceFault) and out[0].device == "camera" and "a.png" in out[0].message
    assert out[1] == ev.GyroYaw(2.0, 0.5)  # the replay goes on after the lost frame


def test_log_reader_refuses_a_directory_without_a_log(tmp_path):
    with pytest.raises(FileNotFoundError, match="log.jsonl"):
        list(read_log(tmp_path))


def test_log_reader_on_binary_garbage_names_the_line(tmp_path):
    (tmp_path / "log.jsonl").write_bytes(b'{"t": 1, "type": "gyro", "yaw": 0}\n\xff\xfe\x00garbage\n')
    with pytest.raises(LogFormatError) as info:
        list(read_log(tmp_path))
    assert info.value.line == 2


# -- the calibration file ----------------------------------------------------------------------------
IDEAL = StereoCalibration.ideal()


def calib_text(overrides: dict[str, str]) -> str:
    """OpenCV FileStorage YAML as `save` writes it, with some entries replaced by raw YAML text."""
    def mat(name, m):
        m = np.atleast_2d(np.asarray(m, dtype=float))
        data = ", ".join(repr(float(v)) for v in m.reshape(-1))
        return f"{name}: !!opencv-matrix\n   rows: {m.shape[0]}\n   cols: {m.shape[1]}\n   dt: d\n   data: [ {data} ]\n"

    parts = {"image_width": f"image_width: {IDEAL.image_width}\n", "image_height": f"image_height: {IDEAL.image_height}\n",
             "K1": mat("K1", IDEAL.K1), "D1": mat("D1", IDEAL.D1.reshape(1, -1)), "K2": mat("K2", IDEAL.K2),
             "D2": mat("D2", IDEAL.D2.reshape(1, -1)), "R": mat("R", IDEAL.R), "T": mat("T", IDEAL.T.reshape(3, 1))}
    for key, raw in overrides.items():
        parts[key] = raw
    return "%YAML:1.0\n---\n" + "".join(parts.values())


def bad_matrix(name: str):
    return st.one_of(
        st.just(""),                                                             # missing
        st.builds(lambda r, c, vals: f"{name}: !!opencv-matrix\n   rows: {r}\n   cols: {c}\n   dt: d\n"
                                     f"   data: [ {', '.join(vals)} ]\n",
                  st.integers(0, 4), st.integers(0, 4),
                  st.lists(st.sampled_from(["0.0", "1.0", "-1.0", "1e308", ".nan", ".inf", "420.0"]), max_size=12)),
        st.builds(lambda v: f"{name}: {v}\n", st.sampled_from(["3", "\"text\"", "[1, 2, 3]", "{a: 1}", ".nan"])),
    )


# ±.inf and .nan have their own regression test below, so this property can find other faults.
scalar_text = st.sampled_from(["0", "-5", "512", "1e12", "\"wide\"", "[1]", "4.5", "-0.5"])
calib_overrides = st.fixed_dictionaries({}, optional={
    "image_width": scalar_text.map(lambda v: f"image_width: {v}\n"),
    "image_height": scalar_text.map(lambda v: f"image_height: {v}\n"),
    **{k: bad_matrix(k) for k in ("K1", "D1", "K2", "D2", "R", "T")}})


def load_or_error(text: str | bytes):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calib.yaml"
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        try:
            return StereoCalibration.load(path)
        except CalibrationError as exc:
            assert str(exc)
            return exc


@FILE_SETTINGS
@given(calib_overrides)
def test_calibration_reader_fails_only_with_calibration_error_on_bad_values(overrides):
    got = load_or_error(calib_text(overrides))
    if isinstance(got, StereoCalibration):
        assert got.image_width > 0 and got.image_height > 0
        assert np.all(np.isfinite(got.K1)) and np.linalg.norm(got.T) > 0


def test_calibration_reader_accepts_what_save_writes(tmp_path):
    IDEAL.save(tmp_path / "c.yaml")
    back = StereoCalibration.load(tmp_path / "c.yaml")
    assert np.allclose(back.K1, IDEAL.K1) and np.allclose(back.T, IDEAL.T)
    assert isinstance(load_or_error(calib_text({})), StereoCalibration)


@pytest.mark.parametrize("value", [".inf", "-.inf", ".nan"])
def test_calibration_reader_non_finite_image_size_is_a_calibration_error(value):
    assert isinstance(load_or_error(calib_text({"image_width": f"image_width: {value}\n"})), CalibrationError)


@pytest.mark.parametrize("text", [b"%YAML:1.0\n---\nimage_width: [1, 2\n", b"garbage: : : {{\n",
                                  b"\x00\xff\xfe binary"])
def test_calibration_reader_malformed_yaml_is_a_calibration_error(text):
    assert isinstance(load_or_error(text), CalibrationError)


@FILE_SETTINGS
@given(st.binary(max_size=200).filter(lambda b: b.strip() != b""))
def test_calibration_reader_on_random_bytes_never_crashes_the_process(data):
    # Random bytes are never a calibration: the only outcome is a CalibrationError naming the problem.
    got = load_or_error(data)
    assert isinstance(got, CalibrationError)
