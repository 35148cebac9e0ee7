"""Stereo cameras through OpenCV's real VideoCapture (on MJPG video files standing in for UVC
devices), image-pair directories, and the faults: corrupt frames and lost devices."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from drivers.camera import (DirectoryCamera, DualUvcCamera, FunctionCamera, LogCamera, UvcStereoCamera,
                            camera_from_config, list_pairs, split_side_by_side)
from drivers.events import GyroYaw
from drivers.log import LogWriter
from drivers.events import DeviceFault, StereoFrame

W, H = 160, 120
LEFT_BGR, RIGHT_BGR = (200, 40, 40), (40, 40, 200)


def _write_video(path, frames):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (frames[0].shape[1], frames[0].shape[0]))
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame)
    writer.release()


def _sbs_frame():
    frame = np.zeros((H, 2 * W, 3), np.uint8)
    frame[:, :W] = LEFT_BGR
    frame[:, W:] = RIGHT_BGR
    return frame


def _step_events(camera, n):
    events = []
    camera.emit = events.append
    for _ in range(n):
        if not camera.step():
            break
    return events


def test_side_by_side_split():
    left, right = split_side_by_side(_sbs_frame())
    assert left.shape == right.shape == (H, W, 3)
    assert tuple(left[0, 0]) == LEFT_BGR and tuple(right[0, 0]) == RIGHT_BGR
    gray_left, _ = split_side_by_side(np.zeros((4, 8), np.uint8))
    assert gray_left.shape == (4, 4, 3)
    with pytest.raises(ValueError):
        split_side_by_side(np.zeros((4, 7, 3), np.uint8))


def test_uvc_side_by_side_via_videocapture_and_reconnect_at_end_of_stream(tmp_path):
    video = tmp_path / "sbs.avi"
    _write_video(video, [_sbs_frame()] * 3)
    camera = UvcStereoCamera(str(video), max_failures=1)
    events = _step_events(camera, 6)
    frames = [e for e in events if isinstance(e, StereoFrame)]
    faults = [e for e in events if isinstance(e, DeviceFault)]
    assert len(frames) >= 4 and faults  # 3 frames, the stream ends (fault), reopened, frames again
    assert camera.reconnects >= 1
    left = frames[0].left.astype(int)
    assert frames[0].left.shape == (H, W, 3)
    assert np.abs(left.mean(axis=(0, 1)) - LEFT_BGR).max() < 12  # MJPG is lossy
    assert np.abs(frames[0].right.astype(int).mean(axis=(0, 1)) - RIGHT_BGR).max() < 12
    assert all(a.t <= b.t for a, b in zip(frames, frames[1:]))
    camera.release()


def test_dual_camera_grabs_both(tmp_path):
    single_l = np.full((H, W, 3), LEFT_BGR, np.uint8)
    single_r = np.full((H, W, 3), RIGHT_BGR, np.uint8)
    _write_video(tmp_path / "l.avi", [single_l] * 2)
    _write_video(tmp_path / "r.avi", [single_r] * 2)
    camera = DualUvcCamera(str(tmp_path / "l.avi"), str(tmp_path / "r.avi"))
    frames = [e for e in _step_events(camera, 2) if isinstance(e, StereoFrame)]
    assert len(frames) == 2
    assert frames[0].left.mean(axis=(0, 1))[0] > frames[0].right.mean(axis=(0, 1))[0] + 100
    camera.release()


def test_unopenable_device_is_a_fault(tmp_path):
    bogus = tmp_path / "bogus.avi"
    bogus.write_bytes(b"this is not a video" * 10)
    events = _step_events(UvcStereoCamera(str(bogus)), 2)
    assert events and all(isinstance(e, DeviceFault) for e in events)
    assert "cannot open" in events[0].message


def test_directory_camera_skips_a_corrupt_pair(tmp_path):
    img = np.full((H, W, 3), 90, np.uint8)
    for name in ("a", "c"):
        cv2.imwrite(str(tmp_path / f"{name}_left.png"), img)
        cv2.imwrite(str(tmp_path / f"{name}_right.png"), img)
    (tmp_path / "b_left.png").write_bytes(b"broken")
    (tmp_path / "b_right.png").write_bytes(b"broken")
    (tmp_path / "lonely_left.png").write_bytes(b"no partner")
    assert [n for n, _, _ in list_pairs(tmp_path)] == ["a", "b", "c"]
    camera = DirectoryCamera(tmp_path)
    events = _step_events(camera, 10)
    assert [type(e).__name__ for e in events] == ["StereoFrame", "DeviceFault", "StereoFrame"]
    assert "'b'" in events[1].message and camera.finished
    assert camera.health()["frames"] == 2 and camera.health()["errors"] == 1


def test_log_camera_plays_the_recorded_pairs(tmp_path):
    img = np.full((H, W, 3), 60, np.uint8)
    with LogWriter(tmp_path) as writer:
        writer.write(GyroYaw(0.5, 0.0))
        writer.write(StereoFrame(1.0, img, img + 1))
        writer.write(StereoFrame(2.0, img, img + 2))
    (tmp_path / "frames/000001_left.png").unlink()
    camera = camera_from_config({"kind": "log", "path": str(tmp_path)})
    assert isinstance(camera, LogCamera)
    events = _step_events(camera, 5)
    assert [type(e).__name__ for e in events] == ["StereoFrame", "DeviceFault"]
    assert events[0].t == 1.0 and np.array_equal(events[0].right, img + 1) and camera.finished


def test_function_camera_and_threaded_run():
    import time

    calls = []

    def render():
        calls.append(1)
        return np.zeros((4, 4, 3), np.uint8), np.ones((4, 4, 3), np.uint8)

    got = []
    camera = FunctionCamera(render, emit=got.append, rate_hz=50)
    camera.start()
    deadline = time.monotonic() + 3
    while len(got) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    camera.close()
    assert len(got) >= 3 and all(isinstance(e, StereoFrame) for e in got)


@pytest.mark.parametrize("config", [{"kind": "laser"}, {"kind": "uvc"}, {"kind": "dual", "left": 0},
                                    {"kind": "directory", "path": "x", "zoom": 2}])
def test_bad_camera_config(config):
    with pytest.raises(ValueError):
        camera_from_config(config)


@pytest.mark.parametrize("config,needle", [
    ([1], "device config 'camera' must be an object, got list"),
    ({"kind": ["uvc"]}, "kind must be a string"),
    ({"kind": "directory", "path": "x", "rate_hz": 0}, "rate_hz must be a number in (0, 1000], got 0"),
    ({"kind": "directory", "path": "x", "rate_hz": -5}, "rate_hz must be a number in (0, 1000]"),
    ({"kind": "directory", "path": "x", "rate_hz": float("nan")}, "rate_hz must be a number"),
    ({"kind": "directory", "path": "x", "rate_hz": "10"}, "rate_hz must be a number"),
    ({"kind": "uvc", "device": 0, "width": "640"}, "width must be a whole number of pixels"),
    ({"kind": "uvc", "device": 0, "height": 0}, "height must be a whole number of pixels"),
    ({"kind": "uvc", "device": 0, "fps": float("inf")}, "fps must be a number"),
])
def test_bad_camera_values_are_named(config, needle):
    with pytest.raises(ValueError) as info:
        camera_from_config(config)
    assert needle in str(info.value)


def test_a_camera_thread_that_dies_shows_in_health():
    """A bug outside the capture's own guard ends the thread: health must not look idle-but-fine."""
    import time

    got = []
    camera = FunctionCamera(lambda: (np.zeros((4, 4, 3), np.uint8),) * 2, emit=got.append, rate_hz=50)
    camera.rate_hz = 0  # what an unchecked config used to give: 1 / 0 in the thread
    camera.start()
    deadline = time.monotonic() + 3
    while camera.health()["running"] and time.monotonic() < deadline:
        time.sleep(0.01)
    health = camera.health()
    camera.close()
    assert not health["running"] and not health["connected"]
    assert "camera thread ended (ZeroDivisionError" in health["last_error"] and health["errors"] == 1
    assert any(isinstance(e, DeviceFault) and "thread ended" in e.message for e in got)


