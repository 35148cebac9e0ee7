"""One robot's fused pose: an extended Kalman filter over (x, y, yaw, gyro offset, gyro drift).

Why an EKF: the state is five numbers, every measurement model is smooth and, once the
robot is localized, the prior is tight (centimetres, a few degrees), so a linearisation at
the estimate is accurate; an EKF update costs microseconds, which lets late fixes be
re-applied by re-predicting a few seconds of history. The one strongly non-linear moment,
the global start from nothing, is not done by the filter but by a batch solve over three
or more signs (trilateration, paper eq. 5–8, plus the bearings for heading, refined by
Gauss–Newton on the full stereo points) that also yields the starting covariance. A
particle filter would only pay off for multi-modal beliefs, which the numbered signs avoid.

The core follows robot_localization: it knows nothing of drivers, images or the web; it
takes typed, timestamped measurements (`backend.localization.measurements`) and gives
poses with covariances. Each update passes a Mahalanobis gate (χ², 99 %); a measurement
that fails it, or that cannot be used, is counted with its reason (`diagnostics()`), never
silently dropped. Modes:

- LOST: no pose. A fix with ≥ 3 signs starts it (global start).
- TRACKING: odometry predicts (paper eq. 16–19, exact arc); gyro, one-sign (eq. 11–13),
  two-or-more-sign and bearing-heading fixes update.
- DEGRADED: localized, but the wheels have gone quiet: nothing predicts the motion, so the
  covariance grows with time as far as the robot's top speed could have carried it.
- PRECISE: tracking with an RFID floor-tag fix (paper §3) in the last few seconds and a
  position standard deviation under 2 cm.

Past the paper: late fixes are applied at their capture time (a short history of states is
kept and the later odometry re-applied); an odometry increment that arrives after measurements
stamped inside it — above all the one ending a wheel outage, whose cumulative ticks carry the
whole gap — is replayed from the state at its start, piecewise under them (`_replay_span`), so
the gyro's turn during the gap is not added again by the wheels'; when K consecutive fixes
fail the gate but agree with each other (a kidnapped robot, or an estimate gone wrong) the
filter re-initialises from them; a staff "set pose" is tentative until the next fixes confirm it, and is rolled
back if they reject it.

State: X = [x, y, yaw, b, w, s_l, s_r] in `map`; the gyro reads yaw + b, b drifts at rate
w, and each wheel really rolls (1 + s) times what its encoder says: worn or mis-measured
wheels are a systematic error that grows with distance, which white odometry noise cannot
describe honestly, so the filter estimates them (the gyro sees s_r − s_l at once, the signs
the mean).
"""
from __future__ import annotations

import math
from bisect import bisect_right
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from backend.localization.measurements import (
    BearingHeading,
    GyroHeading,
    GyroZeroReset,
    LandmarkFix,
    LandmarkObservation,
    MultiLandmarkFix,
    OdometryIncrement,
    SetPose,
    TagFix,
)

LOST, TRACKING, PRECISE, DEGRADED = "LOST", "TRACKING", "PRECISE", "DEGRADED"

N = 7   # x, y, yaw, gyro offset b, gyro drift w, left and right wheel scale errors

# χ² quantiles at 99 % for 1..12 degrees of freedom (Wilson–Hilferty beyond).
_CHI2_99 = [6.635, 9.210, 11.345, 13.277, 15.086, 16.812, 18.475, 20.090, 21.666, 23.209, 24.725, 26.217]


def chi2_99(dof: int) -> float:
    if dof <= 0:
        return 0.0
    if dof <= len(_CHI2_99):
        return _CHI2_99[dof - 1]
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + 2.326 * math.sqrt(a)) ** 3


