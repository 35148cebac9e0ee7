"""Stereo cameras as devices: OpenCV `VideoCapture` (UVC), an image-pair directory, or a callable.

- `UvcStereoCamera`: one side-by-side UVC stereo camera delivering a double-width frame
  (left half = left camera). MJPG is selected *before* the frame size, since many UVC
  cameras only offer the double-width size in MJPG and refuse it under the default YUYV.
- `DualUvcCamera`: two separate devices; `grab()` both first, then `retrieve()` both, so the
  two exposures are as close in time as the driver allows.
- `DirectoryCamera`: plays `NAME_left.png` / `NAME_right.png` pairs (any OpenCV format).
- `LogCamera`: plays the stereo pairs of a sensor log.
- `FunctionCamera`: frames from a callable (the simulator renders its pixels through this).

Every camera runs one thread, stamps each pair with the time it was grabbed, emits
`StereoFrame`, and turns a missing/corrupt frame into a `DeviceFault`, never an exception;
a lost device is released and reopened with back-off.
"""
from __future__ import annotations

import logging
import os
import re
import threading
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from drivers.events import DeviceFault, StereoFrame

log = logging.getLogger(__name__)


def _noop(event) -> None:
    pass


def split_side_by_side(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right halves of a double-width frame (raises ValueError if it is not one)."""
    if frame is None or frame.ndim not in (2, 3) or frame.shape[1] < 2 or frame.shape[1] % 2:
        raise ValueError(f"not a side-by-side frame: shape {None if frame is None else frame.shape}")
    if frame.ndim == 2:
        frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    half = frame.shape[1] // 2
    return np.ascontiguousarray(frame[:, :half]), np.ascontiguousarray(frame[:, half:])


def check_pair(left, right) -> None:
    """What every StereoFrame holds: two BGR uint8 images of one shape (ValueError if not),
    so a broken source is a DeviceFault here, not a crash in the pipeline's vision."""
    for side, image in (("left", left), ("right", right)):
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 \
                or image.shape[2] != 3 or min(image.shape[:2]) < 1:
            what = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
            raise ValueError(f"{side} image is not a BGR uint8 image: {what}")
    if left.shape != right.shape:
        raise ValueError(f"left {left.shape} and right {right.shape} differ")


class StereoCamera:
    """Base: a thread calling `capture()` at `rate_hz`; subclasses implement open/capture/release."""

    device = "camera"

    def __init__(self, emit: Callable[[object], None] | None = None, *, name: str = "camera",
                 rate_hz: float = 10.0, clock: Callable[[], float] = time.time, max_failures: int = 5):
        self.emit = emit or _noop
        self.name = name
        self.rate_hz = _positive_number(f"{name} ({self.device})", "rate_hz", rate_hz, 1000.0)
        self.clock = clock
        self.max_failures = max_failures
        self.frames = 0
        self.errors = 0
        self.reconnects = 0
        self.last_seen: float | None = None
        self.last_error: str | None = None
        self.opened = False
        self.finished = False  # a finite source (directory) ran out
        self._failures = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def open(self) -> None:
        self.opened = True

    def release(self) -> None:
        self.opened = False

    def capture(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        """One pair (t, left, right); None when a finite source is exhausted; raises on a bad frame."""
        raise NotImplementedError

    def fault(self, message: str) -> None:
        self.errors += 1
        self.last_error = message
        self.emit(DeviceFault(self.clock(), self.name, message))

    def step(self) -> bool:
        """Open if needed and deliver one pair (or one fault). False once the source ended."""
        if not self.opened:
            try:
                self.open()
            except (OSError, ValueError, cv2.error) as exc:
                self.fault(f"cannot open camera: {exc}")
                return True
        try:
            pair = self.capture()
            if pair is not None:
                check_pair(pair[1], pair[2])
        except (OSError, ValueError, cv2.error) as exc:
            self._failures += 1
            self.fault(f"bad frame: {exc}")
            if self._failures >= self.max_failures:
                self.release()  # treat as a lost device: reopen on the next step
                self.reconnects += 1
                self._failures = 0
            return True
        if pair is None:
            self.finished = True
            return False
        self._failures = 0
        t, left, right = pair
        self.frames += 1
        self.last_seen = t
        self.emit(StereoFrame(t, left, right))
        return True

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 — the thread is ending: health must say why
            message = f"camera thread ended ({type(exc).__name__}: {exc})"
            log.exception("%s (%s): %s", self.name, self.device, message)
            self.opened = False
            try:
                self.fault(message)
            except Exception:  # an emit that fails too: health still holds the message
                self.last_error = message

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        backoff = 0.05
        while not self._stop.is_set():
            began = time.monotonic()
            try:
                if not self.step():
                    break
            except Exception as exc:  # a source's bug must not silently end the camera thread
                message = f"camera error ({type(exc).__name__}: {exc}); reopening"
                if message != self.last_error:  # the traceback once, not at every retry
                    log.exception("%s (%s): %s", self.name, self.device, message)
                self.fault(message)
                self.release()
                self.reconnects += 1
            if not self.opened:
                self._stop.wait(backoff)
                backoff = min(backoff * 2, 1.0)
                continue
            backoff = 0.05
            self._stop.wait(max(0.0, period - (time.monotonic() - began)))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None
        self.release()

    def health(self) -> dict:
        return {"device": self.device, "connected": self.opened, "frames": self.frames,
                "running": self._thread is not None and self._thread.is_alive(),
                "errors": self.errors, "last_seen": self.last_seen, "last_error": self.last_error,
                "counters": {"reconnects": self.reconnects}, "finished": self.finished}


def _capture_source(source):
    """Device index (int or digit string) or path/URL/GStreamer string, as VideoCapture takes it."""
    if isinstance(source, str) and source.isdigit():
        return int(source)
    return source


def _request_mode(cap, fourcc: str | None, width: int | None, height: int | None, fps: float | None) -> None:
    """Ask a UVC device for a pixel format, size and rate (it may choose another mode)."""
    if fourcc:
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))  # before the size
    if width:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
    if height:
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    if fps:
        cap.set(cv2.CAP_PROP_FPS, fps)


