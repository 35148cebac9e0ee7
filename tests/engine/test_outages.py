"""Device outages on a closed-form world: the wheels (and the gyro) go silent while the robot
drives on, then the encoders' cumulative ticks come back as one increment spanning the gap.

The truth is an exact circle (or a stop followed by a circle), evaluated in closed form, not by
the integrator the estimator uses. Gyro readings are stamped between the wheel stamps, as the
real drivers' are. The reference for every outage run is the same stream with the wheels
reporting throughout: after the outage the estimate must come back to it, with the heading
turned once (not once by the gyro and again by the increment).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from backend.localization.estimator import DEGRADED, PRECISE, TRACKING, Estimator, EstimatorConfig
from backend.localization.measurements import (
    GyroHeading, LandmarkFix, LandmarkObservation, MultiLandmarkFix, OdometryIncrement, TagFix,
)
from engine_synthetic import SIGNS, WHEEL_BASE, rot

DT = 0.02                    # wheel increments at 50 Hz
GYRO_LAG = 0.011             # gyro stamps fall between wheel stamps
GYRO_OFFSET = 0.7            # the gyro's unknown zero (rad)
GYRO_SIGMA = math.radians(0.15)
READER = np.array([0.15, 0.0])


class Circle:
    """Constant speed v and turn rate w from `start` (after `stop_until` s standing still)."""

    def __init__(self, v=0.3, w=0.35, start=(3.0, 2.5, 0.4), stop=None):
        self.v, self.w = v, w
        self.start = np.array(start, dtype=float)
        self.stop = stop            # (t0, t1): standing still in this window, then driving on

    def moving_time(self, t: float) -> float:
        """Seconds of driving done by time t."""
        if self.stop is None:
            return t
        a, b = self.stop
        return t if t <= a else (a if t <= b else t - (b - a))

    def pose(self, t: float) -> np.ndarray:
        s = self.moving_time(t)
        x0, y0, th0 = self.start
        th = th0 + self.w * s
        if abs(self.w) < 1e-12:
            return np.array([x0 + self.v * s * math.cos(th0), y0 + self.v * s * math.sin(th0), th0])
        r = self.v / self.w
        return np.array([x0 + r * (math.sin(th) - math.sin(th0)), y0 - r * (math.cos(th) - math.cos(th0)), th])

    def wheel_travel(self, t0: float, t1: float) -> tuple[float, float]:
        s = self.moving_time(t1) - self.moving_time(t0)
        return (self.v - 0.5 * WHEEL_BASE * self.w) * s, (self.v + 0.5 * WHEEL_BASE * self.w) * s


def wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


class Feed:
    """Builds the time-ordered measurement stream; an outage holds back the wheel increments."""

    def __init__(self, world: Circle, seed: int, slip=0.01):
        self.world = world
        self.rng = np.random.default_rng(seed)
        self.slip = slip

    def gyro(self, t):
        return GyroHeading(t, wrap(self.world.pose(t)[2] + GYRO_OFFSET + self.rng.normal(0, GYRO_SIGMA)),
                           GYRO_SIGMA ** 2)

    def signs(self, t, max_signs=3):
        p = self.world.pose(t)
        out = []
        for n, L in SIGNS.items():
            z = rot(p[2]).T @ (L - p[:2])
            r = float(np.hypot(*z))
            if r < 0.5 or r > 4.5:
                continue
            sr, sb = 0.004 + 0.003 * r * r, math.radians(0.3) * r
            Rb = rot(math.atan2(z[1], z[0]))
            cov = Rb @ np.diag([sr ** 2, sb ** 2]) @ Rb.T
            out.append(LandmarkObservation(n, L, self.rng.multivariate_normal(z, cov), cov))
        out.sort(key=lambda o: o.range)
        out = out[:max_signs]
        if not out:
            return None
        return LandmarkFix(t, out[0]) if len(out) == 1 else MultiLandmarkFix(t, tuple(out))

    def tag(self, t, sigma=0.006):
        p = self.world.pose(t)
        xy = p[:2] + rot(p[2]) @ READER + self.rng.normal(0, sigma, 2)
        return TagFix(t, "middle", "04a1b2c3", xy, READER, np.eye(2) * sigma ** 2)

    def stream(self, seconds, outage=None, gyro_outage=None, fixes_every=1.0, extra=()):
        """Measurements in arrival order. `outage=(a, b)`: no increments between a and b; the
        first one after b spans it. `gyro_outage`: no gyro readings in that window. `extra`:
        (t, kind) fixes to add ('sign' or 'tag')."""
        items = []
        steps = int(round(seconds / DT))
        last_inc_t = 0.0
        held = np.zeros(2)        # travel the encoders counted while silent (cumulative ticks)
        fix_times = set(round(k * fixes_every, 6) for k in range(1, int(seconds / fixes_every) + 1)) if fixes_every else set()
        pending_fix = sorted((float(t), kind) for t, kind in extra)
        for k in range(1, steps + 1):
            t = k * DT
            # Noise drawn every step whether reported or not: a stream with the outage and one
            # without it see the same wheel totals, gyro readings and fixes.
            dl, dr = self.world.wheel_travel(t - DT, t)
            held += (dl + self.rng.normal(0, self.slip * math.sqrt(abs(dl))),
                     dr + self.rng.normal(0, self.slip * math.sqrt(abs(dr))))
            if not (outage and outage[0] < t < outage[1]):
                items.append(OdometryIncrement(t, last_inc_t, float(held[0]), float(held[1])))
                held[:] = 0.0
                last_inc_t = t
            tg = t + GYRO_LAG
            g = self.gyro(tg)
            if not (gyro_outage and gyro_outage[0] < tg < gyro_outage[1]):
                items.append(g)
            if round(t, 6) in fix_times:
                f = self.signs(t + 0.005)
                if f is not None and not (outage and outage[0] < t < outage[1]):
                    items.append(f)
            while pending_fix and pending_fix[0][0] <= t + DT / 2:
                tf, kind = pending_fix.pop(0)
                f = self.signs(tf) if kind == "sign" else self.tag(tf)
                if f is not None:
                    items.append(f)
        return items


def start_estimator(world: Circle) -> Estimator:
    """Localized at the truth with an honest few-cm / 1° doubt (as after a global start)."""
    est = Estimator(EstimatorConfig(wheel_base=WHEEL_BASE))
    p0 = world.pose(0.0)
    est.process(GyroHeading(0.0, wrap(p0[2] + GYRO_OFFSET), GYRO_SIGMA ** 2))
    obs = Feed(world, 999).signs(0.0, max_signs=4)
    assert isinstance(obs, MultiLandmarkFix) and len(obs.observations) >= 3
    assert est.process(obs)
    return est


def run(items, world):
    est = start_estimator(world)
    trace = []
    for m in items:
        est.process(m)
        p = est.pose()
        if p is not None:
            trace.append(p)
    return est, trace


def errors(pose: dict, world: Circle):
    truth = world.pose(pose["t"])
    return math.hypot(pose["x"] - truth[0], pose["y"] - truth[1]), abs(wrap(pose["yaw"] - truth[2]))


def nees(pose: dict, world: Circle) -> float:
    truth = world.pose(pose["t"])
    e = np.array([pose["x"] - truth[0], pose["y"] - truth[1], wrap(pose["yaw"] - truth[2])])
    P = np.array(pose["cov"]).reshape(3, 3)
    return float(e @ np.linalg.solve(P, e))


def resumed_pose(trace, after):
    """The first pose published once the spanning increment is in (odometry among the sources)."""
    for p in trace:
        if p["t"] >= after and p["mode"] != DEGRADED and "odometry" in p["sources"]:
            return p
    raise AssertionError("the wheels never came back in the estimate")


def assert_came_back(world, items, outage, reference_items, yaw_tol=math.radians(1.0), pos_tol=0.03,
                     ref_pos_tol=0.015, fed_during=True):
    """The estimate after the spanning increment: on the closed-form circle (within the tolerance
    and the 99 % ellipse), as the stream that never lost its wheels, and as sure as it, not more."""
    est, trace = run(items, world)
    _, ref_trace = run(reference_items, world)
    during = [p for p in trace if outage[0] + 0.9 < p["t"] < outage[1] - 0.05]
    if fed_during:
        assert during and all(p["mode"] == DEGRADED for p in during), "the outage was not shown"
    back = resumed_pose(trace, outage[1])
    pos_err, yaw_err = errors(back, world)
    assert yaw_err < yaw_tol, f"heading off by {math.degrees(yaw_err):.2f} deg after the outage"
    assert pos_err < pos_tol, f"position off by {pos_err:.3f} m after the outage"
    assert nees(back, world) < 11.34                                 # χ²₃ 99 %
    # The same wheel totals, gyro readings and fixes, with the wheels reporting throughout.
    ref_back = min(ref_trace, key=lambda p: abs(p["t"] - back["t"]))
    # Between gyro fusions (10 Hz) both headings wander by the wheels' slip: compared within that.
    sigma = math.sqrt(back["cov"][8] + ref_back["cov"][8])
    assert abs(wrap(back["yaw"] - ref_back["yaw"])) < 3 * sigma, (back["yaw"], ref_back["yaw"], sigma)
    assert math.hypot(back["x"] - ref_back["x"], back["y"] - ref_back["y"]) < ref_pos_tol
    # The outage's unknown motion leaves P once the ticks have measured it, yet P stays no
    # smaller than that of the stream that never lost its wheels.
    if during:
        peak = max(p["cov"][0] + p["cov"][4] for p in during)
        assert back["cov"][0] + back["cov"][4] < 0.1 * peak
    assert back["cov"][8] >= 0.5 * ref_back["cov"][8]
    assert back["cov"][0] + back["cov"][4] >= 0.5 * (ref_back["cov"][0] + ref_back["cov"][4])
    # Carrying on: a couple of seconds later still on the circle and consistent.
    final = trace[-1]
    pos_err, yaw_err = errors(final, world)
    assert pos_err < pos_tol and yaw_err < yaw_tol and nees(final, world) < 11.34, (pos_err, math.degrees(yaw_err))
    return est, back


OUTAGES = [(3.0, 4.0), (3.0, 4.6), (2.5, 4.5)]


@pytest.mark.parametrize("outage", OUTAGES, ids=lambda o: f"{o[1] - o[0]:.1f}s")
def test_wheel_outage_with_the_gyro_reading_turns_the_heading_once(outage):
    world = Circle()
    feed = Feed(world, 1)
    items = feed.stream(7.0, outage=outage, fixes_every=None)
    reference = Feed(world, 1).stream(7.0, fixes_every=None)
    est, _ = assert_came_back(world, items, outage, reference)
    assert est.accepted["odometry_outage_replayed"] == 1
    assert any(e["event"] == "odometry_resumed" for e in est.events)


@pytest.mark.parametrize("kind", ["sign", "tag"])
def test_wheel_outage_with_a_fix_during_it(kind):
    outage = (3.0, 4.6)
    world = Circle()
    t_fix = 3.9
    items = Feed(world, 2).stream(7.0, outage=outage, fixes_every=None, extra=[(t_fix, kind)])
    reference = Feed(world, 2).stream(7.0, fixes_every=None, extra=[(t_fix, kind)])
    est, back = assert_came_back(world, items, outage, reference)
    source = "rfid" if kind == "tag" else "landmark"
    assert any(f["source"].startswith(source) and abs(f["t"] - t_fix) < 1e-9 for f in est.fixes)


def test_wheel_and_gyro_both_silent_then_back():
    """Nothing reports the turn during the gap: the increment's own differential turn is all there
    is, and it must be applied once."""
    outage = (3.0, 4.5)
    world = Circle()
    items = Feed(world, 3).stream(7.0, outage=outage, gyro_outage=(2.99, 4.5), fixes_every=None)
    reference = Feed(world, 3).stream(7.0, gyro_outage=(2.99, 4.5), fixes_every=None)
    # Wheels alone over 1.5 s: σ_yaw ≈ 1.4° from slip, so the truth bound is that, not the gyro's.
    # Nothing at all arrives during the gap here, so this feed publishes nothing then.
    assert_came_back(world, items, outage, reference, yaw_tol=math.radians(4.0), pos_tol=0.04, fed_during=False)


def test_robot_standing_still_then_turning_during_the_outage():
    """The motion is not uniform over the gap: still for the first second, then the circle. The
    gyro says when the turn happened, so the sign read while standing still must agree with the
    replayed pose (it is not gated out) and the heading after the gap is right."""
    outage = (3.0, 5.0)
    world = Circle(stop=(3.0, 4.0))
    items = Feed(world, 4).stream(8.0, outage=outage, fixes_every=None, extra=[(3.6, "sign")])
    reference = Feed(world, 4).stream(8.0, fixes_every=None, extra=[(3.6, "sign")])
    # The ticks cannot say the first second was the still one: the end is off by a few cm,
    # within the covariance the filter gives it (the NEES checks), not hidden.
    est, _ = assert_came_back(world, items, outage, reference, pos_tol=0.05, ref_pos_tol=0.04)
    fix = [f for f in est.fixes if abs(f["t"] - 3.6) < 1e-9]
    assert fix, "the sign read during the outage was not used"
    assert est.rejected.get(("landmark", "gate"), 0) + est.rejected.get(("landmarks", "gate"), 0) == 0


def test_outage_longer_than_the_late_fix_history_is_still_replayed():
    outage = (2.0, 6.0)          # 4 s: beyond history_s = 3 s
    world = Circle(v=0.25, w=0.2)
    items = Feed(world, 5).stream(9.0, outage=outage, fixes_every=None)
    reference = Feed(world, 5).stream(9.0, fixes_every=None)
    est, _ = assert_came_back(world, items, outage, reference, pos_tol=0.03)
    assert est.accepted["odometry_outage_replayed"] == 1


def test_in_span_readings_give_the_in_order_estimate():
    """Without an outage the gyro stamps fall between wheel stamps too: the increment that
    arrives after them must give the estimate of a stream where it had been split at their
    stamps (the replay is exact, not a second approximation)."""
    world = Circle()
    items = Feed(world, 6).stream(2.0, fixes_every=0.5)
    est, trace = run(items, world)
    pos_err, yaw_err = errors(trace[-1], world)
    assert pos_err < 0.02 and yaw_err < math.radians(0.5)
    assert est.accepted["odometry_outage_replayed"] == 0
    # Deterministic: the same stream twice gives the same pose to the bit.
    est2, trace2 = run(items, world)
    assert trace2[-1] == trace[-1]


# Derandomized: the same 12 cases every run, so a statistical bound cannot make it flaky.
@settings(max_examples=12, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), start=st.floats(2.0, 3.5), length=st.floats(0.9, 2.5),
       w=st.floats(-0.6, 0.6), fix=st.sampled_from([None, "sign", "tag"]), gyro=st.booleans())
def test_any_outage_comes_back_to_the_truth(seed, start, length, w, fix, gyro):
    world = Circle(v=0.3, w=w)
    outage = (start, start + length)
    extra = [(start + 0.6 * length, fix)] if fix else []
    gyro_outage = None if gyro else (start - 0.01, start + length)
    items = Feed(world, seed).stream(start + length + 1.5, outage=outage, gyro_outage=gyro_outage,
                                     fixes_every=None, extra=extra)
    est, trace = run(items, world)
    back = resumed_pose(trace, outage[1])
    pos_err, yaw_err = errors(back, world)
    # With the gyro the heading is the gyro's; without it, only as good as the wheels' slip over
    # the gap, which the filter's own σ must then admit.
    bound = math.radians(1.0) if gyro else 4.0 * math.sqrt(back["cov"][8])
    assert yaw_err < bound, (math.degrees(yaw_err), math.degrees(bound))
    assert pos_err < 0.04
    assert nees(back, world) < 16.27          # χ²₃ 99.9 %: one of twelve random cases
    assert est.pose()["mode"] in (TRACKING, PRECISE)


def _localizer_on_a_circle(w: float):
    """A pipeline Localizer (no map) started on a known pose of a 0.3 m/s circle of turn rate `w`:
    (localizer, the circle, wheel ticks per metre)."""
    from backend.pipeline import Localizer
    from drivers.events import GyroYaw

    robot = {"wheel_radius": 0.05, "wheel_base": WHEEL_BASE, "ticks_per_rev": 4096,
             "rfid_readers": {"middle": [0.15, 0.0]},
             "head": {"base_to_pan": [0.0, 0.0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]}}
    world = Circle(v=0.3, w=w)
    loc = Localizer(robot, {"name": "m", "tables": [], "tags": []})
    p0 = world.pose(0.0)
    loc.handle(GyroYaw(0.0, wrap(p0[2] + GYRO_OFFSET)))
    loc.set_pose(0.0, float(p0[0]), float(p0[1]), float(p0[2]), np.diag([1e-4, 1e-4, 1e-4]))
    return loc, world, 4096 / (2 * math.pi * 0.05)


def test_localizer_keeps_the_ticks_of_a_long_outage_and_still_catches_an_encoder_reset():
    """Through the Localizer (device events): after 7 s without wheel frames the cumulative ticks
    carry 2.1 m — more than the old fixed 2 m 'reset' bound — and that is motion the robot could
    have driven, so it is replayed, not dropped. A jump no robot could drive is still a reset."""
    from drivers.events import GyroYaw, WheelTicks

    loc, world, ticks_per_m = _localizer_on_a_circle(w=0.15)
    outage = (2.0, 9.0)
    for k in range(0, 551):
        t = k * DT
        if not (outage[0] < t < outage[1]):
            dl, dr = world.wheel_travel(0.0, t)
            loc.handle(WheelTicks(t, int(round(dl * ticks_per_m)), int(round(dr * ticks_per_m))))
        loc.handle(GyroYaw(t + GYRO_LAG, wrap(world.pose(t + GYRO_LAG)[2] + GYRO_OFFSET)))
    est = loc.estimator
    assert loc.counters["faults"] == 0
    assert est.accepted["odometry_outage_replayed"] == 1
    pose = est.pose()
    pos_err, yaw_err = errors(pose, world)
    assert pos_err < 0.03 and yaw_err < math.radians(0.5), (pos_err, math.degrees(yaw_err))
    # An encoder reset (counts back to zero) is still no motion.
    loc.handle(WheelTicks(11.02, 0, 0))
    assert loc.counters["faults"] == 1
    assert math.hypot(est.pose()["x"] - pose["x"], est.pose()["y"] - pose["y"]) < 1e-3


def test_every_device_silent_degrades_the_pose_at_now_without_touching_the_state():
    """No measurement at all (the USB hub gone): the estimator's time stands still, so the pose
    asked for at the sensors' `now` must say DEGRADED with the reach of the robot since, and
    hold the truth; the state itself is untouched and the wheels' return replays as usual."""
    world = Circle()
    items = Feed(world, 7).stream(2.0, fixes_every=None)
    est, trace = run(items, world)
    last = est.pose()
    t_last = last["t"]
    assert last["mode"] == TRACKING
    assert est.pose(now=t_last + 0.5) == last          # within the stale time: nothing to say yet
    silent = est.pose(now=t_last + 2.0)
    assert silent["mode"] == DEGRADED and silent["t"] == t_last + 2.0
    assert "unknown_motion" in silent["sources"] and "odometry" not in silent["sources"]
    assert silent["cov"][0] > 10 * last["cov"][0]
    assert nees(silent, world) < 11.34                 # the robot drove on 0.6 m: still inside
    assert math.sqrt(silent["cov"][0]) <= 0.5 * 2.0 + math.sqrt(last["cov"][0])   # bounded by v_max·T/2
    assert est.pose() == last                          # asking changed nothing
    # Devices back: the increment spanning the silence and the gyro after it.
    t_back = round(t_last + 2.0, 6)
    dl, dr = world.wheel_travel(2.0, t_back)
    est.process(OdometryIncrement(t_back, 2.0, dl, dr))
    est.process(Feed(world, 8).gyro(t_back + GYRO_LAG))
    back = est.pose(now=t_back + GYRO_LAG)
    assert back["mode"] == TRACKING
    pos_err, _ = errors(back, world)
    assert pos_err < 0.03


