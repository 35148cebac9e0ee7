"""A thin stick across a sign's rim (a straw, a chair's rail, a cable) and the position's covariance.

The stick straightens a stretch of the ring's outer edge by a pixel or two. The sign's centre comes
from the outer and inner ellipses together (`detect.concentric_centre`), which amplifies such a
fault: centres 2–3 px off while the centre's σ said 0.35 px, so the position's squared Mahalanobis
error reached 50–70. With the camera known, the outer ellipse alone puts the centre at one of two
points (`locate.perspective_centres`), barely moved by the stick; `locate.sign_centre` takes the one
the detector's centre is near and grows the σ by how far apart they are.
"""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from backend.vision import locate as locate_module
from backend.vision.calibration import StereoCalibration
from backend.vision.detect import Detection, detect
from backend.vision.locate import CENTRE_SIGMA_PX, locate, perspective_centres, sign_centre
from backend.vision.synth import Patch, as_matrix4, facing_camera, project_point, render_patches, sign_patch, \
    texture_px_for

CALIB = StereoCalibration.ideal()
NUMBERS = list(range(1, 60))
CHI2_3_P999 = 16.27


def _stick_scene(rng, stick=True):
    """A sign 0.8–3 m away turned up to ±34°, with a dark stick 2–6 image px wide on a transparent
    plane 3 cm in front of it, crossing its rim (0.85–1.05 of its radius from its centre)."""
    z = rng.uniform(0.8, 3.0)
    p = np.array([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.12, 0.12) * z, z])
    T = facing_camera(p, yaw=rng.uniform(-0.6, 0.6), aim=True)
    n = int(rng.choice(NUMBERS))
    tex, sigma = texture_px_for(0.3, z, CALIB.fx)
    patches = [sign_patch(n, T, 0.3, tex, sigma)]
    if stick:
        size = 1024
        plane = np.zeros((size, size, 4), np.uint8)
        R = size / 0.6 * 0.15
        ang, rho = rng.uniform(0, 2 * np.pi), rng.uniform(0.85, 1.05)
        at = np.array([size / 2, size / 2]) + rho * R * np.array([np.cos(ang), np.sin(ang)])
        along = rng.uniform(0, np.pi)
        half = np.array([np.cos(along), np.sin(along)]) * 0.6 * R
        width = rng.uniform(2.0, 6.0) * size / (CALIB.fx * 0.6 / z)
        colour = tuple(int(v) for v in rng.integers(0, 120, 3)) + (255,)
        p1, p2 = at - half, at + half
        cv2.line(plane, (int(p1[0] * 16), int(p1[1] * 16)), (int(p2[0] * 16), int(p2[1] * 16)), colour,
                 max(1, int(round(width))), cv2.LINE_AA, 4)
        M = as_matrix4(T).copy()
        M[:3, 3] += 0.03 * M[:3, 2]   # the patch's +z faces the camera
        patches.append(Patch(plane, M, 0.6, 0.6, antialias_sigma=0.5 * size / (CALIB.fx * 0.6 / z)))
    cond = dict(gain=rng.uniform(0.7, 1.3), blur_sigma=rng.uniform(0, 0.8), noise_sigma=rng.uniform(0, 3),
                jpeg_quality=int(rng.integers(70, 95)))
    left, right = render_patches(CALIB, patches, rng=rng, conditions=cond)
    return left, right, p, n


def _located(scenes):
    out = []
    for left, right, p, n in scenes:
        uv = project_point(CALIB, p)
        found = [o for o in locate(left, right, CALIB, numbers=NUMBERS)
                 if np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]) < 8]
        out.append((found[0] if found else None, p, n))
    return out


@pytest.fixture(scope="module")
def stick_scenes():
    rng = np.random.default_rng(9090)
    return [_stick_scene(rng) for _ in range(60)]


def _nees(located):
    return np.array([float((o.position - p) @ np.linalg.solve(o.cov, o.position - p))
                     for o, p, _n in located if o is not None and o.position is not None])


def _centre_errors(located):
    return np.array([np.hypot(o.center_px[0] - project_point(CALIB, p)[0], o.center_px[1] - project_point(CALIB, p)[1])
                     for o, p, _n in located if o is not None])


