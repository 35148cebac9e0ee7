"""Signs turned about two axes at once (ocr.upright_bases).

The ellipse of a sign's outer edge fixes its plane only up to a rotation about its centre, and
the reader's views (S⁻¹ of the ellipse's symmetric shape S) show a sign turned about two axes
rotated in its plane — by 20° at yaw 46°, pitch 25°, beyond the ±12° the rotation search covers
about 0: on an independent renderer 11 % of the signs within 4 m fitted best beyond it. A sign
that stands or leans upright keeps one of its axes along one of the image's, which fixes the
rotation; the search is also centred there.

Two ways of being turned twice: a sign leaning back (pitched about its own horizontal axis after
its yaw) before a level camera, and an upright sign turned about the vertical seen by a camera
tilted down at it.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from backend.vision.calibration import StereoCalibration
from backend.vision.locate import locate
from backend.vision.ocr import _rotation, upright_bases
from backend.vision.synth import Conditions, facing_camera, pose_matrix, project_point, random_sign_in_view, \
    render_stereo_pair, rot_x, rot_y

CALIB = StereoCalibration.ideal()


def _sym_sqrt(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(M)
    return V @ np.diag(np.sqrt(w)) @ V.T


@pytest.mark.parametrize("seed", range(5))
def test_the_bases_are_the_rotations_that_keep_an_axis_along_the_images(seed):
    """For the affine image A of a unit disk whose horizontal axis stays horizontal (A upper
    triangular) or whose vertical axis stays vertical (lower triangular), the symmetric shape
    S = √(A·Aᵀ) the ellipse gives, turned by one of `upright_bases(S)`, is A itself."""
    rng = np.random.default_rng(seed)
    for _ in range(40):
        a, d = rng.uniform(0.5, 1.0, 2) * rng.uniform(10, 120)
        off = rng.uniform(-0.6, 0.6) * max(a, d)
        for A in (np.array([[a, off], [0.0, d]]), np.array([[a, 0.0], [off, d]])):
            S = _sym_sqrt(A @ A.T)
            bases = upright_bases(S)
            err = min(np.abs(S @ _rotation(b) - A).max() for b in bases)
            tilt = abs(math.degrees(math.atan2(off, a + d)))   # A's rotation from its polar decomposition
            if tilt >= 6.5:
                assert err < 1e-6 * max(a, d), (A, S, bases)
            assert bases[0] == 0.0 and all(abs(b) < math.pi / 2 for b in bases)


def test_a_round_ellipse_searches_about_zero_only():
    """A sign seen face on, or turned about one image axis, needs no other base: none is added."""
    assert upright_bases(np.diag([40.0, 40.0])) == [0.0]
    assert upright_bases(np.diag([40.0, 22.0])) == [0.0]
    assert upright_bases(np.diag([22.0, 40.0])) == [0.0]


def _leaning_back(p, yaw, pitch, roll):
    return facing_camera(p, yaw=yaw, pitch=pitch, roll=roll, aim=True)


def _camera_looking_down(p, yaw, tilt, roll):
    """An upright sign turned by `yaw` about the vertical, seen by a camera tilted down by `tilt`:
    in the camera's frame the sign is turned by the tilt after its own yaw."""
    T = np.asarray(facing_camera(p, yaw=yaw, roll=roll, aim=True), float)
    R = rot_x(tilt) @ T[:3, :3]
    return pose_matrix(R, p)


@pytest.mark.parametrize("model", [_leaning_back, _camera_looking_down])
def test_signs_turned_two_ways_are_read(model):
    """Yaw 38-50° and pitch (or tilt) 30-40° of either sign (at most 60° from face on), rolled up
    to ±8°, 0.8-2.5 m away: read, and never misread. Searching about 0 alone, 20 and 14 of these
    24 were read (the rest refused, at S 0.72-0.89); about the bases, 24 and 24."""
    rng = np.random.default_rng(5)
    read = total = 0
    for _ in range(24):
        n, p = random_sign_in_view(rng, (0.8, 2.5), (0.25, 0.2))
        yaw = math.radians(rng.uniform(38, 50)) * rng.choice([-1, 1])
        pitch = math.radians(rng.uniform(30, 40)) * rng.choice([-1, 1])
        T = model(p, yaw, pitch, math.radians(rng.uniform(-8, 8)))
        cond = Conditions(blur_sigma=rng.uniform(0.0, 0.5), noise_sigma=rng.uniform(0.5, 2.0),
                          jpeg_quality=int(rng.integers(85, 95)))
        left, right = render_stereo_pair(CALIB, [(n, T, 0.30)], rng=rng, conditions=cond)
        uv = project_point(CALIB, p)
        obs = locate(left, right, CALIB)
        assert all(o.number in (None, n) for o in obs), [(o.number, n) for o in obs]
        o = min(obs, key=lambda o: math.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]), default=None)
        total += 1
        read += o is not None and o.number == n
    assert read >= total - 2, f"{read} of {total} read"
