"""The live simulated restaurant: robots in a room, seen only through emulated devices.

`SimRestaurant(map_file, robots=2 | ["name", ...], seed)` builds one `SimRobot` per robot and,
on `start()`, a physics thread stepping every robot's `SimBody` at 100 Hz in real time. Each
robot's sensors leave the simulator exactly as hardware's would:

- three PN532 readers (`drivers/sim/emulators/pn532.py`), whose tag in the field is the
  map tag under that reader's antenna, its memory holding `drivers/tag_format.py`'s record;
- a RoboClaw (`emulators/roboclaw.py`) whose encoders are the true wheel rotation in whole
  ticks (unsigned 32-bit, starting anywhere, so the driver's unwrapping is exercised);
- a BNO055 (`emulators/bno055.py`) reporting the drifting gyroscope, clockwise degrees;
- the Dynamixel head (`emulators/head.py`): present positions are the simulated servos;
  goal positions written by the host become `command_head` for the robot's head behaviour;
- a camera object with `drivers/camera.py`'s interface (a `StereoCamera`) rendering the room
  from the true pose at capture time.

`device_config(name)` is the `DeviceSet.from_config` config (pty paths, the map id and
bounds); `SimRobot.devices` is that DeviceSet with the simulated camera, built on first use.
`truth(name)` gives the true pose now, `truth_at(name, t)` on the device clock (time.time()).
The pipeline therefore cannot tell the simulator from hardware except by configuration.

Robots do not see or avoid each other (no robot-robot collisions or occlusion).
"""
from __future__ import annotations

import bisect
import logging
import math
import threading
import time
from collections import deque
from typing import Callable

import numpy as np

from drivers.camera import StereoCamera
from drivers.sim.body import SimBody
from drivers.sim.demo import demo_robot, ideal_calibration, map_bounds
from drivers.sim.emulators.bno055 import BNO055Emulator
from drivers.sim.emulators.head import HeadEmulator
from drivers.sim.emulators.pn532 import PN532Emulator, ntag213_memory
from drivers.sim.emulators.roboclaw import RoboClawEmulator
from drivers.sim.world import RoomRenderer
from drivers.tag_format import encode_record, map_id_for

log = logging.getLogger(__name__)

PHYSICS_HZ = 100.0
TRUTH_HISTORY_S = 30.0


class SimHeadEmulator(HeadEmulator):
    """The head emulator with the simulator as its world: present positions come from the
    simulated servos, and goal positions the host writes are passed on as head commands."""

    def __init__(self, angles: Callable[[], tuple[float, float]],
                 on_goal: Callable[[float, float], None], **kw):
        super().__init__(angles_override=angles, **kw)
        self.on_goal = on_goal

    def handle(self, data: bytes) -> list[bytes]:
        before = list(self._goal)
        out = super().handle(data)
        if list(self._goal) != before:
            self.on_goal(float(self._goal[0]), float(self._goal[1]))
        return out


class SimCamera(StereoCamera):
    """The robot's stereo camera: renders the room from the true pose at capture time."""

    device = "sim_camera"

    def __init__(self, robot: "SimRobot", rate_hz: float = 5.0, **kw):
        super().__init__(name="camera", rate_hz=rate_hz, **kw)
        self.robot = robot
        self._frame = 0

    def capture(self):
        t, T_map_cam, conditions_rng = self.robot._camera_snapshot(self._frame)
        self._frame += 1
        left, right, _ = self.robot.renderer.render(
            T_map_cam, rng=conditions_rng,
            conditions=self.robot.body.camera_conditions(conditions_rng, self.robot.calibration.fx))
        return t, left, right

    def read(self):
        """One pair now: (t, left, right), as a camera's read()."""
        return self.capture()


