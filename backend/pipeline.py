"""Drives one robot: device events in, fused poses out (Moonraker-style: factory + start/close).

Two layers:

- `Localizer` is synchronous and deterministic: it turns device events (`drivers.events`)
  into typed measurements (`backend.localization.measurements`) — wheel ticks into odometry
  increments, gyro readings, floor-tag reads (a pass over one tag becomes one fix at the
  pass's middle), stereo pairs through VISION's `locate` into sign observations carried to
  `base_link` by GEOMETRY's head chain — and feeds the estimator. Replay uses it directly,
  so two replays of a log give identical poses.
- `RobotPipeline` runs a `Localizer` over a live `DeviceSet`: an event thread, a vision
  worker that always takes the newest stereo pair (stale ones are dropped and counted, never
  queued), a pose publisher at ≥ 50 Hz, and the head command that turns the camera when the
  robot is LOST and sees fewer than three signs.

A failed optional device (camera, head, RFID) is a warning in `device_health()`, never a crash.
"""
from __future__ import annotations

import bisect
import inspect
import logging
import math
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from backend.localization.estimator import LOST, Estimator, EstimatorConfig
from backend.localization.measurements import (
    GyroHeading,
    GyroZeroReset,
    LandmarkFix,
    MultiLandmarkFix,
    OdometryIncrement,
    SetPose,
    TagFix,
    observation_from_camera,
)

log = logging.getLogger(__name__)

PUBLISH_PERIOD_S = 0.016           # 62.5 Hz on a fixed schedule: ≥ 50 Hz even with jitter
TAG_PASS_GAP_S = 0.35              # reads of one tag closer than this are one pass over it
SIGN_HEIGHT_TOLERANCE = 0.35       # m: a "sign" far off its table's sign height is not that sign
HEAD_SEARCH_STEP = math.radians(50.0)   # without a calibration to take the field of view from
HEAD_SEARCH_LIMIT = math.radians(150.0)
# A hobby-class pan servo turns ~60° in 0.2 s; a frame captured this long after the command is
# taken at the new bearing (a smeared frame in between reads nothing and is not counted).
HEAD_SETTLE_S = 0.35
HEAD_SEARCH_OVERLAP = 0.8          # step = 80 % of the field of view: a sign at one edge is whole in the next


_DEVICE_OF_EVENT = {"WheelTicks": "wheels", "GyroYaw": "gyro", "HeadAngles": "head", "StereoFrame": "camera"}


@dataclass
class LocalizerConfig:
    """Sensor noise that is not in the measurements themselves."""

    gyro_sigma: float = math.radians(0.25)
    # m per axis: where under the antenna the tag was. A 2.2 cm antenna reads a 2.8 cm tag
    # once half its area overlaps (paper §4.1): a ±14 mm, diamond-like zone, σ ≈ 6 mm.
    tag_sigma: float = 0.006
    # The stereo point's covariance is VISION's × stereo_cov_scale + min_stereo_sigma² per axis.
    # Measured against the truth on held-out simulated logs with real vision (`bench/engine.py
    # --sign-nees`, seeds 7100–7111: 673 signs; 7120–7127: 547), VISION's covariance alone
    # (scale 1, no floor) looks χ²₃-honest on average (NEES mean 3.04 / 2.42, 94.2 / 94.5 % in
    # the 95 % ellipse) but only as a mix of two wrongs: signs nearer than 2.5 m err 3–7 mm rms
    # where it claims σ 1–4 mm (68–87 % inside), farther ones err less than claimed (99–100 %
    # inside, median |e|/σ 0.4 instead of 0.67). As the only stereo noise (1 mm floor) its sign
    # fixes were 81.7 / 91.5 % inside within 2 m, 98.4 / 98.7 % beyond 3.5 m. A quarter of its
    # variance (σ/2, the far signs' ratio) plus a 5 mm floor (the near signs' error) fits both
    # ends: sign-fix 2-D NEES with the true yaw (χ²₂: 95 % ≤ 5.99) p95 5.76 / 5.38, 95.7 / 96.3 %
    # inside, 92.3–98.8 % in each range band; with the estimator's yaw and its variance p95
    # 4.59 / 3.67 (97.1 / 97.7 %). Scale and floor were chosen on seeds 5000–5011, so these are
    # independent checks; tests/engine/test_sign_fix_nees.py holds them on fresh seeds.
    stereo_cov_scale: float = 0.25
    min_stereo_sigma: float = 0.005     # m floor on the stereo point's standard deviation, see above
    # Pan/tilt read-back σ: measured, read against true angles at 1220 frames of seeds 7100–7127,
    # 0.146° rms in pan and 0.12–0.13° in tilt (potentiometer noise + zero offset); was a 0.3°
    # guess, which left the sign fixes pessimistic (97.5 / 97.8 % inside instead of 95.7 / 96.3 %).
    head_sigma: float = math.radians(0.15)


