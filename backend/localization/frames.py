"""Frames and rigid transforms of Tableside (REP 103 / REP 105), paper §2.1 and eq. 1, 9–12.

One convention inside the code (see docs/conventions.md):

* SI units: metres, radians. Angles wrap to (−π, π].
* ``map`` (paper GCS), ``odom``, ``base_link`` (paper RCS; x forward, y left, z up), ``head``
  (after pan and tilt), ``camera`` (left camera *optical* frame: x right, y down, z forward).
* ``T_parent_child`` maps points expressed in ``child`` into ``parent``:
  ``p_parent = T_parent_child.apply(p_child)`` and ``T_a_c = T_a_b @ T_b_c``.

The paper writes its rotations clockwise and its stereo frame with y forward; the tests convert
its numbers, the code never does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

TWO_PI = 2.0 * math.pi
_I3 = np.eye(3)


def wrap_angle(a):
    """Wrap an angle (or an array of angles) to (−π, π].

    ``π − ((π − a) mod 2π)`` lands in (−π, π] exactly, so −π maps to +π.
    """
    if isinstance(a, np.ndarray):
        a = a.astype(float)
        inside = (a > -math.pi) & (a <= math.pi)
        return np.where(inside, a, math.pi - np.mod(math.pi - a, TWO_PI))
    a = float(a)
    if -math.pi < a <= math.pi:     # already wrapped: return it bit-for-bit
        return a
    w = math.pi - math.fmod(math.pi - a, TWO_PI)
    # fmod keeps the sign of its argument; fold the negative branch back into (−π, π].
    if w > math.pi:
        w -= TWO_PI
    elif w <= -math.pi:
        w += TWO_PI
    return w


def rot_x(angle: float) -> np.ndarray:
    """Right-handed rotation about x by ``angle`` (counter-clockwise seen from +x)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Right-handed rotation about y: a positive angle turns +x towards −z (looks down)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """Right-handed rotation about z (counter-clockwise seen from above, REP 103 yaw)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot2(angle: float) -> np.ndarray:
    """2×2 counter-clockwise rotation; the paper's clockwise R_β (eq. 11–12) is ``rot2(−β)``."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


@dataclass(frozen=True)
class SE2:
    """A planar rigid transform / pose ``(x, y, yaw)``; paper eq. 1 and eq. 12 (``T''``).

    ``yaw`` is stored wrapped to (−π, π]. ``a @ b`` composes (apply ``b`` first).
    """

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "x", _finite("x", self.x))
        object.__setattr__(self, "y", _finite("y", self.y))
        object.__setattr__(self, "yaw", wrap_angle(_finite("yaw", self.yaw)))

    @staticmethod
    def identity() -> "SE2":
        return SE2(0.0, 0.0, 0.0)

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])

    def rotation(self) -> np.ndarray:
        return rot2(self.yaw)

    def __matmul__(self, other: "SE2") -> "SE2":
        if not isinstance(other, SE2):
            return NotImplemented
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return SE2(self.x + c * other.x - s * other.y,
                   self.y + s * other.x + c * other.y,
                   self.yaw + other.yaw)

    def inverse(self) -> "SE2":
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return SE2(-c * self.x - s * self.y, s * self.x - c * self.y, -self.yaw)

    def apply(self, pts) -> np.ndarray:
        """Map points ``pts[..., 2]`` from the child frame into the parent frame."""
        p = np.asarray(pts, dtype=float)
        if p.shape[-1] != 2:
            raise ValueError(f"SE2.apply needs points of shape (..., 2), got {p.shape}")
        return p @ rot2(self.yaw).T + np.array([self.x, self.y])

    def as_matrix(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]])

    @staticmethod
    def from_matrix(M) -> "SE2":
        M = np.asarray(M, dtype=float)
        if M.shape != (3, 3):
            raise ValueError(f"SE2.from_matrix needs a 3×3 matrix, got {M.shape}")
        return SE2(M[0, 2], M[1, 2], math.atan2(M[1, 0], M[0, 0]))

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw])

    def __iter__(self):
        return iter((self.x, self.y, self.yaw))


