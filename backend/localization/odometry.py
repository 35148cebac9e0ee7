"""Differential-drive odometry between vision fixes: paper §2.5, eq. 16–19.

Wheel distances are signed metres, positive when that wheel rolls forward; ``wheel_base`` is the
paper's d (distance between the wheels). Headings follow REP 103 (counter-clockwise positive), so
the paper's θ̇ = r/d (ω_R − ω_L) (eq. 17) carries over unchanged.

Noise model (Siegwart & Nourbakhsh, *Introduction to Autonomous Mobile Robots*, §5.2.4): the two
wheel distances are independent with variances proportional to the distance each rolled,
``σ_L² = k_left·|d_L|``, ``σ_R² = k_right·|d_R|`` (units m²/m). They are pushed through the exact
arc step's Jacobians, ``Σ' = F_p Σ F_pᵀ + F_d Σ_d F_dᵀ``. A robot standing still gains no
uncertainty; a turn on the spot gains heading variance only through its wheel distances.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .frames import SE2


def ticks_delta(prev: int, cur: int, bits: int = 32) -> int:
    """Signed ticks between two readings of a ``bits``-wide counter, across wrap-around.

    Motor controllers report unsigned 32-bit counts (RoboClaw: 0 … 2³²−1); a step is the shortest
    signed distance modulo 2^bits, so 0xFFFFFFFF → 0x00000001 is +2 and the reverse is −2. Steps
    larger than half the counter range are indistinguishable from wrapping the other way, which
    bounds the safe polling interval.
    """
    for name, v in (("prev", prev), ("cur", cur)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"ticks_delta: {name} must be an integer tick count, got {v!r}")
    if not isinstance(bits, (int, np.integer)) or bits < 2:
        raise ValueError(f"ticks_delta: bits must be an integer ≥ 2, got {bits!r}")
    modulus = 1 << int(bits)
    d = (int(cur) - int(prev)) % modulus
    if d >= modulus >> 1:
        d -= modulus
    return d


def ticks_to_angle(dticks, ticks_per_rev: float):
    """Wheel rotation (rad) of ``dticks`` encoder ticks: ``2π · dticks / ticks_per_rev`` (the
    integral ∫ω dt of eq. 17–18)."""
    if not ticks_per_rev > 0:
        raise ValueError("ticks_to_angle: ticks_per_rev must be positive")
    if isinstance(dticks, np.ndarray):
        return 2.0 * math.pi * dticks.astype(float) / ticks_per_rev
    return 2.0 * math.pi * float(dticks) / ticks_per_rev


def ticks_to_distance(dticks, ticks_per_rev: float, wheel_radius: float):
    """Wheel arc length of ``dticks`` encoder ticks: ``2π r · dticks / ticks_per_rev`` (the
    integral r∫ω dt of eq. 18)."""
    if not (ticks_per_rev > 0 and wheel_radius > 0):
        raise ValueError("ticks_to_distance: ticks_per_rev and wheel_radius must be positive")
    scale = 2.0 * math.pi * wheel_radius / ticks_per_rev
    if isinstance(dticks, np.ndarray):
        return scale * dticks.astype(float)
    return scale * float(dticks)


def _check_step(d_left: float, d_right: float, wheel_base: float) -> tuple[float, float, float]:
    dl, dr, b = float(d_left), float(d_right), float(wheel_base)
    if not (math.isfinite(dl) and math.isfinite(dr)):
        raise ValueError(f"odometry: wheel distances must be finite, got {d_left!r}, {d_right!r}")
    if not (math.isfinite(b) and b > 0.0):
        raise ValueError(f"odometry: wheel_base must be positive, got {wheel_base!r}")
    return dl, dr, b


def step_constant_heading(pose: SE2, d_left: float, d_right: float, wheel_base: float) -> SE2:
    """The paper's step (eq. 19): translate along the heading at the *start* of the interval,
    ``x += (d_L + d_R)/2 · cos θ_i``, ``y += … sin θ_i``, ``θ += (d_R − d_L)/d``."""
    dl, dr, b = _check_step(d_left, d_right, wheel_base)
    ds = 0.5 * (dl + dr)
    return SE2(pose.x + ds * math.cos(pose.yaw), pose.y + ds * math.sin(pose.yaw),
               pose.yaw + (dr - dl) / b)


def _sinc_half(dtheta: float) -> tuple[float, float]:
    """s(u) = sin(u)/u at u = dθ/2 and ds/du, with series near 0 (no 0/0)."""
    u = 0.5 * dtheta
    if abs(u) < 1e-4:
        u2 = u * u
        return 1.0 - u2 / 6.0 + u2 * u2 / 120.0, -u / 3.0 + u * u2 / 30.0
    s = math.sin(u) / u
    return s, (math.cos(u) - s) / u


def step_arc(pose: SE2, d_left: float, d_right: float, wheel_base: float) -> SE2:
    """Exact integration of eq. 18 for constant wheel speeds over the interval (a circular arc).

    Written as the chord ``ds·sin(Δθ/2)/(Δθ/2)`` along the mid-heading ``θ + Δθ/2``, which equals
    the arc R(sin(θ+Δθ) − sin θ, cos θ − cos(θ+Δθ)) and stays exact as Δθ → 0.
    """
    dl, dr, b = _check_step(d_left, d_right, wheel_base)
    ds = 0.5 * (dl + dr)
    dth = (dr - dl) / b
    s, _ = _sinc_half(dth)
    chord = ds * s
    mid = pose.yaw + 0.5 * dth
    return SE2(pose.x + chord * math.cos(mid), pose.y + chord * math.sin(mid), pose.yaw + dth)


@dataclass(frozen=True)
class OdometryNoise:
    """Per-wheel distance noise, Siegwart's k_l / k_r model: ``σ² = k·|d|`` (m² per metre rolled).

    The default 1e-4 m²/m is a 1 cm standard deviation after one metre on each wheel (the paper
    reports no encoder figures; calibrate per robot). ``floor`` adds a constant variance (m²) per
    wheel per step for encoders whose quantisation matters at low speed.
    """

    k_left: float = 1e-4
    k_right: float = 1e-4
    floor: float = 0.0

    def __post_init__(self):
        for name in ("k_left", "k_right", "floor"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"OdometryNoise.{name} must be a non-negative number, got {v!r}")

    def wheel_covariance(self, d_left: float, d_right: float) -> np.ndarray:
        return np.diag([self.k_left * abs(d_left) + self.floor, self.k_right * abs(d_right) + self.floor])


def arc_jacobians(pose: SE2, d_left: float, d_right: float, wheel_base: float) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`step_arc`: F_p = ∂pose'/∂pose (3×3) and F_d = ∂pose'/∂(d_L, d_R) (3×2)."""
    dl, dr, b = _check_step(d_left, d_right, wheel_base)
    ds = 0.5 * (dl + dr)
    dth = (dr - dl) / b
    s, ds_du = _sinc_half(dth)
    chord = ds * s
    mid = pose.yaw + 0.5 * dth
    c, sn = math.cos(mid), math.sin(mid)
    F_p = np.array([[1.0, 0.0, -chord * sn], [0.0, 1.0, chord * c], [0.0, 0.0, 1.0]])
    # chord = ds·s(dθ/2): ∂chord/∂dθ = ds·s'(u)/2; the mid-heading moves by ∂dθ/2.
    dchord_dth = 0.5 * ds * ds_du
    cols = []
    for dds, ddth in ((0.5, -1.0 / b), (0.5, 1.0 / b)):     # ∂/∂d_L, ∂/∂d_R
        dchord = dds * s + dchord_dth * ddth
        dmid = 0.5 * ddth
        cols.append([dchord * c - chord * sn * dmid, dchord * sn + chord * c * dmid, ddth])
    return F_p, np.array(cols).T


def propagate(pose: SE2, cov, d_left: float, d_right: float, wheel_base: float,
              noise: OdometryNoise = OdometryNoise()) -> tuple[SE2, np.ndarray]:
    """Advance a pose and its 3×3 (x, y, yaw) covariance by one odometry interval.

    The mean is the exact arc (eq. 18 for constant wheel speeds); the covariance is first order:
    ``F_p Σ F_pᵀ + F_d diag(k_L|d_L|, k_R|d_R|) F_dᵀ`` (Siegwart eq. 5.9–5.11 for the arc step).
    """
    P = np.asarray(cov, dtype=float)
    if P.shape != (3, 3) or not np.all(np.isfinite(P)):
        raise ValueError(f"propagate: cov must be a finite 3×3 matrix, got shape {P.shape}")
    F_p, F_d = arc_jacobians(pose, d_left, d_right, wheel_base)
    new_pose = step_arc(pose, d_left, d_right, wheel_base)
    P_new = F_p @ P @ F_p.T + F_d @ noise.wheel_covariance(d_left, d_right) @ F_d.T
    return new_pose, 0.5 * (P_new + P_new.T)