@pytest.mark.parametrize("step", [0.5, 5.0], ids=["within-history", "beyond-history"])
def test_host_clock_set_back_mid_run_keeps_every_device_on_one_timeline(step):
    """An NTP step sets the host clock back while the robot drives: every device's stamps jump
    back by `step`. The wheel ticks must not be dropped as out of order until the clock catches
    up (5 s of dead reckoning lost), nor gyro readings inserted into the past as if late."""
    from drivers.events import GyroYaw, WheelTicks

    loc, world, ticks_per_m = _localizer_on_a_circle(w=0.3)
    t_step = 3.0
    for k in range(0, 301):
        t = k * DT                       # true time
        stamp = t if t < t_step else t - step
        dl, dr = world.wheel_travel(0.0, t)
        loc.handle(WheelTicks(stamp, int(round(dl * ticks_per_m)), int(round(dr * ticks_per_m))))
        tg = t + GYRO_LAG
        loc.handle(GyroYaw(tg if tg < t_step else tg - step, wrap(world.pose(tg)[2] + GYRO_OFFSET)))
    est = loc.estimator
    assert loc.counters["clock_steps"] == 2                  # seen once by each device
    assert any("clock stepped back" in f["message"] for f in loc.faults)
    pose = est.pose()
    assert pose["mode"] == TRACKING and "odometry" in pose["sources"]
    assert abs(pose["t"] - (6.0 + GYRO_LAG)) < 0.05          # the timeline went on, not back
    truth = world.pose(6.0 + GYRO_LAG)
    assert math.hypot(pose["x"] - truth[0], pose["y"] - truth[1]) < 0.03
    assert abs(wrap(pose["yaw"] - truth[2])) < math.radians(0.5)
    assert est.rejected.get(("odometry", "out_of_order"), 0) == 0 and est.rejected.get(("gyro", "too_late"), 0) == 0


