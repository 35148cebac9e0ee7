"""Vision bench: ms per 512×384 stereo pair of the whole locate step and of dense disparity, each
against OpenCV StereoSGBM's dense disparity on the same pairs in the same run (interleaved pair
by pair; wall-clock and the thread's own CPU time, OpenCV held to one thread for both).

    .venv/bin/python bench/vision.py [--pairs 20] [--seed 3]
    .venv/bin/python bench/vision.py --calibrate-reader [--samples 400] [--seed 1234 --seeds 1] [--zmin 0.5 --zmax 6]
        [--harsh-share 0.5] [--tables 1-59]   (read against a restaurant's tables, not all 999)
    .venv/bin/python bench/vision.py --stereo-noise [--samples 60] [--seed 3000 --seeds 2]
    .venv/bin/python bench/vision.py --logs var/bench-engine/fr2-t1/seed*   (misreads on simulator logs)

The second form is the λ/μ calibration procedure documented in backend/vision/ocr.py: it prints the
misreads and read rates of candidate rules on freshly rendered signs.
"""
from __future__ import annotations

import argparse
import os
import sys

# One BLAS thread: on a shared 2-core machine a thread pool only fights the other processes.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from backend.vision.calibration import StereoCalibration  # noqa: E402
from backend.vision.detect import detect  # noqa: E402
from backend.vision.disparity import dense_disparity, sgbm_disparity  # noqa: E402
from backend.vision.locate import MIN_DEPTH_M, locate, read_in_right, right_eye_objects, sign_disparity  # noqa: E402
from backend.vision import ocr  # noqa: E402
from backend.vision.synth import facing_camera, harsh_conditions, project_point, render_stereo_pair, single_sign_samples  # noqa: E402

CALIB = StereoCalibration.ideal()


def _pairs(n, seed):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        signs = []
        for _k in range(int(rng.integers(1, 4))):
            z = rng.uniform(0.8, 4.0)
            p = [rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.2, 0.2) * z, z]
            signs.append((int(rng.integers(1, 60)), facing_camera(p, yaw=rng.uniform(-0.8, 0.8), aim=True), 0.3))
        out.append(render_stereo_pair(CALIB, signs, rng=rng, conditions=dict(noise_sigma=2, jpeg_quality=90)))
    return out


def _time_interleaved(steps, pairs, rounds: int = 3):
    """Per step: (median wall ms, median thread-CPU ms) per pair. Every pair runs every step back
    to back, round after round, so a shared machine's load falls on all steps alike; thread CPU
    time (OpenCV held to one thread) is what each step itself costs, whoever else runs. The steps'
    order is shuffled for every pair (seeded), so no step always runs on caches a similar step
    before it warmed (turning the order would keep each step's neighbours)."""
    wall = {name: [] for name, _fn, _sub in steps}
    cpu = {name: [] for name, _fn, _sub in steps}
    order_rng = np.random.default_rng(0)
    for _k in range(rounds):
        for i, (left, right) in enumerate(pairs):
            for s in order_rng.permutation(len(steps)):
                name, fn, every = steps[s]
                if i % every:
                    continue
                t0, c0 = time.perf_counter(), time.thread_time()
                fn(left, right)
                wall[name].append((time.perf_counter() - t0) * 1000)
                cpu[name].append((time.thread_time() - c0) * 1000)
    return {name: (float(np.median(wall[name])), float(np.median(cpu[name]))) for name in wall}


