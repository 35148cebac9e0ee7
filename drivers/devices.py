"""The devices of one robot behind one interface: live (`DeviceSet`) or replayed (`LogDeviceSet`).

Moonraker-style: a factory (`DeviceSet.from_config`) builds every configured driver, `start()`
runs them, `close()` stops them. All events go into one queue read with `get(timeout)`, so the
pipeline cannot tell hardware, the simulator's emulators and a log apart except by
configuration. A device that is missing or keeps failing is reported by `health()` and by
`DeviceFault` events; it never stops the others.

Config (dict, e.g. from a JSON file; URLs are anything `serial.serial_for_url` opens):

    {"rfid":   {"left": URL, "middle": URL, "right": URL, "map_id": 903,
                "map_bounds": [x_min, y_min, x_max, y_max], "rate_hz": 25},
     "wheels": {"url": URL, "address": 128, "left": "m1", "invert_left": false,
                "invert_right": false, "max_ticks_per_s": 50000, "baudrate": 38400},
     "gyro":   {"url": URL, "rate_hz": 50},
     "head":   {"url": URL, "pan_id": 1, "tilt_id": 2, "baudrate": 57600},
     "camera": {"kind": "uvc" | "dual" | "directory", ...}}
"""
from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from drivers.bno055 import BNO055Gyro
from drivers.camera import StereoCamera, camera_from_config
from drivers.dynamixel import DynamixelHead
from drivers.events import StereoFrame
from drivers.log import read_log, read_robot_file
from drivers.pn532 import PN532Reader
from drivers.roboclaw import RoboClawWheels

log = logging.getLogger(__name__)

READERS = ("left", "middle", "right")
_SECTIONS = {"rfid", "wheels", "gyro", "head", "camera"}


def _options(section: str, cfg: Any, allowed: set[str], required: set[str] = frozenset()) -> dict:
    if not isinstance(cfg, dict):
        raise ValueError(f"device config {section!r} must be an object, got {type(cfg).__name__}")
    unknown = set(cfg) - allowed
    if unknown:
        raise ValueError(f"device config {section!r}: unknown keys {sorted(unknown)}; "
                         f"allowed {sorted(allowed)}")
    missing = required - set(cfg)
    if missing:
        raise ValueError(f"device config {section!r}: missing {sorted(missing)}")
    rate = cfg.get("rate_hz")
    if rate is not None and (isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 < rate <= 1000):
        raise ValueError(f"device config {section!r}: rate_hz must be a number in (0, 1000], got {rate!r}")
    for key in ("url",):
        if key in cfg and (not isinstance(cfg[key], str) or not cfg[key]):
            raise ValueError(f"device config {section!r}: {key} must be a non-empty string, got {cfg[key]!r}")
    return dict(cfg)


def _map_bounds(bounds: Any) -> tuple[float, float, float, float] | None:
    """[x_min, y_min, x_max, y_max] in metres, finite and ordered (a NaN would pass any check)."""
    if bounds is None:
        return None
    ok = (isinstance(bounds, (list, tuple)) and len(bounds) == 4
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in bounds))
    if not ok or bounds[0] >= bounds[2] or bounds[1] >= bounds[3]:
        raise ValueError(f"rfid.map_bounds must be [x_min, y_min, x_max, y_max], finite metres, got {bounds!r}")
    return tuple(float(v) for v in bounds)


