"""Robots: list, detail, live pose (from the bus), pose history (the store), diagnostics and device
health (the pipeline), set-pose (relocalize), the camera image and the disparity image."""
from __future__ import annotations

import logging
import math
import re
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool

from backend.api.deps import Admin, ApiError, BusDep, DbDep, Editor, FleetDep, Reader, jsonable
from backend.api.schemas import Pose, RobotConfig, RobotDetail, RobotSummary, SetPose
from backend.store import maps as map_repo
from backend.store import robots as robot_repo

log = logging.getLogger(__name__)
router = APIRouter(prefix="/robots", tags=["robots"])
# A time bound is a UNIX stamp in seconds: finite (inf/nan would be a silent no-op bound).
StampQuery = Annotated[float | None, Query(allow_inf_nan=False, description="UNIX time, seconds")]


def _pipelines(fleet: Any) -> dict:
    return dict(getattr(fleet, "pipelines", None) or {})


def _known(db, fleet, bus) -> list[str]:
    with db.read() as conn:
        names = {r["name"] for r in robot_repo.list_robots(conn)}
    return sorted(names | set(_pipelines(fleet)) | set(bus.latest_poses()))


def _require(robot_id: str, db, fleet, bus) -> None:
    if robot_id not in _known(db, fleet, bus):
        raise ApiError(404, f"there is no robot {robot_id!r}; GET /api/robots lists them")


def _pipeline(robot_id: str, fleet, db=None, bus=None) -> Any:
    p = _pipelines(fleet).get(robot_id)
    if p is None and db is not None:
        _require(robot_id, db, fleet, bus)   # unknown: 404; known but not running: 503 below
    if p is None:
        raise ApiError(503, f"robot {robot_id!r} has no running pipeline (is the service running with --sim or a "
                            f"hardware configuration that lists it?)")
    return p


def _summary(name: str, bus, fleet) -> dict:
    pose = bus.latest_pose(name)
    mode = (pose or {}).get("mode") or ("LOST" if bus.lost(name) else "starting" if name in _pipelines(fleet)
                                        else "offline")
    return {"id": name, "name": name, "mode": mode, "pose": pose}


@router.get("", response_model=list[RobotSummary])
def list_robots(db: DbDep, bus: BusDep, fleet: FleetDep, _: Reader) -> list[dict]:
    return [_summary(n, bus, fleet) for n in _known(db, fleet, bus)]


@router.get("/{robot_id}", response_model=RobotDetail)
def get_robot(robot_id: str, db: DbDep, bus: BusDep, fleet: FleetDep, _: Reader) -> dict:
    _require(robot_id, db, fleet, bus)
    with db.read() as conn:
        row = robot_repo.get_robot(conn, robot_id)
    pipeline = _pipelines(fleet).get(robot_id)
    devices = {}
    if pipeline is not None:
        try:
            devices = jsonable(pipeline.device_health())
        except Exception as exc:
            devices = {"error": f"device health unavailable: {exc}"}
    stored = None if row is None else {"devices": row["devices"], "calibration_stored": bool(row["calibration"]),
                                       "updated_at": row["updated_at"]}
    return {**_summary(robot_id, bus, fleet), "geometry": row["geometry"] if row else None,
            "devices": devices, "running": pipeline is not None, "stored": stored}


ROBOT_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


def _check_devices(devices: dict) -> None:
    try:
        from drivers.devices import DeviceSet
    except ImportError:
        return
    try:
        DeviceSet.from_config(devices)   # builds the drivers without opening a port
    except (ValueError, TypeError, KeyError) as exc:
        raise ApiError(422, f"devices: {exc}") from None


def _check_calibration(text: str) -> None:
    import tempfile
    from pathlib import Path

    try:
        from backend.vision.calibration import StereoCalibration
    except ImportError:
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calib.yaml"
        path.write_text(text)
        try:
            StereoCalibration.load(path)
        except Exception as exc:
            # the server's scratch path is no business of the client's
            raise ApiError(422, "calibration: not an OpenCV stereo calibration file: "
                           + str(exc).replace(str(path), "the calibration")) from None


@router.put("/{robot_id}", response_model=RobotDetail,
            summary="Store a robot's geometry, devices and calibration (admin; a hardware robot starts with them)",
            description="Stored now; a running pipeline keeps what it started with. At the next start a hardware "
                        "robot (`serve --config`) uses, field by field (geometry, calibration, devices), what is "
                        "stored here — unless the configuration file changed that field since the last start: "
                        "then the file's value is used, and stored. A field the file does not give is always "
                        "the stored one. A body without `calibration` keeps the stored calibration (`null` clears it). "
                        "`GET /api/robots/{robot_id}` shows what is stored (`geometry`, "
                        "`stored.devices`, `stored.calibration_stored`). Simulated robots ignore it.")