class SimRobot:
    """One simulated robot: its body in the world and the emulated devices it speaks through."""

    def __init__(self, name: str, map_file: dict, seed: int, start=None, n_tables: int = 2,
                 calibration=None, frame_rate: float = 5.0, rfid_miss: float = 0.05,
                 clock: Callable[[], float] = time.time, difficulty: str = "normal",
                 room_seed: int = 0):
        self.name = name
        self.map_file = map_file
        self.seed = seed
        self.clock = clock
        self.robot_file = demo_robot(name)
        self.calibration = calibration or ideal_calibration()
        if self.calibration is None:
            raise RuntimeError("backend.vision.calibration is needed to render the camera")
        rng = np.random.default_rng(seed)
        self.body = SimBody(map_file, self.robot_file, rng, start=start, n_tables=n_tables, loop=True,
                            difficulty=difficulty)
        # Every robot of a restaurant sees the same room: the decoration has its own seed.
        self.renderer = RoomRenderer(map_file, self.calibration, seed=room_seed)
        self.map_id = map_id_for(map_file.get("name", ""))
        self.rfid_miss = rfid_miss
        self._rfid_rng = np.random.default_rng([seed, 3])
        self._lock = threading.Lock()
        self._history: deque = deque()     # (t, x, y, yaw) on the device clock
        self._memory: dict[str, bytes] = {}
        # A RoboClaw's counters start wherever they were left: anywhere in 32 bits.
        self.encoder_offset = tuple(int(v) for v in np.random.default_rng([seed, 4]).integers(0, 2**32, 2))
        self.readers = {reader: PN532Emulator(tag_in_field=self._tag_provider(reader), seed=seed)
                        for reader in ("left", "middle", "right")}
        self.wheels = RoboClawEmulator(encoders=self._encoders, seed=seed)
        self.gyro = BNO055Emulator(heading_cw_deg=self._heading_cw_deg, seed=seed)
        self.head = SimHeadEmulator(angles=self._head_angles, on_goal=self._on_head_goal, seed=seed)
        self.camera = SimCamera(self, rate_hz=frame_rate, clock=clock)
        self._devices = None
        self.started = False
        self._record()

    # ------------------------------------------------------------------ lifecycle
    @property
    def emulators(self) -> dict:
        return {**{f"rfid_{k}": v for k, v in self.readers.items()},
                "wheels": self.wheels, "gyro": self.gyro, "head": self.head}

    def start(self) -> "SimRobot":
        for emulator in self.emulators.values():
            emulator.start()
        self.started = True
        return self

    def close(self) -> None:
        if self._devices is not None:
            try:
                self._devices.close()
            except Exception:   # the emulators must close even if a driver misbehaves
                log.exception("closing the device set of %s failed", self.name)
        for emulator in self.emulators.values():
            try:
                emulator.close()
            except Exception:
                log.exception("closing emulator %s failed", emulator)
        self.started = False

    def device_config(self) -> dict:
        """`DeviceSet.from_config` config reaching this robot's emulators (camera excluded:
        pass `self.camera`, or use `self.devices`)."""
        return {
            "rfid": {**{k: v.port for k, v in self.readers.items()}, "map_id": self.map_id,
                     "map_bounds": list(map_bounds(self.map_file))},
            "wheels": {"url": self.wheels.port, "address": self.wheels.address},
            "gyro": {"url": self.gyro.port},
            "head": {"url": self.head.port},
        }

    @property
    def devices(self):
        """The DeviceSet the pipeline reads (built on first use; closed with the robot)."""
        if self._devices is None:
            from drivers.devices import DeviceSet
            self._devices = DeviceSet.from_config(self.device_config(), camera=self.camera)
        return self._devices

    # ------------------------------------------------------------------ physics (one thread)
    def step(self, dt: float) -> None:
        with self._lock:
            self.body.step(dt)
        self._record()

    def _record(self) -> None:
        x, y, yaw = self.body.pose()
        t = self.clock()
        with self._lock:
            self._history.append((t, x, y, yaw))
            while self._history and self._history[0][0] < t - TRUTH_HISTORY_S:
                self._history.popleft()

    def truth(self) -> tuple[float, float, float, float]:
        """(t, x, y, yaw) of the true pose now (t on the device clock)."""
        with self._lock:
            return self._history[-1]

    def truth_at(self, t: float) -> tuple[float, float, float]:
        """True (x, y, yaw) at device time `t` (linear interpolation over the last 30 s)."""
        with self._lock:
            hist = list(self._history)
        times = [h[0] for h in hist]
        i = bisect.bisect_left(times, t)
        if i <= 0:
            return hist[0][1:]
        if i >= len(hist):
            return hist[-1][1:]
        (t0, x0, y0, a0), (t1, x1, y1, a1) = hist[i - 1], hist[i]
        f = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        return (x0 + f * (x1 - x0), y0 + f * (y1 - y0),
                a0 + f * math.remainder(a1 - a0, 2 * math.pi))

    # ------------------------------------------------------------------ device providers
    def _tag_provider(self, reader: str) -> Callable[[], bytes | None]:
        def tag_in_field() -> bytes | None:
            with self._lock:
                tag = self.body.tags_in_field().get(reader)
            if tag is None or self._rfid_rng.random() < self.rfid_miss:
                return None
            memory = self._memory.get(tag["uid"])
            if memory is None:
                memory = ntag213_memory(bytes.fromhex(tag["uid"]),
                                        encode_record(self.map_id, tag["x"], tag["y"]))
                self._memory[tag["uid"]] = memory
            return memory
        return tag_in_field

    def _encoders(self) -> tuple[int, int]:
        with self._lock:
            left, right = self.body.drive.encoder_ticks()
        return ((left + self.encoder_offset[0]) & 0xFFFFFFFF,
                (right + self.encoder_offset[1]) & 0xFFFFFFFF)

    def _heading_cw_deg(self) -> float:
        with self._lock:
            return self.body.gyro.read_cw_degrees()

    def _head_angles(self) -> tuple[float, float]:
        with self._lock:
            return self.body.head.read()

    def _on_head_goal(self, pan: float, tilt: float) -> None:
        with self._lock:
            self.body.command_head(pan, tilt)

    def _camera_snapshot(self, frame: int):
        with self._lock:
            T = self.body.camera_pose()
            t = self.clock()
        return t, T, np.random.default_rng([self.seed, 2, frame])