class DeviceSet:
    """Live drivers of one robot. `get(timeout)` → next event or None."""

    def __init__(self, drivers: dict[str, Any] | None = None, camera: StereoCamera | Any | None = None,
                 max_pending_frames: int = 4, max_pending_events: int = 20_000):
        self._queue: queue.Queue = queue.Queue()
        self.max_pending_events = max_pending_events
        self.dropped_events = 0
        self.drivers: dict[str, Any] = {}
        self.max_pending_frames = max_pending_frames
        self._pending_frames = 0
        self._frames_lock = threading.Lock()
        self.dropped_frames = 0
        for name, driver in (drivers or {}).items():
            self.add(name, driver)
        if camera is not None:
            self.add("camera", camera)
        self.started = False

    def add(self, name: str, driver: Any) -> None:
        driver.emit = self._put
        self.drivers[name] = driver

    @classmethod
    def from_config(cls, config: dict, camera: StereoCamera | Any | None = None,
                    clock: Callable[[], float] = time.time) -> "DeviceSet":
        if not isinstance(config, dict):
            raise ValueError("device config must be a JSON object")
        unknown = set(config) - _SECTIONS
        if unknown:
            raise ValueError(f"device config: unknown sections {sorted(unknown)}; allowed {sorted(_SECTIONS)}")
        devices = cls()
        emit = devices._put
        if "rfid" in config:
            rfid = _options("rfid", config["rfid"], set(READERS) | {"map_id", "map_bounds", "rate_hz"})
            map_id = rfid.get("map_id")
            if map_id is not None and (isinstance(map_id, bool) or not isinstance(map_id, int)
                                       or not 0 <= map_id <= 0xFFFF):
                raise ValueError(f"rfid.map_id must be an integer 0..65535, got {map_id!r}")
            bounds = _map_bounds(rfid.get("map_bounds"))
            for reader in READERS:
                if rfid.get(reader):
                    devices.add(f"rfid_{reader}", PN532Reader(
                        rfid[reader], emit, reader=reader, map_id=rfid.get("map_id"),
                        map_bounds=bounds, rate_hz=float(rfid.get("rate_hz", 25.0)), clock=clock))
        if "wheels" in config:
            w = _options("wheels", config["wheels"], {"url", "address", "left", "invert_left", "invert_right",
                                                      "max_ticks_per_s", "baudrate", "rate_hz"}, {"url"})
            devices.add("wheels", RoboClawWheels(w.pop("url"), emit, clock=clock, **w))
        if "gyro" in config:
            g = _options("gyro", config["gyro"], {"url", "rate_hz"}, {"url"})
            devices.add("gyro", BNO055Gyro(g.pop("url"), emit, clock=clock, **g))
        if "head" in config:
            h = _options("head", config["head"], {"url", "pan_id", "tilt_id", "pan_sign", "tilt_sign",
                                                  "pan_offset", "tilt_offset", "baudrate", "rate_hz"}, {"url"})
            devices.add("head", DynamixelHead(h.pop("url"), emit, clock=clock, **h))
        users: dict[str, str] = {}
        for name, driver in devices.drivers.items():
            # Two devices on one port would be refused at open time ("in use"); say which now.
            key = os.path.realpath(driver.url) if "://" not in driver.url else driver.url
            if key in users:
                raise ValueError(f"device config: {users[key]} and {name} both use {driver.url}; "
                                 f"each device needs its own port")
            users[key] = name
        if camera is not None:
            devices.add("camera", camera)
        elif "camera" in config:
            devices.add("camera", camera_from_config(config["camera"], emit))
        return devices

    def _put(self, event) -> None:
        if isinstance(event, StereoFrame):
            with self._frames_lock:
                if self._pending_frames >= self.max_pending_frames:
                    self.dropped_frames += 1  # the consumer is behind: drop images, never ticks
                    return
                self._pending_frames += 1
        if self._queue.qsize() >= self.max_pending_events:
            # Nobody is reading (a stalled consumer): keep the newest, count what is lost.
            try:
                old = self._queue.get_nowait()
                self.dropped_events += 1
                if isinstance(old, StereoFrame):
                    with self._frames_lock:
                        self._pending_frames -= 1
            except queue.Empty:
                pass
        self._queue.put(event)

    def start(self) -> None:
        for driver in self.drivers.values():
            driver.start()
        self.started = True

    def close(self) -> None:
        for driver in self.drivers.values():
            try:
                driver.close()
            except Exception:  # one failing close must not leave the others running
                log.exception("closing %s failed", driver)
        self.started = False

    def __enter__(self) -> "DeviceSet":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def get(self, timeout: float | None = None):
        try:
            event = self._queue.get(timeout=timeout) if timeout != 0 else self._queue.get_nowait()
        except queue.Empty:
            return None
        if isinstance(event, StereoFrame):
            with self._frames_lock:
                self._pending_frames -= 1
        return event

    def health(self) -> dict:
        return {name: driver.health() for name, driver in self.drivers.items()}

    def command_head(self, pan: float, tilt: float) -> bool:
        head = self.drivers.get("head")
        if head is None:
            return False
        head.command(pan, tilt)
        return True

    def set_map(self, map_id: int | None, map_bounds: tuple[float, float, float, float] | None) -> None:
        """A new active map: readers validate tags against it from now on."""
        for name, driver in self.drivers.items():
            if isinstance(driver, PN532Reader):
                driver.map_id = map_id
                driver.map_bounds = tuple(map_bounds) if map_bounds is not None else None


