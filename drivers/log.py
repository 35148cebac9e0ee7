"""Sensor logs: record any run (real or simulated) and read it back as typed events.

Format (DESIGN.md): a directory holding `robot.json`, the files it names, and `log.jsonl`, one
JSON object a line ordered by `t` (seconds). Line types: `wheels`, `gyro`, `head`, `rfid`,
`stereo` (image paths relative to the log directory, under `frames/`), `truth`. Lines of an
unknown type are ignored; a malformed line raises `LogFormatError` naming its line number
(with `cut_tail_ok=True`, a last line cut off mid-write is a warning and the log ends there).
A stereo line whose image is missing or unreadable yields a `DeviceFault` (the camera's
fault, not the log's), so one lost frame does not end a replay.
"""
from __future__ import annotations

import heapq
import itertools
import json
import logging
import math
import os
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from drivers.events import (DeviceFault, GyroYaw, HeadAngles, StereoFrame, TagRead, Truth,
                            WheelTicks, event_record)

log = logging.getLogger(__name__)

LOG_NAME = "log.jsonl"
FRAMES_DIR = "frames"
READERS = ("left", "middle", "right")


class LogExistsError(FileExistsError):
    """The directory already holds a log; writing on would mix two runs."""


class LogFormatError(ValueError):
    """A line of log.jsonl does not follow the format; `line` is 1-based."""

    def __init__(self, path: Path, line: int, reason: str):
        super().__init__(f"{path}:{line}: {reason}")
        self.path = path
        self.line = line
        self.reason = reason


def _number(obj: dict, key: str) -> float:
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"field {key!r} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"field {key!r} must be finite, got {value!r}")
    return float(value)


def _integer(obj: dict, key: str) -> int:
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"field {key!r} must be an integer, got {value!r}")
    return value


def _string(obj: dict, key: str) -> str:
    value = obj.get(key)
    if not isinstance(value, str) or not value:
        raise ValueError(f"field {key!r} must be a non-empty string, got {value!r}")
    return value


def _frame_path(logdir: Path, rel: str) -> Path:
    # The check is lexical: a log line may not name a file outside its directory ("../x",
    # "/etc/x"), but a frames/ folder the user symlinked elsewhere (shared storage) is theirs.
    parts = Path(rel).parts
    if Path(rel).is_absolute() or ".." in parts:
        raise ValueError(f"frame path {rel!r} leaves the log directory")
    return logdir / rel


KNOWN_TYPES = frozenset({"wheels", "gyro", "head", "rfid", "truth", "stereo"})


def parse_line(obj: Any, logdir: Path, load_images: bool = True):
    """One decoded JSON line → an event, None (unknown type), or ValueError (malformed)."""
    if not isinstance(obj, dict):
        raise ValueError("a line must be a JSON object")
    kind = obj.get("type")
    if not isinstance(kind, str):
        raise ValueError("field 'type' is missing or not a string")
    if kind not in KNOWN_TYPES:
        return None  # unknown type: ignored by contract, whatever else the line holds
    t = _number(obj, "t")
    if kind == "wheels":
        return WheelTicks(t, _integer(obj, "left_ticks"), _integer(obj, "right_ticks"))
    if kind == "gyro":
        return GyroYaw(t, _number(obj, "yaw"))
    if kind == "head":
        return HeadAngles(t, _number(obj, "pan"), _number(obj, "tilt"))
    if kind == "rfid":
        reader = _string(obj, "reader")
        if reader not in READERS:
            raise ValueError(f"field 'reader' must be one of {READERS}, got {reader!r}")
        return TagRead(t, reader, _string(obj, "uid"), _number(obj, "x"), _number(obj, "y"))
    if kind == "truth":
        return Truth(t, _number(obj, "x"), _number(obj, "y"), _number(obj, "yaw"))
    if kind == "stereo":
        rel_left, rel_right = _string(obj, "left"), _string(obj, "right")
        paths = _frame_path(logdir, rel_left), _frame_path(logdir, rel_right)
        if not load_images:
            return StereoFrame(t, np.empty((0, 0, 3), np.uint8), np.empty((0, 0, 3), np.uint8),
                               source=(rel_left, rel_right))
        # (no imread of a missing file: OpenCV would print its own warning for each one)
        images = [cv2.imread(str(p), cv2.IMREAD_COLOR) if p.is_file() else None for p in paths]
        for rel, img in zip((rel_left, rel_right), images):
            if img is None:
                return DeviceFault(t, "camera", f"stereo frame {rel!r} is missing or unreadable")
        if images[0].shape != images[1].shape:
            return DeviceFault(t, "camera", f"stereo pair {rel_left!r}/{rel_right!r} differ in size")
        return StereoFrame(t, images[0], images[1], source=(rel_left, rel_right))
    return None  # unknown type: ignored by contract


