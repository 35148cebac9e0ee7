"""create_app(settings): the FastAPI service — routers, and a lifespan that opens the store,
seeds an empty one with the demo restaurant, starts the pipelines (the simulator by default),
the pose recorder and the viser scene, and stops them all on shutdown."""
from __future__ import annotations

import importlib
import json
import logging
import threading
from contextlib import asynccontextmanager
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend.api import api_router, openapi_doc
from backend.api.bodylimit import BodySizeLimit
from backend.api.deps import ApiError, api_error_response, jsonable
from backend.api.throttle import LoginThrottle
from backend.api.ws import StreamRegistry
from backend.bus import Bus
from backend.settings import Settings
from backend.store import maps as map_repo
from backend.store import robots as robot_repo
from backend.store.db import Database
from backend.store.validation import HARD_KINDS, validate_map

log = logging.getLogger(__name__)
FRONTEND_DIR = Path(__file__).resolve().parents[1] / "frontend"
VERSION = "0.1.0"
NO_MAP = "there is no map yet; the robots start when one is imported (PUT /api/map)"


class PoseRecorder:
    """Writes the pose log: at most `rate_hz` poses per robot, pruned to `retention_s` behind the
    newest pose (by stamp, so simulated and wall-clock time both work). Its own thread, so a slow
    disk never slows a pipeline."""

    def __init__(self, db: Database, bus: Bus, rate_hz: float, retention_s: float):
        self.db, self.bus = db, bus
        self.period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.retention_s = retention_s
        self._last: dict[str, float] = {}
        self._newest = float("-inf")
        self._stop = threading.Event()
        self._sub = bus.subscribe()
        self._thread = threading.Thread(target=self._run, name="pose-recorder", daemon=True)
        self.written = 0

    def start(self) -> None:
        self._thread.start()

    def record(self, batch: list[dict]) -> None:
        rows = []
        for message in batch:
            if message.get("type") != "pose":
                continue
            pose = {k: v for k, v in message.items() if k != "type"}
            stamp = float(pose["stamp"])
            last = self._last.get(pose["robot"])
            if last is not None and stamp - last < self.period and stamp >= last:
                continue
            self._last[pose["robot"]] = stamp
            self._newest = max(self._newest, stamp)
            rows.append(pose)
        if not rows:
            return
        with self.db.write() as conn:
            for pose in rows:
                self.written += robot_repo.log_pose(conn, pose)
            robot_repo.prune_poses(conn, self._newest - self.retention_s)

    def _run(self) -> None:
        while not self._stop.is_set():
            batch = self._sub.wait(timeout=0.5)
            try:
                self.record(batch)
            except Exception:
                log.exception("pose recorder: could not write the pose log")

    def close(self) -> None:
        self._stop.set()
        self._sub.close()
        self._thread.join(timeout=5)