def put_robot(robot_id: str, body: RobotConfig, db: DbDep, bus: BusDep, fleet: FleetDep, who: Admin) -> dict:
    if not ROBOT_NAME.fullmatch(robot_id):
        raise ApiError(422, f"robot name {robot_id!r} must be 1-64 ASCII letters, digits, '-' or '_'")
    _check_devices(body.devices)
    if body.calibration is not None:
        _check_calibration(body.calibration)
    geometry = body.geometry.model_dump()
    try:   # what is stored must be servable back: prove it before anything is written
        RobotDetail(id=robot_id, name=robot_id, mode="offline", pose=None, geometry=geometry,
                    devices=body.devices, running=False).model_dump_json()
    except (ValueError, TypeError, RecursionError) as exc:
        raise ApiError(422, f"this robot configuration could not be served back as JSON: {exc}") from None
    with db.write() as conn:
        calibration = body.calibration
        if "calibration" not in body.model_fields_set:     # left out: the stored one stays (null clears it)
            stored = robot_repo.get_robot(conn, robot_id)
            calibration = stored["calibration"] if stored else None
        robot_repo.upsert_robot(conn, robot_id, geometry, calibration, body.devices)
    log.info("%s stored the configuration of robot %s", who["name"], robot_id)
    return get_robot(robot_id, db, bus, fleet, None)


@router.get("/{robot_id}/pose", response_model=Pose)
async def get_pose(robot_id: str, db: DbDep, bus: BusDep, fleet: FleetDep, _: Reader) -> Response:
    # The hot path: JSON the bus serialised once for this pose, no thread hop, no per-request validation
    # (the bus admitted only finite poses of DESIGN.md's shape; `rest_pose` gives exactly `Pose`'s fields).
    text = bus.latest_pose_json(robot_id)
    if text is None:
        await run_in_threadpool(_require, robot_id, db, fleet, bus)
        lost = bus.lost(robot_id)
        if lost is not None:
            raise ApiError(503, f"robot {robot_id} lost its localization: {lost['message']} "
                                f"(POST /api/robots/{robot_id}/set-pose)")
        if robot_id not in _pipelines(fleet):
            raise ApiError(503, f"robot {robot_id} is not running (it is stored, but no pipeline runs it: is the "
                                f"service running with --sim or a hardware configuration that lists it?)")
        raise ApiError(503, f"robot {robot_id} is not localized yet: it needs a sign in view, the pantry tags, or "
                            f"POST /api/robots/{robot_id}/set-pose")
    return Response(text, media_type="application/json")


@router.get("/{robot_id}/poses", response_model=list[Pose], summary="Pose history (downsampled) over [since, until]",
            description="About one pose a second, kept for `pose_log_retention_s`. The answer is the **newest** `limit` "
                        "poses within [since, until], in ascending `stamp` order. When older poses of the window were "
                        "left out, the answer carries `X-Truncated: true` and `X-Oldest-Stamp` (the first stamp "
                        "returned): ask again with `until` just below it for the ones before.",
            responses={200: {"headers": {
                "X-Truncated": {"description": "`true` when more than `limit` poses matched (the oldest were left "
                                               "out), else `false`", "schema": {"type": "string", "enum": ["true", "false"]}},
                "X-Oldest-Stamp": {"description": "the stamp of the first (oldest) pose returned, when any",
                                   "schema": {"type": "string"}}}}})
def get_poses(robot_id: str, db: DbDep, bus: BusDep, fleet: FleetDep, _: Reader, response: Response,
              since: StampQuery = None, until: StampQuery = None,
              limit: Annotated[int, Query(ge=1, le=100000, description="at most this many, the newest")] = 10000) -> list[dict]:
    _require(robot_id, db, fleet, bus)
    if since is not None and until is not None and until < since:
        raise ApiError(422, f"until ({until}) is before since ({since})")
    with db.read() as conn:
        rows, truncated = robot_repo.poses_page(conn, robot_id, since, until, max(1, min(limit, 100000)))
    response.headers["X-Truncated"] = "true" if truncated else "false"
    if rows:
        response.headers["X-Oldest-Stamp"] = repr(rows[0]["stamp"])
    return rows


@router.get("/{robot_id}/diagnostics")
def get_diagnostics(robot_id: str, db: DbDep, bus: BusDep, fleet: FleetDep, _: Reader) -> dict:
    _require(robot_id, db, fleet, bus)
    return jsonable(_pipeline(robot_id, fleet).diagnostics())


@router.get("/{robot_id}/devices")
def get_devices(robot_id: str, db: DbDep, bus: BusDep, fleet: FleetDep, _: Reader) -> dict:
    _require(robot_id, db, fleet, bus)
    return jsonable(_pipeline(robot_id, fleet).device_health())


