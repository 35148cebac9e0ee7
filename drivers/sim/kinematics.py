"""Truth-side physics of one simulated robot: differential drive with imperfect wheels and
slip, wheel encoders, a drifting gyroscope, and the pan/tilt head servos.

Everything here is the *world*: the robot's nominal robot-file parameters are what a
controller believes; the true ones (`DriveTruth`) differ by about a percent, the ground
under each wheel slips a little, and encoders only see whole ticks of wheel rotation. The
estimator must cope with that, exactly as on hardware. SI units, REP 103 (yaw CCW from x).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def arc_step(x: float, y: float, yaw: float, d_left: float, d_right: float,
             wheel_base: float) -> tuple[float, float, float]:
    """Exact pose change of a differential drive whose wheels roll d_left, d_right on the
    ground (a circular arc; the limit of paper eq. 18 with constant wheel rates)."""
    ds = 0.5 * (d_left + d_right)
    dth = (d_right - d_left) / wheel_base
    if abs(dth) < 1e-9:
        # Straight line; second-order term keeps tiny turns accurate.
        mid = yaw + 0.5 * dth
        return x + ds * math.cos(mid), y + ds * math.sin(mid), wrap_angle(yaw + dth)
    radius = ds / dth
    return (x + radius * (math.sin(yaw + dth) - math.sin(yaw)),
            y - radius * (math.cos(yaw + dth) - math.cos(yaw)),
            wrap_angle(yaw + dth))


@dataclass
class DriveTruth:
    """True wheel radii and base, against the nominal ones in the robot file."""
    wheel_radius_left: float
    wheel_radius_right: float
    wheel_base: float

    @classmethod
    def perturbed(cls, wheel_radius: float, wheel_base: float, rng: np.random.Generator,
                  rel_sigma: float = 0.005) -> "DriveTruth":
        """Each dimension off its nominal value by N(0, rel_sigma) relative, clipped to
        2 sigma: within +-1 % by default, like tyres worn or inflated unevenly."""
        e = np.clip(rng.normal(0.0, rel_sigma, 3), -2 * rel_sigma, 2 * rel_sigma)
        return cls(wheel_radius * (1 + e[0]), wheel_radius * (1 + e[1]), wheel_base * (1 + e[2]))


@dataclass
class SlipModel:
    """Ground slip of each wheel: an Ornstein-Uhlenbeck relative error (a patch of carpet
    lasts a while) plus extra skid proportional to the turn rate, and optionally rare bursts
    (a wet patch, a cable): for `burst_duration` s one wheel loses `burst_slip` of its travel."""
    sigma: float = 0.01          # stationary std of relative slip
    tau: float = 0.5             # s, correlation time
    turn_skid: float = 0.01      # relative slip per rad/s of turn rate (scrubbing wheels)
    burst_rate: float = 0.0      # bursts per second (0: none, and no random draws for them)
    burst_duration: float = 0.4  # s
    burst_slip: float = 0.35     # fraction of the wheel's travel lost during a burst


@dataclass
class DiffDriveRobot:
    """The true state of the robot body and its wheels.

    `command(v, w)` is what the motion controller asks for, converted to wheel rates with
    the NOMINAL dimensions (as firmware would); `step(dt)` moves the body with the TRUE
    dimensions and slip, and turns the wheels (what encoders see).
    """
    x: float
    y: float
    yaw: float
    nominal_radius: float
    nominal_base: float
    ticks_per_rev: int
    truth: DriveTruth
    rng: np.random.Generator
    slip: SlipModel = field(default_factory=SlipModel)
    max_wheel_accel: float = 12.0      # rad/s^2 at the wheel (motor + controller limit)
    phi_left: float = 0.0              # rad, cumulative wheel rotation
    phi_right: float = 0.0
    rate_left: float = 0.0             # rad/s, current wheel rates
    rate_right: float = 0.0
    t: float = 0.0
    _target: tuple[float, float] = (0.0, 0.0)
    _slip_state: tuple[float, float] = (0.0, 0.0)
    _burst: tuple[float, int] = (0.0, 0)     # (seconds left, wheel 0 left / 1 right)
    bursts: int = 0                          # slip bursts so far
    v: float = 0.0                     # true body velocities of the last step
    w: float = 0.0

    def command(self, v: float, w: float) -> None:
        """Body velocity command (m/s, rad/s) -> wheel rate targets via nominal geometry."""
        r, b = self.nominal_radius, self.nominal_base
        self._target = ((v - 0.5 * w * b) / r, (v + 0.5 * w * b) / r)

    def step(self, dt: float) -> None:
        lim = self.max_wheel_accel * dt
        self.rate_left += _clamp(self._target[0] - self.rate_left, -lim, lim)
        self.rate_right += _clamp(self._target[1] - self.rate_right, -lim, lim)
        dphi_l, dphi_r = self.rate_left * dt, self.rate_right * dt
        self.phi_left += dphi_l
        self.phi_right += dphi_r
        # Slip: exact OU discretisation, then the turn-rate skid.
        a = math.exp(-dt / self.slip.tau)
        noise = self.rng.normal(size=4)
        b = self.slip.sigma * math.sqrt(1 - a * a)
        sl = a * self._slip_state[0] + b * float(noise[0])
        sr = a * self._slip_state[1] + b * float(noise[1])
        self._slip_state = (sl, sr)
        turn = abs(self.rate_right - self.rate_left) * self.nominal_radius / self.nominal_base
        skid = self.slip.turn_skid * turn
        d_l = self.truth.wheel_radius_left * dphi_l * (1.0 + sl + skid * float(noise[2]))
        d_r = self.truth.wheel_radius_right * dphi_r * (1.0 + sr + skid * float(noise[3]))
        if self.slip.burst_rate > 0.0:
            if self._burst[0] <= 0.0 and self.rng.random() < self.slip.burst_rate * dt:
                self._burst = (self.slip.burst_duration, int(self.rng.integers(2)))
                self.bursts += 1
            if self._burst[0] > 0.0:
                if self._burst[1] == 0:
                    d_l *= 1.0 - self.slip.burst_slip
                else:
                    d_r *= 1.0 - self.slip.burst_slip
                self._burst = (self._burst[0] - dt, self._burst[1])
        x0, y0, yaw0 = self.x, self.y, self.yaw
        self.x, self.y, self.yaw = arc_step(x0, y0, yaw0, d_l, d_r, self.truth.wheel_base)
        self.v = 0.5 * (d_l + d_r) / dt
        self.w = (d_r - d_l) / self.truth.wheel_base / dt
        self.t += dt

    def encoder_ticks(self) -> tuple[int, int]:
        """Cumulative signed encoder counts (whole ticks; both grow driving forward)."""
        k = self.ticks_per_rev / (2.0 * math.pi)
        return math.floor(self.phi_left * k), math.floor(self.phi_right * k)

    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.yaw


@dataclass
class Gyroscope:
    """A yaw gyroscope / fusion IMU in relative mode (like a BNO055 in IMUPLUS mode):
    reports integrated heading CCW+ from an arbitrary zero, with a bias that random-walks,
    a small scale error, white noise and the BNO055's 1/16 degree resolution."""
    rng: np.random.Generator
    zero: float = 0.0                   # rad, heading reported when the true yaw is 0
    bias: float = 0.0                   # rad/s, current rate bias
    bias_walk: float = 2e-5             # rad/s/sqrt(s)
    scale_error: float = 0.0            # relative
    noise: float = 0.0015               # rad, white noise std of each reading
    resolution: float = math.radians(1.0 / 16.0)
    _integrated: float = 0.0            # unwrapped reported heading without noise
    _last_true: float | None = None

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Gyroscope":
        return cls(rng=rng, zero=float(rng.uniform(-math.pi, math.pi)),
                   bias=float(rng.normal(0.0, 1.5e-4)),
                   scale_error=float(rng.normal(0.0, 0.002)))

    def step(self, true_yaw: float, dt: float) -> None:
        if self._last_true is None:
            self._last_true = true_yaw
            self._integrated = self.zero + true_yaw
            return
        dyaw = wrap_angle(true_yaw - self._last_true)
        self._last_true = true_yaw
        self._integrated += dyaw * (1.0 + self.scale_error) + self.bias * dt
        self.bias += self.bias_walk * math.sqrt(dt) * float(self.rng.normal())

    def read(self) -> float:
        """Heading in (-pi, pi], CCW positive, arbitrary zero, quantised."""
        yaw = self._integrated + self.noise * float(self.rng.normal())
        yaw = round(yaw / self.resolution) * self.resolution
        return wrap_angle(yaw)

    def read_cw_degrees(self) -> float:
        """The same reading as the BNO055 heading register shows it: clockwise, [0, 360)."""
        return (-math.degrees(self.read())) % 360.0