@dataclass(frozen=True, eq=False)
class SE3:
    """A rigid transform ``p_parent = R @ p_child + t``; the paper's homogeneous T (eq. 9, 11)."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        R = np.array(self.R, dtype=float).reshape(3, 3)
        t = np.array(self.t, dtype=float).reshape(3)
        if not (np.isfinite(R).all() and np.isfinite(t).all()):
            raise ValueError("SE3 needs a finite rotation and translation")
        if np.abs(R.T @ R - _I3).max() > 1e-6 or np.dot(np.cross(R[:, 0], R[:, 1]), R[:, 2]) < 0:
            raise ValueError("SE3.R must be a proper rotation matrix (orthonormal, det +1)")
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @classmethod
    def _trusted(cls, R: np.ndarray, t: np.ndarray) -> "SE3":
        """Build from a product of rotations we made ourselves: skips the validation."""
        T = object.__new__(cls)
        R = np.array(R, dtype=float)
        t = np.array(t, dtype=float)
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(T, "R", R)
        object.__setattr__(T, "t", t)
        return T

    @staticmethod
    def identity() -> "SE3":
        return SE3._trusted(np.eye(3), np.zeros(3))

    @staticmethod
    def from_translation(t) -> "SE3":
        return SE3(np.eye(3), t)

    @staticmethod
    def from_rotation(R) -> "SE3":
        return SE3(R, np.zeros(3))

    def __matmul__(self, other: "SE3") -> "SE3":
        if not isinstance(other, SE3):
            return NotImplemented
        return SE3._trusted(self.R @ other.R, self.R @ other.t + self.t)

    def inverse(self) -> "SE3":
        Rt = self.R.T
        return SE3._trusted(Rt, -Rt @ self.t)

    def apply(self, pts) -> np.ndarray:
        """Map points ``pts[..., 3]`` from the child frame into the parent frame."""
        p = np.asarray(pts, dtype=float)
        if p.shape[-1] != 3:
            raise ValueError(f"SE3.apply needs points of shape (..., 3), got {p.shape}")
        return p @ self.R.T + self.t

    def as_matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.t
        return M

    @staticmethod
    def from_matrix(M) -> "SE3":
        M = np.asarray(M, dtype=float)
        if M.shape != (4, 4):
            raise ValueError(f"SE3.from_matrix needs a 4×4 matrix, got {M.shape}")
        return SE3(M[:3, :3], M[:3, 3])

    def to_se2(self) -> SE2:
        """Project onto the ground plane: (x, y) of t and the yaw of R's x axis."""
        return SE2(self.t[0], self.t[1], math.atan2(self.R[1, 0], self.R[0, 0]))

    def __repr__(self) -> str:
        return f"SE3(R={self.R.tolist()}, t={self.t.tolist()})"


# Rotation from the camera optical frame (x right, y down, z forward) to the head frame
# (x forward, y left, z up): optical z = head x, optical x = head −y, optical y = head −z.
# Its columns are the optical axes written in the head frame.
R_HEAD_OPTICAL = np.array([[0.0, 0.0, 1.0],
                           [-1.0, 0.0, 0.0],
                           [0.0, -1.0, 0.0]])
R_HEAD_OPTICAL.setflags(write=False)


def _vec3(name: str, v) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be three finite numbers (metres), got {v!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class HeadGeometry:
    """The two-joint head of the robot file: ``base_to_pan`` (in base_link, to the pan axis) and
    ``pan_to_camera`` (in the head frame after pan and tilt, to the left camera's centre), metres.

    The paper's head (eq. 9) is ``HeadGeometry((0, 0, 0), (0, 0.06, 0))``: the left camera 6 cm
    to the left of the head axis.
    """

    base_to_pan: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pan_to_camera: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "base_to_pan", _vec3("head.base_to_pan", self.base_to_pan))
        object.__setattr__(self, "pan_to_camera", _vec3("head.pan_to_camera", self.pan_to_camera))


def T_base_head(pan: float, tilt: float, head: HeadGeometry) -> SE3:
    """The head frame (after pan about z, CCW+, then tilt about y, down+) in base_link."""
    pan = _finite("pan", pan)
    tilt = _finite("tilt", tilt)
    return SE3._trusted(rot_z(pan) @ rot_y(tilt), head.base_to_pan)