class Runtime:
    """Everything the service runs; `app.state.runtime`."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.bus = Bus()
        self.db: Database | None = None
        self.fleet: Any = None
        self.fleet_error: str | None = None
        self.viz: Any = None
        self.recorder: PoseRecorder | None = None
        self.problems: list[str] = []
        self.schema_version = 0

    # -- start ----------------------------------------------------------------------------
    def start(self) -> None:
        s = self.settings
        self.db = Database(s.db_path)
        self.db.migrate()
        self.schema_version = self.db.schema_version()
        self.seed()
        self.recorder = PoseRecorder(self.db, self.bus, s.pose_log_rate_hz, s.pose_log_retention_s)
        self.recorder.start()
        self.bus.on_event("map", self._map_changed)
        self.start_fleet()
        if s.viz_enabled:
            self.start_viz()

    def active_map(self) -> dict | None:
        with self.db.read() as conn:
            try:
                return map_repo.load(conn)
            except map_repo.MapNotFound:
                return None

    def seed(self) -> None:
        """An empty database gets the configured map file, or else the demo restaurant."""
        if self.active_map() is not None:
            return
        s = self.settings
        if s.map_file is not None:
            doc, warnings = check_map_file(s.map_file)
            self.problems.extend(warnings)
            with self.db.write() as conn:
                map_repo.save_version(conn, doc, author="import", message=f"imported {Path(s.map_file).name}")
            log.info("imported the map %s", s.map_file)
            return
        if not s.seed_demo or (s.robots and not s.sim):   # never put the demo tables under real robots
            return
        demo = _optional("drivers.sim.demo")
        if demo is None:
            self.problems.append("the demo restaurant (drivers.sim.demo) is not available; the map is empty")
            log.warning("drivers.sim.demo is missing: the database starts without a map")
            return
        with self.db.write() as conn:
            map_repo.save_version(conn, demo.demo_map(), author="seed", message="the demo restaurant")
        log.info("seeded the database with the demo restaurant")

    def _on_event(self, kind: str, data: Any = None) -> None:
        """Pipeline events onto the bus: `on_event(kind, data)` with data naming its robot.
        Device faults become the WebSocket's `device` messages; others keep their kind."""
        data = dict(data) if isinstance(data, dict) else {"message": str(data)}
        if kind == "lost":
            self.bus.mark_lost(data.get("robot"), data.get("stamp"), data.get("message", ""))
        elif kind in ("device_fault", "device"):
            self.bus.publish_event("device", {"robot": data.get("robot"), "device": data.get("device"),
                                              "status": data.get("status", "fault"),
                                              "message": data.get("message", "")})
        else:
            self.bus.publish_event(kind, jsonable(data))

    def _map_changed(self, message: dict) -> None:
        """The first map of an empty database starts the robots that were waiting for it."""
        if self.fleet is None and self.fleet_error == NO_MAP:
            self.fleet_error = "starting the robots on the new map"
            threading.Thread(target=self.start_fleet, name="fleet-start", daemon=True).start()

    def start_fleet(self) -> None:
        s = self.settings
        map_file = self.active_map()
        self.fleet_error = None
        pipeline_mod = _optional("backend.pipeline")
        if pipeline_mod is None:
            self.fleet_error = "backend.pipeline is not installed in this build"
            log.warning("no robots: %s", self.fleet_error)
            return
        if map_file is None:
            self.fleet_error = NO_MAP
            log.warning("no robots: %s", self.fleet_error)
            return
        try:
            if s.sim:
                self.fleet = pipeline_mod.start_sim_fleet(map_file, self.bus.publish_pose, on_event=self._on_event,
                                                          robots=s.sim_robots, seed=s.sim_seed)
            elif s.robots:
                self.fleet = self._start_hardware(pipeline_mod, map_file)
            else:
                self.fleet_error = "no robots configured (serve --sim, or --config FILE with a robots list)"
                return
        except ImportError as exc:   # a subsystem not built yet: one clear line, not a traceback
            self.fleet_error = f"the pipelines cannot start: {exc}"
            log.warning("no robots: %s", self.fleet_error)
            return
        except Exception as exc:
            self.fleet_error = f"the pipelines failed to start: {exc}"
            log.exception("no robots: the pipelines failed to start")
            return
        self._register_robots()

    def _start_hardware(self, pipeline_mod: Any, map_file: dict) -> Any:
        devices_mod = importlib.import_module("drivers.devices")
        calib_mod = importlib.import_module("backend.vision.calibration")
        pipelines = {}
        for cfg in self.settings.robots:
            name = cfg["name"]
            try:
                file_values = _config_file_values(cfg)
                with self.db.read() as conn:
                    stored = robot_repo.get_robot(conn, name)
                # The configuration file and PUT /api/robots/{id} both configure a robot: per field,
                # whichever changed last is used (robot_repo.merge_config_file), never a NULL over a
                # stored calibration, and what is used is what the robots row then says.
                used = robot_repo.merge_config_file(stored, file_values)
                if not used["geometry"]:
                    raise ValueError("no geometry: give 'geometry' or 'robot_file' in the configuration, "
                                     f"or store one with PUT /api/robots/{name}")
                if not used["calibration"]:
                    raise ValueError("no stereo calibration: give 'calibration' in the configuration, "
                                     f"or store one with PUT /api/robots/{name}")
                calib = _load_calibration(calib_mod, used["calibration"])
                devices = devices_mod.DeviceSet.from_config(used["devices"] or {})
                p = pipeline_mod.RobotPipeline(name, used["geometry"], map_file, calib, devices,
                                               self.bus.publish_pose, on_event=self._on_event)
                p.start()
                pipelines[name] = p
                with self.db.write() as conn:
                    robot_repo.record_start(conn, name, used, file_values)
            except Exception as exc:  # one broken robot is a warning, never the whole service
                self.problems.append(f"robot {name} did not start: {exc}")
                log.exception("robot %s did not start", name)
        return SimpleNamespace(pipelines=pipelines, close=lambda: [p.close() for p in pipelines.values()])

    def _register_robots(self) -> None:
        demo = _optional("drivers.sim.demo")
        for name in (getattr(self.fleet, "pipelines", None) or {}):
            with self.db.write() as conn:
                if robot_repo.get_robot(conn, name) is None:
                    geometry = demo.demo_robot(name) if (demo and self.settings.sim) else {}
                    robot_repo.upsert_robot(conn, name, geometry, devices={"sim": True} if self.settings.sim else {})

    def start_viz(self) -> None:
        try:
            from backend.viz import VizScene

            self.viz = VizScene(self.settings.viz_host, self.settings.viz_port, self.bus, map_provider=self.active_map,
                                fleet=lambda: self.fleet, rate_hz=self.settings.viz_rate_hz,
                                robots_provider=self._robot_geometries)
            self.viz.start()
        except Exception as exc:  # the 3D view is optional; the service runs without it
            self.viz = None
            self.problems.append(f"the 3D scene did not start: {exc}")
            log.exception("the viser scene did not start")

    def _robot_geometries(self) -> dict[str, dict]:
        with self.db.read() as conn:
            return {r["name"]: r["geometry"] for r in robot_repo.list_robots(conn)}

    # -- stop -----------------------------------------------------------------------------
    def close(self) -> None:
        for what, stop in (("viz", lambda: self.viz and self.viz.close()),
                           ("fleet", lambda: self.fleet and self.fleet.close()),
                           ("recorder", lambda: self.recorder and self.recorder.close()),
                           ("db", lambda: self.db and self.db.close())):
            try:
                stop()
            except Exception:
                log.exception("stopping the %s failed", what)