@dataclass
class HeadServo:
    """Pan/tilt servos: first-order approach to the commanded angle, rate- and range-limited,
    read back through potentiometers with noise and a small fixed offset."""
    rng: np.random.Generator
    pan: float = 0.0
    tilt: float = 0.0
    pan_limits: tuple[float, float] = (math.radians(-170), math.radians(170))
    tilt_limits: tuple[float, float] = (math.radians(-30), math.radians(45))
    max_rate: float = math.radians(120)    # rad/s
    tau: float = 0.08                      # s, servo time constant
    sensor_noise: float = math.radians(0.1)
    pan_offset: float = 0.0                # rad, potentiometer zero error
    tilt_offset: float = 0.0
    target_pan: float = 0.0
    target_tilt: float = 0.0
    pan_rate: float = 0.0

    @classmethod
    def random(cls, rng: np.random.Generator) -> "HeadServo":
        return cls(rng=rng, pan_offset=float(rng.normal(0, math.radians(0.1))),
                   tilt_offset=float(rng.normal(0, math.radians(0.1))))

    def command(self, pan: float, tilt: float) -> None:
        self.target_pan = _clamp(float(pan), *self.pan_limits)
        self.target_tilt = _clamp(float(tilt), *self.tilt_limits)

    def step(self, dt: float) -> None:
        k = 1.0 - math.exp(-dt / self.tau)
        lim = self.max_rate * dt
        dp = _clamp((self.target_pan - self.pan) * k, -lim, lim)
        dt_ = _clamp((self.target_tilt - self.tilt) * k, -lim, lim)
        self.pan += dp
        self.tilt += dt_
        self.pan_rate = dp / dt if dt > 0 else 0.0

    def read(self) -> tuple[float, float]:
        """Measured (pan, tilt), rad."""
        return (self.pan + self.pan_offset + self.sensor_noise * float(self.rng.normal()),
                self.tilt + self.tilt_offset + self.sensor_noise * float(self.rng.normal()))