def bench(n_pairs: int, seed: int) -> None:
    cv2.setNumThreads(1)  # a fair single-core comparison: StereoSGBM would otherwise use both cores
    pairs = _pairs(n_pairs, seed)
    map_numbers = list(range(1, 60))  # a restaurant's tables: the pipeline passes the map's numbers
    ocr.template_bank(map_numbers)
    ocr.template_bank(None)
    for left, right in pairs:  # warm caches (templates of the numbers seen, against either bank)
        locate(left, right, CALIB, numbers=map_numbers)
        locate(left, right, CALIB)
    # The sign disparity step alone, on the signs the detector found (images converted beforehand).
    prepared = {id(l): (cv2.cvtColor(l, cv2.COLOR_BGR2GRAY), cv2.cvtColor(r, cv2.COLOR_BGR2GRAY), detect(l))
                for l, r in pairs}
    max_disparity = CALIB.fx * CALIB.baseline / MIN_DEPTH_M

    def disparity_only(l, r):
        lg, rg, dets = prepared[id(l)]
        for d in dets:
            sign_disparity(lg, rg, d, max_disparity)

    steps = [
        ("locate (map's 59 numbers)", lambda l, r: locate(l, r, CALIB, numbers=map_numbers), 1),
        ("locate (all 999 numbers)", lambda l, r: locate(l, r, CALIB), 1),
        # what the right eye's second look and objection cost: the same locate with the left eye only
        ("locate, left eye only (59)", lambda l, r: locate(l, r, CALIB, numbers=map_numbers, second_eye=False), 1),
        ("detect only (left image)", lambda l, r: detect(l), 1),
        ("sign disparity (its signs)", disparity_only, 1),
        ("StereoSGBM (64 d)", lambda l, r: sgbm_disparity(l, r, 64), 1),
        # locate searches every sign down to MIN_DEPTH_M (0.4 m: 126 px of disparity at fx 420, b 0.12);
        # SGBM needs 128 disparities to see that near. Context only: the ratios above are against 64.
        ("StereoSGBM (128 d, same depths)", lambda l, r: sgbm_disparity(l, r, 128), 2),
        ("dense NCC disparity (64 d)", lambda l, r: dense_disparity(l, r, 64), 4),
    ]
    res = _time_interleaved(steps, pairs)
    sgbm_wall, sgbm_cpu = res["StereoSGBM (64 d)"]
    load = os.getloadavg()[0]
    print(f"# {n_pairs} pairs 512x384 with 1-3 signs, seed {seed}; load average {load:.1f} on {os.cpu_count()} cores; "
          f"OpenCV 1 thread")
    print(f"{'step':30s} {'wall ms':>8s} {'SGBM/step':>10s} {'CPU ms':>8s} {'SGBM/step':>10s}")
    for name, (w, c) in res.items():
        print(f"{name:30s} {w:8.2f} {sgbm_wall / w:9.2f}x {c:8.2f} {sgbm_cpu / max(c, 1e-6):9.2f}x")


def _reader_samples(samples: int, seed: int, zmin: float, zmax: float, harsh_share: float = 0.5,
                    tables: list[int] | None = None):
    """Single signs with a random number 1–999 under random (half of them harsh) conditions, read by
    both readers with all 999 candidates: rows of (Z, true number, ocr.ReadDetails, what the second
    look at the right image reads when the left eye refused, else None).

    With `tables` (a restaurant's table numbers), every sign is one of them and is read against them,
    as the pipeline reads against its map."""
    rng = np.random.default_rng(seed)
    rows = []
    table_map = None if tables is None else sorted(set(tables))
    for _ in range(samples):
        z = rng.uniform(zmin, zmax)
        u, v = rng.uniform(60, 452), rng.uniform(60, 324)
        p = np.array([(u - 255.5) * z / 420, (v - 191.5) * z / 420, z])
        yaw = rng.uniform(-1.05, 1.05) + (np.pi if rng.random() < 0.3 else 0.0)
        n = int(rng.integers(1, 1000))
        if table_map is not None:
            n = table_map[n % len(table_map)]
        if rng.random() >= harsh_share:
            cond = dict(gain=rng.uniform(0.6, 1.4), gamma=rng.uniform(0.7, 1.4), blur_sigma=rng.uniform(0, 1.0),
                        noise_sigma=rng.uniform(0, 4), jpeg_quality=int(rng.integers(70, 95)))
        else:  # harsh: the conditions of tests/vision's hard scenes and beyond
            cond = harsh_conditions(rng)
        left, right = render_stereo_pair(CALIB, [(n, facing_camera(p, yaw=yaw, roll=rng.uniform(-0.08, 0.08), aim=True), 0.3)],
                                         rng=rng, conditions=cond)
        uv = project_point(CALIB, p)
        g = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY).astype(np.float32)
        for d in detect(left):
            if np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]) < 5 and ocr.wholly_visible(d):
                details = ocr.read_details(g, d.center_px, d.shape_matrix(), d.radius_px, table_map, d.ellipse_center_px)
                rows.append((z, n, details, *_right_eye(left, right, d, details, table_map)))
    return rows


def _right_eye(left, right, det, details, numbers):
    """What locate's right eye does with a sign: (what its second look reads of a sign the left
    eye refused, else None; the number it objects to a left-eye reading with, else None)."""
    left_read = ocr.decide(details)
    if left_read is None and not ocr.worth_a_second_look(details):
        return None, None
    disp, _peak = sign_disparity(cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(right, cv2.COLOR_BGR2GRAY), det,
                                 CALIB.fx * CALIB.baseline / MIN_DEPTH_M)
    if disp is None:
        return None, None
    if left_read is not None:
        det.read, det.number = details, left_read
        return None, right_eye_objects(right, det, disp, CALIB.fx)
    return ocr.second_look(details, read_in_right(right, det, disp, numbers)), None


