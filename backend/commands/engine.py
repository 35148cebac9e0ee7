"""`tableside replay`, `tableside evaluate` and `tableside simulate` (the engine's commands)."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from backend.commands import CliError, emit


def register(sub) -> None:
    p = sub.add_parser("replay", help="run a sensor log through the localization engine")
    p.add_argument("logdir", type=Path)
    p.add_argument("--out", type=Path, required=True, help="POSES.jsonl to write")
    p.add_argument("--no-vision", action="store_true", help="skip the stereo frames (odometry, gyro, RFID only)")
    p.add_argument("--workers", type=int, default=None, help="processes for vision (default: up to 4 cores)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("evaluate", help="score replays of simulated logs against their truth")
    p.add_argument("logdirs", type=Path, nargs="+", metavar="LOGDIR")
    p.add_argument("--poses", type=Path, nargs="+", help="score these POSES.jsonl (one per LOGDIR) instead of replaying")
    p.add_argument("--plot", type=Path, help="PNG of truth, estimate and fixes (the first log)")
    p.add_argument("--no-vision", action="store_true")
    p.add_argument("--workers", type=int, default=None, help="processes for vision (default: up to 4 cores)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("simulate", help="generate a simulated sensor log with truth")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="log directory to create")
    p.add_argument("--duration", type=float, default=None, help="cap the run at this many seconds")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_simulate)


def _replay(logdir: Path, no_vision: bool, workers: int | None = None):
    from backend.evaluation import EvaluationError, replay
    from drivers.log import LogFormatError

    if not logdir.is_dir():
        raise CliError(f"{logdir} is not a directory")
    try:
        if workers is not None and workers < 1:
            raise CliError("--workers must be at least 1")
        return replay(logdir, use_vision=not no_vision, workers=workers)
    except (EvaluationError, LogFormatError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    except ValueError as exc:  # a robot or map file with a bad field
        raise CliError(f"{logdir}: {exc}") from None


def cmd_replay(args) -> int:
    from backend.evaluation import write_poses

    res = _replay(args.logdir, args.no_vision, args.workers)
    write_poses(res.poses, args.out)
    summary = {"poses": len(res.poses), "out": str(args.out), "log_duration_s": res.log_duration,
               "wall_time_s": res.wall_time,
               "speed_x_realtime": res.log_duration / res.wall_time if res.wall_time > 0 else None,
               "frames": res.frames, "mode": res.diagnostics["mode"],
               "accepted": res.diagnostics["accepted"], "rejected": res.diagnostics["rejected"]}
    faults = res.extra.get("camera_faults", 0)
    summary["camera_faults"] = faults
    if faults:
        print(f"tableside replay: warning: {faults} stereo frame(s) of the log were missing or unreadable and were "
              f"skipped (first: {res.extra.get('first_camera_fault')})", file=sys.stderr)
    emit(summary, args.json, f"{len(res.poses)} poses → {args.out} "
                             f"({res.log_duration:.1f} s of log in {res.wall_time:.1f} s)")
    return 0


def cmd_evaluate(args) -> int:
    from backend.evaluation import (EvaluationError, aggregate, check_plot_path, load_log_files, plot, public,
                                    read_poses, read_truth, score)
    from drivers.log import LogFormatError

    if args.poses and len(args.poses) != len(args.logdirs):
        raise CliError(f"--poses needs one file per LOGDIR ({len(args.logdirs)}), got {len(args.poses)}")
    if args.plot:
        try:
            check_plot_path(args.plot)
        except EvaluationError as exc:
            raise CliError(str(exc)) from None
    runs = []
    first = None
    for i, logdir in enumerate(args.logdirs):
        try:
            if args.poses:
                _, map_file, _ = load_log_files(logdir)
                poses, truth, fixes = read_poses(args.poses[i], require_mode=True), read_truth(logdir), []
                start = float(truth[0, 0]) if truth.size else None
            else:
                res = _replay(logdir, args.no_vision, args.workers)
                poses, truth, fixes, map_file, start = res.poses, res.truth, res.fixes, res.map_file, res.start_t
            run = score(poses, truth, map_file, fixes, start_t=start)
        except (EvaluationError, LogFormatError, FileNotFoundError) as exc:
            raise CliError(str(exc)) from None
        run["log"] = str(logdir)
        runs.append(run)
        if first is None:
            first = (map_file, truth, poses, fixes)
    result = {"summary": aggregate(runs), "runs": [public(r) for r in runs]}
    if args.plot:
        try:
            plot(args.plot, *first)
        except EvaluationError as exc:
            raise CliError(str(exc)) from None
        result["plot"] = str(args.plot)
    s = result["summary"]

    def cm(v):
        return "n/a" if v is None else f"{100 * v:.1f} cm"

    text = (f"{s['localized_runs']}/{s['runs']} localized; error p95 {cm(s['error_m']['p95'])}, "
            f"near a sign {cm(s['error_near_sign_m']['p95'])}, at the pantry {cm(s['error_at_pantry_m']['p95'])}; "
            f"95% ellipse holds truth {100 * (s['consistency']['inside_95'] or 0):.0f}%")
    emit(result, args.json, text)
    return 0


def cmd_simulate(args) -> int:
    try:
        from drivers.sim import generate_log
    except ImportError:
        try:
            from drivers.sim.generate import generate_log  # type: ignore[no-redef]
        except ImportError:
            raise CliError("the simulator is not installed (drivers.sim.generate_log is missing)") from None
    if args.out.exists() and any(args.out.iterdir()):
        raise CliError(f"{args.out} exists and is not empty; choose a new directory")
    kwargs = {}
    if args.seed < 0:
        raise CliError(f"--seed must be a non-negative integer, got {args.seed}")
    if args.duration is not None:
        if not (args.duration > 0 and math.isfinite(args.duration)):
            raise CliError("--duration must be a positive number of seconds")
        kwargs["duration"] = args.duration
    try:
        info = generate_log(args.out, seed=args.seed, **kwargs)
    except (TypeError, ValueError) as exc:
        raise CliError(f"the simulator rejected the options: {exc}") from None
    summary = {"out": str(args.out), "seed": args.seed}
    if isinstance(info, dict):
        summary.update({k: v for k, v in info.items() if isinstance(v, (int, float, str, bool, type(None)))})
    emit(summary, args.json, f"simulated log (seed {args.seed}) → {args.out}")
    return 0