def wrap_angle(a: float) -> float:
    """Wrap to (−π, π]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _drot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[-s, -c], [c, -s]])


@dataclass
class EstimatorConfig:
    """Noise and policy. Defaults describe a small differential-drive robot on restaurant floors."""

    wheel_base: float = 0.40
    wheel_sigma_per_sqrt_m: float = 0.02      # per-wheel travel noise: σ² = k²·|d| (slip, carpet)
    wheel_scale_sigma0: float = 0.02          # prior on each wheel's scale error (2 %)
    wheel_scale_rw: float = 1e-3              # per √m: load, tyre pressure, floor change
    wheel_sigma_floor: float = 1e-4           # m per increment, quantisation of the encoders
    gyro_offset_rw: float = 5e-4              # rad/√s random walk of the gyro zero
    gyro_interval_s: float = 0.1              # fuse the gyro at ≤ 10 Hz
    gyro_scale_sigma: float = 0.01            # relative scale error of the gyro per turn
    gyro_drift_rw: float = 2e-5               # rad/s/√s random walk of its drift rate
    gyro_drift_sigma0: float = np.deg2rad(1.0) / 60.0   # prior on drift: 1°/min
    map_sigma: float = 0.005                  # sign centres as surveyed
    history_s: float = 3.0                    # how late a fix may be and still be applied
    lost_carry_sigma: float = 0.05            # m, see _global_start
    two_sign_start_sigma: float = 0.05        # m: the worst axis of a two-sign start
    two_sign_start_sigma_yaw: float = np.deg2rad(2.0)
    lost_window_s: float = 30.0               # memory bound on views kept while LOST (see _global_start)
    relocalize_after: int = 3                 # K consecutive gated-out fixes that agree
    confirm_after: int = 2                    # fixes to confirm a staff set pose
    precise_window_s: float = 3.0
    precise_sigma: float = 0.02
    source_window_s: float = 5.0
    # Odometry silent this long means the motion is unknown. Shorter gaps are the wheel driver
    # retrying through garbage or a brief silence: its ticks are cumulative, so the next
    # increment still carries all the motion, and inflating for it would only lose the heading
    # the gyro updates hold meanwhile (they are gated against a pose nothing moved).
    odometry_stale_s: float = 0.8
    max_speed: float = 0.5                    # m/s: a service robot among guests (sim cruises at 0.35)
    # The history is kept back to the last odometry for up to this long, so the increment that
    # ends an outage can be replayed under what came during it (see `_replay_span`); a longer
    # outage has grown the covariance to metres and takes the share rule in `_predict`.
    outage_replay_s: float = 20.0
    max_yaw_rate: float = 1.5                 # rad/s


@dataclass
class _Candidate:
    """A pose implied by a gated-out fix, kept to detect a kidnapped robot."""

    t: float
    pose: np.ndarray        # x, y, yaw at t
    cov: np.ndarray         # 3x3
    odom: np.ndarray        # dead-reckoned pose at t (odom frame)
    path: float             # odometer reading at t (m)


@dataclass
class _Core:
    """Everything a re-prediction must restore."""

    X: np.ndarray = field(default_factory=lambda: np.zeros(N))
    P: np.ndarray = field(default_factory=lambda: np.eye(N))
    t: float | None = None
    localized: bool = False
    gyro_ready: bool = False
    last_gyro: tuple[float, float, float] | None = None     # t, raw yaw, variance
    odom: np.ndarray = field(default_factory=lambda: np.zeros(3))
    path: float = 0.0
    last_accept: dict = field(default_factory=dict)           # source -> t
    candidates: list = field(default_factory=list)
    tentative: dict | None = None                             # set-pose bookkeeping
    predicted: bool = False
    odom_t: float | None = None                               # end of the last odometry increment
    gyro_disagree: int = 0
    scales_known: bool = False
    lost_views: list = field(default_factory=list)            # recent views while LOST
    motion_t: float | None = None                             # motion accounted for up to here
    outage_covered: float = 0.0                               # s of unknown motion already in P
    span: object = None                                       # _SpanProfile of the last piece applied

    def copy(self) -> "_Core":
        c = _Core(self.X.copy(), self.P.copy(), self.t, self.localized, self.gyro_ready,
                  self.last_gyro, self.odom.copy(), self.path, dict(self.last_accept),
                  list(self.candidates), None, self.predicted, self.odom_t, self.gyro_disagree, self.scales_known,
                  list(self.lost_views), self.motion_t, self.outage_covered, self.span)
        if self.tentative is not None:
            c.tentative = dict(self.tentative)
            if self.tentative.get("fallback") is not None:
                c.tentative["fallback"] = self.tentative["fallback"].copy()
        return c


class _SpanProfile:
    """Cumulative travel s(τ) and turn θ(τ) of one odometry increment over its span [t0, t1].

    The ticks give only the totals. The travel is spread evenly in time (nothing says
    otherwise). The turn, when gyro readings cover the span, follows the gyro's own turn (it
    says when the robot turned) plus the remainder — the wheels' and gyro's disagreement —
    spread over the time the gyro did not cover; without the gyro it is spread evenly too.
    `doubt(τ, yaw)` is the covariance (x, y, yaw) of the pose at τ from that timing alone: the
    true fraction done by τ is anything the robot's top speed allows (uniform over it).
    """

    def __init__(self, t0, t1, d, dth, max_speed, max_yaw_rate, yaw0=0.0):
        self.t0, self.t1, self.d, self.dth = t0, t1, d, dth
        self.yaw0 = yaw0            # heading at t0, for `endpoint_doubt`
        self.T = max(t1 - t0, 1e-12)
        self.v_max, self.w_max = max_speed, max_yaw_rate
        self.shaped = False
        self.rest = dth            # the part of the turn spread over `uncovered` time
        self.turn_range = abs(dth)  # bound on how far the heading swings within the span

    def shape_turn(self, ts, g, c0, c1) -> None:
        self.shaped = True
        self.ts, self.g, self.c0, self.c1 = ts, g, c0, c1
        self.g0 = float(np.interp(c0, ts, g))
        self.rest = self.dth - (float(np.interp(c1, ts, g)) - self.g0)
        self.uncovered = (c0 - self.t0) + (self.t1 - c1)
        inside = g[(ts > c0) & (ts < c1)]
        swing = np.concatenate([inside, [self.g0, float(np.interp(c1, ts, g))]])
        self.turn_range = float(swing.max() - swing.min()) + abs(self.rest)

    def _uncovered_before(self, tau: float) -> float:
        return (min(tau, self.c0) - self.t0) + max(0.0, tau - self.c1)

    def __call__(self, tau: float) -> tuple[float, float]:
        a = min(1.0, max(0.0, (tau - self.t0) / self.T))
        if not self.shaped:
            return self.d * a, self.dth * a
        gyro = float(np.interp(min(max(tau, self.c0), self.c1), self.ts, self.g)) - self.g0
        share = self._uncovered_before(tau) / self.uncovered if self.uncovered > 1e-9 else a
        return self.d * a, gyro + self.rest * share

    def turn_at(self, taus: np.ndarray) -> np.ndarray:
        """θ(τ) for many τ at once (what `__call__` gives for each)."""
        a = np.clip((taus - self.t0) / self.T, 0.0, 1.0)
        if not self.shaped:
            return self.dth * a
        gyro = np.interp(np.clip(taus, self.c0, self.c1), self.ts, self.g) - self.g0
        if self.uncovered > 1e-9:
            share = ((np.minimum(taus, self.c0) - self.t0) + np.maximum(0.0, taus - self.c1)) / self.uncovered
        else:
            share = a
        return gyro + self.rest * share

    @staticmethod
    def _fraction_var(a, amount, rate, before, after) -> float:
        if amount < 1e-12:
            return 0.0
        hi = min(1.0, rate * before / amount)
        lo = max(0.0, 1.0 - rate * after / amount)
        if lo > hi:                 # faster than the configured top speed: no bound from it
            lo, hi = 0.0, 1.0
        return (hi - lo) ** 2 / 12.0 + (0.5 * (lo + hi) - a) ** 2

    def endpoint_doubt(self, negligible: float = 0.0, steps: int = 16) -> np.ndarray | None:
        """Covariance (x, y) of where the span ends, from the timing of the travel alone.

        The totals fix the end of a straight run whatever the timing, but not of a turning one:
        travel done early goes the way the robot pointed early. The two extremes the top speed
        allows — all of it as early, or as late, as possible — bound the end; uniform between
        them, around the constant-speed end the filter took. None when its bound, |d|·(heading
        swing), is below `negligible` (a variance): most increments, a few cm long.
        """
        if abs(self.d) < 1e-12 or (abs(self.d) * self.turn_range) ** 2 < negligible:
            return None
        edges = self.t0 + self.T * np.arange(steps + 1) / steps
        theta = self.turn_at(edges)
        mid = self.yaw0 + 0.5 * (theta[:-1] + theta[1:])
        u = np.stack([np.cos(mid), np.sin(mid)], axis=1)
        cap = self.v_max * self.T / steps              # the most one step can carry
        n = abs(self.d) / cap if cap > 0 else float("inf")
        if n >= steps:                                  # no slack: the timing is forced
            return None
        early = np.clip(n - np.arange(steps), 0.0, 1.0) * cap
        late = early[::-1]
        sign = 1.0 if self.d >= 0 else -1.0
        p_lin = sign * (abs(self.d) / steps) * u.sum(axis=0)
        p_early = sign * (early[:, None] * u).sum(axis=0)
        p_late = sign * (late[:, None] * u).sum(axis=0)
        e = p_early - p_late
        off = 0.5 * (p_early + p_late) - p_lin
        return np.outer(e, e) / 12.0 + np.outer(off, off)

    def doubt(self, tau: float, yaw: float) -> np.ndarray | None:
        if not (self.t0 < tau < self.t1):
            return None
        before, after = tau - self.t0, self.t1 - tau
        var_s = self._fraction_var(before / self.T, abs(self.d), self.v_max, before, after)
        if self.shaped and self.uncovered > 1e-9:
            ub = self._uncovered_before(tau)
            var_th = self._fraction_var(ub / self.uncovered, abs(self.rest), self.w_max, ub, self.uncovered - ub)
        else:
            var_th = self._fraction_var(before / self.T, abs(self.rest), self.w_max, before, after)
        u = np.array([math.cos(yaw), math.sin(yaw)]) * self.d
        cov = np.zeros((3, 3))
        cov[:2, :2] = var_s * np.outer(u, u)
        cov[2, 2] = var_th * self.rest ** 2
        return cov


@dataclass(frozen=True)
class _SpanPiece(OdometryIncrement):
    """A piece of an increment replayed over its span; carries the span's profile so every
    re-application (a late fix, another replay) gives its measurements the same timing doubt."""

    span: _SpanProfile | None = field(default=None, compare=False, repr=False)


class Estimator:
    """The fused pose of one robot. Feed measurements with `process`; read `pose()`."""

    def __init__(self, config: EstimatorConfig | None = None):
        self.config = config or EstimatorConfig()
        self.core = _Core()
        self._history: list[tuple[float, object, _Core]] = []   # (t, measurement, core before it)
        self._live = True
        self._timing_cov: np.ndarray | None = None     # while applying a measurement inside a span
        self._replaying_outage = False
        self.accepted: Counter = Counter()
        self.rejected: Counter = Counter()          # (kind, reason) -> count
        self.recent_rejections: deque = deque(maxlen=50)
        self.events: deque = deque(maxlen=100)
        self.fixes: list[dict] = []                 # accepted absolute fixes, for plots and fix rate

    # ------------------------------------------------------------------ public
    @property
    def mode(self) -> str:
        c = self.core
        if not c.localized:
            return LOST
        if self.odometry_stale:
            return DEGRADED
        last_tag = c.last_accept.get("rfid")
        if (last_tag is not None and c.t is not None and c.t - last_tag <= self.config.precise_window_s
                and math.sqrt(max(np.linalg.eigvalsh(c.P[:2, :2]))) < self.config.precise_sigma):
            return PRECISE
        return TRACKING

    @property
    def odometry_stale(self) -> bool:
        """No odometry for longer than `odometry_stale_s`: the motion since is unknown."""
        c = self.core
        return (c.localized and c.t is not None and c.motion_t is not None
                and c.t - c.motion_t > self.config.odometry_stale_s)

    def process(self, m) -> bool:
        """Apply one measurement at its capture time. Returns whether it was used."""
        kind = m.kind
        now = self.core.t
        if (isinstance(m, GyroZeroReset) and now is not None and m.t < now
                and (not self._history or m.t < self._history[0][0])):
            m = GyroZeroReset(now)     # reported too late to place: the zero is void from now on
        if now is not None and m.t < now - 1e-9 and not isinstance(m, OdometryIncrement):
            return self._insert_late(m)
        odom_t = self.core.odom_t
        if isinstance(m, OdometryIncrement) and odom_t is not None and m.t <= odom_t:
            self._reject(m, "out_of_order", "odometry increment older than the state")
            return False
        if isinstance(m, OdometryIncrement) and not isinstance(m, _SpanPiece):
            if self._history and self._history[-1][0] > m.t0:
                replayed = self._replay_span(m)
                if replayed is not None:
                    return replayed
            # Applied whole, but as a span all the same: a late fix landing inside it later gets
            # the timing doubt it would have had in order.
            m = _SpanPiece(m.t, m.t0, m.d_left, m.d_right, span=self._span_profile(m, self.core, []))
        before = self.core.copy()
        ok = self._apply(m)
        self._history.append((m.t, m, before))
        self._prune()
        return ok

    def pose(self, now: float | None = None) -> dict | None:
        """The current pose: {t, x, y, yaw, cov[9], mode, sources}, or None while LOST.

        `now` (the sensors' clock): when nothing at all has arrived for longer than
        `odometry_stale_s` — every device silent, so no measurement moves the state's time on —
        the pose is given at `now` with the covariance grown to the robot's reach since the last
        odometry, DEGRADED, as `_cover_unknown_motion` would once a measurement came. The state
        itself is not changed.
        """
        c = self.core
        if not c.localized:
            return None
        cov = c.P[:3, :3].copy()
        t, mode, sources = c.t, self.mode, self.sources()
        if now is not None and c.t is not None and now > c.t and c.motion_t is not None:
            dp, dyaw = self._unknown_motion_growth(now - c.motion_t, c.outage_covered)
            if now - c.motion_t > self.config.odometry_stale_s:
                cov[0, 0] += dp
                cov[1, 1] += dp
                cov[2, 2] += dyaw
                t, mode = now, DEGRADED
                sources = sorted((set(sources) - {"odometry"}) | {"unknown_motion"})
        return {
            "t": t, "x": float(c.X[0]), "y": float(c.X[1]), "yaw": wrap_angle(float(c.X[2])),
            "cov": [float(v) for v in cov.reshape(-1)], "mode": mode, "sources": sources,
        }

    def sources(self) -> list[str]:
        c = self.core
        if c.t is None:
            return []
        window = self.config.source_window_s
        src = {k for k, t in c.last_accept.items() if c.t - t <= window}
        if self.odometry_stale:
            src.add("unknown_motion")
        elif c.predicted:
            src.add("odometry")
        if c.tentative is not None:
            src.add("set_pose")
        return sorted(src)

    @property
    def gyro_offset(self) -> tuple[float, float]:
        return float(self.core.X[3]), float(self.core.P[3, 3])

    def diagnostics(self) -> dict:
        return {
            "mode": self.mode,
            "t": self.core.t,
            "accepted": dict(self.accepted),
            "rejected": {f"{k}:{r}": n for (k, r), n in self.rejected.items()},
            "recent_rejections": list(self.recent_rejections),
            "events": list(self.events),
            "fixes": list(self.fixes[-20:]),        # newest last: what shaped the pose, with residuals
            "gyro_offset": self.gyro_offset[0] if self.core.gyro_ready else None,
            "gyro_drift": float(self.core.X[4]) if self.core.gyro_ready else None,
            "set_pose_pending": self.core.tentative is not None,
            "wheel_scale_errors": [float(v) for v in self.core.X[5:7]] if self.core.localized else None,
        }

    # ------------------------------------------------------------------ time
    def _insert_late(self, m) -> bool:
        if not self._history or m.t < self._history[0][0]:
            self._reject(m, "too_late", f"captured {self.core.t - m.t:.2f} s ago, beyond the history")
            return False
        times = [h[0] for h in self._history]
        i = bisect_right(times, m.t)
        tail = self._history[i:]
        # An odometry increment spanning the fix's time is split so the fix lands exactly then.
        if tail and isinstance(tail[0][1], OdometryIncrement) and tail[0][1].t0 < m.t < tail[0][1].t:
            inc = tail[0][1]
            a = (m.t - inc.t0) / (inc.t - inc.t0)
            if isinstance(inc, _SpanPiece):     # a piece of a replayed span stays one
                first = _SpanPiece(m.t, inc.t0, a * inc.d_left, a * inc.d_right, span=inc.span)
                second = _SpanPiece(inc.t, m.t, (1 - a) * inc.d_left, (1 - a) * inc.d_right, span=inc.span)
            else:
                first = OdometryIncrement(m.t, inc.t0, a * inc.d_left, a * inc.d_right)
                second = OdometryIncrement(inc.t, m.t, (1 - a) * inc.d_left, (1 - a) * inc.d_right)
            self.core = tail[0][2]
            del self._history[i:]
            self._history.append((first.t, first, self.core.copy()))
            self._apply_quiet(first)
            replay = [second] + [h[1] for h in tail[1:]]
        else:
            self.core = tail[0][2] if tail else self.core
            del self._history[i:]
            replay = [h[1] for h in tail]
        before = self.core.copy()
        ok = self._apply(m)
        self._history.append((m.t, m, before))
        for r in replay:
            b = self.core.copy()
            self._apply_quiet(r)
            self._history.append((r.t, r, b))
        self._prune()
        return ok

    def _replay_span(self, m: OdometryIncrement) -> bool | None:
        """An increment that arrives after measurements stamped inside it, above all the one that
        ends a wheel outage (the encoders' ticks are cumulative: it carries all the motion of the
        gap). Those measurements were applied to a state nothing had moved — gyro readings would
        turn the heading that the increment's own turn turns again, fixes placed a robot the
        increment would then drive on from. So the filter goes back to its state at the
        increment's start, applies the increment piecewise up to each of their stamps (paper
        eq. 16–19 per piece) and each measurement again at its own stamp. The unknown-motion
        covariance the outage added is not carried over: the ticks have measured that motion.
        What they do not say is when in the gap it happened; that doubt goes into the replayed
        measurements' noise (`_SpanProfile.doubt`) and, once, into where the span ends
        (`_SpanProfile.endpoint_doubt`).

        Returns None when the history no longer holds the state at the increment's start.
        """
        cfg = self.config
        times = [h[0] for h in self._history]
        i = bisect_right(times, m.t0)
        if i >= len(self._history):
            return None
        tail = self._history[i:]
        base = tail[0][2]
        if ((base.t is not None and base.t > m.t0 + 1e-9) or (base.odom_t is not None and base.odom_t > m.t0 + 1e-9)
                or any(isinstance(h[1], OdometryIncrement) for h in tail)):
            return None
        measurements = [h[1] for h in tail]
        profile = self._span_profile(m, base, measurements)
        outage = m.t - m.t0 > cfg.odometry_stale_s
        self.core = base
        del self._history[i:]
        self._replaying_outage = outage
        try:
            cur = m.t0
            for r in measurements:
                if r.t > cur and cur < m.t:
                    end = min(r.t, m.t)
                    self._replay_piece(m, profile, cur, end)
                    cur = end
                before = self.core.copy()
                self._apply_quiet(r)
                self._history.append((r.t, r, before))
            if cur < m.t:
                self._replay_piece(m, profile, cur, m.t)
        finally:
            self._replaying_outage = False
        if outage:
            if self._live:
                self.accepted["odometry_outage_replayed"] += 1
            self._event(m.t, "odometry_resumed", gap=float(m.t - m.t0), replayed=len(measurements),
                        turn_from_gyro=profile.shaped)
        self._prune()
        return True

    def _replay_piece(self, m: OdometryIncrement, profile: "_SpanProfile", start: float, end: float) -> None:
        s0, th0 = profile(start)
        s1, th1 = profile(end)
        half = 0.5 * self.config.wheel_base * (th1 - th0)
        piece = _SpanPiece(end, start, (s1 - s0) - half, (s1 - s0) + half, span=profile)
        before = self.core.copy()
        self._apply_quiet(piece)
        self._history.append((piece.t, piece, before))

    def _span_profile(self, m: OdometryIncrement, base: "_Core", measurements) -> "_SpanProfile":
        """How the increment's travel and turn are spread over its span (see `_SpanProfile`)."""
        cfg = self.config
        d = 0.5 * (m.d_left + m.d_right)
        dth = (m.d_right - m.d_left) / cfg.wheel_base
        samples = []
        if base.last_gyro is not None and not any(isinstance(r, GyroZeroReset) for r in measurements):
            samples.append((base.last_gyro[0], base.last_gyro[1]))
            samples += [(r.t, r.yaw) for r in measurements if isinstance(r, GyroHeading)]
        prof = _SpanProfile(m.t0, m.t, d, dth, cfg.max_speed, cfg.max_yaw_rate, float(base.X[2]))
        if len(samples) >= 2:
            ts = np.array([t for t, _ in samples])
            g = np.cumsum([samples[0][1]] + [wrap_angle(b[1] - a[1]) for a, b in zip(samples, samples[1:])])
            # Within one sample period of either end the gyro's next reading has just not come
            # yet: that time is covered (interpolated), not a gap in it.
            period = float(np.median(np.diff(ts))) if len(ts) >= 3 else 0.0
            c0, c1 = max(m.t0, ts[0] - period), min(m.t, ts[-1] + period)
            ts = np.concatenate([[ts[0] - period], ts, [ts[-1] + period]])
            g = np.concatenate([[g[0]], g, [g[-1]]])
            if c1 > c0:
                turn = float(np.interp(c1, ts, g) - np.interp(c0, ts, g))
                uncovered = (c0 - m.t0) + (m.t - c1)
                # The gyro's turn and the wheels' may differ by their noise, the wheel scale errors
                # and whatever turn fell where the gyro did not read; a bigger difference means one
                # of them is wrong, and the gyro then does not get to say when the turn happened.
                X, P = base.X, base.P
                var = base.last_gyro[2]
                k2 = cfg.wheel_sigma_per_sqrt_m ** 2 * (abs(m.d_left) + abs(m.d_right)) / cfg.wheel_base ** 2
                scale = ((abs(X[5]) + math.sqrt(max(P[5, 5], 0.0))) * abs(m.d_left)
                         + (abs(X[6]) + math.sqrt(max(P[6, 6], 0.0))) * abs(m.d_right)) / cfg.wheel_base
                allowed = (3.0 * math.sqrt((cfg.gyro_scale_sigma * turn) ** 2 + k2 + 2.0 * var) + scale
                           + cfg.max_yaw_rate * uncovered)
                if abs(dth - turn) <= allowed:
                    prof.shape_turn(ts, g, c0, c1)
        return prof

    def _apply_quiet(self, m) -> None:
        live, self._live = self._live, False
        try:
            self._apply(m)
        finally:
            self._live = live

    def _prune(self) -> None:
        if self.core.t is None:
            return
        c, cfg = self.core, self.config
        horizon = c.t - cfg.history_s
        if c.odom_t is not None and c.odom_t < horizon:
            # Wheels silent: keep what came since their last increment (bounded), to replay it
            # under the increment that will span the gap.
            horizon = max(c.odom_t, c.t - cfg.outage_replay_s)
        k = 0
        while k < len(self._history) and self._history[k][0] < horizon:
            k += 1
        if k:
            del self._history[:k]

    # ------------------------------------------------------------------ dispatch
    def _apply(self, m) -> bool:
        c = self.core
        if isinstance(m, OdometryIncrement):
            self._predict(m)
            return True
        if c.t is None or m.t > c.t:
            c.t = m.t
        if c.localized:
            self._cover_unknown_motion(c.t)
        # Inside a replayed span: when in it the robot drove is not known (see _SpanProfile.doubt).
        self._timing_cov = c.span.doubt(m.t, float(c.X[2])) if c.span is not None else None
        try:
            return self._dispatch(m)
        finally:
            self._timing_cov = None

    def _dispatch(self, m) -> bool:
        if isinstance(m, GyroHeading):
            return self._gyro(m)
        if isinstance(m, GyroZeroReset):
            return self._gyro_reset(m)
        if isinstance(m, SetPose):
            return self._set_pose(m)
        if isinstance(m, (LandmarkFix, MultiLandmarkFix)):
            return self._landmarks(m)
        if isinstance(m, TagFix):
            return self._tag(m)
        if isinstance(m, BearingHeading):
            return self._bearing(m)
        raise TypeError(f"not a measurement: {type(m).__name__}")

    def _accept(self, m, source: str, detail: dict | None = None) -> None:
        self.core.last_accept[source] = m.t
        if self._live:
            self.accepted[source] += 1
            if source not in ("gyro",):
                self.fixes.append({"t": m.t, "source": source, **(detail or {})})
        elif self._replaying_outage and source not in ("gyro",):
            # A fix the stale pose gated out but the replayed one takes: it shapes the pose now.
            if not any(f["t"] == m.t and f["source"] == source for f in self.fixes[-50:]):
                self.accepted[f"{source}_on_replay"] += 1
                self.fixes.append({"t": m.t, "source": source, "replayed": True, **(detail or {})})
                self.fixes.sort(key=lambda f: f["t"])

    def _reject(self, m, reason: str, detail: str = "") -> None:
        if not self._live:
            return
        self.rejected[(m.kind, reason)] += 1
        self.recent_rejections.append({"t": m.t, "kind": m.kind, "reason": reason, "detail": detail})

    def _event(self, t: float, kind: str, **data) -> None:
        if self._live:
            self.events.append({"t": t, "event": kind, **data})

    # ------------------------------------------------------------------ prediction
    def _predict(self, m: OdometryIncrement) -> None:
        c, cfg = self.core, self.config
        dt = 0.0 if c.t is None else max(0.0, m.t - c.t)
        X = c.X
        dl_raw, dr_raw = m.d_left, m.d_right
        dl = dl_raw * (1.0 + X[5]) if c.localized else dl_raw
        dr = dr_raw * (1.0 + X[6]) if c.localized else dr_raw
        d = 0.5 * (dl + dr)
        dth = (dr - dl) / cfg.wheel_base
        # Dead reckoning in `odom` (for kidnap candidates), exact arc (eq. 18).
        c.odom = self._arc(c.odom, d, dth)
        c.path += abs(d)
        c.t = m.t if c.t is None else max(c.t, m.t)
        c.odom_t = m.t
        spans_outage = c.outage_covered > 0.0
        last_fix = max((c.last_accept.get(s, -math.inf)
                        for s in ("landmark", "landmarks", "trilateration", "rfid", "relocalization", "set_pose")),
                       default=-math.inf)
        fixed_since = c.motion_t is not None and last_fix > c.motion_t
        c.motion_t = m.t
        c.outage_covered = 0.0
        if not c.localized:
            return
        if spans_outage:
            self._event(m.t, "odometry_resumed", gap=float(m.t - m.t0))
            if fixed_since:
                # The wheels are back after an outage in which an absolute fix already placed the
                # robot: the motion before that fix is in it, so only the share of the increment
                # after it is applied (constant speed over the gap — the grown covariance covers
                # the rest); applying all of it would count that motion twice.
                share = min(1.0, max(0.0, (m.t - last_fix) / max(m.t - m.t0, 1e-9)))
                if share <= 0.0:
                    self._reject(m, "spans_outage", f"{m.t - m.t0:.2f} s of motion already fixed")
                    return
                if self._live:
                    self.accepted["odometry_after_outage_fix"] += 1
                dl_raw, dr_raw = share * dl_raw, share * dr_raw
                dl, dr = share * dl, share * dr
                d = 0.5 * (dl + dr)
                dth = (dr - dl) / cfg.wheel_base
        P = c.P
        mid = X[2] + 0.5 * dth
        X[0] += d * math.cos(mid)
        X[1] += d * math.sin(mid)
        X[2] = wrap_angle(X[2] + dth)
        X[3] += X[4] * dt
        F = np.eye(N)
        F[0, 2] = -d * math.sin(mid)
        F[1, 2] = d * math.cos(mid)
        F[3, 4] = dt
        G = np.zeros((N, 2))
        for j, (dd, ddth) in enumerate(((0.5, -1.0 / cfg.wheel_base), (0.5, 1.0 / cfg.wheel_base))):
            G[0, j] = math.cos(mid) * dd - 0.5 * d * math.sin(mid) * ddth
            G[1, j] = math.sin(mid) * dd + 0.5 * d * math.cos(mid) * ddth
            G[2, j] = ddth
        F[:3, 5] = G[:3, 0] * dl_raw
        F[:3, 6] = G[:3, 1] * dr_raw
        k2 = cfg.wheel_sigma_per_sqrt_m ** 2
        f2 = cfg.wheel_sigma_floor ** 2
        Q = np.diag([k2 * abs(dl) + f2, k2 * abs(dr) + f2])
        P[:] = F @ P @ F.T + G @ Q @ G.T
        # The gyro's zero wanders with time and, through its scale error, with each turn.
        P[3, 3] += cfg.gyro_offset_rw ** 2 * dt + (cfg.gyro_scale_sigma * dth) ** 2
        P[4, 4] += cfg.gyro_drift_rw ** 2 * dt
        P[5, 5] += cfg.wheel_scale_rw ** 2 * abs(dl)
        P[6, 6] += cfg.wheel_scale_rw ** 2 * abs(dr)
        c.predicted = True
        span = m.span if isinstance(m, _SpanPiece) else None
        c.span = span
        if span is not None and m.t >= span.t1:
            # Where the span ended depends on when the robot drove in it, which the ticks do not
            # say: added once, with its last piece (so every replay of it adds it again, once).
            # Skipped below 1 % of the variance the increment's own travel noise adds.
            doubt = span.endpoint_doubt(negligible=0.01 * (k2 * (abs(dl) + abs(dr)) + f2))
            if doubt is not None:
                P[:2, :2] += doubt
        if c.tentative is not None and c.tentative.get("fallback") is not None:
            # The pose before a staff set-pose keeps moving with the robot, for a roll-back.
            fb = c.tentative["fallback"]
            saved, self.core = self.core, fb
            live, self._live = self._live, False
            self._predict(m)
            self._live, self.core = live, saved

    def _cover_unknown_motion(self, t: float) -> None:
        """Odometry silent (wheels unplugged, controller hung): the robot may still be driving.

        Over T seconds it can be anywhere within v_max·T and turned by up to ω_max·T. The mean
        is left where it is (no better guess) and the covariance grows to that reach: per axis
        (v_max·T)²/4, the spread of a uniform disc of that radius, and (ω_max·T)²/3 in yaw. The
        reach grows linearly with T (a robot drives straight, its motion is not a random walk),
        so each call adds Q(T) − Q(T already covered), not Q(Δt).
        """
        c, cfg = self.core, self.config
        if c.motion_t is None:
            c.motion_t = t
            return
        T = t - c.motion_t
        if T <= cfg.odometry_stale_s or T <= c.outage_covered:
            return
        T0 = c.outage_covered
        dp, dyaw = self._unknown_motion_growth(T, T0)
        c.P[0, 0] += dp
        c.P[1, 1] += dp
        c.P[2, 2] += dyaw
        c.outage_covered = T
        if T0 == 0.0:
            self._event(t, "odometry_stale", since=float(c.motion_t))

    def _unknown_motion_growth(self, T: float, T0: float) -> tuple[float, float]:
        """Variance (per axis, yaw) the reach of T s of unknown motion adds beyond T0 s of it."""
        cfg = self.config
        if T <= T0:
            return 0.0, 0.0
        return (cfg.max_speed ** 2 * (T * T - T0 * T0) / 4.0,
                cfg.max_yaw_rate ** 2 * (T * T - T0 * T0) / 3.0)

    @staticmethod
    def _arc(pose: np.ndarray, d: float, dth: float) -> np.ndarray:
        mid = pose[2] + 0.5 * dth
        return np.array([pose[0] + d * math.cos(mid), pose[1] + d * math.sin(mid), wrap_angle(pose[2] + dth)])

    # ------------------------------------------------------------------ updates
    def _update(self, z_res: np.ndarray, H: np.ndarray, R: np.ndarray) -> tuple[bool, float, int]:
        """Gated EKF update (Joseph form). Returns (accepted, mahalanobis², dof)."""
        P = self.core.P
        if self._timing_cov is not None:
            # Replaying an outage: where in the gap the robot was at this stamp is not known
            # exactly (the ticks give the total, not its timing). That doubt is the measurement's,
            # not the state's — it vanishes once the whole increment is in.
            Hp = H[:, :3]
            R = R + Hp @ self._timing_cov @ Hp.T
        S = H @ P @ H.T + R
        try:
            Si = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return False, float("inf"), len(z_res)
        with np.errstate(over="ignore", invalid="ignore"):   # an absurd measurement: d2 = inf, refused below
            d2 = float(z_res @ Si @ z_res)
        dof = len(z_res)
        if not math.isfinite(d2) or d2 > chi2_99(dof):
            return False, d2, dof
        K = P @ H.T @ Si
        self.core.X = self.core.X + K @ z_res
        self.core.X[2] = wrap_angle(self.core.X[2])
        I_KH = np.eye(N) - K @ H
        self.core.P = I_KH @ P @ I_KH.T + K @ R @ K.T
        self.core.P = 0.5 * (self.core.P + self.core.P.T)
        return True, d2, dof

    def _gyro(self, m: GyroHeading) -> bool:
        c = self.core
        c.last_gyro = (m.t, m.yaw, m.variance)
        if not c.localized:
            return True       # remembered: its zero is set at the global start
        if not c.gyro_ready:
            self._init_gyro_offset()
            return True
        if self.odometry_stale or (c.odom_t is not None and m.t - c.odom_t > self.config.gyro_interval_s):
            # Nothing has moved the state to this reading's time (the wheels are late or silent):
            # its innovation would be the robot's turning, not an error. The increment that
            # covers it brings that turn and replays this reading under it (`_replay_span`).
            if self._live:
                self.accepted["gyro_deferred"] += 1
            return True
        last = c.last_accept.get("gyro")
        if last is not None and m.t - last < self.config.gyro_interval_s:
            # Successive readings share most of their error (the heading is integrated on the
            # chip): fusing each one would count the same information many times over.
            if self._live:
                self.accepted["gyro_decimated"] += 1
            return True
        H = np.zeros((1, N))
        H[0, 2] = 1.0
        H[0, 3] = 1.0
        res = np.array([wrap_angle(m.yaw - (c.X[2] + c.X[3]))])
        ok, d2, _ = self._update(res, H, np.array([[m.variance]]))
        if ok:
            self._accept(m, "gyro")
        else:
            self._reject(m, "gate", f"d2={d2:.1f}")
            # A gyro that keeps disagreeing: its zero moved more than the model allows (a
            # knock, a re-zero of the chip). Admit the doubt on b rather than fight it; a
            # jump of many degrees re-learns the zero outright.
            c.gyro_disagree += 1
            if c.gyro_disagree >= 5:
                c.gyro_disagree = 0
                if abs(res[0]) > 0.2:
                    self._init_gyro_offset()
                    self._event(m.t, "gyro_rezeroed", jump=float(res[0]))
                else:
                    c.P[3, 3] += float(res[0]) ** 2
            return False
        c.gyro_disagree = 0
        return True

    def _gyro_reset(self, m: GyroZeroReset) -> bool:
        """The chip re-zeroed: readings from now on are against a new, unknown zero. Forget the
        old zero (and the reading taken against it) so the next reading re-anchors b with the
        pose's own yaw uncertainty instead of being gated out as a jump."""
        c = self.core
        old = float(c.X[3]) if c.gyro_ready else None
        c.gyro_ready = False
        c.last_gyro = None
        c.gyro_disagree = 0
        c.X[3] = 0.0
        c.X[4] = 0.0
        c.P[3, :] = 0.0
        c.P[:, 3] = 0.0
        c.P[4, :] = 0.0
        c.P[:, 4] = 0.0
        c.P[3, 3] = 1.0
        c.P[4, 4] = self.config.gyro_drift_sigma0 ** 2
        c.last_accept.pop("gyro", None)
        if self._live:
            self.accepted["gyro_reset"] += 1
        self._event(m.t, "gyro_reanchored", old_offset=old)
        return True

    def _init_gyro_offset(self) -> None:
        """b = g − yaw with the joint covariance, so the first reading carries no information."""
        c = self.core
        if c.last_gyro is None:
            return
        _, g, var = c.last_gyro
        X, P = c.X.copy(), c.P.copy()
        X[3] = wrap_angle(g - X[2])
        X[4] = 0.0
        P[3, :] = -P[2, :]
        P[:, 3] = -P[:, 2]
        P[3, 3] = P[2, 2] + var
        P[4, :] = 0.0
        P[:, 4] = 0.0
        P[4, 4] = self.config.gyro_drift_sigma0 ** 2
        c.X, c.P = X, P
        c.gyro_ready = True

    def _bearing(self, m: BearingHeading) -> bool:
        c = self.core
        if not c.localized:
            self._reject(m, "lost", "a heading alone cannot start localization")
            return False
        H = np.zeros((1, N))
        H[0, 2] = 1.0
        res = np.array([wrap_angle(m.yaw - c.X[2])])
        ok, d2, _ = self._update(res, H, np.array([[m.variance]]))
        if ok:
            self._accept(m, "bearing_heading")
            return True
        self._reject(m, "gate", f"d2={d2:.1f}")
        return False

    def _tag(self, m: TagFix) -> bool:
        c = self.core
        if not c.localized:
            self._reject(m, "lost", "a floor tag alone does not give a heading")
            return False
        yaw = c.X[2]
        pred = c.X[:2] + _rot(yaw) @ m.reader_xy_base
        H = np.zeros((2, N))
        H[:, :2] = np.eye(2)
        H[:, 2] = _drot(yaw) @ m.reader_xy_base
        res = m.tag_xy - pred
        ok, d2, _ = self._update(res, H, m.cov)
        if ok:
            self._accept(m, "rfid", {"uid": m.uid, "reader": m.reader, "x": float(m.tag_xy[0]), "y": float(m.tag_xy[1]),
                                     "residuals": self._norms(res), "d2": d2})
            self._confirm(m)
            return True
        self._reject(m, "gate", f"tag {m.uid} d2={d2:.1f}")
        if c.tentative is not None:
            c.tentative["rejects"] = c.tentative.get("rejects", 0) + 1
            self.check_set_pose_rejection()
        return False

    def _obs_model(self, obs: list[LandmarkObservation], X: np.ndarray):
        """Stacked z_i = R(yaw)ᵀ(L_i − p) in base_link (eq. 13 inverted), with Jacobian and noise."""
        n = len(obs)
        yaw = X[2]
        Rt = _rot(yaw).T
        dRt = _drot(yaw).T
        z = np.zeros(2 * n)
        zhat = np.zeros(2 * n)
        H = np.zeros((2 * n, N))
        R = np.zeros((2 * n, 2 * n))
        ms2 = self.config.map_sigma ** 2
        for i, o in enumerate(obs):
            diff = o.landmark_xy - X[:2]
            z[2 * i:2 * i + 2] = o.p_base
            zhat[2 * i:2 * i + 2] = Rt @ diff
            H[2 * i:2 * i + 2, :2] = -Rt
            H[2 * i:2 * i + 2, 2] = dRt @ diff
            R[2 * i:2 * i + 2, 2 * i:2 * i + 2] = o.cov_base + ms2 * np.eye(2)
        return z, zhat, H, R

    def _landmarks(self, m) -> bool:
        c = self.core
        obs = list(m.observations)
        if not c.localized:
            return self._global_start(m, obs)
        z, zhat, H, R = self._obs_model(obs, c.X)
        ok, d2, dof = self._update(z - zhat, H, R)
        source = "landmark" if len(obs) == 1 else "landmarks"
        numbers = [o.number for o in obs]
        if ok:
            c.candidates = []
            self._accept(m, source, {"signs": self._sign_reads(obs, z - zhat), "residuals": self._norms(z - zhat),
                                     "d2": d2, "x": float(c.X[0]), "y": float(c.X[1])})
            self._confirm(m)
            return True
        self._reject(m, "gate", f"signs {numbers} d2={d2:.1f} > {chi2_99(dof):.1f}")
        if c.tentative is not None:
            c.tentative["rejects"] = c.tentative.get("rejects", 0) + 1
        self._consider_relocalization(m, obs)
        self.check_set_pose_rejection()
        return False

    # ------------------------------------------------------------------ global start / relocalization
    def _global_start(self, m, obs) -> bool:
        """LOST: start from ≥ 3 signs — in one view, or in the views of the last few seconds
        (the head sweeping, the robot turning) carried into this view by odometry and gyro."""
        c, cfg = self.core, self.config
        g_now = c.last_gyro[1] if c.last_gyro is not None else None
        view = (m.t, tuple(obs), c.odom.copy(), c.path, g_now)
        # Which earlier views still count: not a fixed age but what the motion since did to them.
        # A sign seen earlier is carried into this view by odometry and gyro with the doubt that
        # adds; the solve weighs it by that covariance, so it helps while it still carries a fair
        # share of a fresh view's information — here ≥ 1/10 (carried variance ≤ 10× its own
        # stereo variance). Past that it adds little and only risks the carrying model's error.
        # A near sign's stereo noise is millimetres, so the bound also allows `lost_carry_sigma`,
        # the range noise of a sign at the camera's working range (~3 m, σ_z = z²σ_d/(f·b) ≈ 5 cm):
        # a carried point that good still cannot mislead a solve the χ² check then accepts.
        # A robot waiting or turning its head keeps its views for long; one driving away
        # forgets them within a metre or two.
        recent = []
        combined = {o.number: o for o in obs}
        for v in reversed([v for v in c.lost_views if m.t - v[0] <= cfg.lost_window_s]):
            useful = False
            for o in v[1]:
                carried = self._carry_observation(o, v)
                if np.trace(carried.cov_base) > 10.0 * np.trace(o.cov_base) + 2 * cfg.lost_carry_sigma ** 2:
                    continue
                useful = True
                if o.number not in combined:
                    combined[o.number] = carried
            if useful:
                recent.insert(0, v)
        everything = list(combined.values())
        if len(everything) == 2 and len(recent) >= 1:
            # Two signs' stereo points fix x, y and yaw on their own (a rigid registration; the
            # paper's ≥ 3 is for ranges alone). Taken only when read in two or more views (one
            # misread would have to repeat) and when the pose is as good as tracking needs: a σ
            # that keeps the next one-sign update's linearisation error under its stereo noise.
            sol = self.solve_global(everything)
            if sol is not None:
                pose, cov, used = sol
                if (math.sqrt(max(np.linalg.eigvalsh(cov[:2, :2]))) <= cfg.two_sign_start_sigma
                        and math.sqrt(cov[2, 2]) <= cfg.two_sign_start_sigma_yaw):
                    return self._start(m, pose, cov, used, everything, recent)
        if len(everything) < 3:
            c.lost_views = recent + [view]
            self._reject(m, "lost", f"global start needs ≥ 3 signs, saw {len(everything)} in {len(recent) + 1} views")
            return False
        sol = self.solve_global(everything)
        if sol is None and len(obs) >= 3:
            sol = self.solve_global(obs)       # the older views may be what disagrees
        if sol is None:
            c.lost_views = recent + [view]
            self._reject(m, "inconsistent", "the signs do not agree on one pose")
            return False
        pose, cov, used = sol
        return self._start(m, pose, cov, used, everything, recent)

    def _start(self, m, pose, cov, used, everything, recent) -> bool:
        c = self.core
        X = np.zeros(N)
        X[:3] = pose
        used_obs = [o for o in everything if o.number in set(used)]
        z, zhat, _, _ = self._obs_model(used_obs, X)
        self._initialise(m.t, pose, cov)
        c.lost_views = []
        self._accept(m, "trilateration" if len(used) >= 3 else "landmarks",
                     {"x": float(pose[0]), "y": float(pose[1]), "signs": self._sign_reads(used_obs, z - zhat),
                      "residuals": self._norms(z - zhat)})
        self._event(m.t, "global_start", x=float(pose[0]), y=float(pose[1]), yaw=float(pose[2]), signs=used,
                    views=len(recent) + 1)
        return True

    @staticmethod
    def _sign_reads(obs, res) -> list[dict]:
        """Per sign of a fix: the number read, vision's score and the residual (base_link, m)."""
        return [{"number": int(o.number), "score": o.score, "range": o.range,
                 "residual": [float(res[2 * i]), float(res[2 * i + 1])]} for i, o in enumerate(obs)]

    @staticmethod
    def _norms(res) -> list[float]:
        r = np.asarray(res, dtype=float).reshape(-1, 2)
        return [float(v) for v in np.hypot(r[:, 0], r[:, 1])]

    def _carry_observation(self, o: LandmarkObservation, view) -> LandmarkObservation:
        """A sign seen at an earlier time, moved into the current base_link by the motion since."""
        c, cfg = self.core, self.config
        _, _, odom_then, path_then, g_then = view
        odom_now = c.odom
        yaw_then = odom_then[2]
        if g_then is not None and c.last_gyro is not None:
            yaw_then = odom_now[2] - wrap_angle(c.last_gyro[1] - g_then)   # the gyro turns better than wheels
        dyaw = wrap_angle(odom_now[2] - yaw_then)
        q = odom_then[:2] + _rot(yaw_then) @ o.p_base
        p_now = _rot(odom_now[2]).T @ (q - odom_now[:2])
        R = _rot(-dyaw)
        travelled = max(0.0, c.path - path_then)
        s_trans = cfg.wheel_sigma_per_sqrt_m * math.sqrt(travelled) + 0.02 * travelled
        s_rot = math.radians(0.5) + cfg.gyro_scale_sigma * abs(dyaw)
        r2 = float(p_now @ p_now)
        cov = R @ o.cov_base @ R.T + (s_trans ** 2 + s_rot ** 2 * r2) * np.eye(2)
        return LandmarkObservation(o.number, o.landmark_xy, p_now, cov, o.score)

    def solve_global(self, obs: list[LandmarkObservation], yaw_prior: tuple[float, float] | None = None):
        """Pose from ≥ 2 signs (or 1 with a heading prior): initial guess, Gauss–Newton, χ² check.

        Returns (pose[3], cov[3x3], numbers used) or None when they disagree. With ≥ 4 signs a
        single misread one is dropped (leave-one-out) rather than spoiling the fix.
        """
        sol = self._solve(obs, yaw_prior)
        if sol is not None or len(obs) < 4:
            return None if sol is None else sol[:3]
        best = None
        for k in range(len(obs)):
            s = self._solve(obs[:k] + obs[k + 1:], yaw_prior)
            if s is not None and (best is None or s[3] < best[3]):
                best = s
        return best[:3] if best is not None else None

    def _solve(self, obs, yaw_prior):
        if len(obs) == 1 and yaw_prior is None:
            return None
        x0 = self._initial_guess(obs, yaw_prior)
        if x0 is None:
            return None
        X = np.zeros(N)
        X[:3] = x0
        for _ in range(10):
            z, zhat, H, R = self._obs_model(obs, X)
            H3 = H[:, :3]
            W = np.linalg.inv(R)
            r = z - zhat
            A = H3.T @ W @ H3
            b = H3.T @ W @ r
            if yaw_prior is not None:
                A[2, 2] += 1.0 / yaw_prior[1]
                b[2] += wrap_angle(yaw_prior[0] - X[2]) / yaw_prior[1]
            try:
                dx = np.linalg.solve(A, b)
            except np.linalg.LinAlgError:
                return None
            X[:3] += dx
            X[2] = wrap_angle(X[2])
            if np.max(np.abs(dx)) < 1e-9:
                break
        z, zhat, H, R = self._obs_model(obs, X)
        H3 = H[:, :3]
        W = np.linalg.inv(R)
        r = z - zhat
        chi2 = float(r @ W @ r)
        A = H3.T @ W @ H3
        if yaw_prior is not None:
            A[2, 2] += 1.0 / yaw_prior[1]
            chi2 += wrap_angle(yaw_prior[0] - X[2]) ** 2 / yaw_prior[1]
        dof = 2 * len(obs) - 3 + (1 if yaw_prior is not None else 0)
        if dof > 0 and chi2 > chi2_99(dof):
            return None
        try:
            cov = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(cov)) or np.any(np.linalg.eigvalsh(cov) <= 0):
            return None
        return X[:3].copy(), 0.5 * (cov + cov.T), [o.number for o in obs], chi2

    @staticmethod
    def _initial_guess(obs, yaw_prior):
        L = np.array([o.landmark_xy for o in obs])
        B = np.array([o.p_base for o in obs])
        if len(obs) >= 2:
            # Closed-form 2-D rigid registration of base_link points onto map points.
            Lc, Bc = L.mean(axis=0), B.mean(axis=0)
            M = (B - Bc).T @ (L - Lc)
            yaw = math.atan2(M[0, 1] - M[1, 0], M[0, 0] + M[1, 1])
            if len(obs) >= 3:
                try:
                    # Paper eq. 5–8 and a bearing heading, through GEOMETRY, when it agrees.
                    from backend.localization.trilateration import trilaterate
                    from backend.localization.heading import heading_from_bearings
                    fix = trilaterate(L, np.hypot(B[:, 0], B[:, 1]))
                    yaw_b, _ = heading_from_bearings(fix.xy, L, np.arctan2(B[:, 1], B[:, 0]))
                    return np.array([fix.xy[0], fix.xy[1], yaw_b])
                except Exception:  # noqa: BLE001 — collinear signs etc.: the registration still holds
                    pass
            p = Lc - _rot(yaw) @ Bc
            return np.array([p[0], p[1], yaw])
        yaw = yaw_prior[0]
        p = L[0] - _rot(yaw) @ B[0]
        return np.array([p[0], p[1], yaw])

    def _initialise(self, t: float, pose, cov3) -> None:
        """A new pose; the wheel scales learned so far are the robot's, so they are kept."""
        c = self.core
        scales, scales_P = c.X[5:7].copy(), c.P[5:7, 5:7].copy()
        if not c.localized and not c.scales_known:
            scales = np.zeros(2)
            scales_P = np.eye(2) * self.config.wheel_scale_sigma0 ** 2
        c.X = np.zeros(N)
        c.X[:3] = pose
        c.X[5:7] = scales
        c.P = np.zeros((N, N))
        c.P[:3, :3] = cov3
        c.P[3, 3] = 1.0
        c.P[4, 4] = self.config.gyro_drift_sigma0 ** 2
        c.P[5:7, 5:7] = scales_P
        c.localized = True
        c.scales_known = True
        c.motion_t = t if c.odom_t is None else max(t, c.odom_t)
        c.outage_covered = 0.0
        c.gyro_ready = False
        c.candidates = []
        c.t = t if c.t is None else max(c.t, t)
        self._init_gyro_offset()

    def _consider_relocalization(self, m, obs) -> None:
        """Kidnapped robot: K consecutive gated-out fixes that agree with each other re-initialise."""
        c, cfg = self.core, self.config
        yaw_prior = (float(c.X[2]), float(c.P[2, 2]) + np.deg2rad(2.0) ** 2) if len(obs) == 1 else None
        sol = self.solve_global(obs, yaw_prior)
        if sol is None:
            return
        pose, cov, _ = sol
        c.candidates = c.candidates + [_Candidate(m.t, pose, cov, c.odom.copy(), c.path)]
        if len(c.candidates) < cfg.relocalize_after:
            return
        c.candidates = c.candidates[-cfg.relocalize_after:]
        now = [self._carry(cd) for cd in c.candidates]
        ref_pose, ref_cov = now[-1]
        agree = True
        for pose_i, cov_i in now[:-1]:
            e = pose_i - ref_pose
            e[2] = wrap_angle(e[2])
            S = cov_i + ref_cov
            d2 = float(e @ np.linalg.solve(S, e))
            if d2 > chi2_99(3):
                agree = False
                break
        if not agree:
            c.candidates = c.candidates[1:]
            return
        was_tentative = c.tentative is not None
        self._initialise(c.t, ref_pose, ref_cov)
        c.tentative = None
        c.last_accept["relocalization"] = m.t
        self._event(m.t, "set_pose_rejected" if was_tentative else "relocalized",
                    x=float(ref_pose[0]), y=float(ref_pose[1]), yaw=float(ref_pose[2]))
        if self._live:
            self.fixes.append({"t": m.t, "source": "relocalization", "x": float(ref_pose[0]), "y": float(ref_pose[1])})

    def _carry(self, cd: _Candidate):
        """A candidate pose carried to now by the odometry since, with the odometry's growth of doubt."""
        c, cfg = self.core, self.config
        o0 = cd.odom
        d = c.odom[:2] - o0[:2]
        rel = _rot(-o0[2]) @ d
        dyaw = wrap_angle(c.odom[2] - o0[2])
        pose = np.array([*(cd.pose[:2] + _rot(cd.pose[2]) @ rel), wrap_angle(cd.pose[2] + dyaw)])
        travelled = max(0.0, c.path - cd.path)
        k2 = cfg.wheel_sigma_per_sqrt_m ** 2 * travelled
        rel_norm = float(np.hypot(*rel))
        cov = cd.cov.copy()
        cov[2, 2] += 2 * k2 / cfg.wheel_base ** 2
        cov[:2, :2] += (k2 + cov[2, 2] * rel_norm ** 2) * np.eye(2)
        return pose, cov

    # ------------------------------------------------------------------ staff set pose
    def _set_pose(self, m: SetPose) -> bool:
        c = self.core
        fallback = c.copy() if c.localized else None
        if fallback is not None:
            fallback.tentative = None
        self._initialise(m.t, np.array([m.x, m.y, m.yaw]), m.cov)
        self.core.tentative = {"t": m.t, "confirms": 0, "rejects": 0, "fallback": fallback,
                               "pose": [m.x, m.y, m.yaw]}
        self.core.last_accept["set_pose"] = m.t
        if self._live:
            self.accepted["set_pose"] += 1
        self._event(m.t, "set_pose", x=m.x, y=m.y, yaw=m.yaw)
        return True

    def _confirm(self, m) -> None:
        tv = self.core.tentative
        if tv is None:
            return
        tv["confirms"] += 1
        if tv["confirms"] >= self.config.confirm_after:
            self.core.tentative = None
            self._event(m.t, "set_pose_confirmed", x=float(self.core.X[0]), y=float(self.core.X[1]))

    def check_set_pose_rejection(self) -> None:
        """Called after each fix: a set pose that K fixes contradicted (and no relocalization) rolls back."""
        tv = self.core.tentative
        if tv is None or tv.get("rejects", 0) < self.config.relocalize_after:
            return
        fb = tv.get("fallback")
        t = self.core.t
        if fb is not None:
            fb.t = t
            self.core = fb
        else:
            self.core.localized = False
        self.core.tentative = None
        self._event(t, "set_pose_rejected", rolled_back=fb is not None)
