"""The viser 3D scene: floor plan, tables with numbers, pantry and tags, and per robot its frame,
covariance ellipse, trail, camera frustum with rays to the signs in view and the stereo points.

It shows and never edits (viser has no authentication): no transform controls, no GUI inputs,
the share button hidden, bound to the configured host. Updates come from a bus subscription,
batched with `server.atomic()` at most `rate_hz`; the vision work stays in the pipelines — this
thread only reads what they already computed (their `diagnostics()`).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from typing import Any, Callable

import numpy as np

log = logging.getLogger(__name__)

TRAIL_LENGTH = 300
CAMERA_HFOV = 2 * math.atan(256 / 420.0)     # the demo head (512 px wide, fx 420 px)
CAMERA_ASPECT = 4 / 3
CAMERA_VFOV = 2 * math.atan(math.tan(CAMERA_HFOV / 2) / CAMERA_ASPECT)
SIGN_RANGE = 6.0                             # m, beyond which a sign is too small to read
TABLE_HEIGHT = 0.75
ROBOT_COLOURS = [(230, 80, 40), (40, 120, 230), (40, 170, 80), (170, 60, 200), (220, 170, 30)]


def covariance_ellipse(x: float, y: float, cov_xy: np.ndarray, n_sigma: float = 2.0, n: int = 48) -> np.ndarray:
    """Points (n, 2) of the n-sigma ellipse of a 2×2 position covariance."""
    cov_xy = 0.5 * (np.asarray(cov_xy, float) + np.asarray(cov_xy, float).T)
    w, v = np.linalg.eigh(cov_xy)
    w = np.sqrt(np.clip(w, 0.0, None))
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    circle = np.stack([np.cos(t) * w[0], np.sin(t) * w[1]], axis=1) * n_sigma
    return circle @ v.T + np.array([x, y])


def _segments(points: np.ndarray, closed: bool, z: float) -> np.ndarray:
    """(N, 2) points into viser line segments (M, 2, 3)."""
    if len(points) < 2:
        return np.zeros((0, 2, 3), np.float32)
    a = points if closed else points[:-1]
    b = np.roll(points, -1, axis=0) if closed else points[1:]
    seg = np.zeros((len(a), 2, 3), np.float32)
    seg[:, 0, :2], seg[:, 1, :2] = a, b
    seg[:, :, 2] = z
    return seg


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# Optical frame (x right, y down, z forward) in the head frame (x forward, y left, z up).
_R_HEAD_OPTICAL = np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])


def camera_in_base(pan: float, tilt: float, head: dict) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the left camera's optical frame in base_link, per DESIGN.md's robot file."""
    try:  # GEOMETRY's implementation when it is there, so the view matches the estimator exactly
        from backend.localization.frames import HeadGeometry, T_base_camera

        T = T_base_camera(pan, tilt, HeadGeometry(tuple(head["base_to_pan"]), tuple(head["pan_to_camera"])))
        M = T.as_matrix()
        return M[:3, :3], M[:3, 3]
    except ImportError:
        R_head = _rot_z(pan) @ _rot_y(tilt)
        t = np.asarray(head.get("base_to_pan", (0, 0, 1.0)), float) + R_head @ np.asarray(head.get("pan_to_camera", (0, 0, 0)), float)
        return R_head @ _R_HEAD_OPTICAL, t