def test_a_stick_across_the_rim_is_never_misread_and_its_position_owns_up_to_the_error(stick_scenes, monkeypatch):
    located = _located(stick_scenes)
    assert sum(o is not None for o, _p, _n in located) >= 57
    assert not [(o.number, n) for o, _p, n in located if o is not None and o.number not in (None, n)]
    errors = np.array([np.linalg.norm(o.position - p) for o, p, _n in located if o is not None and o.position is not None])
    assert np.median(errors) <= 0.01
    nees = _nees(located)
    assert (nees > CHI2_3_P999).sum() <= 1, np.round(np.sort(nees)[-5:], 1)
    # The same scenes with the detector's centre and CENTRE_SIGMA_PX: the centres were worse, and
    # their errors far out.
    monkeypatch.setattr(locate_module, "sign_centre", lambda det, *camera: (det.center_px, CENTRE_SIGMA_PX))
    before = _located(stick_scenes)
    assert (_nees(before) > CHI2_3_P999).sum() >= 3
    assert np.quantile(_centre_errors(located), 0.9) < np.quantile(_centre_errors(before), 0.9)


def test_clean_signs_keep_the_centres_own_sigma():
    rng = np.random.default_rng(9091)
    sigmas = []
    for _ in range(20):
        left, _right, p, _n = _stick_scene(rng, stick=False)
        uv = project_point(CALIB, p)
        sigmas += [sign_centre(d, CALIB.fx, CALIB.fy, CALIB.cx, CALIB.cy)[1] for d in detect(left)
                   if np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]) < 5]
    assert len(sigmas) >= 19
    assert np.median(sigmas) < 1.1 * CENTRE_SIGMA_PX
    assert np.quantile(sigmas, 0.9) < 2 * CENTRE_SIGMA_PX


def _projected_circle(rng):
    """(Detection of a projected circle's exact ellipse, its centre's true image)."""
    z = rng.uniform(0.5, 4.0)
    centre = np.array([rng.uniform(-0.4, 0.4) * z, rng.uniform(-0.3, 0.3) * z, z])
    yaw, pitch = rng.uniform(-1.1, 1.1), rng.uniform(-0.5, 0.5)
    n = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), -np.cos(yaw) * np.cos(pitch)])
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    t = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    X = centre + 0.15 * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
    uv = np.stack([CALIB.fx * X[:, 0] / X[:, 2] + CALIB.cx, CALIB.fy * X[:, 1] / X[:, 2] + CALIB.cy], axis=1)
    (ex, ey), (w, h), ang = cv2.fitEllipse(uv.astype(np.float32))
    a, b, th = (w / 2, h / 2, np.deg2rad(ang)) if w >= h else (h / 2, w / 2, np.deg2rad(ang + 90.0))
    det = Detection(center_px=(ex, ey), ellipse_center_px=(ex, ey), axes_px=(a, b), angle=th, score=1.0)
    truth = np.array([CALIB.fx * centre[0] / z + CALIB.cx, CALIB.fy * centre[1] / z + CALIB.cy])
    return det, truth



def test_the_outer_ellipse_and_the_camera_put_the_centre_at_one_of_two_points():
    rng = np.random.default_rng(77)
    worst = 0.0
    for _ in range(50):
        det, truth = _projected_circle(rng)
        candidates = perspective_centres(det, CALIB.fx, CALIB.fy, CALIB.cx, CALIB.cy)
        worst = max(worst, min(float(np.hypot(*(c - truth))) for c in candidates))
    assert worst < 0.02   # float32 ellipse fits of exact points; the formula itself is exact


def test_the_centre_is_the_candidate_near_the_detectors_and_its_sigma_grows_with_their_distance():
    det, truth = _projected_circle(np.random.default_rng(3))
    out = []
    for dx in (0.0, 1.0, 2.0, 4.0):
        centre, sigma = sign_centre(replace(det, center_px=(truth[0] + dx, truth[1])), CALIB.fx, CALIB.fy, CALIB.cx,
                                    CALIB.cy)
        assert np.hypot(centre[0] - truth[0], centre[1] - truth[1]) < 0.02
        out.append(sigma)
    assert out[0] == pytest.approx(CENTRE_SIGMA_PX)
    assert out[1] < out[2] < out[3] and out[3] > 2 * CENTRE_SIGMA_PX
    # A centre the detector took from the ellipse alone is kept, with the perspective offset it
    # ignored in its σ.
    centre, sigma = sign_centre(det, CALIB.fx, CALIB.fy, CALIB.cx, CALIB.cy)
    assert centre == pytest.approx(det.ellipse_center_px)
    offset = float(np.hypot(*(np.asarray(det.ellipse_center_px) - truth)))
    assert sigma >= min(CENTRE_SIGMA_PX, 0.5 * offset)