def read_log(logdir: str | os.PathLike, load_images: bool = True, cut_tail_ok: bool = False) -> Iterator:
    """Yield the events of a sensor log in file order (DESIGN.md sensor-log format).

    Raises LogFormatError (with `.line`) on the first malformed line: bad JSON, a missing or
    mistyped field, a non-finite number, an unknown reader, or `t` going backwards.
    `cut_tail_ok`: a last line that is not JSON and has no newline (the recorder lost power
    mid-line) is logged as a warning and ends the log, instead of raising.
    """
    logdir = Path(logdir)
    path = logdir / LOG_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{logdir} is not a sensor log: {LOG_NAME} is missing")
    last_t = -math.inf
    with path.open("rb") as fh:
        for number, raw in enumerate(fh, start=1):
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise LogFormatError(path, number, f"not UTF-8 text (byte {exc.start})") from None
            if not text.strip():
                continue
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as exc:
                if cut_tail_ok and not raw.endswith(b"\n"):
                    # Only the file's last line lacks a newline: the recorder stopped mid-line
                    # (power cut, kill -9). Everything before it is a good log.
                    log.warning("%s:%d: last line cut off (%d bytes, no newline): ignored", path, number, len(raw))
                    return
                raise LogFormatError(path, number, f"not JSON ({exc.msg})") from None
            try:
                event = parse_line(obj, logdir, load_images)
            except ValueError as exc:
                raise LogFormatError(path, number, str(exc)) from None
            if event is None:
                continue
            if event.t < last_t:
                raise LogFormatError(path, number, f"t={event.t} goes back in time (previous {last_t})")
            last_t = event.t
            yield event


def read_robot_file(logdir: str | os.PathLike) -> dict | None:
    path = Path(logdir) / "robot.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text(encoding="utf-8"))


class LogWriter:
    """Write events to a sensor-log directory; stereo pairs become PNG files under frames/.

    Events from concurrent devices arrive out of order (a stereo pair is stamped at exposure
    but arrives after decoding or rendering), so lines are held in a reorder buffer
    `reorder_s` long and written sorted by `t`. Non-loggable events
    (DeviceFault, TagRejected) are counted, not written: the format has no line for them.
    """

    def __init__(self, logdir: str | os.PathLike, robot_file: dict | None = None,
                 files: dict[str, bytes | str] | None = None, reorder_s: float = 2.0,
                 image_ext: str = ".png", append: bool = False):
        self.logdir = Path(logdir)
        existing = self.logdir / LOG_NAME
        if not append and existing.exists() and existing.stat().st_size > 0:
            raise LogExistsError(f"{self.logdir} already holds a sensor log; "
                                 "choose a new directory (or append=True to continue it)")
        self.logdir.mkdir(parents=True, exist_ok=True)
        (self.logdir / FRAMES_DIR).mkdir(exist_ok=True)
        if robot_file is not None:
            (self.logdir / "robot.json").write_text(json.dumps(robot_file, indent=2), encoding="utf-8")
        for name, content in (files or {}).items():
            target = _frame_path(self.logdir, name)
            target.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(content, str):
                target.write_text(content, encoding="utf-8")
            else:
                target.write_bytes(content)
        self._fh = (self.logdir / LOG_NAME).open("a", encoding="utf-8")
        self._heap: list[tuple[float, int, dict]] = []
        self._seq = itertools.count()
        # Continue frame numbering when appending, so no earlier image is overwritten.
        self._frames = len(list((self.logdir / FRAMES_DIR).glob(f"*_left{image_ext}"))) if append else 0
        self._last_written = -math.inf
        self._newest = -math.inf
        self.reorder_s = reorder_s
        self.image_ext = image_ext
        self.counts: dict[str, int] = {}
        self.skipped = 0

    def write(self, event) -> None:
        if isinstance(event, StereoFrame):
            record = self._write_frames(event)
        else:
            record = event_record(event)
        if record is None:
            self.skipped += 1
            return
        self.counts[record["type"]] = self.counts.get(record["type"], 0) + 1
        heapq.heappush(self._heap, (record["t"], next(self._seq), record))
        self._newest = max(self._newest, record["t"])
        self._drain(self._newest - self.reorder_s)

    def _write_frames(self, frame: StereoFrame) -> dict:
        index = self._frames
        self._frames += 1
        names = []
        for side, image in (("left", frame.left), ("right", frame.right)):
            rel = f"{FRAMES_DIR}/{index:06d}_{side}{self.image_ext}"
            if not cv2.imwrite(str(self.logdir / rel), image):
                raise OSError(f"could not write {rel}")
            names.append(rel)
        return {"t": frame.t, "type": "stereo", "left": names[0], "right": names[1]}

    def _drain(self, until: float) -> None:
        while self._heap and self._heap[0][0] <= until:
            t, _, record = heapq.heappop(self._heap)
            if t < self._last_written:
                # Later than the reorder window allows: keep order, say so.
                log.warning("log line at t=%.6f arrived %.3f s late; stamped %.6f",
                            t, self._last_written - t, self._last_written)
                record = dict(record, t=self._last_written)
            self._last_written = record["t"]
            self._fh.write(json.dumps(record, separators=(",", ":")) + "\n")

    def flush(self) -> None:
        self._drain(math.inf)
        self._fh.flush()

    def close(self) -> None:
        if self._fh.closed:
            return
        self.flush()
        self._fh.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
