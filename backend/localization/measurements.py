"""Typed, timestamped measurements the estimator consumes (robot_localization style).

Every measurement carries its capture time `t` (seconds, the sensor log's clock) and a
covariance in SI units. They know nothing of drivers or images: the pipeline builds them
from device events and vision observations, tests build them from a known truth.

Frames (REP 103/105): map positions in `map`, landmark points in `base_link` (x forward,
y left) or the left camera's optical frame (x right, y down, z forward).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _as_cov(c, n: int) -> np.ndarray:
    c = np.asarray(c, dtype=float)
    if c.shape == (n,):
        c = np.diag(c)
    if c.shape != (n, n) or not np.all(np.isfinite(c)):
        raise ValueError(f"covariance must be a finite {n}x{n} matrix, got shape {c.shape}")
    c = 0.5 * (c + c.T)
    if np.any(np.linalg.eigvalsh(c) <= 0.0):
        raise ValueError("covariance must be positive definite")
    return c


def _finite(name: str, *values: float) -> None:
    for v in values:
        if isinstance(v, (int, float)):
            ok = math.isfinite(v)      # the common case, 50 times a second: keep it cheap
        else:
            ok = bool(np.all(np.isfinite(np.asarray(v, dtype=float))))
        if not ok:
            raise ValueError(f"{name} must be finite")


@dataclass(frozen=True)
class OdometryIncrement:
    """Wheel travel between `t0` and `t` (metres per wheel, forward positive); paper eq. 16–19."""

    t: float
    t0: float
    d_left: float
    d_right: float
    kind: str = field(default="odometry", init=False)

    def __post_init__(self):
        _finite("odometry increment", self.t, self.t0, self.d_left, self.d_right)
        if self.t < self.t0:
            raise ValueError("odometry increment ends before it starts")


@dataclass(frozen=True)
class GyroHeading:
    """The gyroscope's integrated heading (rad, CCW+) with its unknown zero: z = yaw + offset."""

    t: float
    yaw: float
    variance: float = (0.25 * np.pi / 180.0) ** 2
    kind: str = field(default="gyro", init=False)

    def __post_init__(self):
        _finite("gyro heading", self.t, self.yaw, self.variance)
        if self.variance <= 0:
            raise ValueError("gyro variance must be positive")


@dataclass(frozen=True)
class LandmarkObservation:
    """One sign seen: its table number, its centre in `map` and its centre in `base_link` (x, y)."""

    number: int
    landmark_xy: np.ndarray
    p_base: np.ndarray
    cov_base: np.ndarray
    score: float | None = None      # vision's reading score, for diagnostics only

    def __post_init__(self):
        object.__setattr__(self, "landmark_xy", np.asarray(self.landmark_xy, dtype=float).reshape(2))
        object.__setattr__(self, "p_base", np.asarray(self.p_base, dtype=float).reshape(2))
        object.__setattr__(self, "cov_base", _as_cov(self.cov_base, 2))
        _finite("landmark observation", self.landmark_xy, self.p_base)

    @property
    def range(self) -> float:
        return float(np.hypot(*self.p_base))

    @property
    def bearing(self) -> float:
        return float(np.arctan2(self.p_base[1], self.p_base[0]))


def observation_from_camera(number: int, landmark_xy, p_camera, cov_camera, pan: float, tilt: float,
                            head, sigma_head: float = np.deg2rad(0.3), score: float | None = None
                            ) -> LandmarkObservation:
    """A sign's stereo point (camera optical frame) carried into `base_link` (paper eq. 9–10).

    The covariance takes the stereo covariance through the head's rotation and adds the
    pan/tilt encoder noise by a numeric Jacobian of the head transform.
    """
    from backend.localization.frames import T_base_camera  # GEOMETRY's head model

    p_camera = np.asarray(p_camera, dtype=float).reshape(3)
    cov_camera = _as_cov(cov_camera, 3)

    def to_base(pn: float, tl: float) -> np.ndarray:
        return T_base_camera(pn, tl, head).apply(p_camera)

    T = T_base_camera(pan, tilt, head)
    R = np.asarray(T.R, dtype=float)
    p_b = to_base(pan, tilt)
    eps = 1e-6
    J = np.stack([(to_base(pan + eps, tilt) - p_b) / eps, (to_base(pan, tilt + eps) - p_b) / eps], axis=1)
    cov_b = R @ cov_camera @ R.T + (sigma_head ** 2) * (J @ J.T)
    return LandmarkObservation(number, landmark_xy, p_b[:2], cov_b[:2, :2],
                               None if score is None else float(score))