class LogDeviceSet:
    """A sensor log played through the DeviceSet interface.

    With `realtime=False` (replay, evaluation) `get()` returns the next event at once and
    None when the log is exhausted — deterministic, so two replays give the same poses.
    With `realtime=True` events are released at their recorded pace after `start()`.
    """

    def __init__(self, logdir: str | Path, realtime: bool = False, speed: float = 1.0,
                 load_images: bool = True, cut_tail_ok: bool = False):
        self.logdir = Path(logdir)
        if not (self.logdir / "log.jsonl").is_file():
            raise FileNotFoundError(f"{self.logdir} is not a sensor log (no log.jsonl)")
        self.realtime = realtime
        self.speed = speed
        self.load_images = load_images
        self.cut_tail_ok = cut_tail_ok  # see read_log: a recording cut off by a power loss
        self.robot_file = read_robot_file(self.logdir)
        self._events: Iterator | None = None
        self._next = None
        self._t0_wall: float | None = None
        self._t0_log: float | None = None
        self.exhausted = False
        self.frames = 0
        self.last_seen: float | None = None
        self.head_commands: list[tuple[float, float]] = []
        self._lock = threading.RLock()

    def start(self) -> None:
        with self._lock:
            if self._events is None:
                self._events = read_log(self.logdir, load_images=self.load_images, cut_tail_ok=self.cut_tail_ok)
                self._t0_wall = time.monotonic()

    def close(self) -> None:
        with self._lock:
            if self._events is not None and hasattr(self._events, "close"):
                self._events.close()
            self._events = None
            self.exhausted = True

    def __enter__(self) -> "LogDeviceSet":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __iter__(self):
        self.start()
        while True:
            event = self.get(timeout=None if self.realtime else 0)
            if event is None:
                if self.exhausted:
                    return
                continue
            yield event

    def get(self, timeout: float | None = None):
        with self._lock:
            if self._events is None:
                self.start()
            if self._next is None:
                try:
                    self._next = next(self._events)  # type: ignore[arg-type]
                except StopIteration:
                    self.exhausted = True
                    return None
            event = self._next
            if self.realtime:
                if self._t0_log is None:
                    self._t0_log = event.t
                due = self._t0_wall + (event.t - self._t0_log) / self.speed  # type: ignore[operator]
                wait = due - time.monotonic()
                if wait > 0:
                    if timeout is not None and wait > timeout:
                        time.sleep(timeout)
                        return None
                    time.sleep(wait)
            self._next = None
            self.frames += 1
            self.last_seen = event.t
            return event

    def health(self) -> dict:
        return {"log": {"device": "log", "connected": not self.exhausted, "frames": self.frames,
                        "errors": 0, "last_seen": self.last_seen, "path": str(self.logdir)}}

    def command_head(self, pan: float, tilt: float) -> bool:
        # A recorded head cannot be moved; the command is kept so a replay can be inspected.
        self.head_commands.append((pan, tilt))
        return False

    def set_map(self, map_id, map_bounds) -> None:
        """Logged tag reads were validated when recorded; nothing to do."""


def record(devices: Any, writer, duration: float | None = None,
           stop: threading.Event | None = None, on_event: Callable[[object], None] | None = None) -> dict:
    """Pump events from a (started) device set into a LogWriter for `duration` seconds
    (or until `stop` is set / a log device set is exhausted). Returns counts per type."""
    deadline = None if duration is None else time.monotonic() + duration
    while True:
        if stop is not None and stop.is_set():
            break
        if deadline is not None and time.monotonic() >= deadline:
            break
        timeout = 0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic()))
        event = devices.get(timeout=timeout)
        if event is None:
            if getattr(devices, "exhausted", False):
                break
            continue
        if on_event is not None:
            on_event(event)
        writer.write(event)
    writer.flush()
    return dict(writer.counts)
