"""Replay sensor logs through the engine and score the poses against the simulator's truth.

`replay(logdir)` runs a log through `backend.pipeline.Localizer` synchronously (vision on
every stereo pair, in order), so two replays give identical poses; it writes DESIGN.md's
POSES.jsonl (a pose at every wheels line once localized). `score(...)` compares poses to
truth: errors overall, within 2 m of a sign and at the pantry, the paper's Table 3 figures
(x and y repeatability of the stop at the pantry, mean velocity), time to first fix, fix
rate and covariance consistency (fraction of poses whose 95 % ellipse holds the truth, NEES).
`plot(...)` draws truth, estimate and fixes over the map with OpenCV.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CHI2_2D_95 = 5.991            # 95 % quantile of χ² with 2 degrees of freedom
NEAR_SIGN_M = 2.0
PANTRY_MARGIN_M = 0.05        # around the tag grid's bounding box


class EvaluationError(ValueError):
    """A log or poses file that cannot be scored (no truth, no robot file, bad JSON)."""


@dataclass
class ReplayResult:
    logdir: Path
    poses: list[dict]
    truth: np.ndarray               # (N, 4): t, x, y, yaw
    fixes: list[dict]
    diagnostics: dict
    map_file: dict | None
    log_duration: float
    wall_time: float
    frames: int = 0
    start_t: float = 0.0
    extra: dict = field(default_factory=dict)


def _load_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise EvaluationError(f"{what} {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise EvaluationError(f"{what} {path} is not valid JSON: {exc}") from None


def load_log_files(logdir: Path, require_calibration: bool = False) -> tuple[dict, dict | None, object]:
    """The robot file of a log, its map file and its calibration (None when robot.json names
    none). A calibration robot.json names but the log lacks is an error when
    `require_calibration` (a replay with vision): a typo in a path must not quietly turn the
    camera off and report success with no poses."""
    logdir = Path(logdir)
    if not (logdir / "log.jsonl").is_file():
        raise EvaluationError(f"{logdir} is not a sensor log: log.jsonl is missing")
    robot = _load_json(logdir / "robot.json", "robot file")
    if not isinstance(robot, dict):
        raise EvaluationError(f"robot file {logdir / 'robot.json'} must hold a JSON object, "
                              f"not a {type(robot).__name__}")
    for key in ("map", "calibration"):
        name = robot.get(key)
        if name is not None and not isinstance(name, str):
            raise EvaluationError(f"robot file {logdir / 'robot.json'}: {key!r} must be a file name, got {name!r}")
    map_file = None
    if robot.get("map"):
        map_file = _load_json(logdir / robot["map"], "map file")
        if not isinstance(map_file, dict):
            raise EvaluationError(f"map file {logdir / robot['map']} must hold a JSON object, "
                                  f"not a {type(map_file).__name__}")
    calib = None
    if robot.get("calibration") and not (logdir / robot["calibration"]).is_file():
        if require_calibration:
            raise EvaluationError(
                f"calibration file {logdir / robot['calibration']} named by robot.json does not exist "
                "(replay with --no-vision to use odometry, gyro and RFID only)")
    elif robot.get("calibration"):
        from backend.vision.calibration import StereoCalibration
        calib = StereoCalibration.load(logdir / robot["calibration"])
    return robot, map_file, calib


_worker_calibs: dict = {}

# BLAS/OpenMP/OpenCV each start a thread per core by default; with one vision process per core
# those threads only take turns on the same cores (and thrash caches), so workers run one each.
_SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                      "NUMEXPR_NUM_THREADS": "1"}


def _vision_worker_init() -> None:
    import cv2
    cv2.setNumThreads(1)


def vision_pool(workers: int):
    """A process pool for `locate`: fresh (spawned) interpreters whose BLAS reads the single-thread
    environment before numpy loads (a forked child would inherit the parent's thread pools).
    Reusable across logs, so each worker builds its templates once."""
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    saved = {k: os.environ.get(k) for k in _SINGLE_THREAD_ENV}
    os.environ.update(_SINGLE_THREAD_ENV)
    try:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_vision_worker_init)
        # Start every worker now, while the environment says one thread.
        list(pool.map(_noop, range(workers)))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return pool


def _noop(_):
    return None


class _VisionJobFailed(Exception):
    """What `locate` raised in a vision worker, carried back as its message (any exception
    type need not pickle)."""


def _vision_job(job):
    """One stereo line of a log through VISION's locate (in a worker process), reading only the
    map's numbers. The frames are read as `drivers.log` reads them in a single-process replay,
    so a missing or unreadable frame is the same `DeviceFault` (and OpenCV prints nothing);
    returns that fault, ("ok", signs) or ("error", message)."""
    from backend.vision.locate import locate
    from drivers.log import parse_line

    logdir, t, rel_left, rel_right, calib_path, numbers = job
    calib = _worker_calibs.get(calib_path)
    if calib is None:
        from backend.vision.calibration import StereoCalibration
        calib = _worker_calibs[calib_path] = StereoCalibration.load(calib_path)
    ev = parse_line({"t": t, "type": "stereo", "left": rel_left, "right": rel_right}, Path(logdir))
    if type(ev).__name__ != "StereoFrame":
        return ev
    try:
        return "ok", locate(ev.left, ev.right, calib, numbers=list(numbers) if numbers else None)
    except Exception as exc:  # noqa: BLE001 — one bad frame is a fault, not the end of the replay
        return "error", str(exc)


def _frame_or_fault(frame, result):
    return frame if isinstance(result, tuple) else result


def replay(logdir, locate=None, use_vision: bool = True, workers: int | None = None,
           pool=None, config=None) -> ReplayResult:
    """Run one sensor log through the engine; deterministic for a given log.

    `config`: a `LocalizerConfig` (sensor noise) instead of the defaults, to compare two.

    With VISION's own `locate` and `workers` > 1 the stereo pairs are located in a process
    pool ahead of the estimator and consumed in log order, so the poses are the same as a
    single-process replay, only sooner.
    """
    import os

    from drivers.log import read_log
    from backend.pipeline import Localizer

    logdir = Path(logdir)
    robot, map_file, calib = load_log_files(logdir, require_calibration=use_vision)
    default_locate = locate is None
    if use_vision and locate is None:
        try:
            from backend.vision.locate import locate as vision_locate
            locate = vision_locate
        except ImportError:
            locate = None
    vision = use_vision and locate is not None and calib is not None
    if workers is None:
        workers = min(4, os.cpu_count() or 1)
    pooled = vision and default_locate and (workers > 1 or pool is not None)
    located = None

    def precomputed(left, right, calib):
        """The Localizer's locate in a pooled replay: the worker's answer for this frame, so the
        frame goes through the very code (counts, warnings) of a single-process replay."""
        kind, value = next(located)
        if kind == "error":
            raise _VisionJobFailed(value)
        return value

    loc = Localizer(robot, map_file or {"tables": []}, calib if vision else None,
                    locate=(precomputed if pooled else locate) if vision else None, config=config)
    poses: list[dict] = []
    truth: list[tuple[float, float, float, float]] = []
    first_t = last_t = None
    wall0 = time.perf_counter()
    if pooled:
        events = list(read_log(logdir, load_images=False))
        calib_path = str((logdir / robot["calibration"]).resolve())
        jobs = [(str(logdir), e.t, e.source[0], e.source[1], calib_path, loc.numbers) for e in events
                if type(e).__name__ == "StereoFrame"]
        own_pool = pool is None
        if own_pool:
            pool = vision_pool(workers)
        try:
            results = list(pool.map(_vision_job, jobs, chunksize=4))
        finally:
            if own_pool:
                pool.shutdown()
        # A frame the worker could not read becomes its DeviceFault in the event stream, where
        # the single-process replay has it.
        frame_results = iter(results)
        events = [_frame_or_fault(e, next(frame_results)) if type(e).__name__ == "StereoFrame" else e
                  for e in events]
        located = iter(r for r in results if isinstance(r, tuple))
        source = iter(events)
    else:
        source = read_log(logdir, load_images=vision)
    camera_faults: list[str] = []
    for ev in source:
        first_t = ev.t if first_t is None else first_t
        last_t = ev.t
        name = type(ev).__name__
        if name == "Truth":
            truth.append((ev.t, ev.x, ev.y, ev.yaw))
            continue
        if name == "DeviceFault" and ev.device == "camera":
            # a frame the log names but that is missing or unreadable: said once in the summary
            camera_faults.append(ev.message)
        if name == "StereoFrame" and not vision:
            pass
        else:
            loc.handle(ev)
        if name == "WheelTicks":
            p = loc.pose()
            if p is not None:
                p = dict(p)
                p["t"] = ev.t
                poses.append(p)
    loc.flush()
    wall = time.perf_counter() - wall0
    return ReplayResult(logdir, poses, np.array(truth, dtype=float).reshape(-1, 4),
                        list(loc.estimator.fixes), loc.diagnostics(), map_file,
                        0.0 if first_t is None else last_t - first_t, wall,
                        frames=loc.counters["frames"], start_t=first_t or 0.0,
                        extra={"camera_faults": len(camera_faults), "first_camera_fault": next(iter(camera_faults), None)})


def write_poses(poses: list[dict], path) -> None:
    """Poses as JSON lines, written whole or not at all (a half file would fail `evaluate` later)."""
    from backend.files import written_whole
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with written_whole(path) as scratch, scratch.open("w", encoding="utf-8") as fh:
        for p in poses:
            fh.write(json.dumps({k: p[k] for k in ("t", "x", "y", "yaw", "cov", "mode", "sources")},
                                separators=(",", ":"), allow_nan=False) + "\n")


def read_poses(path, require_mode: bool = False) -> list[dict]:
    """The poses of a POSES.jsonl, each line checked (an error names its line). `require_mode`:
    each must carry its `mode` too, as scoring counts them (DESIGN.md's pose has one)."""
    out = []
    with Path(path).open("r", encoding="utf-8") as fh:
        for n, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                p = json.loads(line)
                if not isinstance(p, dict):
                    raise ValueError("a pose line is a JSON object")
                cov = p["cov"]
                if not isinstance(cov, list) or len(cov) != 9:
                    raise ValueError("cov must have 9 numbers")
                for k, v in [(k, p[k]) for k in ("t", "x", "y", "yaw")] + [("cov", c) for c in cov]:
                    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                        raise ValueError(f"{k} must be a finite number, got {v!r}")
                if require_mode and not isinstance(p["mode"], str):
                    raise ValueError(f"mode must be a string, got {p['mode']!r}")
            except KeyError as exc:
                raise EvaluationError(f"{path}:{n}: not a pose line (field {exc} is missing)") from None
            except (json.JSONDecodeError, TypeError, ValueError) as exc:
                raise EvaluationError(f"{path}:{n}: not a pose line ({exc})") from None
            out.append(p)
    return out


def read_truth(logdir) -> np.ndarray:
    from drivers.log import read_log
    rows = [(e.t, e.x, e.y, e.yaw) for e in read_log(logdir, load_images=False) if type(e).__name__ == "Truth"]
    return np.array(rows, dtype=float).reshape(-1, 4)


def truth_at(truth: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Truth (x, y, yaw) interpolated at times t."""
    yaw = np.unwrap(truth[:, 3])
    return np.stack([np.interp(t, truth[:, 0], truth[:, 1]), np.interp(t, truth[:, 0], truth[:, 2]),
                     np.interp(t, truth[:, 0], yaw)], axis=1)


def _pct(v, q) -> float | None:
    v = np.asarray(v, dtype=float)
    return None if v.size == 0 else float(np.percentile(v, q))


def _finite_mean(v) -> float | None:
    """Mean NEES over the poses that have one (a pose without a proper covariance has none)."""
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None


def _stats(v) -> dict:
    v = np.asarray(v, dtype=float)
    if v.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p95": None, "max": None}
    return {"n": int(v.size), "mean": float(v.mean()), "p50": _pct(v, 50), "p95": _pct(v, 95), "max": float(v.max())}


def pantry_zone(map_file: dict | None):
    """Bounding box (xmin, ymin, xmax, ymax) of the pantry's tag grid, with a margin."""
    if not map_file or not map_file.get("tags"):
        return None
    xy = np.array([[t["x"], t["y"]] for t in map_file["tags"]], dtype=float)
    lo, hi = xy.min(axis=0) - PANTRY_MARGIN_M, xy.max(axis=0) + PANTRY_MARGIN_M
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def score(poses: list[dict], truth: np.ndarray, map_file: dict | None, fixes: list[dict] | None = None,
          start_t: float | None = None) -> dict:
    """Figures of one run. Poses outside the truth's time span are not scored."""
    if truth.size == 0:
        raise EvaluationError("the log has no truth lines: only simulated logs can be scored")
    start_t = float(truth[0, 0]) if start_t is None else start_t
    end_t = float(truth[-1, 0])
    poses = [p for p in poses if truth[0, 0] <= p["t"] <= truth[-1, 0]]
    out: dict = {"duration_s": end_t - start_t, "poses": len(poses)}
    if not poses:
        out.update({"localized": False, "time_to_first_fix_s": None})
        out["_samples"] = {k: np.zeros(0) for k in ("err", "near", "at_pantry", "nees")}
        return out
    t = np.array([p["t"] for p in poses])
    est = np.array([[p["x"], p["y"], p["yaw"]] for p in poses])
    cov = np.array([p["cov"] for p in poses], dtype=float).reshape(-1, 3, 3)
    tr = truth_at(truth, t)
    e_xy = est[:, :2] - tr[:, :2]
    err = np.hypot(e_xy[:, 0], e_xy[:, 1])
    e_yaw = np.abs(np.remainder(est[:, 2] - tr[:, 2] + np.pi, 2 * np.pi) - np.pi)
    P = cov[:, :2, :2]
    # A pose whose position covariance is not positive definite (singular, say) has no 95 %
    # ellipse: it counts as outside, alone, and is counted; the others keep their NEES.
    det = P[:, 0, 0] * P[:, 1, 1] - P[:, 0, 1] * P[:, 1, 0]
    proper = (P[:, 0, 0] > 0) & (det > 0)
    nees = np.full(len(t), np.inf)
    if proper.any():
        nees[proper] = np.einsum("ni,nij,nj->n", e_xy[proper], np.linalg.inv(P[proper]), e_xy[proper])
    near = np.zeros(len(t), dtype=bool)
    if map_file and map_file.get("tables"):
        signs = np.array([[tb["x"], tb["y"]] for tb in map_file["tables"]], dtype=float)
        dmin = np.min(np.hypot(tr[:, None, 0] - signs[None, :, 0], tr[:, None, 1] - signs[None, :, 1]), axis=1)
        near = dmin <= NEAR_SIGN_M
    zone = pantry_zone(map_file)
    at_pantry = np.zeros(len(t), dtype=bool)
    if zone is not None:
        at_pantry = (tr[:, 0] >= zone[0]) & (tr[:, 0] <= zone[2]) & (tr[:, 1] >= zone[1]) & (tr[:, 1] <= zone[3])
    # Speed from truth (the robot's actual motion).
    speed = np.hypot(np.diff(truth[:, 1]), np.diff(truth[:, 2])) / np.maximum(np.diff(truth[:, 0]), 1e-9)
    in_zone_truth = None
    if zone is not None:
        mid = 0.5 * (truth[1:, 1:3] + truth[:-1, 1:3])
        in_zone_truth = (mid[:, 0] >= zone[0]) & (mid[:, 0] <= zone[2]) & (mid[:, 1] >= zone[1]) & (mid[:, 1] <= zone[3])
    moving = speed > 0.02
    fixes = fixes or []
    absolute = [f for f in fixes if f.get("source") in ("landmark", "landmarks", "trilateration", "rfid",
                                                       "relocalization")]
    localized_s = max(end_t - float(t[0]), 1e-9)
    modes: dict[str, int] = {}
    for p in poses:
        modes[p["mode"]] = modes.get(p["mode"], 0) + 1
    final = {"dx": float(e_xy[-1, 0]), "dy": float(e_xy[-1, 1]), "error": float(err[-1]),
             "yaw_error": float(e_yaw[-1]),
             "mode": poses[-1]["mode"], "at_pantry": bool(at_pantry[-1]),
             "sigma_x": float(math.sqrt(cov[-1, 0, 0])), "sigma_y": float(math.sqrt(cov[-1, 1, 1]))}
    out.update({
        "localized": True,
        "time_to_first_fix_s": float(t[0] - start_t),
        "error_m": _stats(err),
        "error_near_sign_m": _stats(err[near]),
        "error_at_pantry_m": _stats(err[at_pantry]),
        "yaw_error_rad": _stats(e_yaw),
        "final": final,
        "mean_velocity_mps": float(np.mean(speed[moving])) if moving.any() else 0.0,
        "mean_velocity_at_pantry_mps": (float(np.mean(speed[in_zone_truth & moving]))
                                        if in_zone_truth is not None and (in_zone_truth & moving).any() else None),
        "fixes": len(absolute),
        "fix_rate_hz": len(absolute) / localized_s,
        "fixes_by_source": {s: sum(1 for f in absolute if f["source"] == s)
                            for s in sorted({f["source"] for f in absolute})},
        "consistency": {"inside_95": float(np.mean(nees <= CHI2_2D_95)), "mean_nees": _finite_mean(nees),
                        "n": int(len(nees)), "singular": int(np.count_nonzero(~proper))},
        "modes": modes,
    })
    out["_samples"] = {"err": err, "near": near, "at_pantry": at_pantry, "nees": nees}
    return out


def aggregate(runs: list[dict]) -> dict:
    """Figures over many runs: pooled percentiles, per-run start times, Table 3 repeatability."""
    localized = [r for r in runs if r.get("localized")]
    pooled = {k: np.concatenate([r["_samples"][k] for r in localized]) if localized else np.zeros(0)
              for k in ("err", "near", "at_pantry", "nees")}
    err = pooled["err"]
    near = pooled["near"].astype(bool)
    pan = pooled["at_pantry"].astype(bool)
    finals = [r["final"] for r in localized if r["final"]["at_pantry"]]
    dx = np.array([f["dx"] for f in finals])
    dy = np.array([f["dy"] for f in finals])
    ttff = [r["time_to_first_fix_s"] for r in localized]
    return {
        "runs": len(runs),
        "localized_runs": len(localized),
        "time_to_first_fix_s": {"max": max(ttff) if ttff else None, "mean": float(np.mean(ttff)) if ttff else None,
                                "under_15s": int(sum(1 for v in ttff if v < 15.0))},
        "error_m": _stats(err),
        "error_near_sign_m": _stats(err[near]) if err.size else _stats([]),
        "error_at_pantry_m": _stats(err[pan]) if err.size else _stats([]),
        "final_at_pantry": {
            "runs": len(finals),
            "error_p95_m": _pct(np.hypot(dx, dy), 95) if len(finals) else None,
            # Paper Table 3: repeatability of the stop in x and y (spread of the errors).
            "repeatability_x_m": float(np.std(dx)) if len(finals) else None,
            "repeatability_y_m": float(np.std(dy)) if len(finals) else None,
            "max_abs_dx_m": float(np.max(np.abs(dx))) if len(finals) else None,
            "max_abs_dy_m": float(np.max(np.abs(dy))) if len(finals) else None,
            # Table 3's "orientation accuracy" (±0.6° for the paper's gyroscope).
            "yaw_error_max_rad": float(max(f["yaw_error"] for f in finals)) if finals else None,
            "yaw_error_p95_rad": _pct([f["yaw_error"] for f in finals], 95) if finals else None,
        },
        "mean_velocity_mps": float(np.mean([r["mean_velocity_mps"] for r in localized])) if localized else None,
        "mean_velocity_at_pantry_mps": (float(np.mean([r["mean_velocity_at_pantry_mps"] for r in localized
                                                        if r["mean_velocity_at_pantry_mps"] is not None]))
                                        if any(r.get("mean_velocity_at_pantry_mps") for r in localized) else None),
        "fix_rate_hz": float(np.mean([r["fix_rate_hz"] for r in localized])) if localized else None,
        "consistency": {"inside_95": float(np.mean(pooled["nees"] <= CHI2_2D_95)) if err.size else None,
                        "mean_nees": _finite_mean(pooled["nees"]) if err.size else None,
                        "singular": int(np.count_nonzero(~np.isfinite(pooled["nees"])))},
    }


def public(run: dict) -> dict:
    """A run's figures without the raw samples (for JSON)."""
    return {k: v for k, v in run.items() if not k.startswith("_")}


# ---------------------------------------------------------------------- plot
_TRUTH, _EST, _SIGN, _TAG = (120, 200, 120), (200, 80, 20), (30, 30, 220), (200, 0, 200)


def _render(lo, hi, px_per_m, map_file, truth, poses, fixes, grid=1.0):
    import cv2

    W = int(math.ceil((hi[0] - lo[0]) * px_per_m))
    H = int(math.ceil((hi[1] - lo[1]) * px_per_m))
    img = np.full((H, W, 3), 255, np.uint8)

    def px(x, y):
        return int(round((x - lo[0]) * px_per_m)), int(round((hi[1] - y) * px_per_m))  # y up

    for gx in np.arange(math.floor(lo[0] / grid) * grid, hi[0] + 1e-9, grid):
        cv2.line(img, px(gx, lo[1]), px(gx, hi[1]), (235, 235, 235), 1)
    for gy in np.arange(math.floor(lo[1] / grid) * grid, hi[1] + 1e-9, grid):
        cv2.line(img, px(lo[0], gy), px(hi[0], gy), (235, 235, 235), 1)
    for tb in (map_file or {}).get("tables", []):
        c = px(tb["x"], tb["y"])
        cv2.circle(img, c, max(2, int(tb.get("radius", 0.4) * px_per_m)), (205, 205, 205), -1)
        cv2.putText(img, str(tb["number"]), (c[0] - 8, c[1] + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (60, 60, 60), 1,
                    cv2.LINE_AA)
    pantry = (map_file or {}).get("pantry")
    if pantry:
        size = (pantry.get("width", 1.0), pantry.get("depth", 0.6))
        box = cv2.boxPoints(((0, 0), size, 0.0))
        yaw = pantry.get("yaw", 0.0)
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        box = box @ R.T + np.array([pantry["x"], pantry["y"]])
        cv2.polylines(img, [np.array([px(*b) for b in box], np.int32)], True, (120, 120, 120), 2)
    for tg in (map_file or {}).get("tags", []):
        cv2.circle(img, px(tg["x"], tg["y"]), max(1, int(0.004 * px_per_m)), (170, 170, 170), -1)
    if truth.size:
        cv2.polylines(img, [np.array([px(x, y) for x, y in truth[:, 1:3]], np.int32)], False, _TRUTH, 3,
                      cv2.LINE_AA)
    if poses:
        cv2.polylines(img, [np.array([px(p["x"], p["y"]) for p in poses], np.int32)], False, _EST, 1,
                      cv2.LINE_AA)
        cv2.circle(img, px(poses[0]["x"], poses[0]["y"]), 5, _EST, 2)
    for f in fixes or []:
        if "x" in f and "y" in f:
            cv2.circle(img, px(f["x"], f["y"]), 3, _TAG if f["source"] == "rfid" else _SIGN, -1)
    return img


def plot(path, map_file: dict | None, truth: np.ndarray, poses: list[dict], fixes: list[dict] | None = None,
         px_per_m: float = 80.0) -> Path:
    """A PNG of the map with truth (green), estimate (blue), sign fixes (red), RFID tags read
    (magenta), and an inset 10× around the pantry's tag grid where millimetres matter."""
    import cv2

    pts = [truth[:, 1:3]] if truth.size else []
    if poses:
        pts.append(np.array([[p["x"], p["y"]] for p in poses]))
    for key in ("tables", "tags"):
        items = (map_file or {}).get(key, [])
        if items:
            pts.append(np.array([[it["x"], it["y"]] for it in items]))
    allp = np.concatenate(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(axis=0) - 0.7, allp.max(axis=0) + 0.7
    img = _render(lo, hi, px_per_m, map_file, truth, poses, fixes)
    zone = pantry_zone(map_file)
    if zone is not None:
        zlo, zhi = np.array(zone[:2]) - 0.1, np.array(zone[2:]) + 0.1
        inset = _render(zlo, zhi, 10 * px_per_m, map_file, truth, poses, fixes, grid=0.05)
        scale = min(1.0, 0.45 * img.shape[0] / inset.shape[0], 0.45 * img.shape[1] / inset.shape[1])
        inset = cv2.resize(inset, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        h, w = inset.shape[:2]
        y0, x0 = img.shape[0] - h - 8, img.shape[1] - w - 8
        img[y0:y0 + h, x0:x0 + w] = inset
        cv2.rectangle(img, (x0 - 1, y0 - 1), (x0 + w, y0 + h), (80, 80, 80), 1)
        cv2.putText(img, "tag grid, 10x", (x0 + 4, y0 + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 60), 1,
                    cv2.LINE_AA)
    legend = [("truth", _TRUTH), ("estimate", _EST), ("sign fix", _SIGN), ("RFID tag read", _TAG)]
    cv2.rectangle(img, (4, 4), (150, 12 + 18 * len(legend)), (255, 255, 255), -1)
    cv2.rectangle(img, (4, 4), (150, 12 + 18 * len(legend)), (160, 160, 160), 1)
    for i, (label, colour) in enumerate(legend):
        y = 20 + 18 * i
        cv2.line(img, (10, y - 4), (30, y - 4), colour, 3)
        cv2.putText(img, label, (36, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (30, 30, 30), 1, cv2.LINE_AA)
    path = Path(path)
    check_plot_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise EvaluationError(f"cannot encode the plot for {path}")
    from backend.files import written_whole
    with written_whole(path) as scratch:
        scratch.write_bytes(buf.tobytes())
    return path


def check_plot_path(path) -> None:
    """The plot is a PNG: refuse another name, or a directory, before minutes of replay."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise EvaluationError(f"the plot is a PNG: give a file name ending in .png, not {path.name!r}")
    if path.is_dir():
        raise EvaluationError(f"{path} is a directory; give a file name ending in .png")
