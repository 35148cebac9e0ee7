"""Stereo range and back-projection in the rectified left camera's optical frame: paper §2.2,
eq. 2–4.

Disparity is ``u_left − u_right`` in pixels of the rectified pair (positive for points in front).
Eq. 4, ``d = b·f / (l_L − l_R)``, is the depth Z; back-projection adds X and Y through the pinhole
model. Covariance is first order in the pixel noise (σ_u = σ_v = ``sigma_px``) and the
disparity noise ``sigma_disparity``; depth variance therefore grows as Z⁴ — the reason far
landmarks weigh less in every fix built on these points.
"""
from __future__ import annotations

import math

import numpy as np

from .trilateration import InvalidMeasurement


def _positive(name: str, v: float) -> float:
    x = float(v)
    if not (math.isfinite(x) and x > 0.0):
        raise InvalidMeasurement(f"{name} must be positive and finite, got {v!r}")
    return x


def range_from_disparity(disparity_px, focal_px: float, baseline_m: float):
    """Depth from disparity, eq. 4: ``Z = b·f / (l_L − l_R)`` (metres).

    A scalar disparity that is zero, negative or not finite raises :class:`InvalidMeasurement`
    (the point is at or beyond infinity, or the match is wrong). An array — e.g. a dense
    disparity map — returns NaN where the disparity is invalid, so one bad pixel does not sink
    the image.
    """
    f = _positive("focal_px", focal_px)
    b = _positive("baseline_m", baseline_m)
    if isinstance(disparity_px, np.ndarray):
        d = disparity_px.astype(float)
        out = np.full(d.shape, np.nan)
        ok = np.isfinite(d) & (d > 0.0)
        out[ok] = f * b / d[ok]
        return out
    d = float(disparity_px)
    if not (math.isfinite(d) and d > 0.0):
        raise InvalidMeasurement(f"disparity must be positive and finite, got {disparity_px!r}")
    return f * b / d


def backproject(u: float, v: float, disparity: float, fx: float, fy: float, cx: float, cy: float,
                baseline: float, sigma_px: float = 0.5, sigma_disparity: float = 0.25
                ) -> tuple[np.ndarray, np.ndarray]:
    """A rectified left-image pixel (u, v) with its disparity → 3D point in the camera optical
    frame (x right, y down, z forward) and its 3×3 covariance (m²).

    ``Z = fx·b/d`` (eq. 4), ``X = (u − cx)·Z/fx``, ``Y = (v − cy)·Z/fy``. The covariance is
    ``J diag(σ_px², σ_px², σ_d²) Jᵀ`` with J = ∂(X, Y, Z)/∂(u, v, d).
    """
    for name, val in (("u", u), ("v", v)):
        if not math.isfinite(float(val)):
            raise InvalidMeasurement(f"pixel {name} must be finite, got {val!r}")
    fx, fy = _positive("fx", fx), _positive("fy", fy)
    if not (math.isfinite(float(cx)) and math.isfinite(float(cy))):
        raise InvalidMeasurement("principal point must be finite")
    if not (math.isfinite(float(sigma_px)) and sigma_px >= 0 and math.isfinite(float(sigma_disparity))
            and sigma_disparity >= 0):
        raise InvalidMeasurement("pixel and disparity sigmas must be non-negative")
    d = float(disparity)
    Z = range_from_disparity(d, fx, baseline)
    X = (float(u) - cx) * Z / fx
    Y = (float(v) - cy) * Z / fy
    J = np.array([[Z / fx, 0.0, -X / d],
                  [0.0, Z / fy, -Y / d],
                  [0.0, 0.0, -Z / d]])
    S = np.diag([sigma_px ** 2, sigma_px ** 2, sigma_disparity ** 2])
    cov = J @ S @ J.T
    return np.array([X, Y, Z]), 0.5 * (cov + cov.T)


def project(xyz, fx: float, fy: float, cx: float, cy: float, baseline: float) -> tuple[float, float, float]:
    """The inverse of :func:`backproject`: a point in the optical frame → (u, v, disparity)."""
    X, Y, Z = (float(c) for c in np.asarray(xyz, dtype=float).reshape(3))
    if not (math.isfinite(Z) and Z > 0.0):
        raise InvalidMeasurement(f"point must be in front of the camera (z > 0), got z = {Z!r}")
    return fx * X / Z + cx, fy * Y / Z + cy, fx * baseline / Z
