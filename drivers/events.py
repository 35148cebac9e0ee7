"""Typed, timestamped device events: what every driver (real, emulated or replayed) emits.

They mirror the sensor-log line types of DESIGN.md one to one, so a recorded log and a live
device set look the same to the pipeline. SI units, REP 103 frames: angles in radians,
counter-clockwise positive; coordinates in the `map` frame, metres. `t` is seconds on the
clock of the device set (``time.time()`` when live, the log's `t` on replay).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Union

import numpy as np


@dataclass(frozen=True)
class WheelTicks:
    """Cumulative signed encoder counts, unwrapped by the driver; both grow driving forward."""

    t: float
    left_ticks: int
    right_ticks: int


@dataclass(frozen=True)
class GyroYaw:
    """Heading of base_link, counter-clockwise positive, arbitrary zero, wrapped to (-pi, pi]."""

    t: float
    yaw: float


@dataclass(frozen=True)
class HeadAngles:
    """Head pan (about z, CCW positive) and tilt (about y, positive looks down), radians."""

    t: float
    pan: float
    tilt: float


@dataclass(frozen=True)
class TagRead:
    """A floor tag read by one reader, decoded and validated: map coordinates in metres."""

    t: float
    reader: str  # "left" | "middle" | "right"
    uid: str  # hex, upper case, as the reader reports the NFCID1
    x: float
    y: float


@dataclass(frozen=True)
class TagRejected:
    """A tag was read but its record is not usable (another map, bad check, outside the map)."""

    t: float
    reader: str
    uid: str
    reason: str  # a drivers.tag_format.RejectReason value
    detail: str = ""


@dataclass(frozen=True, eq=False)
class StereoFrame:
    """A raw (unrectified) stereo pair, BGR uint8 arrays of equal shape."""

    t: float
    left: np.ndarray = field(repr=False)
    right: np.ndarray = field(repr=False)
    # Where the pair came from when replayed (log-relative paths); None when live.
    source: tuple[str, str] | None = None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StereoFrame):
            return NotImplemented
        return (
            self.t == other.t
            and np.array_equal(self.left, other.left)
            and np.array_equal(self.right, other.right)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Truth:
    """Ground-truth pose of base_link in map (simulated logs only)."""

    t: float
    x: float
    y: float
    yaw: float


@dataclass(frozen=True)
class DeviceFault:
    """A device misbehaved (timeout, bad frame, unplugged, corrupt image); the driver recovers."""

    t: float
    device: str
    message: str


Event = Union[WheelTicks, GyroYaw, HeadAngles, TagRead, TagRejected, StereoFrame, Truth, DeviceFault]

# Log line "type" for each event class that has one in DESIGN.md's sensor-log format.
LOG_TYPES: dict[type, str] = {
    WheelTicks: "wheels",
    GyroYaw: "gyro",
    HeadAngles: "head",
    TagRead: "rfid",
    StereoFrame: "stereo",
    Truth: "truth",
}


def event_record(event: Any) -> dict | None:
    """The log-line dict of a non-image event (None for events the log format has no line for)."""
    if isinstance(event, WheelTicks):
        return {"t": event.t, "type": "wheels", "left_ticks": int(event.left_ticks),
                "right_ticks": int(event.right_ticks)}
    if isinstance(event, GyroYaw):
        return {"t": event.t, "type": "gyro", "yaw": float(event.yaw)}
    if isinstance(event, HeadAngles):
        return {"t": event.t, "type": "head", "pan": float(event.pan), "tilt": float(event.tilt)}
    if isinstance(event, TagRead):
        return {"t": event.t, "type": "rfid", "reader": event.reader, "uid": event.uid,
                "x": float(event.x), "y": float(event.y)}
    if isinstance(event, Truth):
        return {"t": event.t, "type": "truth", "x": float(event.x), "y": float(event.y),
                "yaw": float(event.yaw)}
    return None
