"""Calibration files (DESIGN.md: OpenCV FileStorage YAML) that cannot describe the stereo rig are
refused when loaded, naming the field, instead of failing every frame later (or never)."""
from __future__ import annotations

import numpy as np
import pytest

from backend.vision.calibration import CalibrationError, StereoCalibration


def _text(tmp_path, **change) -> str:
    path = tmp_path / "good.yaml"
    c = StereoCalibration.ideal()
    for k, v in change.items():
        setattr(c, k, np.asarray(v, float))
    c.save(path)
    return path.read_text()


def _load(tmp_path, text):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationError) as err:
        StereoCalibration.load(path)
    assert str(path) in str(err.value)
    return str(err.value)


def test_the_ideal_calibration_round_trips(tmp_path):
    (tmp_path / "c.yaml").write_text(_text(tmp_path))
    c = StereoCalibration.load(tmp_path / "c.yaml")
    assert (c.image_width, c.image_height) == (512, 384) and c.baseline == pytest.approx(0.12)


@pytest.mark.parametrize("value", ["abc", '"512"'])
def test_an_image_width_that_is_not_a_number(tmp_path, value):
    text = _text(tmp_path).replace("image_width: 512", f"image_width: {value}")
    msg = _load(tmp_path, text)
    assert "image_width must be a whole number of pixels" in msg and "1797693" not in msg, msg
    assert len(msg) < 200


def test_an_absurd_image_size(tmp_path):
    msg = _load(tmp_path, _text(tmp_path).replace("image_height: 384", "image_height: 1e300"))
    assert "image_height must be a whole number of pixels 1..65536" in msg


def test_a_camera_matrix_whose_last_row_is_not_0_0_1(tmp_path):
    K = StereoCalibration.ideal().K1.copy()
    K[2, 2] = 0.0
    msg = _load(tmp_path, _text(tmp_path, K2=K))
    assert "K2 is not a camera matrix" in msg


def test_swapped_eyes_are_named(tmp_path):
    msg = _load(tmp_path, _text(tmp_path, T=[0.12, 0.0, 0.0]))
    assert "to the LEFT of the left one" in msg and "swapped" in msg


def test_a_rotated_rig_is_judged_by_where_the_right_eye_is():
    """With the eyes rotated the sign of T[0] alone does not say which side the right eye is on."""
    ideal = StereoCalibration.ideal()
    a = np.radians(10.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    centre = np.array([0.12, 0.0, 0.0])             # right of the left eye
    StereoCalibration(512, 384, ideal.K1, np.zeros(5), ideal.K2, np.zeros(5), R, -R @ centre)
    with pytest.raises(CalibrationError, match="LEFT"):
        StereoCalibration(512, 384, ideal.K1, np.zeros(5), ideal.K2, np.zeros(5), R, R @ centre)
