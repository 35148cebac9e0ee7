"""Signs, the scene renderer and the calibration file: what the simulator and the reader build on."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from backend.vision.calibration import CalibrationError, StereoCalibration
from backend.vision.signs import RING_HUE_OPENCV, RING_INNER_RATIO, render_sheet, render_sign
from backend.vision.synth import Conditions, facing_camera, project_point, render_stereo_pair


def test_sign_is_rgba_disk_touching_edges_transparent_outside():
    s = render_sign(42, 200)
    assert s.shape == (200, 200, 4) and s.dtype == np.uint8
    assert s[0, 0, 3] == 0 and s[-1, -1, 3] == 0 and s[0, -1, 3] == 0
    # the outer circle touches all four edges
    assert s[0, 100, 3] > 100 and s[199, 100, 3] > 100 and s[100, 0, 3] > 100 and s[100, 199, 3] > 100
    # the ring is the designed violet, the inner disk white with black strokes
    ring_px = s[100, 6, :3][None, None]
    hsv = cv2.cvtColor(cv2.cvtColor(ring_px, cv2.COLOR_RGB2BGR), cv2.COLOR_BGR2HSV)[0, 0]
    assert abs(int(hsv[0]) - RING_HUE_OPENCV) <= 3 and hsv[1] > 240
    yy, xx = np.mgrid[0:200, 0:200]
    inner = np.hypot(xx - 99.5, yy - 99.5) < RING_INNER_RATIO * 100 - 3
    grey = s[..., :3].mean(axis=2)[inner]
    assert (grey > 240).mean() > 0.6 and 0.05 < (grey < 40).mean() < 0.4


def test_signs_differ_and_are_deterministic():
    assert np.array_equal(render_sign(7, 96), render_sign(7, 96))
    assert not np.array_equal(render_sign(7, 96), render_sign(1, 96))


@pytest.mark.parametrize("bad", [0, 1000, -3, 2.5, "abc", None])
def test_sign_rejects_bad_numbers(bad):
    with pytest.raises(ValueError):
        render_sign(bad, 64)


def test_every_digit_count_prints_as_tall_as_the_disk_allows_inside_the_read_disk():
    # Three-digit numbers are condensed (signs.THREE_DIGIT_WIDTH) so their diagonal fits: before,
    # they printed 15 % shorter than two-digit numbers and were the hardest to read at 2-4 m.
    from backend.vision.signs import TEXT_RADIUS_RATIO, text_box
    r = 32.0
    r_in = RING_INNER_RATIO * r
    for k in (1, 2, 3):
        w, h = text_box(k, r)
        assert h == pytest.approx(r_in)                                        # as tall as allowed
        assert np.hypot(w / 2, h / 2) <= TEXT_RADIUS_RATIO * r_in + 1e-9          # and inside the disk
    def ink_rows(n):
        ink = render_sign(n, 640)[..., :3].min(axis=2) < 128
        rows = np.flatnonzero((ink & (np.hypot(*np.mgrid[-319.5:320, -319.5:320]) < r_in * 10)).any(axis=1))
        return np.ptp(rows) + 1
    assert ink_rows(888) == pytest.approx(ink_rows(88), rel=0.02) == pytest.approx(ink_rows(8), rel=0.02)


def test_sheet_is_physical_size_at_300_dpi():
    sheet = render_sheet([1, 2, 3], diameter_m=0.1, dpi=300, columns=2)
    d_px = round(0.1 * 300 / 0.0254)
    assert sheet.ndim == 3 and sheet.shape[1] >= 2 * d_px and sheet.shape[0] >= 2 * d_px
    violet = (sheet[..., 0] > 120) & (sheet[..., 2] > 200) & (sheet[..., 1] < 60)  # RGB ring pixels
    assert violet.any()


def test_render_places_sign_centre_at_its_projection_in_both_eyes():
    calib = StereoCalibration.ideal()
    p = np.array([0.25, -0.1, 1.5])
    left, right = render_stereo_pair(calib, [(5, facing_camera(p), 0.3)],
                                     background=np.full((384, 512, 3), 128, np.uint8),
                                     rng=np.random.default_rng(3))
    for img, eye in ((left, "left"), (right, "right")):
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        mask = (np.abs(hsv[..., 0].astype(int) - RING_HUE_OPENCV) < 12) & (hsv[..., 1] > 150)
        ys, xs = np.nonzero(mask)
        u, v = project_point(calib, p, eye)
        assert abs(xs.mean() - u) < 0.3 and abs(ys.mean() - v) < 0.3
    # the pair is rectified: same rows, disparity fx*b/Z
    assert abs(project_point(calib, p)[0] - project_point(calib, p, "right")[0] - 420 * 0.12 / 1.5) < 1e-9


def test_back_face_reads_like_the_front():
    calib = StereoCalibration.ideal()
    bg = np.full((384, 512, 3), 100, np.uint8)
    front, _ = render_stereo_pair(calib, [(123, facing_camera([0, 0, 1.2]), 0.3)], background=bg)
    back, _ = render_stereo_pair(calib, [(123, facing_camera([0, 0, 1.2], yaw=np.pi), 0.3)], background=bg)
    crop = np.s_[140:244, 204:308]  # the sign's bounding box, centred on the principal point
    assert np.abs(front[crop].astype(int) - back[crop].astype(int)).mean() < 1.0
    mirrored = front[crop][:, ::-1]
    assert np.abs(mirrored.astype(int) - back[crop].astype(int)).mean() > 5.0


def test_conditions_change_pixels_but_not_geometry():
    calib = StereoCalibration.ideal()
    signs = [(9, facing_camera([0, 0, 2.0]), 0.3)]
    clean, _ = render_stereo_pair(calib, signs, rng=np.random.default_rng(1))
    dark, _ = render_stereo_pair(calib, signs, rng=np.random.default_rng(1),
                                 conditions=Conditions(gain=0.5, noise_sigma=4, jpeg_quality=60))
    assert dark.mean() < 0.7 * clean.mean()
    with pytest.raises(TypeError):
        render_stereo_pair(calib, signs, conditions=3)


def test_calibration_roundtrip_and_camera_info(tmp_path):
    calib = StereoCalibration(640, 480, [[500, 0, 320], [0, 502, 240], [0, 0, 1]], [0.1, -0.05, 0, 0, 0.01],
                              [[505, 0, 318], [0, 506, 242], [0, 0, 1]], [0.08, -0.02, 0, 0, 0],
                              cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0], [-0.12, 0.002, 0.001])
    calib.save(tmp_path / "c.yaml")
    back = StereoCalibration.load(tmp_path / "c.yaml")
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        assert np.allclose(getattr(back, key), getattr(calib, key))
    assert not back.is_rectified
    assert 0.11 < back.baseline < 0.13
    calib.save_camera_info(tmp_path / "left.yaml", tmp_path / "right.yaml")
    ros = StereoCalibration.load_camera_info(tmp_path / "left.yaml", tmp_path / "right.yaml")
    assert np.allclose(ros.R, calib.R, atol=1e-9) and np.allclose(ros.T, calib.T, atol=1e-9)
    assert np.allclose(ros.K1, calib.K1) and np.allclose(ros.D2, calib.D2)


def test_calibration_rejects_bad_files(tmp_path):
    with pytest.raises(CalibrationError):
        StereoCalibration.load(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\nimage_width: 512\n")
    with pytest.raises(CalibrationError):
        StereoCalibration.load(bad)
    with pytest.raises(CalibrationError):
        StereoCalibration(512, 384, np.eye(3), np.zeros(5), np.eye(3), np.zeros(5), np.eye(3), [0, 0, 0])


def test_unrectified_render_rectifies_back():
    """A render through a distorted, rotated rig, rectified with its own maps, matches the ideal projection."""
    calib = StereoCalibration(512, 384, [[420, 0, 250], [0, 421, 195], [0, 0, 1]], [-0.12, 0.03, 0, 0, 0],
                              [[418, 0, 258], [0, 419, 190], [0, 0, 1]], [-0.1, 0.02, 0, 0, 0],
                              cv2.Rodrigues(np.array([0.005, 0.01, -0.004]))[0], [-0.12, 0.001, 0.0])
    p = np.array([-0.2, 0.1, 1.4])
    left, right = render_stereo_pair(calib, [(77, facing_camera(p), 0.3)],
                                     background=np.full((384, 512, 3), 128, np.uint8))
    rl, rr = calib.rectify(left, right)
    for img, eye in ((rl, "left"), (rr, "right")):
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        mask = (np.abs(hsv[..., 0].astype(int) - RING_HUE_OPENCV) < 12) & (hsv[..., 1] > 150)
        ys, xs = np.nonzero(mask)
        u, v = project_point(calib, p, eye)
        assert abs(xs.mean() - u) < 1.0 and abs(ys.mean() - v) < 1.0
