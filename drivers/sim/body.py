"""One simulated robot in the world: its body, wheels, gyroscope, head, route and floor
readers, stepped together. Both the sensor-log generator (no I/O, faster than real time)
and the live restaurant (emulated serial devices) drive the same `SimBody`, so a log and a
live run differ only in how the readings leave the simulator.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.sim.kinematics import DiffDriveRobot, DriveTruth, Gyroscope, HeadServo, SlipModel
from drivers.sim.route import HeadSweep, Leg, RouteFollower, plan_service_route
from drivers.sim.world import RfidField, T_map_camera

EXPOSURE_S = 0.008        # camera exposure: what turns head or body motion into blur
DIFFICULTIES = ("normal", "hard")


@dataclass
class Arrival:
    label: str
    t: float
    x: float
    y: float
    yaw: float


class SimBody:
    """Truth of one robot. `step(dt)` advances physics; the read-outs are what sensors see.

    The route is planned from a seeded random free start (or `start`); with `loop` a new
    service route (tables, then the pantry) is planned from wherever the last one ended.
    """

    def __init__(self, map_file: dict, robot_file: dict, rng: np.random.Generator,
                 start=None, n_tables: int = 2, loop: bool = False, difficulty: str = "normal",
                 route=None):
        self.map = map_file
        self.robot_file = robot_file
        self.rng = rng
        self.n_tables = n_tables
        self.loop = loop
        start, legs = plan_service_route(map_file, rng, start=start, n_tables=n_tables,
                                         table_numbers=route)
        self.start_pose = tuple(float(v) for v in start)
        self.planned: list[Leg] = list(legs)
        self.follower = RouteFollower(legs)
        r, b = float(robot_file["wheel_radius"]), float(robot_file["wheel_base"])
        self.drive = DiffDriveRobot(*self.start_pose, r, b, int(robot_file["ticks_per_rev"]),
                                    DriveTruth.perturbed(r, b, rng), rng)
        self.gyro = Gyroscope.random(rng)
        self.head = HeadServo.random(rng)
        self.sweep = HeadSweep(phase=float(rng.uniform(0, 1)))
        self.rfid = RfidField(map_file, robot_file)
        if difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {difficulty!r}")
        self.difficulty = difficulty
        if difficulty == "hard":
            # Slippery floor with bursts, a worse gyroscope; camera handicaps below.
            self.drive.slip = SlipModel(sigma=0.02, turn_skid=0.02, burst_rate=1 / 15)
            self.gyro.bias *= 3.0
            self.gyro.bias_walk *= 3.0
        self.t = 0.0
        self.arrivals: list[Arrival] = []
        self._n_events = 0
        self.gyro.step(self.drive.yaw, 0.0)

    # ------------------------------------------------------------------ physics
    def step(self, dt: float) -> None:
        if self.follower.done and self.loop:
            _, legs = plan_service_route(self.map, self.rng, start=self.pose(),
                                         n_tables=self.n_tables)
            if not legs:            # nothing to serve in this map: stand still for good
                self.loop = False
            self.planned.extend(legs)
            self.follower = RouteFollower(legs)
            self._n_events = 0
        v, w = self.follower.update(self.pose(), dt)
        self.drive.command(v, w)
        self.drive.step(dt)
        self.gyro.step(self.drive.yaw, dt)
        self.head.command(*self.sweep.target(self.t))
        self.head.step(dt)
        self.t += dt
        for label, _ in self.follower.events[self._n_events:]:
            x, y, yaw = self.pose()
            self.arrivals.append(Arrival(label, self.t, x, y, yaw))
        self._n_events = len(self.follower.events)

    def command_head(self, pan: float, tilt: float) -> None:
        """What the pipeline asks of the head; held for a few seconds, then the sweep resumes."""
        self.sweep.command(pan, tilt, self.t)

    @property
    def done(self) -> bool:
        return self.follower.done and not self.loop

    # ------------------------------------------------------------------ read-outs
    def pose(self) -> tuple[float, float, float]:
        return self.drive.pose()

    def camera_pose(self) -> np.ndarray:
        """4x4 T_map_camera of the left camera at the TRUE head angles."""
        return T_map_camera(self.pose(), self.head.pan, self.head.tilt, self.robot_file["head"])

    def tags_in_field(self) -> dict[str, dict | None]:
        return self.rfid.in_field(self.pose())

    def camera_conditions(self, rng: np.random.Generator, focal_px: float = 420.0) -> dict:
        """Imaging conditions now: motion blur from the camera's turn rate during the
        exposure, light that varies across the room, sensor noise."""
        rate = abs(self.drive.w + self.head.pan_rate)
        blur_px = rate * EXPOSURE_S * focal_px
        x, y, _ = self.pose()
        gain = 1.0 + 0.12 * math.sin(0.7 * x + 0.3) * math.cos(0.5 * y)
        if self.difficulty == "hard":
            # Dim corners and glare, a noisy sensor, MJPEG compression, more blur.
            return {"gain": (1.0 + 2.5 * (gain - 1.0)) * float(rng.uniform(0.85, 1.15)),
                    "noise_sigma": 3.5, "blur_sigma": min(4.0, 0.5 + 0.75 * blur_px),
                    "jpeg_quality": 70,
                    "white_balance": tuple(float(v) for v in rng.uniform(0.85, 1.15, 3))}
        return {"gain": gain * float(rng.uniform(0.97, 1.03)), "noise_sigma": 1.5,
                "blur_sigma": min(3.0, 0.3 + blur_px / 2.0)}
