"""DESIGN.md's sensor-log rules at their edges: unknown lines, and where frames may live."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from drivers.events import StereoFrame, WheelTicks
from drivers.log import LogFormatError, read_log


def write_log(logdir, lines):
    logdir.mkdir(parents=True, exist_ok=True)
    (logdir / "log.jsonl").write_text("".join(json.dumps(o) + "\n" for o in lines))
    return logdir


@pytest.mark.parametrize("unknown", [
    {"type": "note", "text": "lunch rush"},             # no t at all
    {"type": "note", "t": "now"},                        # a t that is not a number
    {"type": "lidar", "t": 0.5, "ranges": [1, 2, 3]},    # a future device
    {"type": "note", "t": -5.0},                         # would go back in time if it counted
])
def test_lines_of_unknown_type_are_ignored_whatever_they_hold(tmp_path, unknown):
    log = write_log(tmp_path / "log", [{"t": 0.0, "type": "wheels", "left_ticks": 0, "right_ticks": 0},
                                       unknown,
                                       {"t": 1.0, "type": "wheels", "left_ticks": 5, "right_ticks": 6}])
    events = list(read_log(log))
    assert events == [WheelTicks(0.0, 0, 0), WheelTicks(1.0, 5, 6)]


def test_a_known_type_without_t_is_still_an_error_naming_its_line(tmp_path):
    log = write_log(tmp_path / "log", [{"t": 0.0, "type": "wheels", "left_ticks": 0, "right_ticks": 0},
                                       {"type": "gyro", "yaw": 0.1}])
    with pytest.raises(LogFormatError) as info:
        list(read_log(log))
    assert info.value.line == 2 and "'t'" in str(info.value)


def test_frames_in_a_symlinked_folder_are_read(tmp_path):
    storage = tmp_path / "shared" / "frames"
    storage.mkdir(parents=True)
    img = np.full((24, 32, 3), 90, np.uint8)
    for eye in ("left", "right"):
        assert cv2.imwrite(str(storage / f"0_{eye}.png"), img)
    log = write_log(tmp_path / "log", [{"t": 0.0, "type": "stereo", "left": "frames/0_left.png",
                                        "right": "frames/0_right.png"}])
    (log / "frames").symlink_to(storage, target_is_directory=True)
    (event,) = list(read_log(log))
    assert isinstance(event, StereoFrame) and event.left.shape == (24, 32, 3)


@pytest.mark.parametrize("rel", ["../outside.png", "frames/../../outside.png", "/etc/hostname"])
def test_a_frame_path_leaving_the_log_directory_is_refused(tmp_path, rel):
    cv2.imwrite(str(tmp_path / "outside.png"), np.zeros((4, 4, 3), np.uint8))
    log = write_log(tmp_path / "log", [{"t": 0.0, "type": "stereo", "left": rel, "right": rel}])
    with pytest.raises(LogFormatError) as info:
        list(read_log(log))
    assert info.value.line == 1 and "leaves the log directory" in str(info.value)
