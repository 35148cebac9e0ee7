"""The estimator on synthetic measurement streams with known truth (no images)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from backend.localization.estimator import LOST, PRECISE, TRACKING, Estimator, EstimatorConfig
from backend.localization.measurements import (
    BearingHeading, GyroHeading, LandmarkFix, LandmarkObservation, MultiLandmarkFix, OdometryIncrement,
    SetPose, TagFix,
)
from engine_synthetic import SIGNS, WHEEL_BASE, SyntheticRun, nees_xy, rot, run_stream


def make() -> Estimator:
    return Estimator(EstimatorConfig(wheel_base=WHEEL_BASE))


def position_error(run: SyntheticRun, pose: dict) -> float:
    return float(math.hypot(pose["x"] - run.pose[0], pose["y"] - run.pose[1]))


def test_lost_until_three_signs_then_global_start():
    est = make()
    run = SyntheticRun(1)
    est.process(run.step())
    obs = run.observations()
    assert len(obs) >= 3
    est.process(MultiLandmarkFix(run.t, tuple(obs[:2])))
    assert est.mode == LOST and est.pose() is None
    assert est.rejected[("landmarks", "lost")] == 1
    est.process(MultiLandmarkFix(run.t, tuple(obs[:3])))
    assert est.mode == TRACKING
    pose = est.pose()
    assert position_error(run, pose) < 0.1
    assert "trilateration" in pose["sources"]
    assert any(e["event"] == "global_start" for e in est.events)


def test_covariance_is_consistent_over_many_runs():
    """The 95 % ellipse holds the truth 90–98 % of the time (pooled over 16 independent runs)."""
    inside, nees = [], []
    for seed in range(16):
        est = make()
        run = SyntheticRun(1000 + seed, start=(4.0, 2.0, 0.3 + 0.2 * seed))
        pairs = run_stream(est, run, 12.0)
        values = [nees_xy(t, p) for t, p in pairs[::10]]
        inside += [v < 5.991 for v in values]
        nees += values
    frac = float(np.mean(inside))
    assert 0.88 <= frac <= 0.99, frac
    assert 1.0 <= float(np.mean(nees)) <= 3.0     # 2-D NEES averages 2 when honest


def test_overconfident_measurements_are_gated_with_reason():
    est = make()
    run = SyntheticRun(2)
    run_stream(est, run, 3.0)
    assert est.mode == TRACKING
    before = est.pose()
    # A sign misread as another table: its point lands 3 m away from where the map says.
    obs = run.observations()[0]
    wrong = LandmarkObservation(obs.number, obs.landmark_xy + np.array([3.0, 0.0]), obs.p_base, obs.cov_base)
    assert est.process(LandmarkFix(run.t, wrong)) is False
    after = est.pose()
    assert after["x"] == pytest.approx(before["x"]) and after["y"] == pytest.approx(before["y"])
    assert est.rejected[("landmark", "gate")] >= 1
    reasons = [r for r in est.recent_rejections if r["kind"] == "landmark"]
    assert reasons and "d2=" in reasons[-1]["detail"]
    diag = est.diagnostics()
    assert diag["rejected"]["landmark:gate"] >= 1


def test_late_fix_applied_at_capture_time_matches_timely_fix():
    def feed(late: bool):
        est = make()
        run = SyntheticRun(3)
        run_stream(est, run, 2.0)
        held = None
        for k in range(40):
            est.process(run.step())
            est.process(run.gyro())
            if k == 5:
                held = run.fix()
                assert held is not None
                if not late:
                    est.process(held)
        if late:
            est.process(held)   # 0.7 s after it was captured
        return est.pose()

    timely, late = feed(False), feed(True)
    assert late["x"] == pytest.approx(timely["x"], abs=2e-3)
    assert late["y"] == pytest.approx(timely["y"], abs=2e-3)
    assert np.allclose(late["cov"], timely["cov"], atol=1e-6, rtol=0.05)


def test_fix_older_than_history_is_rejected_too_late():
    est = make()
    run = SyntheticRun(4)
    run_stream(est, run, 2.0)
    old = run.fix()
    run_stream(est, run, est.config.history_s + 1.0)
    assert est.process(old) is False
    assert est.rejected[(old.kind, "too_late")] == 1


def test_kidnapped_robot_relocalizes_from_agreeing_fixes():
    est = make()
    run = SyntheticRun(5)
    run_stream(est, run, 5.0)
    assert position_error(run, est.pose()) < 0.1
    # Lifted and put down 2 m away (wheels and gyro notice nothing but the turn).
    run.pose = run.pose + np.array([-2.0, 1.5, 0.0])
    pairs = run_stream(est, run, 5.0)
    assert any(e["event"] == "relocalized" for e in est.events)
    assert position_error(run, est.pose()) < 0.1
    assert est.rejected[("landmarks", "gate")] + est.rejected[("landmark", "gate")] >= est.config.relocalize_after
    assert pairs[-1][1]["mode"] == TRACKING


def test_set_pose_confirmed_by_next_fixes():
    est = make()
    run = SyntheticRun(6)
    est.process(run.step())
    est.process(run.gyro())
    est.process(SetPose(run.t, run.pose[0] + 0.1, run.pose[1] - 0.1, run.pose[2] + 0.05))
    assert est.mode == TRACKING and "set_pose" in est.pose()["sources"]
    assert est.diagnostics()["set_pose_pending"]
    run_stream(est, run, 3.0)
    assert any(e["event"] == "set_pose_confirmed" for e in est.events)
    assert not est.diagnostics()["set_pose_pending"]
    assert position_error(run, est.pose()) < 0.1


def test_wrong_set_pose_is_rejected_by_fixes():
    est = make()
    run = SyntheticRun(7)
    run_stream(est, run, 3.0)
    # Staff click the wrong spot, 2.5 m away, and claim to be sure of it.
    est.process(SetPose(run.t, run.pose[0] + 2.5, run.pose[1], run.pose[2],
                        np.diag([0.05 ** 2, 0.05 ** 2, 0.02 ** 2])))
    run_stream(est, run, 5.0)
    assert any(e["event"] == "set_pose_rejected" for e in est.events)
    assert not any(e["event"] == "set_pose_confirmed" for e in est.events)
    assert position_error(run, est.pose()) < 0.1


def test_gyro_offset_and_drift_are_estimated():
    est = make()
    run = SyntheticRun(8, gyro_offset=-2.4, gyro_drift=3e-4)
    run_stream(est, run, 40.0)
    b, var = est.gyro_offset
    true_b = run.gyro_offset + run.gyro_drift * run.t
    assert math.remainder(b - true_b, 2 * math.pi) == pytest.approx(0.0, abs=max(3 * math.sqrt(var), 2e-3))
    assert math.sqrt(var) < math.radians(1.0)


def test_heading_held_by_gyro_between_sparse_fixes():
    """With fixes only every 3 s, fusing the gyro at least halves the heading error of odometry alone."""
    def rms_yaw(use_gyro: bool) -> float:
        est = make()
        run = SyntheticRun(9)
        errs = []
        for k in range(1500):
            est.process(run.step())
            if use_gyro:
                est.process(run.gyro())
            if k % 150 == 0:
                f = run.fix()
                if f is not None:
                    est.process(f)
            p = est.pose()
            if p is not None:
                errs.append(math.remainder(p["yaw"] - run.pose[2], 2 * math.pi))
        return float(np.sqrt(np.mean(np.square(errs))))

    with_gyro, without = rms_yaw(True), rms_yaw(False)
    assert with_gyro < 0.5 * without, (with_gyro, without)
    assert with_gyro < math.radians(1.5)


def test_rfid_tags_make_it_precise():
    est = make()
    run = SyntheticRun(10)
    run_stream(est, run, 3.0)
    for _ in range(8):
        for _ in range(5):
            est.process(run.step(v=0.1, w=0.0))
            est.process(run.gyro())
        est.process(run.tag(0.004))
    pose = est.pose()
    assert pose["mode"] == PRECISE
    assert "rfid" in pose["sources"]
    assert position_error(run, pose) < 0.012
    # A tag read far from the estimate (wrong map entry) is gated, not believed.
    far = TagFix(run.t, "left", "deadbeef", run.pose[:2] + np.array([1.0, 0.0]), np.array([0.1, 0.05]))
    assert est.process(far) is False
    assert est.rejected[("rfid", "gate")] == 1
    # A tag 1e300 m away (a corrupt map entry): refused the same way, without numpy overflow warnings.
    import warnings
    absurd = TagFix(run.t, "left", "deadbeef", np.array([1e300, -1e300]), np.array([0.1, 0.05]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert est.process(absurd) is False
    assert est.rejected[("rfid", "gate")] == 2


def test_bearing_heading_corrects_yaw():
    est = make()
    run = SyntheticRun(11)
    est.process(run.step())
    est.process(SetPose(run.t, run.pose[0], run.pose[1], run.pose[2] + 0.1,
                        np.diag([0.01, 0.01, 0.2 ** 2])))
    est.process(BearingHeading(run.t, run.pose[2], 0.01 ** 2))
    assert abs(math.remainder(est.pose()["yaw"] - run.pose[2], 2 * math.pi)) < 0.02
    lost = make()
    assert lost.process(BearingHeading(0.0, 0.0, 0.01)) is False
    assert lost.rejected[("bearing_heading", "lost")] == 1


def test_bad_measurements_raise_clear_errors():
    with pytest.raises(ValueError, match="finite"):
        OdometryIncrement(1.0, 0.9, float("nan"), 0.0)
    with pytest.raises(ValueError, match="before it starts"):
        OdometryIncrement(0.5, 0.9, 0.0, 0.0)
    with pytest.raises(ValueError, match="positive definite"):
        LandmarkObservation(1, [0, 0], [1, 0], np.diag([1e-4, -1e-4]))
    with pytest.raises(ValueError, match="twice"):
        o = LandmarkObservation(1, [0, 0], [1, 0], np.eye(2) * 1e-4)
        MultiLandmarkFix(0.0, (o, o))
    with pytest.raises(ValueError, match="positive"):
        GyroHeading(0.0, 0.1, 0.0)


def test_misread_sign_is_dropped_at_global_start():
    est = make()
    run = SyntheticRun(12, start=(4.0, 4.0, 0.0), fov=math.pi)
    obs = run.observations()
    assert len(obs) >= 4
    bad = LandmarkObservation(obs[0].number, obs[0].landmark_xy + np.array([1.5, -1.0]), obs[0].p_base, obs[0].cov_base)
    est.process(MultiLandmarkFix(0.0, (bad, *obs[1:])))
    assert est.mode == TRACKING
    assert position_error(run, est.pose()) < 0.05
    start = [e for e in est.events if e["event"] == "global_start"][0]
    assert obs[0].number not in start["signs"]


def test_wheel_scale_errors_are_learned_and_odometry_stays_honest():
    """Wheels 1.5 % and −2 % off their nominal size: learned while signs are in view, then
    10 s of odometry alone stays inside its covariance."""
    est = make()
    run = SyntheticRun(13, wheel_scale=(0.015, -0.02), slip=0.005)
    run_stream(est, run, 40.0, fix_every=0.2)
    sl, sr = est.diagnostics()["wheel_scale_errors"]
    assert sr - sl == pytest.approx(-0.035, abs=0.006)
    assert 0.5 * (sl + sr) == pytest.approx(-0.0025, abs=0.01)
    nees = []
    for _ in range(500):
        est.process(run.step())
        est.process(run.gyro())
        nees.append(nees_xy(run.pose, est.pose()))
    assert np.mean(np.array(nees) < 5.991) > 0.9


def test_global_start_from_signs_seen_one_at_a_time():
    """One sign per view (a narrow camera sweeping): views of the last seconds are combined."""
    est = make()
    run = SyntheticRun(14, start=(4.0, 4.0, 0.0), fov=math.pi)
    t_start = None
    for k in range(300):
        # Turning in place; each 0.3 s the camera sees only the sign straight ahead.
        est.process(run.step(v=0.0, w=0.6))
        est.process(run.gyro())
        if k % 15 == 0:
            ahead = [o for o in run.observations() if abs(o.bearing) < math.radians(25)][:1]
            if ahead:
                est.process(LandmarkFix(run.t, ahead[0]))
        if t_start is None and est.mode != LOST:
            t_start = run.t
    assert t_start is not None and t_start < 6.0
    start = [e for e in est.events if e["event"] == "global_start"][0]
    assert start["views"] >= 3 and len(start["signs"]) >= 3
    assert position_error(run, est.pose()) < 0.1
    assert est.rejected[("landmark", "lost")] >= 2


def test_wheel_outage_grows_the_covariance_with_time_and_says_so():
    """Odometry silent while the robot drives on: the covariance must reach the truth (bounded by
    the robot's top speed), the mode degrade and 'odometry' leave the sources; when the wheels are
    back the pose tracks again."""
    est = make()
    run = SyntheticRun(21)
    run_stream(est, run, 4.0, max_signs=3)
    before = est.pose()
    assert before["mode"] == TRACKING and "odometry" in before["sources"]
    sig_before = math.sqrt(before["cov"][0])
    for _ in range(100):                  # 2 s: the wheels unplugged (increments lost), the gyro reading
        run.step()
        est.process(run.gyro())
    pose = est.pose()
    err = position_error(run, pose)
    assert err > 0.5                      # the robot really did move away from the frozen mean
    assert nees_xy(run.pose, pose) < 9.21, (err, pose["cov"][0])   # 99 % ellipse holds it
    # Bounded: no more than the robot's reach in 2 s (σ = v_max·T/2 = 0.5 m), not unbounded growth.
    assert sig_before < math.sqrt(pose["cov"][0]) <= 0.5 * 2.0 + sig_before
    assert pose["mode"] == "DEGRADED"
    assert "odometry" not in pose["sources"] and "unknown_motion" in pose["sources"]
    assert any(e["event"] == "odometry_stale" for e in est.events)
    # Wheels back: with signs in view, the filter returns to TRACKING and to the truth.
    run_stream(est, run, 3.0, max_signs=3)
    after = est.pose()
    assert after["mode"] == TRACKING and "odometry" in after["sources"]
    assert position_error(run, after) < 0.05


def test_wheel_increment_spanning_an_outage_brings_the_motion_and_the_turn_once():
    """Wheels silent 1.5 s (gyro still reading, deferred): the ticks counted meanwhile arrive as one
    increment, which carries the motion once and tracking resumes — the heading turned once, not
    once by the gyro readings of the gap and again by the increment (tests/engine/test_outages.py
    has the closed-form cases)."""
    est = make()
    run = SyntheticRun(22)
    run_stream(est, run, 3.0, max_signs=3)
    t_last = run.t
    dl = dr = 0.0
    for _ in range(75):
        inc = run.step()
        dl += inc.d_left
        dr += inc.d_right
        est.process(run.gyro())
    assert est.mode == "DEGRADED" and est.accepted["gyro_deferred"] > 0
    est.process(OdometryIncrement(run.t + 0.001, t_last, dl, dr))
    assert est.pose()["mode"] == TRACKING
    assert position_error(run, est.pose()) < 0.05
    # Heading within 3σ of what the filter claims (here b, the gyro zero, is known to ~1.4° only).
    assert abs(math.remainder(est.pose()["yaw"] - run.pose[2], 2 * math.pi)) < 3 * math.sqrt(est.pose()["cov"][8])
    assert est.accepted["odometry_outage_replayed"] == 1



def test_gyro_reset_reanchors_the_offset_instead_of_fighting_the_new_zero():
    from backend.localization.measurements import GyroZeroReset

    est = make()
    run = SyntheticRun(23)
    run_stream(est, run, 4.0, max_signs=3)
    assert abs(est.gyro_offset[0] - run.gyro_offset) < math.radians(2)
    var_before = est.gyro_offset[1]
    run.gyro_offset -= 2.0                       # the BNO055 came back from a reset with a new zero
    est.process(GyroZeroReset(run.t))
    assert est.gyro_offset[1] > 100 * var_before   # the old zero is forgotten, not trusted
    rejected_before = est.rejected[("gyro", "gate")]
    run_stream(est, run, 2.0, max_signs=3)
    assert est.rejected[("gyro", "gate")] == rejected_before      # new readings anchor, none gated
    assert abs(math.remainder(est.gyro_offset[0] - run.gyro_offset, 2 * math.pi)) < math.radians(2)
    assert abs(math.remainder(est.pose()["yaw"] - run.pose[2], 2 * math.pi)) < math.radians(2)
    assert any(e["event"] == "gyro_reanchored" for e in est.events)


def test_localizer_reanchors_on_the_bno055_fault_message():
    from drivers.events import DeviceFault, GyroYaw

    from backend.pipeline import Localizer
    from test_pipeline import MAP, ROBOT

    loc = Localizer(ROBOT, MAP)
    loc.set_pose(0.0, 1.0, 1.0, 0.0)
    loc.handle(GyroYaw(0.05, 0.3))
    assert loc.estimator.core.gyro_ready
    loc.handle(DeviceFault(0.1, "gyro", "BNO055 reset (found mode 0x00): re-initialized; heading zero changed"))
    assert not loc.estimator.core.gyro_ready and loc.estimator.accepted["gyro_reset"] == 1
    loc.handle(DeviceFault(0.2, "gyro", "no reply within 0.2 s"))     # other faults leave the zero alone
    loc.handle(GyroYaw(0.25, -1.2))
    assert loc.estimator.core.gyro_ready and loc.estimator.accepted["gyro_reset"] == 1
    assert abs(math.remainder(loc.estimator.gyro_offset[0] - (-1.2), 2 * math.pi)) < 1e-6


def test_two_signs_read_in_two_views_start_a_good_pose_but_one_view_does_not():
    est = make()
    run = SyntheticRun(24, start=(2.5, 1.0, 0.6))     # two signs 1.5 m away
    est.process(run.step(v=0.0, w=0.0))
    obs = run.observations()[:2]
    assert len(obs) == 2
    est.process(MultiLandmarkFix(run.t, tuple(obs)))
    assert est.mode == LOST                          # one view of two signs: a misread could do that
    for _ in range(10):
        est.process(run.step(v=0.0, w=0.0))
        est.process(run.gyro())
    est.process(MultiLandmarkFix(run.t, tuple(run.observations()[:2])))
    assert est.mode == TRACKING
    pose = est.pose()
    assert position_error(run, pose) < 0.05 and nees_xy(run.pose, pose) < 13.8
    assert est.fixes[-1]["source"] == "landmarks" and len(est.fixes[-1]["signs"]) == 2