class UvcStereoCamera(StereoCamera):
    """A side-by-side stereo UVC camera: `width` is the full double width."""

    device = "uvc_side_by_side"

    def __init__(self, source, width: int | None = None, height: int | None = None,
                 fps: float | None = None, fourcc: str = "MJPG", **kw):
        super().__init__(**kw)
        self.source = _capture_source(source)
        self.width, self.height, self.fps, self.fourcc = width, height, fps, fourcc
        self.cap: cv2.VideoCapture | None = None

    def open(self) -> None:
        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            cap.release()
            raise OSError(f"VideoCapture({self.source!r}) did not open")
        _request_mode(cap, self.fourcc, self.width, self.height, self.fps)
        got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if self.width and self.height and got != (self.width, self.height) and got != (0, 0):
            # The camera chose another mode (often: the size exists only in MJPG). Frames still
            # flow; split_side_by_side refuses them if they are not double-width.
            log.warning("camera %r gives %dx%d, not the requested %dx%d", self.source, *got,
                        self.width, self.height)
        self.cap = cap
        self.opened = True

    def release(self) -> None:
        if self.cap is not None:
            self.cap.release()
        self.cap = None
        self.opened = False

    def capture(self):
        assert self.cap is not None
        ok, frame = self.cap.read()
        t = self.clock()
        if not ok or frame is None:
            raise OSError("no frame from the camera (unplugged, or end of stream)")
        left, right = split_side_by_side(frame)
        return t, left, right


class DualUvcCamera(StereoCamera):
    """Two UVC devices: grab both, then retrieve both."""

    device = "uvc_dual"

    def __init__(self, left, right, width: int | None = None, height: int | None = None,
                 fps: float | None = None, fourcc: str = "MJPG", **kw):
        super().__init__(**kw)
        self.sources = (_capture_source(left), _capture_source(right))
        self.width, self.height, self.fps, self.fourcc = width, height, fps, fourcc
        self.caps: list[cv2.VideoCapture] = []

    def open(self) -> None:
        caps = []
        for source in self.sources:
            cap = cv2.VideoCapture(source)
            if not cap.isOpened():
                for c in caps + [cap]:
                    c.release()
                raise OSError(f"VideoCapture({source!r}) did not open")
            _request_mode(cap, self.fourcc, self.width, self.height, self.fps)
            caps.append(cap)
        self.caps = caps
        self.opened = True

    def release(self) -> None:
        for cap in self.caps:
            cap.release()
        self.caps = []
        self.opened = False

    def capture(self):
        grabbed = [cap.grab() for cap in self.caps]  # both exposures first
        t = self.clock()
        if not all(grabbed):
            raise OSError(f"grab failed on the {'left' if not grabbed[0] else 'right'} camera")
        frames = [cap.retrieve()[1] for cap in self.caps]
        if any(f is None for f in frames):
            raise OSError("retrieve returned no image")
        left, right = frames
        return t, left, right


_PAIR = re.compile(r"^(?P<name>.+)_left\.(?P<ext>png|jpe?g|bmp|tiff?)$", re.IGNORECASE)


def list_pairs(directory: str | os.PathLike) -> list[tuple[str, Path, Path]]:
    """(NAME, left, right) for every NAME_left.* with a matching NAME_right.*, sorted by NAME."""
    directory = Path(directory)
    pairs = []
    for path in sorted(directory.iterdir()):
        m = _PAIR.match(path.name)
        if not m:
            continue
        right = path.with_name(f"{m['name']}_right.{m['ext']}")
        if right.exists():
            pairs.append((m["name"], path, right))
    return pairs


