"""Robot position from one landmark seen in stereo: paper §2.3, eq. 9–13.

The paper's chain is ``[x y]_map = T''(β, x0, y0) · T(θ, α) · [x'' y'' z'']`` (eq. 13) with the
landmark's map position known and the heading β from the gyroscope, solved for (x0, y0). Here the
same chain is written in our frames (docs/conventions.md):

    p_base = T_base_camera(pan, tilt, head) · p_camera                       (eq. 9–10)
    landmark_xy = robot_xy + R(yaw) · p_base[:2]                             (eq. 11–13)
    ⇒ robot_xy = landmark_xy − R(yaw) · p_base[:2]

and the covariance is first order in every input: the stereo point covariance, the heading's
``sigma_yaw``, the head encoders' ``sigma_head`` (pan and tilt alike) and, optionally, how well
the landmark's map position is surveyed (``sigma_landmark``). The Jacobians are analytic.
"""
from __future__ import annotations

import math

import numpy as np

from .frames import R_HEAD_OPTICAL, HeadGeometry, T_base_camera, rot2, rot_y, rot_z
from .trilateration import InvalidMeasurement

#: Heading standard deviation (rad) when none is given: the paper's gyroscope is good to ±0.6°
#: (Table 3).
DEFAULT_SIGMA_YAW = math.radians(0.6)

#: Pan/tilt standard deviation (rad) when none is given: half a degree, a typical hobby-servo
#: potentiometer read-back (the paper gives no figure).
DEFAULT_SIGMA_HEAD = math.radians(0.5)