def test_camera_refusing_the_requested_size_is_warned_about(tmp_path, caplog):
    video = tmp_path / "sbs.avi"
    _write_video(video, [_sbs_frame()] * 2)
    camera = UvcStereoCamera(str(video), width=1280, height=480)
    with caplog.at_level("WARNING", logger="drivers.camera"):
        frames = [e for e in _step_events(camera, 1) if isinstance(e, StereoFrame)]
    camera.release()
    assert frames and frames[0].left.shape == (H, W, 3)  # it still delivers what it has
    assert any("not the requested 1280x480" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("bad_pair,needle", [
    ((np.zeros((4, 4, 3), np.uint8), np.zeros((4, 6, 3), np.uint8)), "differ"),
    ((np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.uint8)), "not a BGR uint8 image"),
    ((np.zeros((4, 4, 3), np.float32), np.zeros((4, 4, 3), np.float32)), "float32"),
    ((np.zeros((0, 4, 3), np.uint8), np.zeros((0, 4, 3), np.uint8)), "not a BGR uint8 image"),
    ((b"jpeg bytes", np.zeros((4, 4, 3), np.uint8)), "bytes"),
])
def test_a_source_giving_a_broken_pair_is_a_fault_not_a_frame(bad_pair, needle):
    good = (np.zeros((4, 4, 3), np.uint8), np.ones((4, 4, 3), np.uint8))
    pairs = iter([good, bad_pair, good])
    got = []
    camera = FunctionCamera(lambda: next(pairs), emit=got.append)
    for _ in range(3):
        assert camera.step()
    frames = [e for e in got if isinstance(e, StereoFrame)]
    faults = [e for e in got if isinstance(e, DeviceFault)]
    assert len(frames) == 2 and all(f.left.shape == (4, 4, 3) for f in frames)
    assert len(faults) == 1 and "bad frame" in faults[0].message and needle in faults[0].message


def test_a_renderer_bug_is_a_fault_and_the_camera_thread_goes_on():
    import time

    state = {"calls": 0}

    def render():
        state["calls"] += 1
        if state["calls"] == 2:
            raise RuntimeError("the renderer tripped")
        return np.zeros((4, 4, 3), np.uint8), np.ones((4, 4, 3), np.uint8)

    got = []
    camera = FunctionCamera(render, emit=got.append, rate_hz=50)
    camera.start()
    deadline = time.monotonic() + 3
    while sum(isinstance(e, StereoFrame) for e in got) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    alive = camera._thread.is_alive()
    camera.close()
    faults = [e for e in got if isinstance(e, DeviceFault)]
    assert alive and sum(isinstance(e, StereoFrame) for e in got) >= 3
    assert len(faults) == 1 and "RuntimeError: the renderer tripped" in faults[0].message
    assert camera.health()["counters"]["reconnects"] == 1
