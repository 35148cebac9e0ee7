"""The bus between pipelines (threads) and clients (asyncio, viz, the pose recorder).

Publishers are threads; `publish_pose` never blocks on a subscriber. Each subscriber keeps only
the latest pose per robot (coalescing: a slow client skips poses, it never falls behind) and a
bounded queue of events (map changes, device faults) whose oldest entries are dropped and
counted when a client does not keep up.
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
from collections import deque
from typing import Callable

log = logging.getLogger(__name__)


def _to_json(message: dict) -> str:
    """Serialised once per publish, shared by every client (20 clients cost one dumps, not 20)."""
    def default(o):
        if hasattr(o, "tolist"):
            return o.tolist()
        return str(o)
    return json.dumps(message, default=default, allow_nan=False, separators=(",", ":"))


class Subscription:
    def __init__(self, bus: "Bus", max_events: int = 256, events: bool = True):
        self._bus = bus
        self._wants_events = events
        self._lock = threading.Lock()
        self._poses: dict[str, tuple[dict, str]] = {}
        self._events: deque[tuple[dict, str]] = deque(maxlen=max_events)
        self._wakers: list[Callable[[], None]] = []
        self._sync_ready = threading.Event()
        self._woken = False
        self.coalesced_poses = 0
        self.dropped_events = 0
        self.closed = False

    # -- bus side -------------------------------------------------------------------------
    def _offer_pose(self, item: tuple[dict, str]) -> None:
        with self._lock:
            robot = item[0]["robot"]
            if robot in self._poses:
                self.coalesced_poses += 1
            self._poses[robot] = item
        self._wake()

    def _offer_lost(self, robot: str, item: tuple[dict, str]) -> None:
        """The robot lost its pose: a pose of it still pending is no longer true and is dropped,
        and the `lost` message goes out with the events."""
        with self._lock:
            self._poses.pop(robot, None)
        self._offer_event(item)

    def _offer_event(self, item: tuple[dict, str]) -> None:
        if not self._wants_events:
            return
        with self._lock:
            if len(self._events) == self._events.maxlen:
                self.dropped_events += 1
            self._events.append(item)
        self._wake()

    def _wake(self) -> None:
        # Wake each waiter once per batch: while a batch is pending and undrained, further
        # publishes only update it (no cross-thread wake-up per pose).
        with self._lock:
            if self._woken:
                return
            self._woken = True
        self._sync_ready.set()
        for w in list(self._wakers):
            w()

    # -- subscriber side ------------------------------------------------------------------
    def pending(self) -> int:
        with self._lock:
            return len(self._poses) + len(self._events)

    def _take(self) -> list[tuple[dict, str]]:
        with self._lock:
            out = list(self._events) + list(self._poses.values())
            self._events.clear()
            self._poses.clear()
            self._sync_ready.clear()
            self._woken = False
        return out

    def drain(self) -> list[dict]:
        """Everything pending, events first, then the latest pose of each robot."""
        return [m for m, _ in self._take()]

    def drain_text(self) -> list[str]:
        """The same, already serialised as JSON (for WebSocket clients)."""
        return [t for _, t in self._take()]

    def wait(self, timeout: float | None = None) -> list[dict]:
        """Block (a thread) until something is pending or `timeout`; returns the drained batch."""
        self._sync_ready.wait(timeout)
        return self.drain()

    async def next_batch(self, text: bool = False) -> list:
        """Await (asyncio) the next non-empty batch (of JSON strings with `text`)."""
        loop = asyncio.get_running_loop()
        ready = asyncio.Event()

        def waker() -> None:
            try:
                loop.call_soon_threadsafe(ready.set)
            except RuntimeError:  # loop closed while a pipeline published
                pass

        self._wakers.append(waker)
        try:
            while True:
                batch = self.drain_text() if text else self.drain()
                if batch:
                    return batch
                await ready.wait()
                ready.clear()
        finally:
            self._wakers.remove(waker)

    def close(self) -> None:
        self.closed = True
        self._bus._unsubscribe(self)
        with self._lock:
            self._woken = False
        self._wake()


REST_POSE_FIELDS = ("robot", "stamp", "frame", "x", "y", "yaw", "cov", "mode", "sources")


def rest_pose(pose: dict) -> dict:
    """DESIGN.md's REST pose and nothing else (a publisher's extra keys stay on the WebSocket)."""
    mode = pose.get("mode")
    return {"robot": str(pose["robot"]), "stamp": float(pose["stamp"]), "frame": "map", "x": float(pose["x"]),
            "y": float(pose["y"]), "yaw": float(pose["yaw"]), "cov": [float(c) for c in pose["cov"]],
            "mode": None if mode is None else str(mode), "sources": list(pose.get("sources") or [])}


class Bus:
    def __init__(self):
        self._lock = threading.Lock()
        self._latest: dict[str, dict] = {}
        self._latest_rest_json: dict[str, str] = {}     # filled on first ask, per published pose
        self._latest_items: dict[str, tuple[dict, str]] = {}
        self._lost: dict[str, dict] = {}                 # robot -> its `lost` message, until its next pose
        self._listeners: dict[str, list[Callable[[dict], None]]] = {}
        self._subs: list[Subscription] = []
        self.rejected_poses = 0

    def publish_pose(self, pose: dict) -> None:
        """A pose in DESIGN.md's REST shape; a pose without a robot or with non-finite numbers is
        dropped with a warning so one bad estimate cannot poison every client."""
        try:
            robot = str(pose["robot"])
            nums = [float(pose[k]) for k in ("x", "y", "yaw", "stamp")] + [float(c) for c in pose["cov"]]
            if len(pose["cov"]) != 9 or not all(math.isfinite(v) for v in nums):
                raise ValueError("non-finite value or a covariance that is not 9 numbers")
        except (KeyError, TypeError, ValueError) as exc:
            self.rejected_poses += 1
            log.warning("bus: dropped a malformed pose (%s)", exc)
            return
        pose = dict(pose, robot=robot, frame=pose.get("frame", "map"))
        pose.pop("type", None)
        # On the stream a pose message IS DESIGN.md's pose, tagged with its type (so `msg["x"]`
        # works for a client written to DESIGN.md, and map/device messages can share the socket).
        message = {"type": "pose", **pose}
        try:
            item = (message, _to_json(message))
        except (TypeError, ValueError) as exc:
            self.rejected_poses += 1
            log.warning("bus: dropped a pose that is not JSON (%s)", exc)
            return
        with self._lock:
            self._latest[robot] = pose
            self._latest_items[robot] = item
            self._latest_rest_json.pop(robot, None)
            self._lost.pop(robot, None)
            subs = list(self._subs)
        for s in subs:
            s._offer_pose(item)

    def mark_lost(self, robot: str, stamp: float | None = None, message: str = "") -> None:
        """The robot's estimator has no pose any more: its last pose stops being served (REST
        answers 503, `/api/robots` says LOST) and subscribers get `{"type": "lost", "robot",
        "stamp", "message"}` instead of a stale pose, until the robot's next pose."""
        robot = str(robot)
        lost = {"type": "lost", "robot": robot,
                "stamp": float(stamp) if isinstance(stamp, (int, float)) and math.isfinite(stamp) else None,
                "message": str(message)}
        item = (lost, _to_json(lost))
        with self._lock:
            self._latest.pop(robot, None)
            self._latest_items.pop(robot, None)
            self._latest_rest_json.pop(robot, None)
            self._lost[robot] = lost
            subs = list(self._subs)
        for s in subs:
            s._offer_lost(robot, item)

    def lost(self, robot: str) -> dict | None:
        """The `lost` message of a robot that has lost its pose (None while it has one, or never had)."""
        with self._lock:
            return self._lost.get(robot)

    def publish_event(self, kind: str, data: dict) -> None:
        """`{"type": kind, **data}`, e.g. ("map", {"version": 3}) or ("device", {"robot", "device", "status", "message"})."""
        message = {"type": kind, **data}
        try:
            item = (message, _to_json(message))
        except (TypeError, ValueError) as exc:
            log.warning("bus: dropped a %s event that is not JSON (%s)", kind, exc)
            return
        with self._lock:
            subs = list(self._subs)
            listeners = list(self._listeners.get(kind, ()))
        for s in subs:
            s._offer_event(item)
        for fn in listeners:
            try:
                fn(message)
            except Exception:  # a listener's failure is its own, never the publisher's
                log.exception("bus: a %s listener failed", kind)

    def on_event(self, kind: str, fn: Callable[[dict], None]) -> None:
        """Call `fn(message)` (on the publisher's thread, so keep it short) for every `kind` event."""
        with self._lock:
            self._listeners.setdefault(kind, []).append(fn)

    def latest_pose(self, robot: str) -> dict | None:
        with self._lock:
            return self._latest.get(robot)

    def latest_pose_json(self, robot: str) -> str | None:
        """The latest pose as the REST answer's JSON: serialised once per published pose however many
        clients ask (the pose endpoint is the service's hottest read)."""
        with self._lock:
            pose = self._latest.get(robot)
            text = self._latest_rest_json.get(robot)
        if pose is None or text is not None:
            return text
        text = _to_json(rest_pose(pose))
        with self._lock:
            if self._latest.get(robot) is pose:    # not replaced meanwhile
                self._latest_rest_json[robot] = text
        return text

    def latest_poses(self) -> dict[str, dict]:
        with self._lock:
            return dict(self._latest)

    def subscribe(self, max_events: int = 256, replay_latest: bool = True, events: bool = True) -> Subscription:
        """A new subscriber; with `events=False` it gets poses only."""
        sub = Subscription(self, max_events=max_events, events=events)
        with self._lock:
            self._subs.append(sub)
            latest = list(self._latest_items.values()) if replay_latest else []
        for item in latest:
            sub._offer_pose(item)
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    @property
    def subscriber_count(self) -> int:
        with self._lock:
            return len(self._subs)
