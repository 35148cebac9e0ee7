"""Close signs turned far from the camera: the sign's centre is found under strong perspective and
the number is read from a projective rectification, or refused — never read short of a digit.

At 0.55-0.85 m turned 55-65°, the image of a sign's centre lies 10-25 px from its outer ellipse's
centre (½·a·√(a² − b²)/f). Reading around the ellipse's centre dropped the leading digit ("121"
read as "21", "171" as "71"; an adversarial grid on 2026-12-15).
"""
from __future__ import annotations

import numpy as np
import pytest

from backend.vision import ocr
from backend.vision.calibration import StereoCalibration
from backend.vision.detect import detect
from backend.vision.locate import locate
from backend.vision.synth import facing_camera, project_point, render_stereo_pair

CAMERAS = {"512x384 f420": StereoCalibration.ideal(),
           "1280x720 f900": StereoCalibration.ideal(1280, 720, 900.0, 0.20)}


@pytest.mark.parametrize("camera", sorted(CAMERAS))
def test_close_oblique_off_axis_signs_are_centred_and_read_right_or_not_at_all(camera):
    calib = CAMERAS[camera]
    wrong, read, centre_errors = [], 0, []
    for n in (121, 747, 181, 606):
        for z in (0.6, 0.8):
            for side, yaw_deg in ((-1, 62), (1, -62), (1, -50)):
                rng = np.random.default_rng([n, int(z * 100), side + 1, yaw_deg + 90, 41])
                r = 0.15 * calib.fx / z
                u = calib.cx + side * (calib.image_width / 2 - 0.8 * r - 6)
                p = np.array([(u - calib.cx) * z / calib.fx, -0.04 * z, z])
                T = facing_camera(p, yaw=np.deg2rad(yaw_deg), pitch=-0.12, aim=True)
                left, right = render_stereo_pair(calib, [(n, T, 0.30)], rng=rng,
                                                 conditions=dict(blur_sigma=0.4, noise_sigma=1.5, jpeg_quality=90))
                uv = project_point(calib, p)
                obs = locate(left, right, calib)
                o = min(obs, key=lambda o: np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]), default=None)
                assert o is not None, f"{n} at {z} m turned {yaw_deg} deg not detected"
                # relative to the sign's size (a 1280x720 sign this close is found on the halved image)
                centre_errors.append(float(np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1])) / r)
                if o.number is not None:
                    read += 1
                    if o.number != n:
                        wrong.append((n, z, yaw_deg, o.number))
    assert wrong == [], f"misread: {wrong}"
    assert max(centre_errors) < 0.025, f"centre errors (fraction of the radius): {np.round(centre_errors, 3)}"
    assert read >= len(centre_errors) // 2, f"only {read} of {len(centre_errors)} close signs read"


def _close_turned_pair(rng, calib, z, yaw_deg, number=None):
    """A sign z m away turned yaw_deg, placed wholly inside both rectified images."""
    r = 0.15 * calib.fx / z
    d = calib.fx * calib.baseline / z
    lo, hi = d + 1.15 * r + 4, calib.image_width - 1.15 * r - 4   # left edge in the right image, right edge in the left
    u = rng.uniform(lo, max(lo, hi))
    v = rng.uniform(calib.cy - 40, calib.cy + 40)
    p = np.array([(u - calib.cx) * z / calib.fx, (v - calib.cy) * z / calib.fy, z])
    T = facing_camera(p, yaw=np.deg2rad(yaw_deg), pitch=rng.uniform(-0.2, 0.2), aim=True)
    n = int(rng.integers(1, 1000)) if number is None else number
    cond = dict(gain=rng.uniform(0.7, 1.3), blur_sigma=rng.uniform(0.2, 0.9), noise_sigma=rng.uniform(1, 4),
                jpeg_quality=int(rng.integers(70, 95)))
    left, right = render_stereo_pair(calib, [(n, T, 0.30)], rng=rng, conditions=cond)
    return left, right, p


def test_close_heavily_turned_signs_get_a_position_from_the_right_images_detection(monkeypatch):
    """At 0.5–0.75 m turned 48–65° the two views of a sign differ so much in foreshortening that
    the NCC match fails; the right image's detection of the sign gives the disparity instead."""
    from backend.vision import locate as locate_module
    calib = CAMERAS["512x384 f420"]
    rng = np.random.default_rng(4242)
    scenes = [_close_turned_pair(rng, calib, rng.uniform(0.5, 0.75), rng.choice([-1, 1]) * rng.uniform(48, 65))
              for _ in range(24)]

    def positions():
        out = []
        for left, right, p in scenes:
            uv = project_point(calib, p)
            obs = [o for o in locate(left, right, calib) if np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]) < 8]
            out.append(None if not obs or obs[0].position is None else (obs[0].position, obs[0].cov, p))
        return out

    with_fallback = positions()
    monkeypatch.setattr(locate_module, "centre_disparity", lambda *a, **k: None)
    ncc_only = positions()
    assert sum(x is not None for x in ncc_only) <= 16   # the NCC alone loses a third or more of them
    found = [x for x in with_fallback if x is not None]
    # Every sign the right image shows whole gets a position. (Turned 60° at 0.5 m, the right eye,
    # 12 cm aside, sees it turned 74°: too thin an ellipse for the detector, and no stereo.)
    seen_by_right = sum(any(ocr.wholly_visible(d) for d in detect(right)) for _left, right, _p in scenes)
    assert seen_by_right >= 18
    assert len(found) >= seen_by_right, f"{len(found)} of {len(scenes)} close turned signs have a position"
    errors = [float(np.linalg.norm(pos - p)) for pos, _cov, p in found]
    assert np.median(errors) <= 0.005 and max(errors) <= 0.02, np.round(errors, 4)
    # … and the covariance owns up to it: no position off by more than 4 σ (Mahalanobis).
    maha = [float(np.sqrt((pos - p) @ np.linalg.solve(cov, pos - p))) for pos, cov, p in found]
    assert max(maha) < 4.0, np.round(maha, 2)


def test_no_disparity_from_a_right_view_cut_by_the_border_or_from_two_look_alikes():
    from backend.vision.locate import MIN_DEPTH_M, centre_disparity
    calib = CAMERAS["512x384 f420"]
    max_disp = calib.fx * calib.baseline / MIN_DEPTH_M
    # A sign at 0.55 m near the left edge: whole in the left image, half outside the right one.
    z = 0.55
    r = 0.15 * calib.fx / z
    u = r + 12
    p = np.array([(u - calib.cx) * z / calib.fx, 0.0, z])
    left, right = render_stereo_pair(calib, [(88, facing_camera(p, yaw=0.9, aim=True), 0.30)],
                                     rng=np.random.default_rng(1), conditions=dict(noise_sigma=1.0))
    det = max(detect(left), key=lambda d: d.radius_px)
    assert centre_disparity(right, det, max_disp) is None
    # Two signs alike side by side on one row, 1.8 m away: both right views lie within the right
    # sign's disparity range, so which is its own is not told; the left sign's range holds one.
    z = 1.8
    signs = [(77, facing_camera(np.array([x, 0.0, z]), yaw=0.0, aim=True), 0.30) for x in (-0.16, 0.16)]
    left, right = render_stereo_pair(calib, signs, rng=np.random.default_rng(2), conditions=dict(noise_sigma=1.0))
    west, east = sorted(detect(left), key=lambda d: d.center_px[0])
    assert centre_disparity(right, east, max_disp) is None
    assert centre_disparity(right, west, max_disp) == pytest.approx(calib.fx * calib.baseline / z, abs=1.0)