class DirectoryCamera(StereoCamera):
    """Plays the image pairs of a directory at `rate_hz`, once (or looping)."""

    device = "directory"

    def __init__(self, directory: str | os.PathLike, loop: bool = False, **kw):
        super().__init__(**kw)
        self.directory = Path(directory)
        self.loop = loop
        self._pairs: list = []
        self._index = 0

    def open(self) -> None:
        if not self.directory.is_dir():
            raise OSError(f"{self.directory} is not a directory")
        self._pairs = list_pairs(self.directory)
        if not self._pairs:
            raise OSError(f"no NAME_left/NAME_right image pairs in {self.directory}")
        self.opened = True

    def capture(self):
        if self._index >= len(self._pairs):
            if not self.loop:
                return None
            self._index = 0
        name, left_path, right_path = self._pairs[self._index]
        self._index += 1
        left = cv2.imread(str(left_path), cv2.IMREAD_COLOR)
        right = cv2.imread(str(right_path), cv2.IMREAD_COLOR)
        if left is None or right is None:
            raise ValueError(f"pair {name!r} is missing or not a readable image")
        if left.shape != right.shape:
            raise ValueError(f"pair {name!r}: left {left.shape} and right {right.shape} differ")
        return self.clock(), left, right


class FunctionCamera(StereoCamera):
    """Pairs from `render() -> (left, right) | None` (None: nothing this time)."""

    device = "function"

    def __init__(self, render: Callable[[], tuple[np.ndarray, np.ndarray] | None], **kw):
        super().__init__(**kw)
        self.render = render

    def capture(self):
        t = self.clock()
        pair = self.render()
        if pair is None:
            raise ValueError("renderer produced no frame")
        left, right = pair
        return t, left, right


class LogCamera(StereoCamera):
    """Plays the stereo pairs of a sensor log (other line types are skipped), stamped with
    their recorded `t`; a missing or corrupt frame in the log is a DeviceFault."""

    device = "log"

    def __init__(self, logdir: str | os.PathLike, **kw):
        super().__init__(**kw)
        self.logdir = Path(logdir)
        self._events = None

    def open(self) -> None:
        from drivers.log import read_log

        if not (self.logdir / "log.jsonl").is_file():
            raise OSError(f"{self.logdir} is not a sensor log")
        self._events = read_log(self.logdir)
        self.opened = True

    def capture(self):
        for event in self._events:
            if isinstance(event, StereoFrame):
                return event.t, event.left, event.right
            if isinstance(event, DeviceFault):
                raise ValueError(event.message)
        return None


def _positive_number(owner: str, key: str, value: object, most: float) -> float:
    """`value` as a float if it is a number in (0, most]; a ValueError naming the option if not
    (a rate of 0 would divide by zero in the capture thread, a negative one run unthrottled)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= most:
        raise ValueError(f"{owner}: {key} must be a number in (0, {most:g}], got {value!r}")
    return float(value)


def camera_from_config(config: dict, emit: Callable[[object], None] | None = None) -> StereoCamera:
    """`{"kind": "uvc", "device": 0, "width", "height", "fps"}` | `{"kind": "dual", "left", "right", ...}`
    | `{"kind": "directory", "path", "loop"}` | `{"kind": "log", "path"}`; `rate_hz` for any."""
    if not isinstance(config, dict):
        raise ValueError(f"device config 'camera' must be an object, got {type(config).__name__}")
    config = dict(config)
    kind = config.pop("kind", "uvc")
    if not isinstance(kind, str):
        raise ValueError(f"device config 'camera': kind must be a string (uvc, dual, directory, log), got {kind!r}")
    owner = "device config 'camera'"
    rate = _positive_number(owner, "rate_hz", config.pop("rate_hz", 10.0), 1000.0)
    for key in ("width", "height"):
        value = config.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= 16384):
            raise ValueError(f"{owner}: {key} must be a whole number of pixels 1..16384, got {value!r}")
    if config.get("fps") is not None:
        _positive_number(owner, "fps", config["fps"], 1000.0)
    try:
        if kind == "uvc":
            return UvcStereoCamera(config.pop("device"), emit=emit, rate_hz=rate, **config)
        if kind == "dual":
            return DualUvcCamera(config.pop("left"), config.pop("right"), emit=emit, rate_hz=rate, **config)
        if kind == "directory":
            return DirectoryCamera(config.pop("path"), emit=emit, rate_hz=rate, **config)
        if kind == "log":
            return LogCamera(config.pop("path"), emit=emit, rate_hz=rate, **config)
    except KeyError as exc:
        raise ValueError(f"camera config of kind {kind!r} needs {exc}") from None
    except TypeError as exc:
        raise ValueError(f"camera config of kind {kind!r}: {exc}") from None
    raise ValueError(f"unknown camera kind {kind!r} (uvc, dual, directory, log)")