@dataclass(frozen=True)
class LandmarkFix:
    """A single sign seen (paper §2.3, eq. 11–13): its point in `base_link` fixes x, y and yaw jointly.

    `p_camera`, `cov_camera`, `pan`, `tilt` keep what the camera saw, for diagnostics.
    """

    t: float
    observation: LandmarkObservation
    p_camera: np.ndarray | None = None
    cov_camera: np.ndarray | None = None
    pan: float | None = None
    tilt: float | None = None
    kind: str = field(default="landmark", init=False)

    def __post_init__(self):
        _finite("landmark fix time", self.t)

    @property
    def number(self) -> int:
        return self.observation.number

    @property
    def observations(self) -> list[LandmarkObservation]:
        return [self.observation]


@dataclass(frozen=True)
class MultiLandmarkFix:
    """Two or more signs seen in one stereo pair (paper §2.2, eq. 5–8): trilateration when ≥ 3."""

    t: float
    observations: tuple[LandmarkObservation, ...]
    kind: str = field(default="landmarks", init=False)

    def __post_init__(self):
        _finite("landmark fix time", self.t)
        object.__setattr__(self, "observations", tuple(self.observations))
        if len(self.observations) < 2:
            raise ValueError("a multi-landmark fix needs at least two signs")
        numbers = [o.number for o in self.observations]
        if len(set(numbers)) != len(numbers):
            raise ValueError(f"a sign appears twice in one fix: {numbers}")


@dataclass(frozen=True)
class BearingHeading:
    """An absolute heading (map yaw) from landmark bearings, with its variance."""

    t: float
    yaw: float
    variance: float
    kind: str = field(default="bearing_heading", init=False)

    def __post_init__(self):
        _finite("bearing heading", self.t, self.yaw, self.variance)
        if self.variance <= 0:
            raise ValueError("bearing heading variance must be positive")


@dataclass(frozen=True)
class TagFix:
    """An RFID floor tag read (paper §3): the tag at `tag_xy` lies under the reader at `reader_xy_base`.

    Measurement model: tag_xy = p + R(yaw)·reader_xy_base (eq. 20–26 generalised to any yaw).
    """

    t: float
    reader: str
    uid: str
    tag_xy: np.ndarray
    reader_xy_base: np.ndarray
    cov: np.ndarray = field(default_factory=lambda: np.eye(2) * 0.01 ** 2)
    kind: str = field(default="rfid", init=False)

    def __post_init__(self):
        object.__setattr__(self, "tag_xy", np.asarray(self.tag_xy, dtype=float).reshape(2))
        object.__setattr__(self, "reader_xy_base", np.asarray(self.reader_xy_base, dtype=float).reshape(2))
        object.__setattr__(self, "cov", _as_cov(self.cov, 2))
        _finite("tag fix", self.t, self.tag_xy, self.reader_xy_base)


@dataclass(frozen=True)
class SetPose:
    """A pose a person gives (staff "set pose"); the robot confirms or rejects it by the next fixes."""

    t: float
    x: float
    y: float
    yaw: float
    cov: np.ndarray = field(default_factory=lambda: np.diag([0.25 ** 2, 0.25 ** 2, np.deg2rad(10) ** 2]))
    kind: str = field(default="set_pose", init=False)

    def __post_init__(self):
        _finite("set pose", self.t, self.x, self.y, self.yaw)
        object.__setattr__(self, "cov", _as_cov(self.cov, 3))


@dataclass(frozen=True)
class GyroZeroReset:
    """The gyro re-initialised (a BNO055 reset): its heading zero is new and unknown from time t."""

    t: float
    kind: str = field(default="gyro_reset", init=False)

    def __post_init__(self):
        _finite("gyro reset", self.t)


Measurement = GyroZeroReset | OdometryIncrement | GyroHeading | LandmarkFix | MultiLandmarkFix | BearingHeading | TagFix | SetPose
