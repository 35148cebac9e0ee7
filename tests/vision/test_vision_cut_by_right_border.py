"""Near signs by the left image's left edge, which the right image shows cut by its border.

A sign at range Z lies f·b/Z px further left in the right image than in the left one: at 1 m that
is 50 px, and a 0.3 m sign whose centre is within about 110 px of the left image's left edge is
not wholly inside the right image. The whole sign's window then cannot be matched at its
disparity, and before `locate.cut_sign_disparity` such a sign was read but had no position: a
band of every near view where a robot gets no fix from the table it is looking at.
"""
from __future__ import annotations

import numpy as np
import pytest

from backend.vision import locate as locate_module
from backend.vision.calibration import StereoCalibration
from backend.vision.locate import locate
from backend.vision.synth import facing_camera, project_point, render_stereo_pair

CALIB = StereoCalibration.ideal()
NUMBERS = list(range(1, 60))


def _cut_scene(rng, harsh: bool):
    """One sign, wholly in the left image, cut by the right image's left border (about 60–95 % of
    its disk inside), 0.5–2.2 m, turned ±50° and pitched ±15°."""
    while True:
        z = rng.uniform(0.5, 2.2)
        r, d = CALIB.fx * 0.15 / z, CALIB.fx * CALIB.baseline / z
        lo, hi = r + 4.0, d + r - 4.0          # whole in the left image … cut in the right one
        if hi > lo and 383 - 2 * r - 8 > 0:
            break
    u, v = rng.uniform(lo, hi), rng.uniform(r + 4, 383 - r - 4)
    p = np.array([(u - CALIB.cx) * z / CALIB.fx, (v - CALIB.cy) * z / CALIB.fy, z])
    T = facing_camera(p, yaw=rng.uniform(-0.87, 0.87), pitch=rng.uniform(-0.26, 0.26), aim=True)
    if harsh:
        cond = dict(gain=rng.uniform(0.5, 1.5), gamma=rng.uniform(0.7, 1.4), blur_sigma=rng.uniform(0.3, 1.3),
                    noise_sigma=rng.uniform(2, 6), jpeg_quality=int(rng.integers(50, 80)))
    else:
        cond = dict(blur_sigma=rng.uniform(0, 0.8), noise_sigma=rng.uniform(0, 3), jpeg_quality=int(rng.integers(80, 95)))
    n = int(rng.choice(NUMBERS))
    left, right = render_stereo_pair(CALIB, [(n, T, 0.30)], rng=rng, conditions=cond)
    return left, right, p, n


@pytest.fixture(scope="module")
def cut_scenes():
    rng = np.random.default_rng(60517)
    return [_cut_scene(rng, harsh=i % 3 == 2) for i in range(30)]


def _observation(left, right, p):
    uv = project_point(CALIB, p)
    found = [o for o in locate(left, right, CALIB, numbers=NUMBERS)
             if np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]) < 5]
    return found[0] if found else None


def test_signs_cut_by_the_right_images_border_get_an_honest_position(cut_scenes, monkeypatch):
    obs = [(_observation(left, right, p), p, n) for left, right, p, n in cut_scenes]
    seen = [(o, p, n) for o, p, n in obs if o is not None]
    assert len(seen) >= 27, "the left image shows these signs whole: the detector must find them"
    assert all(o.number in (None, n) for o, p, n in seen), "a misread"
    placed = [(o, p) for o, p, _n in seen if o.position is not None]
    assert len(placed) == len(seen), f"{len(seen) - len(placed)} of {len(seen)} cut signs have no position"
    errors = np.array([np.linalg.norm(o.position - p) for o, p in placed])
    assert np.median(errors) <= 0.01, np.round(errors, 4)          # DESIGN: ≤ 1 cm within 2 m
    assert np.quantile(errors, 0.9) <= 0.03, np.round(errors, 4)
    # The covariance owns up to the error: Mahalanobis distances as a 3-D normal's (χ²₃'s 99.9 %
    # point is 16.3; its mean is 3).
    nees = np.array([(o.position - p) @ np.linalg.solve(o.cov, o.position - p) for o, p in placed])
    assert nees.max() < 16.3 * 2, np.round(nees, 1)
    assert np.mean(nees) < 6.0, np.round(nees, 1)

    # Without the cut sign's match, these signs have no position (what the test is about).
    monkeypatch.setattr(locate_module, "cut_sign_disparity", lambda *a, **k: (None, 0.0))
    before = [_observation(left, right, p) for left, right, p, _n in cut_scenes[:10]]
    assert sum(o is not None and o.position is not None for o in before) <= 2


def test_a_sign_the_right_eye_does_not_see_at_all_gets_no_position():
    # The left image of a scene with the sign, the right image of the same scene without it (a
    # person between the sign and the right lens): the sign's half window must not take a depth
    # from whatever lies by the right image's border.
    rng = np.random.default_rng(8080)
    wrong = []
    for _ in range(12):
        z = rng.uniform(0.6, 1.8)
        r = CALIB.fx * 0.15 / z
        u, v = rng.uniform(r + 4, r + 40), rng.uniform(r + 4, max(r + 5, 383 - r - 4))
        p = np.array([(u - CALIB.cx) * z / CALIB.fx, (v - CALIB.cy) * z / CALIB.fy, z])
        seed = int(rng.integers(1 << 30))
        sign = [(int(rng.choice(NUMBERS)), facing_camera(p, yaw=rng.uniform(-0.6, 0.6), aim=True), 0.30)]
        left, _ = render_stereo_pair(CALIB, sign, rng=np.random.default_rng(seed), conditions=dict(noise_sigma=2))
        _, right = render_stereo_pair(CALIB, [], rng=np.random.default_rng(seed), conditions=dict(noise_sigma=2))
        o = _observation(left, right, p)
        assert o is not None
        if o.position is not None and np.linalg.norm(o.position - p) > 0.05:
            wrong.append(round(float(o.position[2]), 2))
    assert not wrong, f"depths from a right image without the sign: {wrong}"


def test_the_cut_match_refuses_disparities_the_whole_window_could_have_seen():
    # A sign wholly inside both images, near enough the left edge that the whole window's range
    # stops short of the nearest depth searched: its true disparity is inside that range, and the
    # cut match (which only looks beyond it) must not offer a second opinion.
    import cv2

    from backend.vision.detect import detect
    rng = np.random.default_rng(3)
    z = 1.2
    r = CALIB.fx * 0.15 / z
    u = 150.0
    p = np.array([(u - CALIB.cx) * z / CALIB.fx, 0.0, z])
    left, right = render_stereo_pair(CALIB, [(12, facing_camera(p, yaw=0.3, aim=True), 0.30)], rng=rng,
                                     conditions=dict(noise_sigma=1))
    det = max(detect(left), key=lambda d: d.radius_px)
    lg, rg = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
    max_disp = CALIB.fx * CALIB.baseline / locate_module.MIN_DEPTH_M
    d_whole, _ = locate_module.sign_disparity(lg, rg, det, max_disp)
    assert d_whole == pytest.approx(CALIB.fx * CALIB.baseline / z, abs=0.3)
    assert u - r < max_disp and u - r - CALIB.fx * CALIB.baseline / z > 0   # the case meant
    assert locate_module.cut_sign_disparity(lg, rg, det, max_disp)[0] is None