def calibrate_reader(samples: int, seeds, zmin: float = 0.5, zmax: float = 6.0, dump: str | None = None,
                     harsh_share: float = 0.5, tables: list[int] | None = None) -> None:
    rows = []
    for seed in seeds:
        rows += _reader_samples(samples, seed, zmin, zmax, harsh_share, tables)
    if dump:
        import pickle
        with open(dump, "wb") as f:
            pickle.dump(rows, f)
    z = np.array([r[0] for r in rows])
    truth = np.array([r[1] for r in rows])
    D = [r[2] for r in rows]
    radius = np.array([d.radius_px for d in D])
    whole_ok = np.array([d.whole == t for d, t in zip(D, truth)])
    digit_ok = np.array([d.digit_number == t for d, t in zip(D, truth)])
    seg_ok = np.array([d.seg_count == len(str(t)) for d, t in zip(D, truth)])
    agree = np.array([d.whole is not None and d.whole == d.digit_number and d.seg_count == len(str(d.whole))
                      for d in D])
    dm = np.array([d.digit_margin for d in D])
    ds = np.array([d.digit_score for d in D])
    print(f"# {len(D)} wholly visible detected signs (seeds {list(seeds)}, {samples} renders each, Z {zmin}-{zmax} m, "
          f"{'all 999 numbers' if tables is None else f'a map of {len(set(tables))} tables'})")
    print(f"top-1 correct: whole sign {whole_ok.mean():.3f}, digit reader {digit_ok.mean():.3f}; "
          f"segmentation count right {seg_ok.mean():.3f}; both readers agree and wrong: {int((agree & ~whole_ok).sum())}")
    wrong = ~digit_ok & (radius >= ocr.READ_MIN_RADIUS_PX)
    print("wrong digit readings (Z m, radius px, true, read, min digit S, min digit t, agree), highest t first:")
    for i in np.flatnonzero(wrong)[np.argsort(-dm[wrong])][:10]:
        print(f"  {z[i]:.2f} {radius[i]:5.1f} {truth[i]:4d} {D[i].digit_number} {ds[i]:.3f} {dm[i]:.3f} {int(agree[i])}")
    mid = (z >= 2) & (z < 4)
    rules = [("whole sign only (round 2)", np.array([ocr.decide_whole(d) is not None for d in D])),
             ("shipped (ocr.decide)", np.array([ocr.decide(d) is not None for d in D]))]
    for mu in (0.0, 0.05, 0.1, 0.15, 0.2, 0.3):
        rules.append((f"agree, digit t >= {mu:.2f}", agree & (dm >= mu) & (radius >= ocr.READ_MIN_RADIUS_PX)))
    second = [r[3] for r in rows]
    objection = [r[4] for r in rows]
    both = [ocr.decide(d) if s is None else s for d, s in zip(D, second)]
    both = [None if o is not None else b for b, o in zip(both, objection)]
    both_eyes = np.array([b is not None for b in both])
    both_ok = np.array([b == t for b, t in zip(both, truth)])
    left_ok = np.array([ocr.decide(d) == t for d, t in zip(D, truth)])
    print(f"the right eye objected to {sum(o is not None for o in objection)} left-eye readings, "
          f"{int(sum(o is not None and ok for o, ok in zip(objection, left_ok)))} of them right")
    rules.append(("shipped + the right eye", both_eyes))
    shipped = np.array([ocr.decide(d) == t for d, t in zip(D, truth)])
    k_digits = np.array([len(str(t)) for t in truth])
    for name, ok in (("shipped rule", shipped), ("shipped + the right eye (locate)", both_ok)):
        by_count = [f"{k}-digit {ok[mid & (k_digits == k)].mean():.3f} of {int((mid & (k_digits == k)).sum())}"
                    for k in (1, 2, 3) if (mid & (k_digits == k)).any()]
        print(f"{name}, read 2-4 m by digit count:", ", ".join(by_count) or "none")
    for name, acc in rules:
        print(f"{name:28s} misreads {int((acc & ~whole_ok).sum()):3d}  read<2m {(acc & whole_ok)[z < 2].mean():.3f}  "
              f"read2-4m {(acc & whole_ok)[mid].mean():.3f}  read>4m {(acc & whole_ok)[z >= 4].mean():.3f}")


def stereo_noise(samples: int, seeds) -> None:
    """The measurement behind locate.measurement_sigmas: centre and disparity errors of single
    rendered signs with known truth, by radius, and the NEES of the reported 3D covariance."""
    rows = []
    for seed in seeds:
        for p, left, right, uv in single_sign_samples(CALIB, seed, samples):
            for o in locate(left, right, CALIB):
                if o.position is not None and np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]) < 5:
                    e = o.position - p
                    rows.append((o.radius_px, o.center_px[0] - uv[0], o.center_px[1] - uv[1],
                                 o.disparity - CALIB.fx * CALIB.baseline / p[2], float(e @ np.linalg.solve(o.cov, e))))
    a = np.array(rows)
    print(f"# {len(a)} signs (seeds {list(seeds)}); NEES mean {a[:, 4].mean():.2f} (chi2_3: 3), median "
          f"{np.median(a[:, 4]):.2f} (2.37), p90 {np.percentile(a[:, 4], 90):.2f} (6.25)")
    for lo, hi in ((0, 15), (15, 25), (25, 50), (50, 1000)):
        m = (a[:, 0] >= lo) & (a[:, 0] < hi)
        if m.any():
            print(f"radius {lo:3d}-{hi:<4d} n {int(m.sum()):3d}  centre rms {np.sqrt(np.mean(a[m, 1:3] ** 2)):.3f} px  "
                  f"disparity rms {np.sqrt(np.mean(a[m, 3] ** 2)):.3f} px, robust {np.median(np.abs(a[m, 3])) / 0.6745:.3f}")


