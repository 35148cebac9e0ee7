"""Differential-drive odometry (paper eq. 16–19), counter wrap and covariance growth."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from backend.localization.frames import SE2
from backend.localization.odometry import (
    OdometryNoise, arc_jacobians, propagate, step_arc, step_constant_heading, ticks_delta,
    ticks_to_angle, ticks_to_distance,
)

from .strategies import se2s

finite = dict(allow_nan=False, allow_infinity=False)
wheel = st.floats(-2.0, 2.0, **finite)
bases = st.floats(0.2, 0.8, **finite)


def test_ticks_delta_wraps_unsigned_32bit():
    assert ticks_delta(0xFFFFFFFF, 0x00000001) == 2
    assert ticks_delta(0x00000001, 0xFFFFFFFF) == -2
    assert ticks_delta(100, 350) == 250
    assert ticks_delta(0x7FFFFFF0, 0x80000010) == 0x20
    assert ticks_delta(65530, 4, bits=16) == 10


@given(st.integers(0, 2**32 - 1), st.integers(-(2**31) + 1, 2**31 - 1))
def test_ticks_delta_recovers_any_step(prev, step):
    assert ticks_delta(prev, (prev + step) % 2**32) == step


def test_ticks_delta_rejects_non_integers():
    with pytest.raises(TypeError):
        ticks_delta(1.5, 2)
    with pytest.raises(TypeError):
        ticks_delta(float("nan"), 2)


def test_ticks_to_distance_one_revolution():
    assert ticks_to_angle(500, 2000) == pytest.approx(math.pi / 2)
    assert ticks_to_angle(np.array([-2000]), 2000)[0] == pytest.approx(-2 * math.pi)
    assert ticks_to_distance(2000, 2000, 0.075) == pytest.approx(2 * math.pi * 0.075)
    assert ticks_to_distance(-500, 2000, 0.1) == pytest.approx(-math.pi * 0.1 / 2)
    assert np.allclose(ticks_to_distance(np.array([0, 1000]), 2000, 0.1), [0.0, math.pi * 0.1])
    with pytest.raises(ValueError):
        ticks_to_distance(10, 0, 0.1)


def test_straight_and_spin():
    p = step_arc(SE2(1.0, 2.0, math.pi / 2), 0.5, 0.5, 0.4)
    assert p.as_array() == pytest.approx([1.0, 2.5, math.pi / 2])
    spin = step_arc(SE2(0.0, 0.0, 0.0), -0.1, 0.1, 0.4)
    assert spin.as_array() == pytest.approx([0.0, 0.0, 0.5])
    ch = step_constant_heading(SE2(0.0, 0.0, 0.0), 0.1, 0.3, 0.4)
    assert ch.as_array() == pytest.approx([0.2, 0.0, 0.5])  # eq. 19 moves along θ_i


@given(se2s(), st.floats(-5.0, 5.0, **finite).filter(lambda r: abs(r) > 0.05),
       st.floats(-3.0, 3.0, **finite), bases)
def test_arc_step_is_a_circular_arc(pose, radius, dtheta, b):
    """Wheels at radius R ∓ b/2 turning by Δθ land on the closed-form circle."""
    d_left, d_right = (radius - b / 2) * dtheta, (radius + b / 2) * dtheta
    end = step_arc(pose, d_left, d_right, b)
    cx, cy = pose.x - radius * math.sin(pose.yaw), pose.y + radius * math.cos(pose.yaw)
    th = pose.yaw + dtheta
    assert end.x == pytest.approx(cx + radius * math.sin(th), abs=1e-9)
    assert end.y == pytest.approx(cy - radius * math.cos(th), abs=1e-9)
    assert math.isclose(math.cos(end.yaw - th), 1.0, abs_tol=1e-12)


@given(se2s(), wheel, wheel, bases)
def test_constant_heading_converges_to_arc(pose, d_left, d_right, b):
    """Splitting an interval into n eq. 19 steps approaches the exact arc as O(1/n)."""
    exact = step_arc(pose, d_left, d_right, b)
    errs = []
    for n in (4, 32):
        p = pose
        for _ in range(n):
            p = step_constant_heading(p, d_left / n, d_right / n, b)
        errs.append(math.hypot(p.x - exact.x, p.y - exact.y))
    arc_len = 0.5 * abs(d_left + d_right)
    dth = abs(d_right - d_left) / b
    assert errs[1] <= 0.5 * arc_len * dth / 32 + 1e-9       # first-order bound
    assert errs[1] <= errs[0] + 1e-12


@given(se2s(), wheel, wheel, bases)
def test_arc_jacobians_match_finite_differences(pose, d_left, d_right, b):
    F_p, F_d = arc_jacobians(pose, d_left, d_right, b)
    h = 1e-6
    num_p = np.zeros((3, 3))
    for i in range(3):
        e = np.zeros(3); e[i] = h
        plus = step_arc(SE2(*(pose.as_array() + e)), d_left, d_right, b).as_array()
        minus = step_arc(SE2(*(pose.as_array() - e)), d_left, d_right, b).as_array()
        diff = plus - minus
        diff[2] = math.remainder(diff[2], 2 * math.pi)
        num_p[:, i] = diff / (2 * h)
    num_d = np.zeros((3, 2))
    for i in range(2):
        e = np.zeros(2); e[i] = h
        plus = step_arc(pose, d_left + e[0], d_right + e[1], b).as_array()
        minus = step_arc(pose, d_left - e[0], d_right - e[1], b).as_array()
        diff = plus - minus
        diff[2] = math.remainder(diff[2], 2 * math.pi)
        num_d[:, i] = diff / (2 * h)
    assert np.allclose(F_p, num_p, atol=1e-5)
    assert np.allclose(F_d, num_d, atol=1e-5)


def test_propagate_grows_covariance_only_with_motion():
    P0 = np.diag([1e-4, 1e-4, 1e-5])
    pose, P = propagate(SE2(0, 0, 0), P0, 0.0, 0.0, 0.4)
    assert np.allclose(P, P0)
    pose, P = propagate(SE2(0, 0, 0), P0, 1.0, 1.0, 0.4, OdometryNoise(1e-4, 1e-4))
    assert pose.x == pytest.approx(1.0)
    assert P[1, 1] > P0[1, 1] + 1e-5          # heading uncertainty swings into lateral error
    assert P[0, 0] == pytest.approx(P0[0, 0] + 0.5e-4)  # (σ_L² + σ_R²)/4
    assert np.all(np.linalg.eigvalsh(P) > 0)
    with pytest.raises(ValueError):
        propagate(SE2(), np.eye(2), 0.1, 0.1, 0.4)
    with pytest.raises(ValueError):
        propagate(SE2(), np.eye(3), float("nan"), 0.1, 0.4)
    with pytest.raises(ValueError):
        step_arc(SE2(), 0.1, 0.1, 0.0)
    with pytest.raises(ValueError):
        OdometryNoise(k_left=-1.0)


def test_propagated_covariance_matches_monte_carlo():
    """Drive a curved path in 20 steps with noisy wheels; compare Σ with the sample covariance."""
    rng = np.random.default_rng(7)
    noise = OdometryNoise(4e-4, 2e-4)
    b, steps, dl, dr = 0.4, 20, 0.05, 0.07
    pose, P = SE2(1.0, 1.0, 0.3), np.diag([1e-6, 1e-6, 1e-6])
    for _ in range(steps):
        pose, P = propagate(pose, P, dl, dr, b, noise)
    n = 4000
    x = np.tile([1.0, 1.0, 0.3], (n, 1)) + rng.normal(0, 1e-3, (n, 3))
    for _ in range(steps):
        el = dl + rng.normal(0, math.sqrt(noise.k_left * dl), n)
        er = dr + rng.normal(0, math.sqrt(noise.k_right * dr), n)
        ds, dth = (el + er) / 2, (er - el) / b
        u = dth / 2
        chord = ds * np.sinc(u / math.pi)
        x[:, 0] += chord * np.cos(x[:, 2] + u)
        x[:, 1] += chord * np.sin(x[:, 2] + u)
        x[:, 2] += dth
    S = np.cov(x.T)
    assert np.mean(x, axis=0) == pytest.approx(pose.as_array(), abs=3e-3)
    assert np.allclose(np.sqrt(np.diag(S)), np.sqrt(np.diag(P)), rtol=0.1)
