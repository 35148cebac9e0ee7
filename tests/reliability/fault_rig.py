"""A robot of emulated devices for the fault tests: DEVICES' pty emulators (real bytes over real
pty pairs) fed by a tiny kinematic world, the real drivers (`DeviceSet.from_config`), ENGINE's
`RobotPipeline`, and optionally the real service around it.

The world drives a slow circle in the middle of the demo restaurant, so odometry and the gyro
both change all the time and a device that stops shows in the estimate.
"""
from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import numpy as np


class CircleWorld:
    """base_link moving on a circle at constant wheel speeds; truth for the emulators."""

    def __init__(self, robot_file: dict, centre=(5.0, 4.0), radius=1.0, speed=0.25):
        self.r_wheel = robot_file["wheel_radius"]
        self.base = robot_file["wheel_base"]
        self.tpr = robot_file["ticks_per_rev"]
        self.centre, self.radius, self.speed = centre, radius, speed
        self.omega = speed / radius
        self.t0 = time.monotonic()

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def pose(self, t: float | None = None) -> tuple[float, float, float]:
        t = self.elapsed() if t is None else t
        phi = self.omega * t
        x = self.centre[0] + self.radius * math.sin(phi)
        y = self.centre[1] - self.radius * math.cos(phi)
        return x, y, phi  # heading = phi (moving CCW around the centre, starting heading +x)

    def start_pose(self) -> tuple[float, float, float]:
        return self.pose(0.0)

    def encoders(self) -> tuple[int, int]:
        t = self.elapsed()
        v_l = self.speed - self.omega * self.base / 2
        v_r = self.speed + self.omega * self.base / 2
        k = self.tpr / (2 * math.pi * self.r_wheel)
        return int(v_l * t * k) & 0xFFFFFFFF, int(v_r * t * k) & 0xFFFFFFFF

    def heading_cw_deg(self) -> float:
        return -math.degrees(self.omega * self.elapsed()) + 30.0   # arbitrary zero, clockwise


class FaultRig:
    """Emulators + drivers + pipeline; `.poses` collects what the pipeline publishes."""

    def __init__(self, camera: bool = True, calib=None, render=None, camera_rate_hz: float = 5.0):
        from backend.pipeline import RobotPipeline
        from drivers.camera import FunctionCamera
        from drivers.devices import DeviceSet
        from drivers.sim.demo import demo_map, demo_robot
        from drivers.sim.emulators.bno055 import BNO055Emulator
        from drivers.sim.emulators.head import HeadEmulator
        from drivers.sim.emulators.pn532 import PN532Emulator
        from drivers.sim.emulators.roboclaw import RoboClawEmulator

        self.map_file = demo_map()
        self.robot_file = demo_robot("r1")
        self.world = CircleWorld(self.robot_file)
        self.emulators = {
            "wheels": RoboClawEmulator(self.world.encoders, seed=1),
            "gyro": BNO055Emulator(self.world.heading_cw_deg, seed=2),
            "head": HeadEmulator(seed=3),
            "rfid_middle": PN532Emulator(lambda: None, seed=4),
        }
        for emu in self.emulators.values():
            emu.start()
        config = {"wheels": {"url": self.emulators["wheels"].port},
                  "gyro": {"url": self.emulators["gyro"].port},
                  "head": {"url": self.emulators["head"].port},
                  "rfid": {"middle": self.emulators["rfid_middle"].port}}
        self.camera_ok = threading.Event()
        self.camera_ok.set()
        self.frames_rendered = 0
        blank = np.full((384, 512, 3), 90, np.uint8)
        self._render = render or (lambda: (blank, blank))

        def frame():
            if not self.camera_ok.is_set():
                return None        # the camera delivers nothing: a lost USB camera / dropped frames
            self.frames_rendered += 1
            return self._render()

        cam = FunctionCamera(frame, name="camera", rate_hz=camera_rate_hz) if camera else None
        self.devices = DeviceSet.from_config(config, camera=cam)
        self.poses: list[dict] = []
        self.events: list[tuple] = []
        self._lock = threading.Lock()
        self.publish_hook = None
        self.pipeline = RobotPipeline("r1", self.robot_file, self.map_file, calib, self.devices,
                                      self._publish, on_event=self._on_event)

    def _publish(self, pose: dict) -> None:
        with self._lock:
            self.poses.append(pose)
        if self.publish_hook is not None:
            self.publish_hook(pose)

    def _on_event(self, kind, data) -> None:
        with self._lock:
            self.events.append((kind, data))
        if getattr(self, "event_hook", None) is not None:
            self.event_hook(kind, data)

    def start(self) -> "FaultRig":
        self.pipeline.start()
        x, y, yaw = self.world.pose()
        self.pipeline.set_pose(x, y, yaw, np.diag([0.02 ** 2, 0.02 ** 2, math.radians(2) ** 2]))
        return self

    def close(self) -> None:
        try:
            self.pipeline.close()
        finally:
            for emu in self.emulators.values():
                emu.close()

    # -- observation helpers --------------------------------------------------------------------
    def wait_connected(self, names, timeout: float = 15.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            h = self.pipeline.device_health()
            if all(h.get(n, {}).get("connected") for n in names):
                return h
            time.sleep(0.05)
        raise AssertionError(f"devices {names} not connected within {timeout} s: {self.pipeline.device_health()}")

    def wait_for(self, predicate, timeout: float = 15.0, what: str = "condition"):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = predicate()
            if got:
                return got
            time.sleep(0.05)
        raise AssertionError(f"{what} not reached within {timeout} s")

    def poses_since(self, t_wall_index: int) -> list[dict]:
        with self._lock:
            return list(self.poses[t_wall_index:])

    def mark(self) -> int:
        with self._lock:
            return len(self.poses)

    def truth_now(self):
        return self.world.pose()


def as_fleet(pipeline) -> SimpleNamespace:
    return SimpleNamespace(pipelines={pipeline.name: pipeline}, close=pipeline.close)
