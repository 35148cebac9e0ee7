"""Robot heading from landmark bearings (beyond the paper, which takes β from its gyroscope in
eq. 13; a gyroscope's zero is arbitrary, so the absolute heading must come from the landmarks).

A landmark at map position L_i seen at bearing b_i in base_link (CCW from the robot's x axis)
from a robot at p gives ``yaw_i = atan2(L_i − p) − b_i``. The estimate is the weighted circular
mean of the yaw_i; landmark i weighs ``1/σ_i²`` with ``σ_i² = σ_bearing,i² + (σ_position/r_i)²``,
so a near landmark, whose direction a position error swings most, counts less when the
position is uncertain.
"""
from __future__ import annotations

import math

import numpy as np

from .frames import wrap_angle
from .trilateration import InvalidMeasurement, TooFewLandmarks

#: Bearing standard deviation (rad) when none is given: ~1 px at 420 px focal length.
DEFAULT_SIGMA_BEARING = math.radians(0.15)


def bearing_of(p_base) -> float:
    """Bearing (rad, CCW from base x) of a point in base_link."""
    p = np.asarray(p_base, dtype=float).reshape(-1)
    return math.atan2(float(p[1]), float(p[0]))


def heading_from_bearings(robot_xy, landmarks, bearings, sigma_bearing=DEFAULT_SIGMA_BEARING,
                          sigma_position: float = 0.0, min_landmarks: int = 2) -> tuple[float, float]:
    """Yaw of base_link in ``map`` and its variance (rad²) from bearings to N ≥ ``min_landmarks``.

    The variance is ``1/Σ w_i`` scaled up by the reduced χ² ``Σ w_i·wrap(yaw_i − yaw)²/(N − 1)``
    when the landmarks disagree more than their sigmas say. ``min_landmarks`` is 2 by default so
    the estimate is cross-checked; pass 1 to accept a single landmark.
    """
    p = np.asarray(robot_xy, dtype=float).reshape(-1)
    L = np.asarray(landmarks, dtype=float)
    b = np.asarray(bearings, dtype=float).reshape(-1)
    if p.shape != (2,) or not np.isfinite(p).all():
        raise InvalidMeasurement(f"robot_xy must be a finite (x, y), got {robot_xy!r}")
    if L.ndim != 2 or L.shape[1] != 2:
        raise InvalidMeasurement(f"landmarks must have shape (N, 2), got {L.shape}")
    if b.shape != (L.shape[0],):
        raise InvalidMeasurement(f"need one bearing per landmark, got {b.shape} for {L.shape[0]}")
    if L.shape[0] < max(1, min_landmarks):
        raise TooFewLandmarks(f"heading needs at least {max(1, min_landmarks)} landmarks, got {L.shape[0]}")
    if not (np.isfinite(L).all() and np.isfinite(b).all()):
        raise InvalidMeasurement("landmarks and bearings must be finite")
    sb = np.broadcast_to(np.asarray(sigma_bearing, dtype=float), b.shape)
    if not np.isfinite(sb).all() or (sb <= 0.0).any():
        raise InvalidMeasurement("sigma_bearing must be positive")
    if not (math.isfinite(sigma_position) and sigma_position >= 0.0):
        raise InvalidMeasurement("sigma_position must be non-negative")
    d = L - p
    r = np.hypot(d[:, 0], d[:, 1])
    if np.any(r < 1e-6):
        raise InvalidMeasurement("a landmark coincides with the robot position: its direction is undefined")
    yaw_i = np.arctan2(d[:, 1], d[:, 0]) - b
    var_i = sb ** 2 + (sigma_position / r) ** 2
    w = 1.0 / var_i
    yaw = math.atan2(float(np.sum(w * np.sin(yaw_i))), float(np.sum(w * np.cos(yaw_i))))
    var = 1.0 / float(np.sum(w))
    n = len(b)
    if n > 1:
        spread = wrap_angle(yaw_i - yaw)
        reduced_chi2 = float(np.sum(w * spread ** 2)) / (n - 1)
        var *= max(1.0, reduced_chi2)
    return wrap_angle(yaw), var