class SimRestaurant:
    """Several simulated robots in one room, stepped by one physics thread (see module doc)."""

    def __init__(self, map_file: dict, robots: int | list[str] = 2, seed: int = 0,
                 speed: float = 1.0, starts: dict | None = None, **robot_options):
        """`starts` optionally fixes robots' (x, y, yaw) by name (else random, 1 m apart);
        `robot_options` go to each SimRobot (n_tables, frame_rate, rfid_miss, ...)."""
        if isinstance(robots, int):
            if robots < 1:
                raise ValueError(f"a restaurant needs at least one robot, got {robots}")
            names = [f"robot-{i + 1}" for i in range(robots)]
        else:
            names = [str(n) for n in robots]
            if not names or len(set(names)) != len(names):
                raise ValueError(f"robot names must be unique and non-empty, got {robots!r}")
        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError(f"speed must be a positive factor, got {speed!r}")
        self.map_file = map_file
        self.speed = speed
        self.robots: list[SimRobot] = []
        for i, name in enumerate(names):
            start = (starts or {}).get(name) or self._separated_start(map_file, seed + 1000 * i)
            self.robots.append(SimRobot(name, map_file, seed + 1000 * i, start=start, **robot_options))
        self._by_name = {r.name: r for r in self.robots}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.steps = 0
        self.overruns = 0

    def _separated_start(self, map_file: dict, seed: int):
        """A random free start at least 1 m from the robots already placed."""
        from drivers.sim.route import FreeSpace
        space = FreeSpace(map_file)
        rng = np.random.default_rng([seed, 5])
        for _ in range(200):
            xy = space.random_free_point(rng)
            if all(math.dist(xy, r.body.pose()[:2]) > 1.0 for r in self.robots):
                return (float(xy[0]), float(xy[1]), float(rng.uniform(-math.pi, math.pi)))
        raise RuntimeError("no room for another robot")

    def robot(self, name: str) -> SimRobot:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"no simulated robot {name!r}; robots are {sorted(self._by_name)}") from None

    def device_config(self, name: str) -> dict:
        return self.robot(name).device_config()

    def truth(self, name: str) -> tuple[float, float, float, float]:
        return self.robot(name).truth()

    def truth_at(self, name: str, t: float) -> tuple[float, float, float]:
        return self.robot(name).truth_at(t)

    def start(self) -> "SimRestaurant":
        for r in self.robots:
            if not r.started:
                r.start()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sim-physics", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        dt = 1.0 / PHYSICS_HZ
        began = time.monotonic()
        sim_t = 0.0
        while not self._stop.is_set():
            target = (time.monotonic() - began) * self.speed
            behind = int((target - sim_t) / dt)
            if behind > 50:             # overloaded machine: skip ahead, never burst
                self.overruns += 1
                sim_t = target - 50 * dt
                behind = 50
            for _ in range(max(behind, 0)):
                for r in self.robots:
                    r.step(dt)
                sim_t += dt
                self.steps += 1
            self._stop.wait(dt / self.speed)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None
        for r in self.robots:
            r.close()

    def __enter__(self) -> "SimRestaurant":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