def T_base_camera(pan: float, tilt: float, head: HeadGeometry) -> SE3:
    """Left camera optical frame in base_link: paper eq. 9–10 generalised to the robot file.

    ``T = Trans(base_to_pan) · Rz(pan) · Ry(tilt) · Trans(pan_to_camera) · R_head_optical``.
    The paper's ``T = T_z,θ T_x,α T_x,−6`` is the special case pan = −θ (its matrices turn
    clockwise), tilt = α, base_to_pan = 0, pan_to_camera = (0, 0.06, 0) m, with its stereo frame's
    axes (x right, y forward, z up) relabelled to the optical frame's.
    """
    T_bh = T_base_head(pan, tilt, head)
    return SE3._trusted(T_bh.R @ R_HEAD_OPTICAL, T_bh.R @ np.asarray(head.pan_to_camera) + T_bh.t)


def T_map_base(pose: SE2, z: float = 0.0) -> SE3:
    """Lift a planar pose in ``map`` to SE(3) (paper eq. 11, written counter-clockwise)."""
    return SE3._trusted(rot_z(pose.yaw), np.array([pose.x, pose.y, _finite("z", z)]))


@dataclass
class RobotGeometry:
    """The geometric part of DESIGN.md's robot file, SI units, readers in base_link."""

    wheel_radius: float
    wheel_base: float
    ticks_per_rev: float
    readers: dict[str, tuple[float, float]]
    head: HeadGeometry

    def __post_init__(self):
        for name in ("wheel_radius", "wheel_base", "ticks_per_rev"):
            v = getattr(self, name)
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"robot file: {name} must be a number, got {v!r}") from None
            if not math.isfinite(v) or v <= 0.0:
                raise ValueError(f"robot file: {name} must be a positive finite number, got {v!r}")
            setattr(self, name, v)
        readers: dict[str, tuple[float, float]] = {}
        for reader, xy in dict(self.readers).items():
            a = np.asarray(xy, dtype=float).reshape(-1) if _is_numeric_seq(xy) else None
            if a is None or a.shape != (2,) or not np.all(np.isfinite(a)):
                raise ValueError(f"robot file: rfid_readers.{reader} must be [x, y] in metres, got {xy!r}")
            readers[str(reader)] = (float(a[0]), float(a[1]))
        self.readers = readers
        if not isinstance(self.head, HeadGeometry):
            raise ValueError("robot file: head must be a HeadGeometry")

    @classmethod
    def from_robot_file(cls, robot: Mapping) -> "RobotGeometry":
        """Build from a parsed robot.json; a missing or bad field raises ValueError naming it."""
        if not isinstance(robot, Mapping):
            raise ValueError(f"robot file must be a JSON object, got {type(robot).__name__}")
        missing = [k for k in ("wheel_radius", "wheel_base", "ticks_per_rev", "rfid_readers", "head")
                   if k not in robot]
        if missing:
            raise ValueError(f"robot file is missing {', '.join(missing)}")
        head = robot["head"]
        if not isinstance(head, Mapping) or "base_to_pan" not in head or "pan_to_camera" not in head:
            raise ValueError("robot file: head must be {\"base_to_pan\": [x, y, z], \"pan_to_camera\": [x, y, z]}")
        readers = robot["rfid_readers"]
        if not isinstance(readers, Mapping):
            raise ValueError("robot file: rfid_readers must map a reader name to [x, y]")
        try:
            head_geometry = HeadGeometry(head["base_to_pan"], head["pan_to_camera"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"robot file: {exc}") from None
        return cls(robot["wheel_radius"], robot["wheel_base"], robot["ticks_per_rev"],
                   dict(readers), head_geometry)

    def T_base_camera(self, pan: float, tilt: float) -> SE3:
        return T_base_camera(pan, tilt, self.head)


def _is_numeric_seq(v) -> bool:
    if isinstance(v, (str, bytes)) or isinstance(v, Mapping):
        return False
    try:
        np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return False
    return True