def _config_file_values(cfg: dict) -> dict:
    """What a robot's entry in the configuration file gives: its geometry (inline, or the robot
    file), its calibration (the YAML text of the file it names) and its devices; a key is absent
    when the entry does not give it (then what is stored is used)."""
    base = Path(cfg.get("_base", "."))
    out: dict = {}
    geometry = cfg.get("geometry")
    if geometry is None and cfg.get("robot_file"):
        geometry = json.loads((base / cfg["robot_file"]).read_text())
    if geometry is not None:
        out["geometry"] = geometry
    calib_name = cfg.get("calibration") or (geometry or {}).get("calibration")
    if calib_name:
        try:
            out["calibration"] = (base / calib_name).read_text()
        except OSError as exc:
            raise ValueError(f"cannot read the calibration {calib_name}: {exc.strerror}") from None
    if cfg.get("devices") is not None:
        out["devices"] = cfg["devices"]
    return out


def _load_calibration(calib_mod: Any, text: str) -> Any:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calib.yaml"
        path.write_text(text)
        return calib_mod.StereoCalibration.load(path)


HARD_PROBLEMS = HARD_KINDS


def check_map_file(path: str | Path) -> tuple[dict, list[str]]:
    """Read and validate a map file for import: hard problems (it cannot be stored) raise
    ValueError naming them; the others come back as warnings to show in /api/health."""
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"cannot read the map file {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"the map file {path} is not JSON: {exc}") from None
    from backend.api.maps import map_from_import

    try:   # the same schema and normalisation as PUT /api/map: one set of rules for every way a map gets in
        doc = map_from_import(doc)
    except ValueError as exc:
        raise ValueError(f"the map file {path} cannot be imported: {exc}") from None
    problems = validate_map(doc)
    hard = [p["message"] for p in problems if p["kind"] in HARD_PROBLEMS]
    if hard:
        raise ValueError(f"the map file {path} cannot be imported: " + "; ".join(hard[:5]))
    return doc, [f"map file {Path(path).name}: {p['message']}" for p in problems]


