"""Health and the viser scene's address."""
from __future__ import annotations

from fastapi import APIRouter, Request

from backend.api.deps import ApiError, FleetDep, Reader, jsonable
from backend.api.ws import registry_of

router = APIRouter(tags=["health"])


@router.get("/health")
def health(request: Request, fleet: FleetDep) -> dict:
    runtime = request.app.state.runtime
    robots, degraded = {}, False
    for name, pipeline in (getattr(fleet, "pipelines", None) or {}).items():
        pose = runtime.bus.latest_pose(name)
        try:
            devices = jsonable(pipeline.device_health())
        except Exception as exc:
            devices, degraded = {"error": str(exc)}, True
        if any(isinstance(d, dict) and d.get("connected") is False for d in devices.values()):
            degraded = True
        mode = (pose or {}).get("mode") or ("LOST" if runtime.bus.lost(name) else "starting")
        robots[name] = {"mode": mode, "devices": devices}
    problems = list(runtime.problems)
    if not robots and runtime.fleet_error:   # robots were expected and none run
        degraded = True
        problems.append(f"no robots are running: {runtime.fleet_error}")
    return {"status": "degraded" if degraded else "ok", "version": request.app.version, "robots": robots,
            "problems": problems, "schema_version": runtime.schema_version,
            "streams": registry_of(request.app).snapshot()}


@router.get("/viz", tags=["viz"])
def viz(request: Request, _: Reader) -> dict:
    runtime = request.app.state.runtime
    if runtime.viz is None:
        raise ApiError(503, "the 3D scene is not running (viz_enabled is off or viser failed to start)")
    host = runtime.viz.host
    if host in ("0.0.0.0", "::", ""):
        host = request.url.hostname or "127.0.0.1"
    return {"url": f"http://{host}:{runtime.viz.port}"}
