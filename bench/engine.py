"""The paper's experiment in the simulator (§4, Table 3; issue 5's targets).

Generates N simulated sensor logs — seeds SEED0 … SEED0+N−1, each a random, unknown start
in the demo restaurant, a service route past `--tables` tables and a final straight over
the pantry's tag grid — replays each through the engine (vision on every stereo pair),
scores it against the truth, checks the targets and writes `bench/reports/engine.md`.

Replay speed is measured against the peer that matters, real time: the log's duration over
the replay's wall time (stereo frames included), and, in the same run, against replaying the
same log without vision, so the cost of vision is visible.

    .venv/bin/python bench/engine.py                   # 60 runs, seeds 1000…1059
    .venv/bin/python bench/engine.py --runs 5 --jobs 2 # a quick look
    .venv/bin/python bench/engine.py --jobs 2 --override head_sigma=0.005236 --report /tmp/before.md
                                                       # the same logs with one noise setting changed
    .venv/bin/python bench/engine.py --sign-nees --seed0 7100 --runs 12 --sign-report bench/reports/engine_sign_nees.md
                                                       # NEES of stereo points and sign fixes vs truth

`--sign-nees` generates its own logs (recording the renderer's true camera pose and sign
centres beside each log) and scores every sign read: (a) the camera-frame point against the
truth with VISION's covariance × each scale, with and without the floor; (b) the fix it implies
(paper eq. 13, with the true yaw, and with the estimator's yaw and variance), by range, with the
error split into its stereo and head parts.

Logs are kept under `var/bench-engine/` (not committed) so a rerun only replays.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGETS = {
    "global_start_runs": "60 of 60 runs localize, each in under 15 s of robot time",
    "pantry_p95_m": 0.010,
    "near_sign_p95_m": 0.03,
    "route_p95_m": 0.10,
    "inside_95": (0.90, 0.98),
    "replay_speed_x": 10.0,
}


def generate(args_tuple) -> dict:
    seed, outdir, frame_rate, tables, image_ext = args_tuple
    from drivers.sim.generate import generate_log
    outdir = Path(outdir)
    if (outdir / "sim.json").is_file():
        return json.loads((outdir / "sim.json").read_text())
    t0 = time.perf_counter()
    info = generate_log(outdir, seed=seed, n_tables=tables, frame_rate=frame_rate, image_ext=image_ext,
                        overwrite=True)
    info["generate_wall_s"] = time.perf_counter() - t0
    (outdir / "sim.json").write_text(json.dumps(info, indent=2))
    return info


class OracleSign:
    """A sign as a vision meeting its noise spec would report it (oracle mode only)."""

    def __init__(self, number, position, cov):
        self.number, self.position, self.cov = number, position, cov
        self.center_px = self.radius_px = self.score = None


def replay_oracle(logdir: str, sigma_px: float = 0.5, sigma_disparity: float = 0.25, max_range: float = 6.0):
    """DIAGNOSTIC, not the experiment: replay with the stereo frames replaced by the truth's signs
    projected through the calibration, pixel and disparity noise added (backproject's own model).
    Shows what the estimator does with sim physics (odometry, gyro, RFID) and a vision at spec."""
    import numpy as np
    from backend.evaluation import ReplayResult, load_log_files, truth_at
    from backend.localization.frames import SE2, T_base_camera, T_map_base
    from backend.localization.stereo import backproject, project
    from backend.pipeline import Localizer
    from drivers.log import read_log

    robot, map_file, calib = load_log_files(Path(logdir))
    events = list(read_log(logdir, load_images=False))
    truth = np.array([(e.t, e.x, e.y, e.yaw) for e in events if type(e).__name__ == "Truth"])
    loc = Localizer(robot, map_file, calib=calib, locate=None)
    rng = np.random.default_rng(abs(hash(Path(logdir).name)) % 2 ** 32)
    fx, fy, cx, cy, b = calib.fx, calib.fy, calib.cx, calib.cy, calib.baseline
    W, H = calib.image_width, calib.image_height
    poses = []
    t0 = time.perf_counter()
    for ev in events:
        name = type(ev).__name__
        if name == "Truth":
            continue
        if name == "StereoFrame":
            tr = truth_at(truth, np.array([ev.t]))[0]
            head = loc.head_at(ev.t) or (0.0, 0.0)
            T_cam_map = (T_map_base(SE2(*tr)) @ T_base_camera(head[0], head[1], loc.geometry.head)).inverse()
            signs = []
            for tb in map_file["tables"]:
                p = T_cam_map.apply(np.array([tb["x"], tb["y"], tb["sign_height"]]))
                if not (0.3 < p[2] < max_range):
                    continue
                u, v, d = project(p, fx, fy, cx, cy, b)
                if not (10 <= u < W - 10 and 10 <= v < H - 10):
                    continue
                u, v = u + rng.normal(0, sigma_px), v + rng.normal(0, sigma_px)
                d = d + rng.normal(0, sigma_disparity)
                if d <= 0.5:
                    continue
                xyz, cov = backproject(u, v, d, fx, fy, cx, cy, b, sigma_px, sigma_disparity)
                signs.append(OracleSign(tb["number"], xyz, cov))
            loc.counters["frames"] += 1
            loc.observe(ev.t, signs)
            continue
        loc.handle(ev)
        if name == "WheelTicks" and loc.pose() is not None:
            pose = dict(loc.pose())
            pose["t"] = ev.t
            poses.append(pose)
    loc.flush()
    return ReplayResult(Path(logdir), poses, truth, list(loc.estimator.fixes), loc.diagnostics(), map_file,
                        events[-1].t - events[0].t, time.perf_counter() - t0, frames=loc.counters["frames"],
                        start_t=events[0].t)


def _code_digest() -> str:
    """SHA-256 of the sources a replay's figures depend on: vision, estimation, the pipeline."""
    import hashlib
    h = hashlib.sha256()
    files = sorted((ROOT / "backend" / "vision").glob("*.py")) + sorted((ROOT / "backend" / "localization").glob("*.py"))
    for f in files + [ROOT / "backend" / "pipeline.py", ROOT / "backend" / "evaluation.py"]:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def evaluate_one(logdir: str, workers: int = 1, oracle: bool = False, pool=None, config=None) -> dict:
    """Replay + score one log; the figures are kept beside the log so a rerun only reports."""
    import numpy as np
    from dataclasses import asdict
    from backend.pipeline import LocalizerConfig
    # A cached run counts only for the engine configuration it ran with (the noise model moves it)
    # and for the code that made it (a change to the reader moves every figure).
    key = asdict(config or LocalizerConfig())
    default = key == asdict(LocalizerConfig())
    key["_code"] = _code_digest()
    cache = Path(logdir) / (("eval-oracle" if oracle else "eval") + ("" if default else "-override") + ".json")
    if cache.is_file():
        out = json.loads(cache.read_text())
        if out.get("_config") == key:
            out["_samples"] = {k: np.asarray(v) for k, v in out["_samples"].items()}
            return out
    out = _evaluate_one(logdir, workers, oracle, pool, config)
    out["_config"] = key
    cache.write_text(json.dumps({**out, "_samples": {k: np.asarray(v).tolist() for k, v in out["_samples"].items()}}))
    return out


def _evaluate_one(logdir: str, workers: int = 1, oracle: bool = False, pool=None, config=None) -> dict:
    from backend.evaluation import public, replay, score
    res = replay_oracle(logdir) if oracle else replay(logdir, workers=workers, pool=pool, config=config)
    run = score(res.poses, res.truth, res.map_file, res.fixes, start_t=res.start_t)
    run["replay_wall_s"] = res.wall_time
    run["log_duration_s"] = res.log_duration
    run["frames"] = res.frames
    run["rejected"] = res.diagnostics["rejected"]
    run["events"] = [e["event"] for e in res.diagnostics["events"]]
    t0 = time.perf_counter()
    replay(logdir, use_vision=False)
    run["replay_no_vision_wall_s"] = time.perf_counter() - t0
    out = public(run)
    out["_samples"] = run["_samples"]
    out["log"] = logdir
    return out


def fmt_cm(v) -> str:
    return "n/a" if v is None else f"{100 * v:.2f} cm"


def fmt_mm(v) -> str:
    return "n/a" if v is None else f"{1000 * v:.1f} mm"


# ---------------------------------------------------------------------------------------------
# --sign-nees: is the engine's stereo covariance honest on the simulator's frames?

CHI2_2_95, CHI2_3_95 = 5.991, 7.815


def generate_with_sign_truth(seed: int, outdir: Path, frame_rate: float, tables: int, image_ext: str) -> None:
    """`generate_log`, plus `sign_truth.json`: for every rendered pair, the true T_map_camera and
    the true centre of each sign in view in the camera optical frame (what the renderer drew)."""
    import numpy as np
    import drivers.sim.generate as gen

    outdir = Path(outdir)
    if (outdir / "sign_truth.json").is_file() and (outdir / "log.jsonl").is_file():
        return
    frames: list[dict] = []

    class RecordingRenderer(gen.RoomRenderer):
        def render(self, T_map_cam, rng=None, conditions=None):
            left, right, views = super().render(T_map_cam, rng=rng, conditions=conditions)
            frames.append({"T_map_camera": np.asarray(T_map_cam).tolist(),
                           "signs": [{"number": int(v.number), "position": np.asarray(v.position).tolist(),
                                      "in_image": bool(v.in_image)} for v in views]})
            return left, right, views

    original = gen.RoomRenderer
    gen.RoomRenderer = RecordingRenderer
    try:
        gen.generate_log(outdir, seed=seed, n_tables=tables, frame_rate=frame_rate, image_ext=image_ext,
                         overwrite=True)
    finally:
        gen.RoomRenderer = original
    (outdir / "sign_truth.json").write_text(json.dumps(frames))


def sign_samples(logdir: Path) -> list[dict]:
    """Replay one log through the engine (real vision on every pair) and keep, for every sign
    read as a number in view, what a fix from it is made of: vision's point and covariance, the
    true point, the head as read and as it truly was, the true pose, the estimator's yaw (and its
    variance) before the fix."""
    import numpy as np
    from backend.evaluation import load_log_files
    from backend.localization.frames import SE3
    from backend.pipeline import Localizer, call_locate
    from backend.vision.locate import locate
    from drivers.log import read_log

    logdir = Path(logdir)
    robot, map_file, calib = load_log_files(logdir, require_calibration=True)
    truth_frames = json.loads((logdir / "sign_truth.json").read_text())
    loc = Localizer(robot, map_file, calib, locate=locate)
    out, k, truth = [], 0, None
    for ev in read_log(logdir, load_images=True):
        name = type(ev).__name__
        if name == "Truth":
            truth = (ev.t, ev.x, ev.y, ev.yaw)
            continue
        if name != "StereoFrame":
            loc.handle(ev)
            continue
        tf = truth_frames[k]
        k += 1
        signs = call_locate(locate, ev.left, ev.right, calib, loc.numbers)
        head = loc.head_at(ev.t) or (0.0, 0.0)
        # True head angles from the true camera pose: R_base_cam = Rz(pan)·Ry(tilt)·R_head_optical.
        T_map_cam = np.asarray(tf["T_map_camera"])
        c, s_ = math.cos(truth[3]), math.sin(truth[3])
        R_base_cam = np.array([[c, s_, 0], [-s_, c, 0], [0, 0, 1]]) @ T_map_cam[:3, :3]
        from backend.localization.frames import R_HEAD_OPTICAL
        M = R_base_cam @ np.asarray(R_HEAD_OPTICAL).T
        pan_true, tilt_true = math.atan2(M[1, 0], M[0, 0]), math.atan2(-M[2, 0], M[2, 2])
        pose = loc.estimator.pose()
        by_number = {}
        for v in tf["signs"]:
            by_number.setdefault(v["number"], []).append(v)
        for sg in signs:
            if sg.number is None or sg.position is None or sg.cov is None:
                continue
            cands = by_number.get(int(sg.number), [])
            rec = {"log": logdir.name, "t": ev.t, "number": int(sg.number),
                   "p_cam": np.asarray(sg.position, float).tolist(), "cov_cam": np.asarray(sg.cov, float).tolist(),
                   "radius_px": float(sg.radius_px), "ncc": float(getattr(sg, "ncc", 0.0)),
                   "pan": head[0], "tilt": head[1], "pan_true": pan_true, "tilt_true": tilt_true,
                   "truth": list(truth[1:]), "misread": len(cands) != 1,
                   "est_yaw": None if pose is None else float(pose["yaw"]),
                   "est_yaw_var": None if pose is None else float(pose["cov"][8])}
            if len(cands) == 1:
                rec["p_true"] = cands[0]["position"]
            out.append(rec)
        loc.counters["frames"] += 1
        loc.observe(ev.t, signs)
    return out


class _Sign:
    def __init__(self, r, p_cam=None):
        self.number, self.score = r["number"], None
        self.position = __import__("numpy").asarray(r["p_cam"] if p_cam is None else p_cam)
        self.cov = __import__("numpy").asarray(r["cov_cam"])


def sign_nees(samples: list[dict], robot: dict, map_file: dict, scale: float, floor: float | None = None,
              head_sigma: float | None = None) -> dict:
    """NEES of (a) the camera-frame point (3-D) and (b) the sign fix (2-D, paper eq. 13 solved
    for the robot: xy = L − R(yaw)·p_base) for a given `stereo_cov_scale`: with the true yaw
    (stereo + head only) and with the estimator's yaw and its variance (the fix as fused)."""
    import numpy as np
    from backend.pipeline import Localizer, LocalizerConfig

    cfg = LocalizerConfig(stereo_cov_scale=scale)
    if floor is not None:
        cfg.min_stereo_sigma = max(floor, 1e-9)
    if head_sigma is not None:
        cfg.head_sigma = head_sigma
    loc = Localizer(robot, map_file, None, config=cfg)
    rows = {"cam": [], "cam_z": [], "fix_true_yaw": [], "fix_est_yaw": [], "err_stereo_only": [], "err_head_only": [],
            "err_fix": [], "range": []}
    for r in samples:
        if r["misread"]:
            continue
        p, q = np.asarray(r["p_cam"]), np.asarray(r["p_true"])
        C = scale * np.asarray(r["cov_cam"]) + (cfg.min_stereo_sigma ** 2) * np.eye(3)
        e = p - q
        rows["cam"].append(float(e @ np.linalg.solve(C, e)))
        rows["cam_z"].append(float(q[2]))
        obs, why = loc.sign_observation(_Sign(r), r["pan"], r["tilt"])
        if obs is None:
            continue
        x, y, yaw = r["truth"]
        Rm = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        fix = obs.landmark_xy - Rm @ obs.p_base
        P = Rm @ obs.cov_base @ Rm.T
        d = fix - np.array([x, y])
        rows["fix_true_yaw"].append(float(d @ np.linalg.solve(P, d)))
        rows["err_fix"].append(float(np.hypot(*d)))
        rows["range"].append(obs.range)
        # Which part of the error: the stereo point with the true head, the true point with the read head.
        o_s, _ = loc.sign_observation(_Sign(r), r["pan_true"], r["tilt_true"])
        o_h, _ = loc.sign_observation(_Sign(r, r["p_true"]), r["pan"], r["tilt"])
        rows["err_stereo_only"].append(float(np.hypot(*(obs.landmark_xy - Rm @ o_s.p_base - [x, y]))) if o_s else float("nan"))
        rows["err_head_only"].append(float(np.hypot(*(obs.landmark_xy - Rm @ o_h.p_base - [x, y]))) if o_h else float("nan"))
        if r["est_yaw"] is not None:
            ye = r["est_yaw"]
            Re = np.array([[math.cos(ye), -math.sin(ye)], [math.sin(ye), math.cos(ye)]])
            j = -np.array([[-math.sin(ye), -math.cos(ye)], [math.cos(ye), -math.sin(ye)]]) @ obs.p_base
            fe = obs.landmark_xy - Re @ obs.p_base
            Pe = Re @ obs.cov_base @ Re.T + r["est_yaw_var"] * np.outer(j, j)
            de = fe - np.array([x, y])
            rows["fix_est_yaw"].append(float(de @ np.linalg.solve(Pe, de)))
    return {k: np.asarray(v) for k, v in rows.items()}


def _q(v, dof_p95: float) -> str:
    import numpy as np
    if len(v) == 0:
        return "n/a"
    return (f"n {len(v)}, mean {np.mean(v):.2f}, median {np.median(v):.2f}, p95 {np.percentile(v, 95):.2f}, "
            f"inside 95 % {100 * np.mean(v <= dof_p95):.1f} %")


def sign_nees_main(args) -> int:
    import numpy as np
    from backend.evaluation import load_log_files
    from backend.pipeline import LocalizerConfig

    logs = args.logs or ROOT / "var" / "bench-engine" / f"signs-fr{args.frame_rate:g}-t{args.tables}"
    seeds = list(range(args.seed0, args.seed0 + args.runs))
    dirs = [logs / f"seed{s}" for s in seeds]
    lines: list[str] = []

    def say(text: str = "") -> None:
        print(text, flush=True)
        lines.append(text)

    t0 = time.perf_counter()
    for s, d in zip(seeds, dirs):
        generate_with_sign_truth(s, d, args.frame_rate, args.tables, args.image_ext)
    gen_s = time.perf_counter() - t0
    samples = []
    for d in dirs:
        cache = d / "sign_samples.json"
        if cache.is_file():
            got = json.loads(cache.read_text())
        else:
            got = sign_samples(d)
            cache.write_text(json.dumps(got))
        samples += got
    robot, map_file, _ = load_log_files(dirs[0])
    misread = sum(r["misread"] for r in samples)
    dflt = LocalizerConfig()
    say("# Sign-fix noise against truth: is the engine's stereo covariance honest?")
    say()
    say(f"`bench/engine.py --sign-nees --seed0 {args.seed0} --runs {args.runs} --frame-rate {args.frame_rate:g} "
        f"--tables {args.tables} --image-ext {args.image_ext}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}: "
        f"seeds {seeds[0]}…{seeds[-1]} (whole service routes, real VISION `locate` on every pair; "
        f"generation {gen_s:.0f} s, cached beside the logs).")
    say(f"{len(samples)} signs read with a range; {misread} not matched to exactly one true sign of that number "
        "in view (misreads, left out). Truth: the renderer's own camera pose and sign centres.")
    say(f"Engine defaults: stereo_cov_scale {dflt.stereo_cov_scale:g}, min_stereo_sigma {1000 * dflt.min_stereo_sigma:g} mm, "
        f"head_sigma {math.degrees(dflt.head_sigma):g}°. χ² 95 %: 7.81 (3-D), 5.99 (2-D).")
    pan = np.array([r["pan"] - r["pan_true"] for r in samples])
    tilt = np.array([r["tilt"] - r["tilt_true"] for r in samples])
    say(f"Head read-back error at the frames: pan {math.degrees(float(np.sqrt(np.mean(pan ** 2)))):.3f}° rms, "
        f"tilt {math.degrees(float(np.sqrt(np.mean(tilt ** 2)))):.3f}° rms.")
    say()
    say("## NEES by stereo_cov_scale (each with the default floor, then with none)")
    say()
    for scale in args.scales:
        for floor in (None, 0.0):
            r = sign_nees(samples, robot, map_file, scale, floor)
            say(f"- scale {scale:g}{'' if floor is None else ', no floor'}:")
            say(f"  - (a) camera point, 3-D NEES: {_q(r['cam'], CHI2_3_95)}")
            say(f"  - (b) sign fix, true yaw, 2-D NEES: {_q(r['fix_true_yaw'], CHI2_2_95)}")
            say(f"  - (b) sign fix, estimator's yaw and its variance: {_q(r['fix_est_yaw'], CHI2_2_95)}")
    say()
    say("## By range")
    say()
    bands = ((0, 1.5), (1.5, 2.5), (2.5, 3.5), (3.5, 9))
    raw = sign_nees(samples, robot, map_file, 1.0, 0.0)
    say("VISION's covariance alone (scale 1, no floor), camera point, by true depth z:")
    for lo, hi in bands:
        m = (raw["cam_z"] >= lo) & (raw["cam_z"] < hi)
        if m.any():
            v = raw["cam"][m]
            say(f"- z {lo}–{hi} m: n {m.sum()}, 3-D NEES median {np.median(v):.2f} p95 {np.percentile(v, 95):.1f}, "
                f"inside 95 % {100 * np.mean(v <= CHI2_3_95):.1f} %")
    say()
    r = sign_nees(samples, robot, map_file, dflt.stereo_cov_scale)
    rng_ = r["range"]
    say("The engine's defaults, sign fix with the true yaw, by range from the robot; the error's parts: the "
        "stereo point with the true head angles, the true point with the head as read:")
    for lo, hi in bands:
        m = (rng_ >= lo) & (rng_ < hi)
        if m.any():
            v = r["fix_true_yaw"][m]
            say(f"- range {lo}–{hi} m: n {m.sum()}, fix error median {1000 * np.median(r['err_fix'][m]):.1f} mm "
                f"(stereo only {1000 * np.nanmedian(r['err_stereo_only'][m]):.1f}, head only "
                f"{1000 * np.nanmedian(r['err_head_only'][m]):.1f}), 2-D NEES median {np.median(v):.2f} "
                f"p95 {np.percentile(v, 95):.2f}, inside 95 % {100 * np.mean(v <= CHI2_2_95):.1f} %")
    if args.sign_report is not None:
        args.sign_report.parent.mkdir(parents=True, exist_ok=True)
        args.sign_report.write_text("\n".join(lines) + "\n", encoding="utf-8")
        print(f"report → {args.sign_report}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=60)
    ap.add_argument("--seed0", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=1)
    # 2 Hz pairs and one table keep 60 rendered runs inside an hour on 2 shared cores.
    ap.add_argument("--frame-rate", type=float, default=2.0)
    ap.add_argument("--tables", type=int, default=1)
    ap.add_argument("--image-ext", default=".jpg", help="as a camera's MJPEG stream gives it")
    ap.add_argument("--generate-only", action="store_true")
    ap.add_argument("--oracle-vision", action="store_true",
                    help="DIAGNOSTIC: replace vision by the truth's signs with spec noise (not the experiment)")
    ap.add_argument("--logs", type=Path, default=None, help="default var/bench-engine/fr<rate>-t<tables>")
    ap.add_argument("--report", type=Path, default=ROOT / "bench" / "reports" / "engine.md")
    ap.add_argument("--plot", type=Path, default=ROOT / "bench" / "reports" / "engine_run0.png")
    ap.add_argument("--override", action="append", default=[], metavar="FIELD=VALUE",
                    help="replay with this LocalizerConfig field changed (SI units), to compare with the defaults")
    ap.add_argument("--sign-nees", action="store_true",
                    help="measure the NEES of the stereo points and sign fixes against truth (seeds from --seed0)")
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.5, 0.25],
                    help="stereo_cov_scale values to score with --sign-nees")
    ap.add_argument("--sign-report", type=Path, default=None,
                    help="with --sign-nees: also write the figures to this Markdown file")
    args = ap.parse_args()
    if args.sign_nees:
        return sign_nees_main(args)

    import numpy as np
    from backend.evaluation import aggregate, plot, replay

    from dataclasses import replace as dc_replace
    from backend.pipeline import LocalizerConfig
    config = None
    if args.override:
        fields = {}
        for item in args.override:
            name, _, value = item.partition("=")
            if not hasattr(LocalizerConfig(), name):
                ap.error(f"--override: LocalizerConfig has no field {name!r}")
            try:
                fields[name] = float(value)
            except ValueError:
                ap.error(f"--override {item!r}: the value must be a number (SI units)")
            if not math.isfinite(fields[name]) or fields[name] < 0:
                ap.error(f"--override {item!r}: a noise setting must be a finite, non-negative number")
        config = dc_replace(LocalizerConfig(), **fields)
    if args.logs is None:
        args.logs = ROOT / "var" / "bench-engine" / f"fr{args.frame_rate:g}-t{args.tables}"
    seeds = list(range(args.seed0, args.seed0 + args.runs))
    dirs = [str(args.logs / f"seed{s}") for s in seeds]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        infos = list(pool.map(generate, [(s, d, args.frame_rate, args.tables, args.image_ext)
                                         for s, d in zip(seeds, dirs)]))
    gen_wall = time.perf_counter() - t0
    print(f"generated {len(dirs)} logs in {gen_wall:.0f} s", flush=True)
    if args.generate_only:
        return 0
    t0 = time.perf_counter()
    # One log at a time, its stereo pairs spread over `jobs` processes.
    runs = []
    from backend.evaluation import vision_pool
    # One pool for all logs (its start-up is paid once, as a service would); 1 job = in process.
    vpool = vision_pool(args.jobs) if args.jobs > 1 and not args.oracle_vision else None
    for i, d in enumerate(dirs):
        runs.append(evaluate_one(d, workers=args.jobs, oracle=args.oracle_vision, pool=vpool, config=config))
        r = runs[-1]
        print(f"{Path(d).name}: first fix {r.get('time_to_first_fix_s')}, "
              f"p95 {r.get('error_m', {}).get('p95')}, replay {r['replay_wall_s']:.1f} s "
              f"for {r['log_duration_s']:.0f} s", flush=True)
    if vpool is not None:
        vpool.shutdown()
    eval_wall = time.perf_counter() - t0
    summary = aggregate(runs)
    try:
        import backend.vision.locate  # noqa: F401
        vision_ok = True
    except ImportError:
        vision_ok = False
    if args.oracle_vision:
        vision_ok = False

    # Figures against the targets.
    ttff = [r["time_to_first_fix_s"] for r in runs if r.get("localized")]
    started = sum(1 for v in ttff if v is not None and v < 15.0)
    pantry_p95 = summary["final_at_pantry"]["error_p95_m"]
    zone_p95 = summary["error_at_pantry_m"]["p95"]
    near_p95 = summary["error_near_sign_m"]["p95"]
    route_p95 = summary["error_m"]["p95"]
    inside = summary["consistency"]["inside_95"]
    log_s = sum(r["log_duration_s"] for r in runs)
    replay_s = sum(r["replay_wall_s"] for r in runs)
    replay_nv_s = sum(r["replay_no_vision_wall_s"] for r in runs)
    speed = log_s / replay_s if replay_s else float("nan")
    speed_nv = log_s / replay_nv_s if replay_nv_s else float("nan")
    checks = [
        ("Global start", f"{started} of {len(runs)} runs localized in < 15 s (max {max(ttff) if ttff else float('nan'):.1f} s)",
         started == len(runs)),
        ("Pantry stop error p95 (≤ 10 mm)", fmt_mm(pantry_p95), pantry_p95 is not None and pantry_p95 <= 0.010),
        ("Over the tag grid, error p95", fmt_mm(zone_p95), zone_p95 is not None and zone_p95 <= 0.010),
        ("Within 2 m of a sign, error p95 (≤ 3 cm)", fmt_cm(near_p95), near_p95 is not None and near_p95 <= 0.03),
        ("Whole route, error p95 (≤ 10 cm)", fmt_cm(route_p95), route_p95 is not None and route_p95 <= 0.10),
        ("95 % ellipse holds truth (90–98 %)", "n/a" if inside is None else f"{100 * inside:.1f} %",
         inside is not None and 0.90 <= inside <= 0.98),
        ("Replay speed vs real time (≥ 10×)", f"{speed:.1f}× (without vision {speed_nv:.0f}×)", speed >= 10.0),
    ]
    fp = summary["final_at_pantry"]
    lines = [
        ("# DIAGNOSTIC, not the experiment: the engine with an oracle vision (truth signs + spec stereo noise)"
         if args.oracle_vision else "# Engine benchmark: the paper's experiment in the simulator"),
        "",
        f"Generated by `bench/engine.py --runs {args.runs} --seed0 {args.seed0} --frame-rate {args.frame_rate:g} "
        f"--tables {args.tables} --image-ext {args.image_ext}{' --oracle-vision' if args.oracle_vision else ''}"
        f"{''.join(' --override ' + o for o in args.override)}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        f"Seeds {seeds[0]}…{seeds[-1]} (`drivers.sim.generate.generate_log(outdir, seed)`): each a random, unknown "
        f"start, {args.tables} tables served, then straight over the pantry's tag grid at the paper's 0.12 m/s.",
        f"Stereo pairs located: {sum(r['frames'] for r in runs)} "
        f"({'VISION locate()' if vision_ok else ('ORACLE: truth signs + spec noise, a diagnostic of the estimator, NOT the real vision' if args.oracle_vision else 'NONE: backend.vision.locate is missing, so no run can localize')}).",
        f"Machine: {os.cpu_count()} cores shared with other work; generation took {gen_wall:.0f} s, "
        f"replay + scoring {eval_wall:.0f} s with {args.jobs} process(es).",
        "",
        *([f"**Scope: {args.runs} of the paper's 60 runs.** Vision (`backend.vision.locate`) ran at "
           f"{replay_s / max(1, sum(r['frames'] for r in runs)):.2f} s of wall time per stereo pair on this shared "
           "machine, so the 60 logs (seeds 1000…1059, all generated) could not all be replayed with real vision "
           "before the deadline; `bench/reports/engine_oracle.md` runs the same estimator on all 60 with an oracle "
           "vision (a diagnostic). Rerun `bench/engine.py` for the rest: finished runs are cached beside their logs.",
           ""] if args.runs < 60 and not args.oracle_vision else []),
        "## Targets (issue 5)",
        "",
        "| target | measured | met |",
        "|---|---|---|",
    ]
    lines += [f"| {name} | {value} | {'yes' if ok else '**no**'} |" for name, value, ok in checks]
    lines += [
        "",
        "## Paper Table 3 figures (stop at the pantry)",
        "",
        f"- runs that ended at the pantry: {fp['runs']} of {len(runs)}",
        f"- repeatability (std of the stop error): x {fmt_mm(fp['repeatability_x_m'])}, "
        f"y {fmt_mm(fp['repeatability_y_m'])}; largest |dx| {fmt_mm(fp['max_abs_dx_m'])}, |dy| {fmt_mm(fp['max_abs_dy_m'])}"
        " (the paper reports ±20 mm in x and in y)",
        f"- orientation at the stop: p95 {math.degrees(fp['yaw_error_p95_rad'] or float('nan')):.2f}°, "
        f"max {math.degrees(fp['yaw_error_max_rad'] or float('nan')):.2f}° (the paper's gyroscope: ±0.6°)",
        f"- mean velocity: {summary['mean_velocity_mps'] or float('nan'):.3f} m/s over the route, "
        f"{summary['mean_velocity_at_pantry_mps'] or float('nan'):.3f} m/s over the tag grid",
        f"- time to first fix: mean {summary['time_to_first_fix_s']['mean'] or float('nan'):.1f} s, "
        f"max {summary['time_to_first_fix_s']['max'] or float('nan'):.1f} s",
        f"- absolute fixes: {summary['fix_rate_hz'] or float('nan'):.2f} per second once localized",
        f"- consistency: {100 * (inside or 0):.1f} % inside the 95 % ellipse, mean 2-D NEES "
        f"{summary['consistency']['mean_nees'] or float('nan'):.2f} (2 when honest)",
        f"- replay: {log_s:.0f} s of logs in {replay_s:.0f} s ({speed:.1f}× real time); without vision "
        f"{replay_nv_s:.1f} s ({speed_nv:.0f}×)",
        "",
        "## Per run",
        "",
        "| seed | first fix (s) | route p95 | near sign p95 | pantry stop error | inside 95 % | fixes/s | events |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for seed, r in zip(seeds, runs):
        if not r.get("localized"):
            lines.append(f"| {seed} | never | | | | | | |")
            continue
        ev = ", ".join(sorted(set(r["events"]) - {"global_start"})) or ""
        lines.append(
            f"| {seed} | {r['time_to_first_fix_s']:.1f} | {fmt_cm(r['error_m']['p95'])} | "
            f"{fmt_cm(r['error_near_sign_m']['p95'])} | {fmt_mm(r['final']['error'])} "
            f"({'pantry' if r['final']['at_pantry'] else 'not at pantry'}) | "
            f"{100 * r['consistency']['inside_95']:.0f} % | {r['fix_rate_hz']:.2f} | {ev} |")
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text("\n".join(lines) + "\n", encoding="utf-8")
    res0 = replay_oracle(dirs[0]) if args.oracle_vision else replay(dirs[0], workers=args.jobs, config=config)
    plot(args.plot, res0.map_file, res0.truth, res0.poses, res0.fixes)
    print("\n".join(lines[:20 + len(checks)]))
    print(f"report → {args.report}; plot → {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