class VizScene:
    def __init__(self, host: str, port: int, bus: Any, map_provider: Callable[[], dict | None],
                 fleet: Callable[[], Any] = lambda: None, rate_hz: float = 30.0,
                 robots_provider: Callable[[], dict] = dict):
        self.host, self.requested_port = host, port
        self.bus = bus
        self.map_provider = map_provider
        self.fleet = fleet
        self.robots_provider = robots_provider
        self.period = 1.0 / min(max(rate_hz, 0.5), 30.0)   # never faster than 30 Hz
        self.server = None
        self.port: int | None = None
        self.nodes: dict[str, Any] = {}
        self.map_version: int | None = None
        self._map: dict | None = None
        self.frames_drawn = 0
        self._trails: dict[str, deque] = {}
        self._geometry: dict[str, dict] = {}
        self._diag_at: dict[str, float] = {}
        self._stop = threading.Event()
        self._sub = None
        self._thread: threading.Thread | None = None

    # -- life ---------------------------------------------------------------------------
    def start(self) -> None:
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=False)
        self.port = self.server.get_port()
        self.server.gui.configure_theme(show_share_button=False)
        self.server.scene.set_up_direction("+z")
        self.server.scene.configure_environment_map(None)       # plain lights: true colours, cheap to render
        self.server.scene.configure_default_lights(True, cast_shadow=False)
        self.draw_map(self.map_provider())
        self._sub = self.bus.subscribe()
        self._thread = threading.Thread(target=self._run, name="viz", daemon=True)
        self._thread.start()
        log.info("3D scene at http://%s:%d", self.host, self.port)

    def close(self) -> None:
        self._stop.set()
        if self._sub is not None:
            self._sub.close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.server is not None:
            self.server.stop()

    def _run(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            batch = self._sub.wait(timeout=self.period)
            try:
                self.apply(batch)
            except Exception:
                log.exception("viz: an update failed")
            # Pace: at most one flush per period, whatever the pipelines' rate.
            rest = self.period - (time.monotonic() - started)
            if rest > 0:
                self._stop.wait(rest)

    # -- drawing ------------------------------------------------------------------------
    def _add(self, name: str, handle: Any) -> None:
        self.nodes[name] = handle

    def _remove_prefix(self, prefix: str) -> None:
        for name in [n for n in self.nodes if n.startswith(prefix)]:
            try:
                self.nodes.pop(name).remove()
            except Exception:
                pass

    def apply(self, batch: list[dict]) -> None:
        """One batched update from bus messages (map events redraw the plan; poses move robots)."""
        if not batch:
            return
        redraw = any(m.get("type") == "map" and m.get("version") != self.map_version for m in batch)
        with self.server.atomic():
            if redraw:
                self.draw_map(self.map_provider())
            for m in batch:   # in order: a robot that lost its pose and found it again is drawn again
                if m.get("type") == "pose":
                    self.draw_robot(m)
                elif m.get("type") == "lost":
                    self.remove_robot_pose(str(m.get("robot")))
        self.frames_drawn += 1

    def draw_map(self, m: dict | None) -> None:
        scene = self.server.scene
        self._remove_prefix("/map")
        if m is None:
            return
        self.map_version = m.get("version")
        self._map = m
        walls = np.asarray(m.get("walls") or [], float).reshape(-1, 4)
        if len(walls):
            xmin, ymin = walls[:, [0, 2]].min(), walls[:, [1, 3]].min()
            xmax, ymax = walls[:, [0, 2]].max(), walls[:, [1, 3]].max()
            seg = np.zeros((len(walls), 2, 3), np.float32)
            seg[:, 0, :2], seg[:, 1, :2] = walls[:, :2], walls[:, 2:]
            self._add("/map/walls", scene.add_line_segments("/map/walls", seg, (60, 60, 60), thickness=0.05))
        else:
            pts = [(t["x"], t["y"]) for t in m["tables"]] + [(0.0, 0.0)]
            xmin, ymin = min(p[0] for p in pts) - 1, min(p[1] for p in pts) - 1
            xmax, ymax = max(p[0] for p in pts) + 1, max(p[1] for p in pts) + 1
        # Every new browser starts looking down at the whole room from the south.
        cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
        self.server.initial_camera.position = (cx, ymin - 0.6 * (ymax - ymin), 0.9 * max(xmax - xmin, ymax - ymin))
        self.server.initial_camera.look_at = (cx, cy, 0.0)
        self._add("/map/floor", scene.add_grid("/map/floor", width=float(xmax - xmin), height=float(ymax - ymin),
                                               cell_size=0.5, section_size=1.0,
                                               position=((xmin + xmax) / 2, (ymin + ymax) / 2, 0.0)))
        sd = m.get("sign_diameter") or 0.30
        from viser import transforms as vtf

        for t in m["tables"]:
            n = t["number"]
            self._add(f"/map/tables/{n}", scene.add_cylinder(
                f"/map/tables/{n}", radius=t["radius"], height=TABLE_HEIGHT, color=(200, 170, 120),
                position=(t["x"], t["y"], TABLE_HEIGHT / 2)))      # viser's cylinder axis is its z
            # The sign: a thin disk whose normal (the cylinder's z axis) points along sign_yaw.
            R = _rot_z(t["sign_yaw"]) @ _rot_y(math.pi / 2)
            self._add(f"/map/signs/{n}", scene.add_cylinder(
                f"/map/signs/{n}", radius=(t.get("sign_diameter") or sd) / 2, height=0.01, color=(220, 30, 30),
                position=(t["x"], t["y"], t["sign_height"]), wxyz=vtf.SO3.from_matrix(R).wxyz))
            self._add(f"/map/labels/{n}", scene.add_label(
                f"/map/labels/{n}", str(n), position=(t["x"], t["y"], t["sign_height"] + sd / 2 + 0.1),
                font_screen_scale=1.6, anchor="bottom-center"))
        p = m.get("pantry")
        if p:
            self._add("/map/pantry", scene.add_box(
                "/map/pantry", color=(150, 150, 200), dimensions=(p["depth"], p["width"], TABLE_HEIGHT),
                position=(p["x"], p["y"], TABLE_HEIGHT / 2), wxyz=vtf.SO3.from_z_radians(p["yaw"]).wxyz))
        if m.get("tags"):
            tags = np.array([[g["x"], g["y"], 0.005] for g in m["tags"]], np.float32)
            self._add("/map/tags", scene.add_point_cloud("/map/tags", tags, (255, 200, 0), point_size=0.028,
                                                         point_shape="square"))

    def remove_robot_pose(self, name: str) -> None:
        """The robot's marker and its covariance ellipse go (it has no pose); its trail stays, as history."""
        base = f"/robots/{name}"
        for n in [n for n in self.nodes if n in (base, f"/ellipses/{name}") or n.startswith(base + "/")]:
            try:
                self.nodes.pop(n).remove()
            except Exception:
                pass

    def draw_robot(self, pose: dict) -> None:
        from viser import transforms as vtf

        scene = self.server.scene
        name = pose["robot"]
        colour = ROBOT_COLOURS[hash(name) % len(ROBOT_COLOURS)]
        x, y, yaw = float(pose["x"]), float(pose["y"]), float(pose["yaw"])
        cov = np.asarray(pose["cov"], float).reshape(3, 3)
        base = f"/robots/{name}"
        frame_wxyz = vtf.SO3.from_z_radians(yaw).wxyz
        if base not in self.nodes:
            self._add(base, scene.add_frame(base, axes_length=0.4, axes_radius=0.02))
            self._add(f"{base}/body", scene.add_cylinder(f"{base}/body", radius=0.25, height=0.3, color=colour,
                                                         opacity=0.6, position=(0, 0, 0.15)))
            self._add(f"{base}/label", scene.add_label(f"{base}/label", name, position=(0, 0, 1.6)))
        handle = self.nodes[base]
        handle.position = (x, y, 0.0)
        handle.wxyz = frame_wxyz
        ellipse = covariance_ellipse(x, y, cov[:2, :2])
        self._add(f"/ellipses/{name}", scene.add_line_segments(f"/ellipses/{name}", _segments(ellipse, True, 0.02),
                                                               colour, thickness=0.015))
        trail = self._trails.setdefault(name, deque(maxlen=TRAIL_LENGTH))
        if not trail or math.hypot(trail[-1][0] - x, trail[-1][1] - y) > 0.02:
            trail.append((x, y))
        if len(trail) >= 2:
            self._add(f"/trails/{name}", scene.add_line_segments(f"/trails/{name}", _segments(np.array(trail), False, 0.01),
                                                                 colour, thickness=0.01))
        self._draw_camera(name, base, x, y, yaw)

    def _head_angles(self, pipeline: Any, diag: dict) -> tuple[float, float]:
        head = diag.get("head")
        if isinstance(head, dict) and "pan" in head:
            return float(head["pan"]), float(head.get("tilt", 0.0))
        head_at = getattr(getattr(pipeline, "localizer", None), "head_at", None)
        if head_at is not None:
            try:
                angles = head_at(time.time())
                if angles is not None:
                    return float(angles[0]), float(angles[1])
            except Exception:
                pass
        return 0.0, 0.0

    def _signs_in_view(self, x: float, y: float, yaw: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Map signs inside the camera frustum from pose (x, y, yaw), in the camera optical frame."""
        m = self._map or {}
        if not m.get("tables"):
            return np.zeros((0, 3))
        signs_map = np.array([[tb["x"], tb["y"], tb["sign_height"]] for tb in m["tables"]], float)
        c, s_ = math.cos(yaw), math.sin(yaw)
        R_mb = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
        in_base = (signs_map - np.array([x, y, 0.0])) @ R_mb          # map → base_link
        in_cam = (in_base - t) @ R                                     # base_link → optical
        z = in_cam[:, 2]
        ok = (z > 0.3) & (np.linalg.norm(in_cam, axis=1) < SIGN_RANGE)
        ok &= np.abs(in_cam[:, 0]) < z * math.tan(CAMERA_HFOV / 2)
        ok &= np.abs(in_cam[:, 1]) < z * math.tan(CAMERA_VFOV / 2)
        return in_cam[ok]

    def _draw_camera(self, name: str, base: str, x: float, y: float, yaw: float) -> None:
        """Frustum, rays to signs in view and the stereo points, from the pipeline's diagnostics
        (read at most 5 times a second: the pipeline already did the vision work)."""
        from viser import transforms as vtf

        now = time.monotonic()
        if now - self._diag_at.get(name, 0.0) < 0.2:
            return
        self._diag_at[name] = now
        pipeline = (getattr(self.fleet(), "pipelines", None) or {}).get(name)
        if pipeline is None:
            return
        try:
            diag = pipeline.diagnostics() or {}
        except Exception:
            return
        if name not in self._geometry:
            self._geometry[name] = (self.robots_provider() or {}).get(name) or {}
        head = (self._geometry[name] or {}).get("head") or {"base_to_pan": (0, 0, 1.0), "pan_to_camera": (0, 0, 0)}
        pan, tilt = self._head_angles(pipeline, diag)
        R, t = camera_in_base(pan, tilt, head)
        scene = self.server.scene
        cam = f"{base}/camera"
        self._add(cam, scene.add_camera_frustum(cam, fov=CAMERA_VFOV, aspect=CAMERA_ASPECT, scale=0.25,
                                                color=(20, 20, 20), position=tuple(t),
                                                wxyz=vtf.SO3.from_matrix(R).wxyz))
        # Rays: to the signs the pipeline measured (camera frame) when it reports them, else to the
        # map's signs that fall inside the frustum from the estimated pose (what it should see).
        measured = [o["position"] for o in (diag.get("observations") or [])
                    if isinstance(o, dict) and o.get("position") is not None]
        targets = np.asarray(measured, float).reshape(-1, 3) if measured else self._signs_in_view(x, y, yaw, R, t)
        if len(targets):
            seg = np.zeros((len(targets), 2, 3), np.float32)
            seg[:, 1, :] = targets
            colour = (0, 200, 0) if measured else (150, 150, 150)
            self._add(f"{cam}/rays", scene.add_line_segments(f"{cam}/rays", seg, colour, thickness=0.006))
        else:
            self._remove_prefix(f"{cam}/rays")
        cloud = diag.get("point_cloud")   # camera frame, metres, if the pipeline reports one
        if cloud is not None and len(cloud):
            pts = np.asarray(cloud, np.float32).reshape(-1, 3)[:20000]
            self._add(f"{cam}/cloud", scene.add_point_cloud(f"{cam}/cloud", pts, (90, 160, 255), point_size=0.01))
