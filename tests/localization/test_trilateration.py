"""Trilateration (paper eq. 5–8), its Gauss–Newton refinement and the two-landmark update."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, strategies as st

from backend.localization.trilateration import (
    CollinearLandmarks, GeometryError, InvalidMeasurement, NoIntersection, TooFewLandmarks,
    circle_intersections, trilaterate, trilaterate_linear, two_landmark_update,
)

finite = dict(allow_nan=False, allow_infinity=False)
seeds = st.integers(0, 2**32 - 1)


@st.composite
def scenes(draw, min_n=3, max_n=6):
    """A robot somewhere in a restaurant and N landmarks 0.8–7 m away, spread around it enough
    that the layout is well conditioned (the degenerate layouts have their own tests)."""
    n = draw(st.integers(min_n, max_n))
    robot = np.array([draw(st.floats(-10, 10, **finite)), draw(st.floats(-10, 10, **finite))])
    start = draw(st.floats(-math.pi, math.pi, **finite))
    # Bearings spread over at least ~100° so the landmarks cannot be nearly collinear with the robot.
    gaps = [draw(st.floats(0.5, 1.6, **finite)) for _ in range(n)]
    bearings = start + np.cumsum(gaps)
    ranges = np.array([draw(st.floats(0.8, 7.0, **finite)) for _ in range(n)])
    L = robot + ranges[:, None] * np.c_[np.cos(bearings), np.sin(bearings)]
    sv = np.linalg.svd(L - L.mean(0), compute_uv=False)
    assume(sv[1] / sv[0] > 0.15)
    return robot, L


@given(scenes())
def test_exact_ranges_recover_the_robot(scene):
    robot, L = scene
    D = np.hypot(*(L - robot).T)
    assert trilaterate_linear(L, D) == pytest.approx(robot, abs=1e-7)
    fix = trilaterate(L, D, sigmas=0.01)
    assert fix.xy == pytest.approx(robot, abs=1e-7)
    assert np.abs(fix.residuals).max() < 1e-7


@given(scenes(), st.floats(0.002, 0.05, **finite), seeds)
def test_noisy_ranges_recover_within_the_reported_covariance(scene, sigma, seed):
    robot, L = scene
    rng = np.random.default_rng(seed)
    D = np.hypot(*(L - robot).T) + rng.normal(0.0, sigma, len(L))
    # gate=8: at the default 5 σ, 1,000 examples × 6 ranges would trip the outlier test by
    # honest chance about once in 300 runs; the gate itself is tested on real outliers below.
    fix = trilaterate(L, np.abs(D), sigmas=sigma, gate=8.0)
    err = fix.xy - robot
    # Mahalanobis² of a 2-D Gaussian exceeds 40 with probability 2e-9: a real failure, not noise.
    assert float(err @ np.linalg.solve(fix.cov, err)) < 40.0
    # And the covariance is no looser than the geometry allows.
    assert math.sqrt(np.max(np.linalg.eigvalsh(fix.cov))) < 30 * sigma * max(1.0, math.sqrt(fix.chi2))
    # Gauss–Newton minimises the range residuals; the paper's linear solve cannot do better.
    lin = trilaterate_linear(L, np.abs(D))
    lin_cost = np.sum((np.hypot(*(L - lin).T) - np.abs(D)) ** 2)
    assert np.sum(fix.residuals ** 2) <= lin_cost + 1e-12


@given(st.floats(-1e3, 1e3, **finite), st.floats(-1e3, 1e3, **finite), st.floats(-math.pi, math.pi, **finite),
       st.lists(st.floats(-1.0, 1.0, **finite), min_size=3, max_size=6, unique=True),
       st.sampled_from([1e-3, 1.0, 1e3]))
def test_collinear_landmarks_raise_at_any_scale(x0, y0, heading, ts, scale):
    ts = np.array(ts)
    assume(np.ptp(ts) > 0.1)
    L = np.array([x0, y0]) + scale * ts[:, None] * np.array([math.cos(heading), math.sin(heading)])
    D = np.full(len(L), scale)
    with pytest.raises(CollinearLandmarks):
        trilaterate_linear(L, D)
    with pytest.raises(CollinearLandmarks):
        trilaterate(L, D)


def test_collinearity_test_is_scale_invariant():
    base = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.01]])    # 1 % off the line: accepted
    flat = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1e-5]])    # 0.001 % off: refused
    for scale in (1e-3, 1.0, 1e4):
        trilaterate_linear(base * scale, np.full(3, 1.5 * scale))
        with pytest.raises(CollinearLandmarks):
            trilaterate_linear(flat * scale, np.full(3, 1.5 * scale))


@given(st.integers(0, 2), st.floats(-10, 10, **finite))
def test_too_few_landmarks(n, x):
    L = np.array([[x + i, 2.0 * i] for i in range(n)]).reshape(n, 2)
    with pytest.raises(TooFewLandmarks):
        trilaterate(L, np.ones(n))


def test_too_few_and_bad_shapes():
    with pytest.raises(TooFewLandmarks):
        trilaterate([[0, 0], [1, 0]], [1, 1])
    with pytest.raises(TooFewLandmarks):
        trilaterate_linear([[0, 0], [1, 0]], [1, 1])
    with pytest.raises(InvalidMeasurement):
        trilaterate([[0, 0], [1, 0], [0, 1]], [1, 1])          # ranges do not match landmarks
    with pytest.raises(InvalidMeasurement):
        trilaterate([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [1, 1, 1])
    with pytest.raises(InvalidMeasurement):
        trilaterate([[0, 0], [1, 0], [0, 1]], ["a", 1, 1])
    with pytest.raises(InvalidMeasurement):
        trilaterate([[0, 0], [1, 0], [0, 1]], [1, 1, 1], sigmas=[0.1, 0.0, 0.1])
    with pytest.raises(InvalidMeasurement):
        trilaterate([[0, 0], [1, 0], [0, 1]], [1, 1, 1], initial=[float("nan"), 0])


@given(scenes(), st.integers(0, 5),
       st.one_of(st.sampled_from([float("nan"), float("inf"), -float("inf")]), st.floats(-10.0, -1e-9, **finite)),
       st.booleans())
def test_non_finite_or_negative_input_raises(scene, index, bad, in_landmarks):
    robot, L = scene
    D = np.hypot(*(L - robot).T)
    i = index % len(D)
    if in_landmarks and not math.isfinite(bad):
        L = L.copy(); L[i, i % 2] = bad
    else:
        D = D.copy(); D[i] = bad
    message = "non-negative" if math.isfinite(bad) else "finite"
    with pytest.raises(InvalidMeasurement, match=message):
        trilaterate(L, D)
    with pytest.raises(InvalidMeasurement, match=message):
        trilaterate_linear(L, D)


@given(scenes(), st.integers(0, 5), st.floats(0.02, 0.3, **finite))
def test_circles_that_cannot_meet_raise(scene, index, fraction):
    """Shrink two ranges until their circles stop well short of each other."""
    robot, L = scene
    D = np.hypot(*(L - robot).T)
    i = index % len(D)
    j = (i + 1) % len(D)
    sep = float(np.hypot(*(L[i] - L[j])))
    D[i] = D[j] = fraction * sep
    with pytest.raises(NoIntersection):
        trilaterate(L, D, sigmas=0.01)


def test_pairwise_meeting_circles_without_common_point_raise():
    """Equilateral landmarks 2 m apart, every range 1.05 m: each pair of circles meets, but the
    best point misses all three by ~10 cm — 10 σ at σ = 1 cm."""
    L = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, math.sqrt(3.0)]])
    with pytest.raises(NoIntersection, match="inconsistent"):
        trilaterate(L, np.full(3, 1.05), sigmas=0.01)
    # The same ranges are acceptable to a caller who says they are only good to 5 cm.
    fix = trilaterate(L, np.full(3, 1.05), sigmas=0.05)
    assert fix.xy == pytest.approx([1.0, 1.0 / math.sqrt(3.0)], abs=1e-6)


def test_one_circle_inside_another_raises():
    L = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(NoIntersection, match="differ"):
        trilaterate(L, [5.0, 0.5, 1.0], sigmas=0.01)


def test_errors_are_value_errors():
    assert issubclass(GeometryError, ValueError)
    for cls in (TooFewLandmarks, CollinearLandmarks, InvalidMeasurement, NoIntersection):
        assert issubclass(cls, GeometryError)


def test_bad_initial_guess_still_converges():
    L = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0], [4.0, 3.0]])
    robot = np.array([1.2, 0.9])
    D = np.hypot(*(L - robot).T)
    fix = trilaterate(L, D, sigmas=0.01, initial=[30.0, -40.0])
    assert fix.xy == pytest.approx(robot, abs=1e-6)


# --- two-landmark update -------------------------------------------------------------------

@st.composite
def two_landmark_scenes(draw):
    robot = np.array([draw(st.floats(-10, 10, **finite)), draw(st.floats(-10, 10, **finite))])
    b1 = draw(st.floats(-math.pi, math.pi, **finite))
    b2 = b1 + draw(st.floats(0.5, math.pi - 0.5, **finite))
    r = np.array([draw(st.floats(0.8, 6.0, **finite)), draw(st.floats(0.8, 6.0, **finite))])
    L = robot + r[:, None] * np.c_[np.cos([b1, b2]), np.sin([b1, b2])]
    return robot, L


@given(two_landmark_scenes(), st.floats(0.0, 0.2, **finite), st.floats(-math.pi, math.pi, **finite))
def test_two_landmarks_pick_the_intersection_near_the_prior(scene, prior_frac, prior_dir):
    robot, L = scene
    D = np.hypot(*(L - robot).T)
    a, b = circle_intersections(L[0], D[0], L[1], D[1])
    mirror = b if np.hypot(*(a - robot)) < np.hypot(*(b - robot)) else a
    gap = float(np.hypot(*(mirror - robot)))
    assume(gap > 0.05)
    prior = robot + prior_frac * gap * np.array([math.cos(prior_dir), math.sin(prior_dir)])
    fix = two_landmark_update(L, D, prior, sigmas=0.01)
    assert fix.xy == pytest.approx(robot, abs=1e-6)
    assert fix.other_xy == pytest.approx(mirror, abs=1e-6)
    assert not fix.ambiguous
    assert np.all(np.linalg.eigvalsh(fix.cov) > 0)


@given(two_landmark_scenes(), st.floats(-0.05, 0.05, **finite))
def test_prior_on_the_landmark_line_is_ambiguous(scene, along):
    robot, L = scene
    D = np.hypot(*(L - robot).T)
    a, b = circle_intersections(L[0], D[0], L[1], D[1])
    assume(np.hypot(*(a - b)) > 0.1)
    prior = 0.5 * (a + b) + along * (L[1] - L[0])       # between the mirror candidates
    fix = two_landmark_update(L, D, prior, sigmas=0.01)
    assert fix.ambiguous
    # A confident prior (1 mm) far closer to one candidate than the other is not ambiguous.
    fix2 = two_landmark_update(L, D, robot, sigmas=0.01, prior_sigma=0.001)
    assert not fix2.ambiguous


def test_two_landmark_errors():
    L = np.array([[0.0, 0.0], [4.0, 0.0]])
    with pytest.raises(NoIntersection):
        two_landmark_update(L, [1.0, 1.0], [2.0, 1.0], sigmas=0.01)
    with pytest.raises(NoIntersection):
        two_landmark_update(L, [10.0, 1.0], [2.0, 1.0], sigmas=0.01)
    with pytest.raises(CollinearLandmarks):
        two_landmark_update([[1.0, 1.0], [1.0, 1.0]], [1.0, 1.0], [0.0, 0.0])
    with pytest.raises(InvalidMeasurement):
        two_landmark_update(L, [1.0, float("nan")], [0.0, 0.0])
    with pytest.raises(InvalidMeasurement):
        two_landmark_update(L, [3.0, 3.0], [float("inf"), 0.0])
    with pytest.raises(InvalidMeasurement):
        two_landmark_update(np.array([[0.0, 0.0], [4.0, 0.0], [2.0, 2.0]]), [3.0, 3.0, 1.0], [0.0, 0.0])
    with pytest.raises(TooFewLandmarks):
        two_landmark_update([[0.0, 0.0]], [3.0], [0.0, 0.0])


def test_nearly_tangent_circles_give_one_bounded_fix():
    L = np.array([[0.0, 0.0], [4.0, 0.0]])
    fix = two_landmark_update(L, [2.0, 1.99], [2.0, 0.3], sigmas=0.01)   # 1 cm short of touching
    assert fix.xy == pytest.approx([2.005, 0.0], abs=1e-9)
    assert not fix.ambiguous
    assert np.all(np.isfinite(fix.cov)) and np.max(np.linalg.eigvalsh(fix.cov)) <= 4.0 + 1e-9


def test_covariance_matches_monte_carlo_spread():
    """The nominal covariance (consistent ranges) equals the spread of fixes under range noise."""
    rng = np.random.default_rng(5)
    L = np.array([[0.0, 0.0], [5.0, 0.5], [1.0, 4.0], [4.5, 4.2]])
    robot, sigma = np.array([2.0, 1.5]), 0.03
    D = np.hypot(*(L - robot).T)
    nominal = trilaterate(L, D, sigmas=sigma)
    fixes = np.array([trilaterate(L, D + rng.normal(0, sigma, 4), sigmas=sigma, gate=10.0).xy
                      for _ in range(1500)])
    assert fixes.mean(0) == pytest.approx(robot, abs=3e-3)
    assert np.sqrt(np.diag(np.cov(fixes.T))) == pytest.approx(np.sqrt(np.diag(nominal.cov)), rel=0.1)


def test_two_landmark_covariance_matches_monte_carlo_spread():
    rng = np.random.default_rng(8)
    L = np.array([[0.0, 0.0], [4.0, 0.5]])
    robot, sigma = np.array([1.5, 2.0]), 0.02
    D = np.hypot(*(L - robot).T)
    nominal = two_landmark_update(L, D, robot, sigmas=sigma)
    fixes = np.array([two_landmark_update(L, D + rng.normal(0, sigma, 2), robot, sigmas=sigma).xy
                      for _ in range(1500)])
    assert fixes.mean(0) == pytest.approx(robot, abs=3e-3)
    assert np.sqrt(np.diag(np.cov(fixes.T))) == pytest.approx(np.sqrt(np.diag(nominal.cov)), rel=0.1)