def _observation_dict(sign) -> dict:
    """A vision observation as plain JSON-able numbers (camera frame, metres; pixels)."""
    def num(v):
        return None if v is None else [float(x) for x in np.asarray(v, dtype=float).reshape(-1)]
    return {"number": getattr(sign, "number", None), "position": num(getattr(sign, "position", None)),
            "center_px": num(getattr(sign, "center_px", None)),
            "radius_px": (None if getattr(sign, "radius_px", None) is None else float(sign.radius_px)),
            "score": (None if getattr(sign, "score", None) is None else float(sign.score))}


_ACCEPTS_NUMBERS: dict = {}


def call_locate(locate: Callable, left, right, calib, numbers):
    """`locate(left, right, calib, numbers=...)` when the function takes the candidate numbers.

    VISION reads a sign against a template per candidate number: the map's dozen numbers cost
    a fraction of all 999 (no bank of 999 built per process, fewer products per sign). A
    stand-in locate without that parameter is called plainly.
    """
    takes = _ACCEPTS_NUMBERS.get(locate)
    if takes is None:
        try:
            params = inspect.signature(locate).parameters
            takes = "numbers" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())
        except (TypeError, ValueError):
            takes = False
        try:
            _ACCEPTS_NUMBERS[locate] = takes
        except TypeError:       # unhashable callable: ask again next time
            pass
    if takes and numbers:
        return locate(left, right, calib, numbers=numbers)
    return locate(left, right, calib)


