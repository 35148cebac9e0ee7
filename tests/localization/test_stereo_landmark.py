"""Stereo range (eq. 4), back-projection, single-landmark pose (eq. 11–13) and heading."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from backend.localization.frames import SE2, HeadGeometry, T_base_camera, T_map_base
from backend.localization.heading import bearing_of, heading_from_bearings
from backend.localization.landmark_pose import (
    landmark_in_base, landmark_in_base_jacobians, pose_from_landmark, range_bearing_in_base,
)
from backend.localization.stereo import backproject, project, range_from_disparity
from backend.localization.trilateration import InvalidMeasurement, TooFewLandmarks

from .strategies import se2s

finite = dict(allow_nan=False, allow_infinity=False)
seeds = st.integers(0, 2**32 - 1)
FX, FY, CX, CY, B = 420.0, 420.0, 256.0, 192.0, 0.12
DEMO_HEAD = HeadGeometry((0.0, 0.0, 1.10), (0.05, 0.06, 0.05))


def test_eq4_depth_from_disparity():
    assert range_from_disparity(25.2, 420.0, 0.12) == pytest.approx(2.0)
    dense = range_from_disparity(np.array([[50.4, 0.0], [np.nan, -3.0]]), 420.0, 0.12)
    assert dense[0, 0] == pytest.approx(1.0) and np.all(np.isnan(dense.ravel()[1:]))
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(InvalidMeasurement):
            range_from_disparity(bad, 420.0, 0.12)
    with pytest.raises(InvalidMeasurement):
        range_from_disparity(10.0, 420.0, 0.0)


@given(st.floats(-2.0, 2.0, **finite), st.floats(-1.5, 1.5, **finite), st.floats(0.4, 12.0, **finite))
def test_backproject_inverts_projection(x, y, z):
    u, v, d = project([x, y, z], FX, FY, CX, CY, B)
    xyz, cov = backproject(u, v, d, FX, FY, CX, CY, B)
    assert xyz == pytest.approx([x, y, z], rel=1e-9, abs=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # Depth variance grows as Z⁴ (σ_Z = Z² σ_d / (f b)).
    assert math.sqrt(cov[2, 2]) == pytest.approx(z * z * 0.25 / (FX * B), rel=1e-9)


def test_backproject_covariance_matches_monte_carlo():
    rng = np.random.default_rng(3)
    u, v, d = 300.0, 150.0, 18.0
    mean, cov = backproject(u, v, d, FX, FY, CX, CY, B, sigma_px=0.5, sigma_disparity=0.25)
    n = 20000
    uu, vv = u + rng.normal(0, 0.5, n), v + rng.normal(0, 0.5, n)
    dd = d + rng.normal(0, 0.25, n)
    Z = FX * B / dd
    pts = np.c_[(uu - CX) * Z / FX, (vv - CY) * Z / FY, Z]
    assert np.allclose(np.sqrt(np.diag(np.cov(pts.T))), np.sqrt(np.diag(cov)), rtol=0.05)


def test_backproject_rejects_bad_input():
    with pytest.raises(InvalidMeasurement):
        backproject(10.0, 10.0, 0.0, FX, FY, CX, CY, B)
    with pytest.raises(InvalidMeasurement):
        backproject(float("nan"), 10.0, 5.0, FX, FY, CX, CY, B)
    with pytest.raises(InvalidMeasurement):
        backproject(10.0, 10.0, 5.0, -FX, FY, CX, CY, B)
    with pytest.raises(InvalidMeasurement):
        project([0.0, 0.0, -1.0], FX, FY, CX, CY, B)


@st.composite
def landmark_views(draw):
    """A robot pose, head angles, and a landmark sign placed 0.8–5 m in front of the camera."""
    pose = draw(se2s(extent=15.0))
    pan = draw(st.floats(-1.5, 1.5, **finite))
    tilt = draw(st.floats(-0.4, 0.6, **finite))
    p_cam = np.array([draw(st.floats(-1.0, 1.0, **finite)), draw(st.floats(-0.8, 0.8, **finite)),
                      draw(st.floats(0.8, 5.0, **finite))])
    T_map_cam = T_map_base(pose) @ T_base_camera(pan, tilt, DEMO_HEAD)
    return pose, pan, tilt, p_cam, T_map_cam.apply(p_cam)


@given(landmark_views())
def test_single_landmark_recovers_the_robot(view):
    pose, pan, tilt, p_cam, p_map = view
    xy, cov = pose_from_landmark(p_cam, np.eye(3) * 1e-6, p_map[:2], pan, tilt, pose.yaw, DEMO_HEAD)
    assert xy == pytest.approx(pose.xy, abs=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


@given(landmark_views(), st.floats(1e-3, 0.2, **finite), st.floats(0.001, 0.05, **finite), seeds)
def test_single_landmark_with_noise_stays_in_its_covariance(view, cam_sigma, sigma_yaw, seed):
    pose, pan, tilt, p_cam, p_map = view
    rng = np.random.default_rng(seed)
    C = np.diag([cam_sigma, cam_sigma, 3 * cam_sigma]) ** 2
    sigma_head = math.radians(0.5)
    noisy_cam = p_cam + rng.multivariate_normal(np.zeros(3), C)
    xy, cov = pose_from_landmark(noisy_cam, C, p_map[:2], pan + rng.normal(0, sigma_head),
                                 tilt + rng.normal(0, sigma_head), pose.yaw + rng.normal(0, sigma_yaw),
                                 DEMO_HEAD, sigma_yaw=sigma_yaw, sigma_head=sigma_head)
    err = xy - pose.xy
    # First order is close to exact at these sigmas; 40 is a 2e-9 tail for a 2-D Gaussian.
    assert float(err @ np.linalg.solve(cov, err)) < 40.0


def test_single_landmark_covariance_matches_monte_carlo():
    rng = np.random.default_rng(11)
    pose, pan, tilt = SE2(3.0, 1.0, 2.0), 0.4, 0.25
    p_cam = np.array([0.3, -0.2, 2.5])
    L = (T_map_base(pose) @ T_base_camera(pan, tilt, DEMO_HEAD)).apply(p_cam)[:2]
    C = np.diag([0.01, 0.01, 0.04]) ** 2
    s_yaw, s_head = 0.01, 0.008
    xy, cov = pose_from_landmark(p_cam, C, L, pan, tilt, pose.yaw, DEMO_HEAD, sigma_yaw=s_yaw, sigma_head=s_head)
    n = 6000
    samples = np.empty((n, 2))
    cams = p_cam + rng.multivariate_normal(np.zeros(3), C, n)
    pans, tilts = pan + rng.normal(0, s_head, n), tilt + rng.normal(0, s_head, n)
    yaws = pose.yaw + rng.normal(0, s_yaw, n)
    for i in range(n):
        pb = T_base_camera(pans[i], tilts[i], DEMO_HEAD).apply(cams[i])
        c, s = math.cos(yaws[i]), math.sin(yaws[i])
        samples[i] = L - np.array([c * pb[0] - s * pb[1], s * pb[0] + c * pb[1]])
    S = np.cov(samples.T)
    assert samples.mean(0) == pytest.approx(xy, abs=2e-3)
    assert np.allclose(S, cov, atol=0.08 * np.max(np.abs(cov)))


@given(st.floats(-2, 2, **finite), st.floats(-1, 1, **finite), st.floats(0.5, 5, **finite),
       st.floats(-3, 3, **finite), st.floats(-0.6, 0.6, **finite))
def test_head_jacobians_match_finite_differences(x, y, z, pan, tilt):
    p = np.array([x, y, z])
    p_base, J_cam, j_pan, j_tilt = landmark_in_base_jacobians(p, pan, tilt, DEMO_HEAD)
    assert p_base == pytest.approx(landmark_in_base(p, pan, tilt, DEMO_HEAD))
    h = 1e-6
    num_pan = (landmark_in_base(p, pan + h, tilt, DEMO_HEAD) - landmark_in_base(p, pan - h, tilt, DEMO_HEAD)) / (2 * h)
    num_tilt = (landmark_in_base(p, pan, tilt + h, DEMO_HEAD) - landmark_in_base(p, pan, tilt - h, DEMO_HEAD)) / (2 * h)
    assert j_pan == pytest.approx(num_pan, abs=1e-6)
    assert j_tilt == pytest.approx(num_tilt, abs=1e-6)
    assert np.allclose(J_cam, T_base_camera(pan, tilt, DEMO_HEAD).R)


def test_pose_from_landmark_rejects_bad_input():
    good = dict(p_camera=[0.0, 0.0, 2.0], cov_camera=np.eye(3) * 1e-4, landmark_xy=[1.0, 1.0], pan=0.0,
                tilt=0.0, yaw=0.0, head=DEMO_HEAD)
    pose_from_landmark(**good)
    for key, bad in (("p_camera", [0.0, float("nan"), 2.0]), ("cov_camera", np.eye(2)),
                     ("cov_camera", -np.eye(3)), ("landmark_xy", [1.0]), ("yaw", float("inf")),
                     ("pan", float("nan"))):
        with pytest.raises(InvalidMeasurement):
            pose_from_landmark(**{**good, key: bad})
    with pytest.raises(InvalidMeasurement):
        pose_from_landmark(**good, sigma_yaw=-1.0)


def test_range_bearing_in_base():
    p_cam = np.array([0.0, 0.0, 2.0])   # straight ahead of a camera panned 90° left
    rng_, bearing, cov = range_bearing_in_base(p_cam, np.diag([1e-4, 1e-4, 1e-2]), math.pi / 2, 0.0, DEMO_HEAD)
    pb = landmark_in_base(p_cam, math.pi / 2, 0.0, DEMO_HEAD)
    assert rng_ == pytest.approx(math.hypot(pb[0], pb[1]))
    assert bearing == pytest.approx(bearing_of(pb)) and bearing > 1.0
    assert cov[0, 0] > cov[1, 1] * rng_ ** 2 * 0.5       # depth noise dominates the range


# --- heading from bearings -----------------------------------------------------------------

@given(se2s(), st.lists(st.tuples(st.floats(-np.pi, np.pi, **finite), st.floats(0.5, 8.0, **finite)),
                        min_size=2, max_size=6),
       st.floats(1e-4, 0.05, **finite), seeds)
def test_heading_from_bearings_recovers_yaw(pose, rays, sigma, seed):
    rng = np.random.default_rng(seed)
    L = np.array([[pose.x + r * math.cos(pose.yaw + b), pose.y + r * math.sin(pose.yaw + b)] for b, r in rays])
    d = L - pose.xy
    bearings = np.arctan2(d[:, 1], d[:, 0]) - pose.yaw + rng.normal(0.0, sigma, len(L))
    yaw, var = heading_from_bearings(pose.xy, L, bearings, sigma_bearing=sigma)
    err = math.remainder(yaw - pose.yaw, 2 * math.pi)
    assert -math.pi < yaw <= math.pi
    assert err * err / var < 40.0
    assert var >= sigma * sigma / len(L) * (1 - 1e-9)


def test_heading_wraps_across_pi():
    robot = np.array([0.0, 0.0])
    L = np.array([[-1.0, 0.01], [-1.0, -0.01], [-2.0, 0.0]])
    yaw, var = heading_from_bearings(robot, L, [0.0, 0.0, 0.0], sigma_bearing=0.01)
    assert abs(abs(yaw) - math.pi) < 0.02                # not the naive mean ≈ 0
    assert var < 1e-3


def test_heading_position_uncertainty_downweights_near_landmarks():
    robot = np.array([0.0, 0.0])
    L = np.array([[0.5, 0.0], [10.0, 0.0]])
    # The near landmark says yaw = +0.1, the far one says 0: with 0.3 m position doubt the far wins.
    yaw, _ = heading_from_bearings(robot, L, [-0.1, 0.0], sigma_bearing=0.01, sigma_position=0.3)
    assert abs(yaw) < 0.01


def test_heading_errors():
    with pytest.raises(TooFewLandmarks):
        heading_from_bearings([0, 0], [[1.0, 0.0]], [0.0])
    heading_from_bearings([0, 0], [[1.0, 0.0]], [0.0], min_landmarks=1)
    with pytest.raises(InvalidMeasurement):
        heading_from_bearings([0, 0], [[0.0, 0.0], [1.0, 1.0]], [0.0, 0.0])
    with pytest.raises(InvalidMeasurement):
        heading_from_bearings([0, 0], [[1.0, 0.0], [1.0, 1.0]], [0.0, float("nan")])
    with pytest.raises(InvalidMeasurement):
        heading_from_bearings([0, 0], [[1.0, 0.0], [1.0, 1.0]], [0.0])
    with pytest.raises(InvalidMeasurement):
        heading_from_bearings([0, 0], [[1.0, 0.0], [1.0, 1.0]], [0.0, 0.1], sigma_bearing=0.0)