def _optional(module: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        if exc.name and module.startswith(exc.name):
            return None
        raise


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    runtime = Runtime(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        runtime.start()
        try:
            yield
        finally:
            runtime.close()

    app = FastAPI(title="Tableside", version=VERSION, lifespan=lifespan,
                  description="Localization and operations for restaurant service robots. Metres, radians, `map` frame.")
    app.state.settings = settings
    app.state.runtime = runtime
    app.state.login_throttle = LoginThrottle(burst=settings.login_burst, refill_s=settings.login_refill_s)
    app.state.ws_streams = StreamRegistry()

    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    if settings.cors_origins:  # closed unless origins are configured
        app.add_middleware(CORSMiddleware, allow_origins=list(settings.cors_origins), allow_credentials=True,
                           allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
                           allow_headers=["Authorization", "Content-Type", "If-Match"], expose_headers=["ETag", "X-Truncated", "X-Oldest-Stamp"])

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return api_error_response(exc)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # Every error is JSON, this one too (it is also logged with its traceback).
        log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse({"detail": "internal error: the service could not answer this request; it is logged "
                                       "on the server"}, status_code=500)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 400 and detail == "There was an error parsing the body":
            # FastAPI's words (a 400) for a body json.loads gave up on: a RecursionError, nesting thousands deep.
            # It is the same mistake as any body that is not JSON: one code (422, an invalid body) and one wording.
            cause = exc.__cause__
            why = "it is nested too deeply" if isinstance(cause, RecursionError) else "it cannot be parsed"
            return JSONResponse({"detail": f"the request body is not valid JSON: {why}"}, status_code=422)
        return JSONResponse({"detail": detail}, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        bad_json = next((e for e in errors if e.get("type") == "json_invalid"), None)
        if bad_json is not None:
            # Said in words: FastAPI's own is "15: JSON decode error" (the 15 a byte offset, unexplained).
            loc = bad_json.get("loc") or ()
            at = f" at character {loc[1]}" if len(loc) > 1 and isinstance(loc[1], int) else ""
            why = (bad_json.get("ctx") or {}).get("error") or "it cannot be parsed"
            return JSONResponse({"detail": f"the request body is not valid JSON: {why}{at}"}, status_code=422)
        parts = [f"{'.'.join(str(p) for p in e.get('loc', ()) if p != 'body') or 'body'}: {e.get('msg')}"
                 for e in errors[:5]]
        return JSONResponse({"detail": "; ".join(parts) or "invalid request",
                             "errors": jsonable([{"loc": e.get("loc"), "msg": e.get("msg"), "type": e.get("type")}
                                                 for e in errors])}, status_code=422)

    app.include_router(api_router)
    openapi_doc.install(app)

    if (FRONTEND_DIR / "index.html").exists():
        app.mount("/", StaticFiles(directory=FRONTEND_DIR, html=True), name="frontend")
    else:
        @app.get("/", response_class=HTMLResponse, include_in_schema=False)
        def index() -> str:
            return "<h1>Tableside</h1><p>The dashboard is not built; the API is at <a href='/docs'>/docs</a>.</p>"

    return app