class Localizer:
    """Events → measurements → estimator, synchronously. Not thread-safe: one caller at a time."""

    def __init__(self, robot_file: dict, map_file: dict, calib=None, locate: Callable | None = None,
                 config: LocalizerConfig | None = None, estimator_config: EstimatorConfig | None = None):
        from backend.localization.frames import RobotGeometry

        self.geometry = RobotGeometry.from_robot_file(robot_file)
        self.config = config or LocalizerConfig()
        ec = estimator_config or EstimatorConfig()
        ec.wheel_base = self.geometry.wheel_base
        self.estimator = Estimator(ec)
        self.calib = calib
        self._locate = locate
        self.tables: dict[int, dict] = {}
        self.update_map(map_file)
        self._last_ticks: tuple[float, int, int] | None = None
        self._head: list[tuple[float, float, float]] = []     # (t, pan, tilt), recent
        self._tag_pass: dict[str, dict] = {}                    # reader -> current pass
        self.counters = {"frames": 0, "frames_dropped": 0, "signs_seen": 0, "signs_unknown": 0,
                         "signs_unreadable": 0, "signs_no_range": 0, "signs_wrong_height": 0, "signs_duplicated": 0,
                         "vision_errors": 0, "tag_reads": 0, "tag_unknown_reader": 0, "faults": 0,
                         "clock_steps": 0}
        self._stamps: dict[str, tuple[float, float]] = {}      # device -> (last stamp, last interval)
        self._clock_offset: dict[str, float] = {}              # device -> s added to its stamps
        self.last_signs_in_view = 0
        self.last_observations: list[dict] = []
        self.last_frame_t: float | None = None
        self.faults: list[dict] = []

    # ------------------------------------------------------------------ map
    def update_map(self, map_file: dict) -> None:
        tables = {}
        for tb in map_file.get("tables", []):
            try:
                n = int(tb["number"])
                x, y = float(tb["x"]), float(tb["y"])
                h = float(tb.get("sign_height", 1.2))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"map file: a table entry is invalid ({exc}): {tb!r}") from None
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(h)):
                raise ValueError(f"map file: table {n} has non-finite coordinates")
            tables[n] = {"x": x, "y": y, "sign_height": h}
        self.tables = tables
        # What vision may read: only the numbers on this map (rebuilt with every map edit).
        self.numbers = tuple(sorted(tables))

    # ------------------------------------------------------------------ clock
    @staticmethod
    def device_key(event) -> str | None:
        """Which device's stamps an event continues (one device's events come in order)."""
        name = type(event).__name__
        if name == "TagRead":
            return f"rfid:{event.reader}"
        return _DEVICE_OF_EVENT.get(name)

    def clock_offset(self, device: str) -> float:
        return self._clock_offset.get(device, 0.0)

    def device_time(self, device: str, t: float) -> float:
        """A device's stamp on one continuous timeline.

        The drivers stamp with the host's wall clock, which an NTP step can set back. One
        device's events come in order, so a stamp earlier than that device's previous one is
        such a step: from then on its stamps are shifted to continue where they were (by its
        last interval). Otherwise wheel ticks would be dropped as out of order until the clock
        caught up, and gyro readings and fixes inserted into the past as if late.
        """
        if not math.isfinite(t):
            return t
        off = self._clock_offset.get(device, 0.0)
        tc = t + off
        last = self._stamps.get(device)
        if last is not None and tc < last[0]:
            step = last[0] - tc
            off += step + last[1]
            tc = t + off
            self._clock_offset[device] = off
            self.counters["clock_steps"] += 1
            self.faults.append({"t": tc, "device": device, "message": f"clock stepped back {step:.3f} s"})
            del self.faults[:-20]
            log.warning("%s: stamps stepped back by %.3f s (host clock set back?); continuing its timeline",
                        device, step)
        interval = 0.0 if last is None else min(max(tc - last[0], 0.0), 0.1)
        self._stamps[device] = (tc, interval)
        return tc

    # ------------------------------------------------------------------ events
    def handle(self, event) -> None:
        """Feed one device event (any type of `drivers.events`)."""
        name = type(event).__name__
        device = self.device_key(event) if name != "StereoFrame" else None     # frames: in observe()
        if device is not None:
            t = self.device_time(device, float(event.t))
            if t != event.t:
                event = replace(event, t=t)
        if name == "WheelTicks":
            self.on_wheels(event)
        elif name == "GyroYaw":
            self.estimator.process(GyroHeading(event.t, float(event.yaw), self.config.gyro_sigma ** 2))
        elif name == "HeadAngles":
            self.on_head(event)
        elif name == "TagRead":
            self.on_tag(event)
        elif name == "StereoFrame":
            self.on_frame(event)
        elif name == "DeviceFault":
            self.counters["faults"] += 1
            self.faults.append({"t": event.t, "device": event.device, "message": event.message})
            del self.faults[:-20]
            if "heading zero changed" in str(event.message):
                # DEVICES' BNO055 driver says so after a chip reset: the old gyro zero is void.
                self.estimator.process(GyroZeroReset(float(event.t) + self.clock_offset("gyro")))
        # Truth, TagRejected and unknown events carry nothing for the estimator.

    def on_wheels(self, ev) -> None:
        self._flush_tag_passes(ev.t)
        if self._last_ticks is None:
            self._last_ticks = (ev.t, int(ev.left_ticks), int(ev.right_ticks))
            return
        t0, l0, r0 = self._last_ticks
        if ev.t <= t0:
            return
        g = self.geometry
        k = 2.0 * math.pi * g.wheel_radius / g.ticks_per_rev
        dl, dr = (int(ev.left_ticks) - l0) * k, (int(ev.right_ticks) - r0) * k
        self._last_ticks = (ev.t, int(ev.left_ticks), int(ev.right_ticks))
        # More than the robot could drive in the step (≥ 2 m however short): an encoder reset, not
        # motion. A step that ends an outage may be long; its ticks are the outage's real motion.
        limit = max(2.0, 2.0 * self.estimator.config.max_speed * (ev.t - t0))
        if abs(dl) > limit or abs(dr) > limit:
            log.warning("wheel ticks jumped by %.2f/%.2f m in %.2f s at t=%.3f; ignoring that step",
                        dl, dr, ev.t - t0, ev.t)
            self.counters["faults"] += 1
            return
        self.estimator.process(OdometryIncrement(ev.t, t0, dl, dr))

    def on_head(self, ev) -> None:
        self._head.append((ev.t, float(ev.pan), float(ev.tilt)))
        if len(self._head) > 400:
            del self._head[:200]

    def head_at(self, t: float) -> tuple[float, float] | None:
        """Head angles at time t, interpolated between readings."""
        if not self._head:
            return None
        times = [h[0] for h in self._head]
        i = bisect.bisect_left(times, t)
        if i <= 0:
            return self._head[0][1:]
        if i >= len(self._head):
            return self._head[-1][1:]
        (ta, pa, la), (tb, pb, lb) = self._head[i - 1], self._head[i]
        a = 0.0 if tb <= ta else (t - ta) / (tb - ta)
        return pa + a * (pb - pa), la + a * (lb - la)

    def on_tag(self, ev) -> None:
        self.counters["tag_reads"] += 1
        if ev.reader not in self.geometry.readers:
            self.counters["tag_unknown_reader"] += 1
            return
        cur = self._tag_pass.get(ev.reader)
        if cur is not None and (cur["uid"] != ev.uid or ev.t - cur["t1"] > TAG_PASS_GAP_S):
            self._emit_tag_pass(ev.reader)
            cur = None
        if cur is None:
            self._tag_pass[ev.reader] = {"uid": ev.uid, "t0": ev.t, "t1": ev.t, "x": ev.x, "y": ev.y}
        else:
            cur["t1"] = ev.t

    def _flush_tag_passes(self, t: float) -> None:
        for reader, cur in list(self._tag_pass.items()):
            if t - cur["t1"] > TAG_PASS_GAP_S:
                self._emit_tag_pass(reader)

    def _emit_tag_pass(self, reader: str) -> None:
        cur = self._tag_pass.pop(reader)
        # The reader was over the tag for the whole pass; its middle is the best single time.
        t_mid = 0.5 * (cur["t0"] + cur["t1"])
        s = self.config.tag_sigma
        self.estimator.process(TagFix(t_mid, reader, cur["uid"], (cur["x"], cur["y"]),
                                      self.geometry.readers[reader], np.eye(2) * s * s))

    def flush(self) -> None:
        """End of input: emit what is pending."""
        for reader in list(self._tag_pass):
            self._emit_tag_pass(reader)

    def on_frame(self, ev) -> None:
        if self._locate is None or self.calib is None:
            return
        self.counters["frames"] += 1
        try:
            signs = call_locate(self._locate, ev.left, ev.right, self.calib, self.numbers)
        except Exception as exc:  # noqa: BLE001 — a bad frame is the camera's fault, not ours
            self.counters["vision_errors"] += 1
            log.warning("vision failed on the frame at t=%.3f: %s", ev.t, exc)
            return
        self.observe(ev.t, signs)

    def observe(self, t: float, signs) -> None:
        """Sign observations of the stereo pair captured at t → a landmark fix (possibly late)."""
        t = self.device_time("camera", float(t))
        self.last_frame_t = t
        head = self.head_at(t)
        if head is None:
            head = (0.0, 0.0)
        pan, tilt = head
        observations = []
        numbers = [s.number for s in signs if s.number is not None]
        dup = {n for n in numbers if numbers.count(n) > 1}
        for s in signs:
            self.counters["signs_seen"] += 1
            if s.number is not None and s.number in dup:
                self.counters["signs_duplicated"] += 1
                continue
            obs, refused = self.sign_observation(s, pan, tilt)
            if obs is None:
                self.counters[refused] += 1
                continue
            observations.append(obs)
        self.last_signs_in_view = len(observations)
        self.last_observations = [_observation_dict(sg) for sg in signs]
        if not observations:
            return
        if len(observations) == 1:
            fix = LandmarkFix(t, observations[0], p_camera=None, pan=pan, tilt=tilt)
        else:
            fix = MultiLandmarkFix(t, tuple(observations))
        self.estimator.process(fix)

    def sign_observation(self, s, pan: float, tilt: float):
        """One vision sign → (`LandmarkObservation` in base_link, None), or (None, the counter
        that says why it is not one). The engine's stereo noise model is applied here: VISION's
        camera-frame covariance × `stereo_cov_scale` + the `min_stereo_sigma` floor, carried
        through the head chain with `head_sigma` on pan and tilt (paper eq. 9–10)."""
        cfg = self.config
        if s.number is None:
            return None, "signs_unreadable"
        table = self.tables.get(int(s.number))
        if table is None:
            return None, "signs_unknown"
        if getattr(s, "position", None) is None or getattr(s, "cov", None) is None:
            return None, "signs_no_range"      # read but no disparity: no 3-D point
        p_cam = np.asarray(s.position, dtype=float).reshape(-1)
        cov_cam = np.asarray(s.cov, dtype=float).reshape(-1)
        if p_cam.size != 3 or cov_cam.size != 9:
            return None, "signs_unreadable"
        cov_cam = cov_cam.reshape(3, 3)
        if not (np.all(np.isfinite(p_cam)) and np.all(np.isfinite(cov_cam))) or p_cam[2] <= 0:
            return None, "signs_unreadable"
        cov_cam = cfg.stereo_cov_scale * 0.5 * (cov_cam + cov_cam.T) + np.eye(3) * cfg.min_stereo_sigma ** 2
        try:
            obs = observation_from_camera(int(s.number), (table["x"], table["y"]), p_cam, cov_cam,
                                          pan, tilt, self.geometry.head, cfg.head_sigma,
                                          score=getattr(s, "score", None))
        except ValueError:
            return None, "signs_unreadable"
        z = float(self.geometry.T_base_camera(pan, tilt).apply(p_cam)[2])
        if abs(z - table["sign_height"]) > SIGN_HEIGHT_TOLERANCE + 3 * math.sqrt(cov_cam[1, 1]):
            return None, "signs_wrong_height"
        return obs, None

    def set_pose(self, t: float, x: float, y: float, yaw: float, cov=None) -> None:
        kw = {} if cov is None else {"cov": np.asarray(cov, dtype=float).reshape(3, 3)}
        self.estimator.process(SetPose(t, float(x), float(y), float(yaw), **kw))

    def pose(self, now: float | None = None) -> dict | None:
        return self.estimator.pose(now)

    def diagnostics(self) -> dict:
        d = self.estimator.diagnostics()
        d.update({"counters": dict(self.counters), "signs_in_view": self.last_signs_in_view,
                  "observations": list(self.last_observations), "frame_t": self.last_frame_t,
                  # The stereo points of the last pair (left camera optical frame, m), for the 3-D view.
                  "point_cloud": [o["position"] for o in self.last_observations if o.get("position") is not None],
                  "faults": list(self.faults)})
        if self._head:
            t, pan, tilt = self._head[-1]
            d["head"] = {"t": t, "pan": pan, "tilt": tilt}
        return d