def sim_logs(logdirs) -> None:
    """Misreads on recorded sensor logs with truth (the simulator's, e.g. the engine bench's
    var/bench-engine/*/seed*): every read sign is put on the map with the true pose and head
    angles; a read whose table is > 0.6 m away while another table is where the sign is, is a misread."""
    import json
    from backend.localization.frames import SE2, RobotGeometry, T_map_base
    total_reads = total_bad = 0
    for base in logdirs:
        base = Path(base)
        calib = StereoCalibration.load(base / "calib.yaml")
        tables = {int(t["number"]): t for t in json.loads((base / "map.json").read_text())["tables"]}
        geo = RobotGeometry.from_robot_file(json.loads((base / "robot.json").read_text()))
        truth = head = None
        reads = bad = 0
        for line in (base / "log.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if rec["type"] == "truth":
                truth = rec
            elif rec["type"] == "head":
                head = rec
            elif rec["type"] == "stereo" and truth and head:
                left, right = cv2.imread(str(base / rec["left"])), cv2.imread(str(base / rec["right"]))
                T = T_map_base(SE2(truth["x"], truth["y"], truth["yaw"])) @ geo.T_base_camera(head["pan"], head["tilt"])
                for o in locate(left, right, calib, numbers=sorted(tables)):
                    if o.number is None or o.position is None:
                        continue
                    reads += 1
                    p = T.apply(np.asarray(o.position))
                    dist = {n: float(np.hypot(p[0] - t["x"], p[1] - t["y"])) for n, t in tables.items()}
                    near = min(dist, key=dist.get)
                    if near != o.number and dist[o.number] > 0.6:
                        bad += 1
                        print(f"  {base.name} t {rec['t']:.2f} {rec['left']}: read {o.number}, it is table {near} "
                              f"({dist[near]:.2f} m away); radius {o.radius_px:.1f} px, score {o.score:.3f}")
        print(f"{base}: {reads} reads, {bad} misreads")
        total_reads += reads
        total_bad += bad
    print(f"# {len(logdirs)} logs: {total_reads} reads, {total_bad} misreads")


def _table_spec(spec: str) -> list[int]:
    out = []
    try:
        for part in spec.split(","):
            lo, _, hi = part.partition("-")
            out += range(int(lo), int(hi or lo) + 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected table numbers like 1-59 or 101-120,201-220: {spec!r}") from None
    if not out or min(out) < 1 or max(out) > 999:
        raise argparse.ArgumentTypeError(f"table numbers must be 1-999: {spec!r}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--calibrate-reader", action="store_true")
    ap.add_argument("--stereo-noise", action="store_true", help="measure the centre/disparity noise and the NEES")
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--zmin", type=float, default=0.5)
    ap.add_argument("--zmax", type=float, default=6.0)
    ap.add_argument("--harsh-share", type=float, default=0.5, help="share of renders under harsh conditions")
    ap.add_argument("--tables", type=_table_spec, metavar="SPEC",
                    help="read against a restaurant's tables, e.g. 1-59 or 101-120,201-220 (default: all 999)")
    ap.add_argument("--dump", help="pickle the calibration rows (Z, number, ReadDetails, second look) here")
    ap.add_argument("--seeds", type=int, default=1, help="calibration seeds seed, seed+1, ...")
    ap.add_argument("--logs", nargs="+", metavar="LOGDIR", help="count misreads on sensor logs with truth")
    args = ap.parse_args()
    if args.logs:
        sim_logs(args.logs)
    elif args.stereo_noise:
        seed = args.seed if args.seed != 3 else 3000
        stereo_noise(args.samples if args.samples != 400 else 60, range(seed, seed + args.seeds))
    elif args.calibrate_reader:
        seed = args.seed if args.seed != 3 else 1234
        calibrate_reader(args.samples, range(seed, seed + args.seeds), args.zmin, args.zmax, args.dump,
                         args.harsh_share, args.tables)
    else:
        bench(args.pairs, args.seed)


if __name__ == "__main__":
    main()
