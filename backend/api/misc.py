"""Health and the viser scene's address."""
from __future__ import annotations

from fastapi import APIRouter, Request

from backend.api.deps import ApiError, FleetDep, PrincipalDep, Reader, SettingsDep, jsonable
from backend.api.ws import registry_of

router = APIRouter(tags=["health"])


@router.get("/health", summary="Service status; with TABLESIDE_REQUIRE_LOGIN_FOR_READS, anonymous callers get the status only",
            description="`status` is `ok` or `degraded`; `problems` says why in words (a robot that did not start, a "
                        "device that is not connected, map warnings). Anonymous callers of a service that requires "
                        "a login for reads (the Docker healthcheck) get only `status`, `version` and "
                        "`schema_version`: robots, devices (their ports, errors) and problems need a login.")
def health(request: Request, fleet: FleetDep, settings: SettingsDep, principal: PrincipalDep) -> dict:
    runtime = request.app.state.runtime
    robots, degraded = {}, False
    device_problems = []
    for name, pipeline in (getattr(fleet, "pipelines", None) or {}).items():
        pose = runtime.bus.latest_pose(name)
        try:
            devices = jsonable(pipeline.device_health())
        except Exception as exc:
            devices, degraded = {"error": str(exc)}, True
            device_problems.append(f"robot {name}: its device health is unavailable ({exc})")
        for device, d in devices.items():
            if isinstance(d, dict) and d.get("connected") is False:
                degraded = True
                why = d.get("last_error") or d.get("error") or "no answer from it"
                device_problems.append(f"robot {name}: {device} is not connected ({why}); "
                                       f"it localizes without it")
        mode = (pose or {}).get("mode") or ("LOST" if runtime.bus.lost(name) else "starting")
        robots[name] = {"mode": mode, "devices": devices}
    problems = list(runtime.problems) + device_problems
    if not robots and runtime.fleet_error:   # robots were expected and none run
        degraded = True
        problems.append(f"no robots are running: {runtime.fleet_error}")
    status = {"status": "degraded" if degraded else "ok", "version": request.app.version,
              "schema_version": runtime.schema_version}
    if settings.require_login_for_reads and principal is None:
        return status
    return {**status, "robots": robots, "problems": problems, "streams": registry_of(request.app).snapshot()}


@router.get("/viz", tags=["viz"])
def viz(request: Request, _: Reader) -> dict:
    runtime = request.app.state.runtime
    if runtime.viz is None:
        raise ApiError(503, "the 3D scene is not running (viz_enabled is off or viser failed to start)")
    host = runtime.viz.host
    if host in ("0.0.0.0", "::", ""):
        host = request.url.hostname or "127.0.0.1"
    return {"url": f"http://{host}:{runtime.viz.port}"}