class PublishSchedule:
    """Fixed-rate deadlines for the pose publisher: jitter in one period is made up in the next,
    and a long stall restarts the schedule instead of bursting to catch up."""

    def __init__(self, period: float = PUBLISH_PERIOD_S, now: float = 0.0):
        self.period = period
        self.next_due = now

    def timeout(self, now: float) -> float:
        return max(0.0, min(self.period, self.next_due - now))

    def due(self, now: float) -> bool:
        if now < self.next_due:
            return False
        self.next_due += self.period
        if self.next_due < now:
            self.next_due = now + self.period
        return True


class RobotPipeline:
    """One robot, live: a DeviceSet's events through a Localizer, poses to `publish`."""

    def __init__(self, name: str, robot_file: dict, map_file: dict, calib, devices,
                 publish: Callable[[dict], None], on_event: Callable[[str, dict], None] | None = None,
                 locate: Callable | None = None, clock: Callable[[], float] = time.time):
        if locate is None and calib is not None:
            try:
                from backend.vision.locate import locate as vision_locate
                locate = vision_locate
            except ImportError:
                log.warning("vision is not available: robot %s runs on odometry and RFID only", name)
        self.name = name
        self.devices = devices
        self.publish = publish
        self.on_event = on_event
        self.clock = clock
        self.localizer = Localizer(robot_file, map_file, calib, locate=None)
        self._locate = locate
        self.calib = calib
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._frame_ready = threading.Condition()
        self._pending_frame = None
        self._threads: list[threading.Thread] = []
        self._published = 0
        self._serving_pose = False   # a pose of this robot is out there (published, not yet withdrawn)
        self._events_seen = 0
        self._n_events_reported = 0
        self._head_search = {"t": -1e9, "pan": 0.0, "dir": 1.0}
        self._latest_frame: dict | None = None
        self.warnings: list[str] = []
        # The sensors' clock, read off their stamps: the newest stamp and when (monotonic) it came.
        self._newest_stamp: float | None = None
        self._newest_arrival = 0.0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        try:
            self.devices.start()
        except Exception as exc:  # noqa: BLE001 — the robot keeps running on what works
            self.warnings.append(f"device set did not start cleanly: {exc}")
            log.warning("robot %s: device set did not start cleanly: %s", self.name, exc)
        self._stop.clear()
        self._threads = [threading.Thread(target=self._event_loop, name=f"{self.name}-events", daemon=True),
                         threading.Thread(target=self._vision_loop, name=f"{self.name}-vision", daemon=True)]
        for th in self._threads:
            th.start()

    def close(self) -> None:
        self._stop.set()
        with self._frame_ready:
            self._frame_ready.notify_all()
        for th in self._threads:
            th.join(timeout=5.0)
        self._threads = []
        try:
            self.devices.close()
        except Exception as exc:  # noqa: BLE001
            log.warning("robot %s: closing devices: %s", self.name, exc)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ API
    def update_map(self, map_file: dict) -> None:
        with self._lock:
            # Map edits notify after they commit, from their own threads: an older version can arrive
            # after a newer one. Versions only grow, so a late older one is ignored, never applied.
            version = map_file.get("version")
            held = getattr(self, "_map_version", None)
            if isinstance(version, int) and isinstance(held, int) and version <= held:
                return
            self.localizer.update_map(map_file)
            if isinstance(version, int):
                self._map_version = version

    def set_pose(self, x: float, y: float, yaw: float, cov=None) -> None:
        with self._lock:
            t = self.localizer.estimator.core.t
            self.localizer.set_pose(self.clock() if t is None else t, x, y, yaw, cov)
        self._emit_events()

    def pose(self) -> dict | None:
        with self._lock:
            p = self.localizer.pose(self.sensor_now())
        return None if p is None else self._rest_pose(p)

    def sensor_now(self) -> float | None:
        """Now on the devices' clock: the newest event stamp plus the wall time since it came.
        With every device silent the estimator's own time stands still; this does not, so the
        published pose degrades instead of claiming the last moment the robot was tracked."""
        if self._newest_stamp is None:
            return None
        return self._newest_stamp + (time.monotonic() - self._newest_arrival)

    def _note_stamp(self, ev) -> None:
        t = getattr(ev, "t", None)
        if not isinstance(t, (int, float)):
            return
        device = self.localizer.device_key(ev)
        if device is not None:
            t = t + self.localizer.clock_offset(device)     # on the timeline the estimator sees
        if math.isfinite(t) and (self._newest_stamp is None or t > self._newest_stamp):
            self._newest_stamp = float(t)
            self._newest_arrival = time.monotonic()

    def diagnostics(self) -> dict:
        with self._lock:
            d = self.localizer.diagnostics()
        # "events" stays the estimator's list of events; the device-event count has its own name.
        d.update({"robot": self.name, "published": self._published, "events_seen": self._events_seen,
                  "warnings": list(self.warnings)})
        return d

    def latest_frame(self) -> dict | None:
        """The newest stereo pair vision has read, with what it saw: {t, left, right, observations}."""
        with self._lock:
            return None if self._latest_frame is None else dict(self._latest_frame)

    def device_health(self) -> dict:
        try:
            health = dict(self.devices.health())
        except Exception as exc:  # noqa: BLE001
            health = {"devices": {"connected": False, "error": str(exc)}}
        for name, h in health.items():
            if isinstance(h, dict) and not h.get("connected", True):
                h.setdefault("warning", f"{name} is not connected; localization continues without it")
        return health

    # ------------------------------------------------------------------ threads
    def _rest_pose(self, p: dict) -> dict:
        return {"robot": self.name, "stamp": p["t"], "frame": "map", "x": p["x"], "y": p["y"],
                "yaw": p["yaw"], "cov": p["cov"], "mode": p["mode"], "sources": p["sources"]}

    def _event_loop(self) -> None:
        schedule = PublishSchedule(PUBLISH_PERIOD_S, time.monotonic())
        while not self._stop.is_set():
            try:
                ev = self.devices.get(timeout=schedule.timeout(time.monotonic()))
            except Exception as exc:  # noqa: BLE001
                log.warning("robot %s: reading devices: %s", self.name, exc)
                time.sleep(PUBLISH_PERIOD_S)
                ev = None
            if ev is not None:
                self._events_seen += 1
                self._note_stamp(ev)
                if type(ev).__name__ == "StereoFrame":
                    with self._frame_ready:
                        if self._pending_frame is not None:
                            self.localizer.counters["frames_dropped"] += 1
                        self._pending_frame = ev
                        self._frame_ready.notify()
                else:
                    try:
                        with self._lock:
                            self.localizer.handle(ev)
                    except Exception as exc:  # noqa: BLE001 — one bad event never stops the robot
                        log.warning("robot %s: event %s rejected: %s", self.name, type(ev).__name__, exc)
                    if type(ev).__name__ == "DeviceFault" and self.on_event is not None:
                        self.on_event("device_fault", {"robot": self.name, "device": ev.device,
                                                       "message": ev.message})
            if schedule.due(time.monotonic()):
                with self._lock:
                    p = self.localizer.pose(self.sensor_now())
                if p is not None:
                    self._published += 1
                    self._serving_pose = True
                    try:
                        self.publish(self._rest_pose(p))
                    except Exception as exc:  # noqa: BLE001
                        log.warning("robot %s: publish failed: %s", self.name, exc)
                elif self._serving_pose:
                    self._withdraw_pose()
                self._emit_events()

    def _vision_loop(self) -> None:
        while not self._stop.is_set():
            with self._frame_ready:
                while self._pending_frame is None and not self._stop.is_set():
                    self._frame_ready.wait(timeout=0.5)
                frame, self._pending_frame = self._pending_frame, None
            if frame is None or self._locate is None:
                continue
            with self._lock:
                numbers = self.localizer.numbers
            try:
                signs = call_locate(self._locate, frame.left, frame.right, self.calib, numbers)
            except Exception as exc:  # noqa: BLE001
                self.localizer.counters["vision_errors"] += 1
                log.warning("robot %s: vision failed: %s", self.name, exc)
                continue
            with self._lock:
                self.localizer.counters["frames"] += 1
                self.localizer.observe(frame.t, signs)
                self._latest_frame = {"t": frame.t, "left": frame.left, "right": frame.right,
                                      "observations": list(self.localizer.last_observations)}
                lost = self.localizer.estimator.mode == LOST
                n = self.localizer.last_signs_in_view
            if lost and n < 3:
                self._search_with_head(frame.t)

    def _search_with_head(self, t: float) -> None:
        """LOST with fewer than three signs in view: turn the head to the next bearing."""
        # Sweep the whole pan range, and move on as soon as vision has read one frame captured
        # after the head settled at this bearing: every direction is looked at once, no longer
        # (a fixed hold would waste the time a fast camera gives, and miss with a slow one).
        hs = self._head_search
        if t < hs["t"] + HEAD_SETTLE_S:
            return
        step = self._head_search_step()
        pan = hs["pan"] + hs["dir"] * step
        if abs(pan) > HEAD_SEARCH_LIMIT + 1e-9:
            hs["dir"] = -hs["dir"]
            pan = hs["pan"] + hs["dir"] * step
        hs.update(t=t, pan=pan)
        try:
            self.devices.command_head(pan, math.radians(5.0))
        except Exception as exc:  # noqa: BLE001 — a head that will not turn is a warning
            msg = f"head command failed: {exc}"
            if msg not in self.warnings:
                self.warnings.append(msg)
            log.warning("robot %s: %s", self.name, msg)

    def _head_search_step(self) -> float:
        """HEAD_SEARCH_OVERLAP of the camera's horizontal field of view, from the calibration."""
        try:
            hfov = 2.0 * math.atan(0.5 * float(self.calib.image_width) / float(self.calib.fx))
        except (AttributeError, TypeError, ValueError, ZeroDivisionError):
            return HEAD_SEARCH_STEP
        if not (math.isfinite(hfov) and hfov > 0):
            return HEAD_SEARCH_STEP
        return min(HEAD_SEARCH_OVERLAP * hfov, HEAD_SEARCH_LIMIT)

    def _withdraw_pose(self) -> None:
        """The estimator dropped its pose (a set pose the fixes contradicted, …): the last one
        published must not go on being served as where the robot is."""
        self._serving_pose = False
        with self._lock:
            t = self.localizer.estimator.core.t
            last = [e for e in self.localizer.estimator.events if e.get("event")][-1:]
        why = f" after {last[0]['event']}" if last else ""
        log.warning("robot %s: lost its localization%s", self.name, why)
        if self.on_event is not None:
            try:
                self.on_event("lost", {"robot": self.name, "stamp": t,
                                       "message": f"the estimator has no pose any more{why}; it needs three signs in "
                                                  f"view, the pantry tags, or a set-pose"})
            except Exception as exc:  # noqa: BLE001
                log.warning("robot %s: on_event failed: %s", self.name, exc)

    def _emit_events(self) -> None:
        if self.on_event is None:
            return
        events = list(self.localizer.estimator.events)
        new = events[self._n_events_reported:] if self._n_events_reported <= len(events) else events
        self._n_events_reported = len(events)
        for e in new:
            try:
                self.on_event("localization", {"robot": self.name, **e})
            except Exception as exc:  # noqa: BLE001
                log.warning("robot %s: on_event failed: %s", self.name, exc)


class Fleet:
    """The simulated restaurant and one pipeline per robot."""

    def __init__(self, restaurant, pipelines: dict[str, RobotPipeline]):
        self.restaurant = restaurant
        self.pipelines = pipelines

    def close(self) -> None:
        for p in self.pipelines.values():
            p.close()
        if self.restaurant is not None and hasattr(self.restaurant, "close"):
            self.restaurant.close()


def start_sim_fleet(map_file: dict, publish: Callable[[dict], None], on_event=None, robots: int = 2,
                    seed: int = 0) -> Fleet:
    """SIM's restaurant with `robots` robots over emulated devices, each with its pipeline, started."""
    from drivers.sim.restaurant import SimRestaurant

    restaurant = SimRestaurant(map_file, robots=robots, seed=seed)
    restaurant.start()
    pipelines: dict[str, RobotPipeline] = {}
    try:
        for robot in restaurant.robots:
            pipe = RobotPipeline(robot.name, robot.robot_file, map_file, robot.calibration,
                                 robot.devices, publish, on_event)
            pipe.start()
            pipelines[robot.name] = pipe
    except Exception:
        Fleet(restaurant, pipelines).close()
        raise
    return Fleet(restaurant, pipelines)