def _point(name: str, p) -> np.ndarray:
    a = np.asarray(p, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise InvalidMeasurement(f"{name} must be three finite numbers, got {p!r}")
    return a


def _covariance(name: str, c, n: int) -> np.ndarray:
    C = np.asarray(c, dtype=float)
    if C.shape != (n, n) or not np.isfinite(C).all():
        raise InvalidMeasurement(f"{name} must be a finite {n}×{n} matrix, got shape {C.shape}")
    C = 0.5 * (C + C.T)
    if np.min(np.linalg.eigvalsh(C)) < -1e-12 * max(1.0, float(np.max(np.abs(C)))):
        raise InvalidMeasurement(f"{name} must be positive semi-definite")
    return C


def _angle(name: str, a) -> float:
    x = float(a)
    if not math.isfinite(x):
        raise InvalidMeasurement(f"{name} must be finite, got {a!r}")
    return x


def landmark_in_base(p_camera, pan: float, tilt: float, head: HeadGeometry) -> np.ndarray:
    """A point in the left camera optical frame expressed in base_link (paper eq. 10)."""
    return T_base_camera(_angle("pan", pan), _angle("tilt", tilt), head).apply(_point("p_camera", p_camera))


def landmark_in_base_jacobians(p_camera, pan: float, tilt: float, head: HeadGeometry
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``p_base`` and its Jacobians: ∂/∂p_camera (3×3), ∂/∂pan (3,), ∂/∂tilt (3,).

    With ``h = pan_to_camera + R_head_optical·p_camera`` and ``p_base = base_to_pan +
    Rz(pan)·Ry(tilt)·h``: ∂/∂pan = Rz·(e_z × Ry·h), ∂/∂tilt = Rz·Ry·(e_y × h).
    """
    p_c = _point("p_camera", p_camera)
    pan, tilt = _angle("pan", pan), _angle("tilt", tilt)
    Rz, Ry = rot_z(pan), rot_y(tilt)
    h = np.asarray(head.pan_to_camera) + R_HEAD_OPTICAL @ p_c
    q = Ry @ h
    p_base = np.asarray(head.base_to_pan) + Rz @ q
    # e_z × q = (−q_y, q_x, 0) and e_y × h = (h_z, 0, −h_x), written out (np.cross is slow).
    ez_q = np.array([-q[1], q[0], 0.0])
    ey_h = np.array([h[2], 0.0, -h[0]])
    RzRy = Rz @ Ry
    return p_base, RzRy @ R_HEAD_OPTICAL, Rz @ ez_q, RzRy @ ey_h


def pose_from_landmark(p_camera, cov_camera, landmark_xy, pan: float, tilt: float, yaw: float,
                       head: HeadGeometry, sigma_yaw: float = DEFAULT_SIGMA_YAW,
                       sigma_head: float = DEFAULT_SIGMA_HEAD, sigma_landmark: float = 0.0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Robot (x, y) in ``map`` from one landmark (paper eq. 11–13 solved for x0, y0).

    ``yaw`` is the robot's heading in ``map`` (the paper's β, written counter-clockwise from the
    map's x axis: yaw = π/2 − β for the paper's clockwise-from-y β). Returns ``(xy, cov)`` with
    ``cov = A Σ_cam Aᵀ + σ_yaw² j_yaw j_yawᵀ + σ_head² (j_pan j_panᵀ + j_tilt j_tiltᵀ) + σ_L² I``.
    """
    C = _covariance("cov_camera", cov_camera, 3)
    L = np.asarray(landmark_xy, dtype=float).reshape(-1)
    if L.shape != (2,) or not np.isfinite(L).all():
        raise InvalidMeasurement(f"landmark_xy must be a finite (x, y), got {landmark_xy!r}")
    yaw = _angle("yaw", yaw)
    for name, s in (("sigma_yaw", sigma_yaw), ("sigma_head", sigma_head), ("sigma_landmark", sigma_landmark)):
        if not (math.isfinite(float(s)) and s >= 0.0):
            raise InvalidMeasurement(f"{name} must be non-negative, got {s!r}")
    p_base, J_cam, j_pan, j_tilt = landmark_in_base_jacobians(p_camera, pan, tilt, head)
    R = rot2(yaw)
    xy = L - R @ p_base[:2]
    A = -R @ J_cam[:2, :]
    j_yaw = -(rot2(yaw + math.pi / 2) @ p_base[:2])
    jp, jt = -R @ j_pan[:2], -R @ j_tilt[:2]
    cov = (A @ C @ A.T + sigma_yaw ** 2 * np.outer(j_yaw, j_yaw)
           + sigma_head ** 2 * (np.outer(jp, jp) + np.outer(jt, jt)) + sigma_landmark ** 2 * np.eye(2))
    return xy, 0.5 * (cov + cov.T)


def range_bearing_in_base(p_camera, cov_camera, pan: float, tilt: float, head: HeadGeometry,
                          sigma_head: float = DEFAULT_SIGMA_HEAD) -> tuple[float, float, np.ndarray]:
    """Horizontal range (m) and bearing (rad, CCW from base x) from the robot centre to a
    landmark seen by the camera, with their 2×2 covariance.

    The paper turns camera ranges into ranges from the robot centre before trilaterating (§2.2,
    "according to the transformation mentioned in Fig. 1"); this is that step, and the bearing
    feeds :func:`backend.localization.heading.heading_from_bearings`.
    """
    C = _covariance("cov_camera", cov_camera, 3)
    p_base, J_cam, j_pan, j_tilt = landmark_in_base_jacobians(p_camera, pan, tilt, head)
    x, y = float(p_base[0]), float(p_base[1])
    rng = math.hypot(x, y)
    if rng < 1e-9:
        raise InvalidMeasurement("the landmark is above the robot centre: bearing undefined")
    # ∂(range, bearing)/∂(x, y)
    G = np.array([[x / rng, y / rng], [-y / rng ** 2, x / rng ** 2]])
    A = G @ J_cam[:2, :]
    jp, jt = G @ j_pan[:2], G @ j_tilt[:2]
    cov = A @ C @ A.T + sigma_head ** 2 * (np.outer(jp, jp) + np.outer(jt, jt))
    return rng, math.atan2(y, x), 0.5 * (cov + cov.T)
