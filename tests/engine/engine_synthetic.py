"""A synthetic robot with known truth producing measurement streams (no images: fast)."""
from __future__ import annotations

import math

import numpy as np

from backend.localization.measurements import (
    GyroHeading, LandmarkFix, LandmarkObservation, MultiLandmarkFix, OdometryIncrement, TagFix,
)

WHEEL_BASE = 0.40
SIGNS = {n: np.array([x, y]) for n, (x, y) in enumerate(
    [(1.0, 1.0), (4.0, 1.0), (7.0, 1.0), (1.0, 4.0), (4.0, 4.0), (7.0, 4.0),
     (1.0, 7.0), (4.0, 7.0), (7.0, 7.0), (2.5, 2.5), (5.5, 5.5), (2.5, 5.5)], start=1)}


def rot(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


class SyntheticRun:
    """Truth drives a smooth loop; measurements get the noise their covariances claim.

    Wheel slip is drawn with the same per-√m law the estimator assumes, the gyro has an
    offset and a slow drift, and stereo noise grows with the square of the range.
    """

    def __init__(self, seed: int, start=(4.0, 2.0, 0.3), gyro_offset=1.1, gyro_drift=2e-4,
                 slip=0.02, view_range=4.0, fov=math.radians(60), wheel_scale=(0.0, 0.0)):
        self.rng = np.random.default_rng(seed)
        self.pose = np.array(start, dtype=float)
        self.t = 0.0
        self.gyro_offset = gyro_offset
        self.gyro_drift = gyro_drift
        self.slip = slip
        self.wheel_scale = wheel_scale     # true travel = (1 + s) × what the encoder reports
        self.view_range = view_range
        self.fov = fov
        self.truth: list[tuple[float, np.ndarray]] = [(0.0, self.pose.copy())]

    def controls(self, t):
        v = 0.35
        w = 0.45 * math.sin(0.25 * t) + 0.15
        return v, w

    def step(self, dt=0.02, v=None, w=None):
        if v is None:
            v, w = self.controls(self.t)
        dl_true = (v - 0.5 * WHEEL_BASE * w) * dt
        dr_true = (v + 0.5 * WHEEL_BASE * w) * dt
        # Reported travel differs from true travel by slip ~ N(0, k²|d|).
        dl = dl_true / (1 + self.wheel_scale[0]) + self.rng.normal(0, self.slip * math.sqrt(abs(dl_true)))
        dr = dr_true / (1 + self.wheel_scale[1]) + self.rng.normal(0, self.slip * math.sqrt(abs(dr_true)))
        d = 0.5 * (dl_true + dr_true)
        dth = (dr_true - dl_true) / WHEEL_BASE
        mid = self.pose[2] + 0.5 * dth
        t0 = self.t
        self.t += dt
        self.pose = np.array([self.pose[0] + d * math.cos(mid), self.pose[1] + d * math.sin(mid),
                              self.pose[2] + dth])
        self.truth.append((self.t, self.pose.copy()))
        return OdometryIncrement(self.t, t0, dl, dr)

    def gyro(self, sigma=math.radians(0.1)):
        g = self.pose[2] + self.gyro_offset + self.gyro_drift * self.t + self.rng.normal(0, sigma)
        g = math.atan2(math.sin(g), math.cos(g))
        return GyroHeading(self.t, g, sigma ** 2 + math.radians(0.1) ** 2)

    def observations(self, pose=None, max_signs=None):
        pose = self.pose if pose is None else pose
        out = []
        for n, L in SIGNS.items():
            p = rot(pose[2]).T @ (L - pose[:2])
            r = float(np.hypot(*p))
            if r > self.view_range or r < 0.3 or abs(math.atan2(p[1], p[0])) > self.fov:
                continue
            sr = 0.004 + 0.004 * r * r           # stereo range noise grows with r²
            sb = math.radians(0.3) * r           # lateral noise
            b = math.atan2(p[1], p[0])
            Rb = rot(b)
            cov = Rb @ np.diag([sr ** 2, sb ** 2]) @ Rb.T
            z = self.rng.multivariate_normal(p, cov)
            out.append(LandmarkObservation(n, L, z, cov))
        out.sort(key=lambda o: o.range)
        return out[:max_signs] if max_signs else out

    def fix(self, max_signs=None, t=None):
        obs = self.observations(max_signs=max_signs)
        t = self.t if t is None else t
        if not obs:
            return None
        if len(obs) == 1:
            return LandmarkFix(t, obs[0])
        return MultiLandmarkFix(t, tuple(obs))

    def tag(self, tag_xy_offset_sigma=0.01):
        reader = np.array([0.15, 0.0])
        tag_xy = self.pose[:2] + rot(self.pose[2]) @ reader + self.rng.normal(0, tag_xy_offset_sigma, 2)
        return TagFix(self.t, "middle", "04a1b2c3", tag_xy, reader, np.eye(2) * tag_xy_offset_sigma ** 2)


def run_stream(est, run: SyntheticRun, seconds: float, fix_every=0.5, gyro_every=0.02, max_signs=None,
               on_step=None):
    """Feed odometry at 50 Hz, gyro, and a fix every `fix_every` s; yield (truth, pose) pairs."""
    pairs = []
    next_fix = 0.0
    steps = int(round(seconds / 0.02))
    for _ in range(steps):
        est.process(run.step())
        est.process(run.gyro())
        if run.t >= next_fix - 1e-9:
            f = run.fix(max_signs=max_signs)
            if f is not None:
                est.process(f)
            next_fix += fix_every
        if on_step is not None:
            on_step(est, run)
        p = est.pose()
        if p is not None:
            pairs.append((run.pose.copy(), p))
    return pairs


def nees_xy(truth, pose) -> float:
    e = np.array([pose["x"] - truth[0], pose["y"] - truth[1]])
    P = np.array(pose["cov"]).reshape(3, 3)[:2, :2]
    return float(e @ np.linalg.solve(P, e))