def test_outage_beyond_the_replay_bound_keeps_memory_bounded_and_the_covariance_honest():
    """25 s without wheels (beyond `outage_replay_s`): the history stops growing at the bound, the
    spanning increment cannot be replayed and is applied on the grown covariance (σ of metres,
    the robot's reach), which must still hold the truth; the gyro after it gives the heading."""
    world = Circle(v=0.2, w=0.05)
    outage = (2.0, 27.0)
    items = Feed(world, 9).stream(29.0, outage=outage, fixes_every=None)
    est = start_estimator(world)
    longest = 0
    for m in items:
        est.process(m)
        longest = max(longest, len(est._history))
    cfg = est.config
    # Entries per second of history: ~100 (wheels and gyro at 50 Hz each) over the replay bound.
    assert longest <= (cfg.outage_replay_s + 1.0) * 2.0 / DT
    assert est.accepted["odometry_outage_replayed"] == 0
    pose = est.pose()
    assert pose["mode"] == TRACKING
    assert nees(pose, world) < 11.34
    assert errors(pose, world)[1] < math.radians(1.0)


@pytest.mark.parametrize("gyro", [True, False], ids=["gyro", "no-gyro"])
@pytest.mark.parametrize("delay", [0.3, 1.0], ids=["before-wheels-back", "after-wheels-back"])
def test_a_late_fix_inside_an_outage_gives_the_in_order_estimate(delay, gyro):
    """Vision is late (a sign read at 4.0 s, during a 3.0–4.6 s wheel outage, handed over `delay`
    s later — before or after the wheels are back): the estimate must be the one the in-order
    stream gives, timing doubt included — a late fix is not trusted more than a timely one."""
    outage = (3.0, 4.6)
    world = Circle()
    t_fix = 4.0
    kw = dict(outage=outage, fixes_every=None, extra=[(t_fix, "sign")])
    if not gyro:
        kw["gyro_outage"] = (2.99, 4.6)
    items = Feed(world, 10).stream(6.0, **kw)
    fix = next(m for m in items if isinstance(m, (LandmarkFix, MultiLandmarkFix)))
    late = [m for m in items if m is not fix]
    at = next(i for i, m in enumerate(late) if m.t > t_fix + delay)
    late.insert(at, fix)
    in_order, _ = run(items, world)
    delayed, _ = run(late, world)
    a, b = in_order.pose(), delayed.pose()
    assert np.allclose([a["x"], a["y"], a["yaw"]], [b["x"], b["y"], b["yaw"]], atol=1e-9)
    assert np.allclose(a["cov"], b["cov"], atol=1e-12)
    assert any(abs(f["t"] - t_fix) < 1e-9 for f in delayed.fixes)


def test_gyro_silent_while_the_wheels_drive_then_back():
    """The other way round: the gyro is out for 2 s, the wheels carry the heading alone (its
    variance grows with their slip), and the gyro's first reading after the gap — an absolute,
    integrated heading — pulls it back without any turn counted twice."""
    world = Circle()
    gap = (3.0, 5.0)
    items = Feed(world, 11).stream(7.0, gyro_outage=gap, fixes_every=None)
    est, trace = run(items, world)
    before = [p for p in trace if p["t"] < gap[0]][-1]
    end_of_gap = [p for p in trace if p["t"] < gap[1]][-1]
    after = [p for p in trace if p["t"] > gap[1] + 0.05][0]
    assert end_of_gap["mode"] == TRACKING                      # wheels kept predicting
    assert end_of_gap["cov"][8] > 2 * before["cov"][8]
    assert nees(end_of_gap, world) < 11.34
    assert after["cov"][8] < 0.5 * end_of_gap["cov"][8]
    assert errors(after, world)[1] < math.radians(1.0) and nees(after, world) < 11.34
    assert est.accepted["odometry_outage_replayed"] == 0