@router.post("/{robot_id}/set-pose", status_code=202, summary="Relocalize: tell the estimator where the robot is")
def set_pose(robot_id: str, body: SetPose, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor) -> dict:
    _require(robot_id, db, fleet, bus)
    pipeline = _pipeline(robot_id, fleet)
    with db.read() as conn:
        try:
            walls = map_repo.load(conn)["walls"]
        except map_repo.MapNotFound:
            walls = []
    if walls:
        xs = [c for w in walls for c in (w[0], w[2])]
        ys = [c for w in walls for c in (w[1], w[3])]
        if not (min(xs) <= body.x <= max(xs) and min(ys) <= body.y <= max(ys)):
            raise ApiError(422, f"({body.x:.2f}, {body.y:.2f}) m is outside the restaurant's walls "
                                f"(x {min(xs):.2f}..{max(xs):.2f}, y {min(ys):.2f}..{max(ys):.2f})")
    yaw = math.atan2(math.sin(body.yaw), math.cos(body.yaw))
    cov = np.diag([body.sigma_xy ** 2, body.sigma_xy ** 2, body.sigma_yaw ** 2])
    pipeline.set_pose(body.x, body.y, yaw, cov)
    log.info("%s set the pose of %s to (%.3f, %.3f, %.3f)", who["name"], robot_id, body.x, body.y, yaw)
    return {"robot": robot_id, "x": body.x, "y": body.y, "yaw": yaw, "cov": cov.reshape(-1).tolist()}


def _latest_frame(robot_id: str, fleet, db, bus) -> dict:
    """The pipeline's latest stereo frame: `latest_frame() -> {"left", "right", "observations"}`."""
    pipeline = _pipeline(robot_id, fleet, db, bus)
    getter = getattr(pipeline, "latest_frame", None)
    if getter is None:
        raise ApiError(503, f"robot {robot_id}'s pipeline does not expose camera frames")
    frame = getter()
    if not frame or frame.get("left") is None:
        raise ApiError(503, f"robot {robot_id} has no camera frame yet")
    return frame


def _draw_detections(left: np.ndarray, observations: list) -> bytes:
    import cv2

    img = left.copy()
    for o in observations or []:
        get = (lambda k: o.get(k)) if isinstance(o, dict) else (lambda k: getattr(o, k, None))
        c, r, n = get("center_px"), get("radius_px"), get("number")
        if c is None or r is None:
            continue
        centre = (int(round(c[0])), int(round(c[1])))
        colour = (0, 200, 0) if n is not None else (0, 0, 255)
        cv2.circle(img, centre, int(round(r)), colour, 2)
        cv2.putText(img, str(n) if n is not None else "?", (centre[0] + int(r) + 4, centre[1]),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.7, colour, 2)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise ApiError(500, "could not encode the camera frame as JPEG")
    return buf.tobytes()


def _disparity_png(left: np.ndarray, right: np.ndarray, max_disparity: int = 64) -> bytes:
    import cv2

    gl = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY) if left.ndim == 3 else left
    gr = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY) if right.ndim == 3 else right
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=max_disparity, blockSize=5,
                                 P1=8 * 25, P2=32 * 25, uniquenessRatio=10)
    disp = sgbm.compute(gl, gr).astype(np.float32) / 16.0
    valid = disp > 0
    scaled = np.zeros(disp.shape, np.uint8)
    scaled[valid] = np.clip(disp[valid] * (255.0 / max_disparity), 0, 255).astype(np.uint8)
    coloured = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    coloured[~valid] = 0
    ok, buf = cv2.imencode(".png", coloured)
    if not ok:
        raise ApiError(500, "could not encode the disparity image")
    return buf.tobytes()


@router.get("/{robot_id}/camera.jpg", response_class=Response, responses={200: {"content": {"image/jpeg": {}}}})
async def camera_jpg(robot_id: str, db: DbDep, bus: BusDep, fleet: FleetDep, _: Reader) -> Response:
    frame = await run_in_threadpool(_latest_frame, robot_id, fleet, db, bus)
    data = await run_in_threadpool(_draw_detections, frame["left"], frame.get("observations"))
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


@router.get("/{robot_id}/depth.png", response_class=Response, responses={200: {"content": {"image/png": {}}}})
async def depth_png(robot_id: str, db: DbDep, bus: BusDep, fleet: FleetDep, _: Reader) -> Response:
    frame = await run_in_threadpool(_latest_frame, robot_id, fleet, db, bus)
    if frame.get("right") is None:
        raise ApiError(503, f"robot {robot_id} has no right image yet")
    data = await run_in_threadpool(_disparity_png, frame["left"], frame["right"])
    return Response(data, media_type="image/png", headers={"Cache-Control": "no-store"})
