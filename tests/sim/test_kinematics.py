"""The simulated robot's physics against closed-form motion."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from drivers.sim.kinematics import (DiffDriveRobot, DriveTruth, Gyroscope, HeadServo,
                                    SlipModel, arc_step, wrap_angle)

NO_SLIP = SlipModel(sigma=0.0, turn_skid=0.0)


def _ideal_robot(x=0.0, y=0.0, yaw=0.0, truth=None, ticks=4096):
    rng = np.random.default_rng(0)
    return DiffDriveRobot(x, y, yaw, 0.05, 0.30, ticks, truth or DriveTruth(0.05, 0.05, 0.30),
                          rng, slip=NO_SLIP, max_wheel_accel=1e9)


def test_constant_wheel_rates_trace_the_closed_form_circle():
    robot = _ideal_robot(1.0, 2.0, 0.3)
    v, w = 0.3, 0.5
    robot.command(v, w)
    T = 7.0
    for _ in range(700):
        robot.step(0.01)
    R = v / w
    # Circle centre to the robot's left; after T the heading advanced w*T.
    cx, cy = 1.0 - R * math.sin(0.3), 2.0 + R * math.cos(0.3)
    th = 0.3 + w * T
    assert robot.x == pytest.approx(cx + R * math.sin(th), abs=1e-9)
    assert robot.y == pytest.approx(cy - R * math.cos(th), abs=1e-9)
    assert robot.yaw == pytest.approx(wrap_angle(th), abs=1e-9)


def test_unequal_true_wheels_curve_a_straight_command():
    # Right wheel 1 % larger than nominal: a "straight" command turns left, by exactly
    # (r_R - r_L) * phi / b, while the encoders still count equal ticks.
    robot = _ideal_robot(truth=DriveTruth(0.05, 0.0505, 0.30))
    robot.command(0.2, 0.0)
    for _ in range(1000):
        robot.step(0.01)
    phi = 0.2 / 0.05 * 10.0
    assert robot.yaw == pytest.approx((0.0505 - 0.05) * phi / 0.30, rel=1e-9)
    left, right = robot.encoder_ticks()
    assert left == right == math.floor(phi * 4096 / (2 * math.pi))


@settings(max_examples=50)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-math.pi, math.pi), st.integers(2, 20))
def test_arc_steps_compose(d_left, d_right, yaw, n):
    # One arc equals n arcs of 1/n each: the exact integration has no step-size error.
    whole = arc_step(0.0, 0.0, yaw, d_left, d_right, 0.3)
    x, y, th = 0.0, 0.0, yaw
    for _ in range(n):
        x, y, th = arc_step(x, y, th, d_left / n, d_right / n, 0.3)
    assert x == pytest.approx(whole[0], abs=1e-9)
    assert y == pytest.approx(whole[1], abs=1e-9)
    assert wrap_angle(th - whole[2]) == pytest.approx(0.0, abs=1e-9)


def test_encoders_are_quantised_and_signed():
    robot = _ideal_robot(ticks=100)
    robot.command(-0.05, 0.0)       # backwards: both counts go negative
    for _ in range(100):
        robot.step(0.01)
    left, right = robot.encoder_ticks()
    phi = -0.05 / 0.05 * 1.0
    assert left == right == math.floor(phi * 100 / (2 * math.pi))
    assert left < 0


def test_slip_makes_odometry_disagree_with_truth_but_not_wildly():
    rng = np.random.default_rng(3)
    robot = DiffDriveRobot(0, 0, 0, 0.05, 0.30, 4096, DriveTruth(0.05, 0.05, 0.30), rng,
                           slip=SlipModel(sigma=0.02, tau=0.5, turn_skid=0.0))
    robot.command(0.3, 0.0)
    for _ in range(1000):
        robot.step(0.01)
    travelled = math.hypot(robot.x, robot.y)
    wheel_says = robot.phi_left * 0.05
    assert travelled != pytest.approx(wheel_says, abs=1e-6)
    assert abs(travelled - wheel_says) < 0.1 * wheel_says


def test_acceleration_is_limited():
    robot = _ideal_robot()
    robot.max_wheel_accel = 10.0
    robot.command(0.5, 0.0)          # 10 rad/s at the wheel
    robot.step(0.1)
    assert robot.rate_left == pytest.approx(1.0)


def test_gyro_starts_at_an_arbitrary_zero_and_drifts():
    rng = np.random.default_rng(5)
    gyro = Gyroscope(rng=rng, zero=1.0, bias=1e-3, bias_walk=0.0, noise=0.0)
    gyro.step(0.2, 0.01)
    assert gyro.read() == pytest.approx(1.2, abs=math.radians(1 / 16))
    for _ in range(1000):            # 10 s standing still at yaw 0.2
        gyro.step(0.2, 0.01)
    assert gyro.read() == pytest.approx(1.2 + 1e-3 * 10.0, abs=2e-3)
    # The BNO055 register view is clockwise degrees in [0, 360).
    assert gyro.read_cw_degrees() == pytest.approx((-math.degrees(gyro.read())) % 360, abs=1e-9)


def test_gyro_follows_turns_through_the_wrap():
    gyro = Gyroscope(rng=np.random.default_rng(0), zero=3.0, noise=0.0)
    yaw = 0.0
    for _ in range(400):             # two full turns
        yaw = wrap_angle(yaw + 2 * math.pi / 200)
        gyro.step(yaw, 0.01)
    assert wrap_angle(gyro.read() - (3.0 + yaw)) == pytest.approx(0.0, abs=1e-3)


def test_head_servo_is_rate_limited_and_reaches_its_target():
    head = HeadServo(rng=np.random.default_rng(0), sensor_noise=0.0)
    head.command(math.radians(90), math.radians(10))
    head.step(0.01)
    assert head.pan <= head.max_rate * 0.01 + 1e-12
    for _ in range(300):
        head.step(0.01)
    assert head.read() == pytest.approx((math.radians(90), math.radians(10)), abs=1e-4)
    head.command(math.radians(500), math.radians(-80))    # beyond the limits: clipped
    assert head.target_pan == pytest.approx(head.pan_limits[1])
    assert head.target_tilt == pytest.approx(head.tilt_limits[0])


def test_slip_bursts_cost_one_wheel_its_travel():
    def run(rate):
        rng = np.random.default_rng(9)
        robot = DiffDriveRobot(0, 0, 0, 0.05, 0.30, 4096, DriveTruth(0.05, 0.05, 0.30), rng,
                               slip=SlipModel(sigma=0.0, turn_skid=0.0, burst_rate=rate),
                               max_wheel_accel=1e9)
        robot.command(0.3, 0.0)
        worst = 0.0
        for _ in range(2000):
            robot.step(0.01)
            worst = max(worst, abs(robot.yaw))
        return robot, worst
    (calm, calm_worst), (bursty, bursty_worst) = run(0.0), run(0.5)
    assert calm.bursts == 0 and calm_worst == pytest.approx(0.0, abs=1e-12)
    assert bursty.bursts >= 3
    # A burst loses 35 % of one wheel's travel for 0.4 s: the robot swings towards that wheel
    # by that lost travel over the wheel base (bursts on either side may later cancel).
    lost = 0.35 * 0.3 * 0.4
    assert bursty_worst >= 0.99 * lost / 0.30
    assert abs(bursty.y) > 0.01
    assert math.hypot(bursty.x, bursty.y) < math.hypot(calm.x, calm.y)
