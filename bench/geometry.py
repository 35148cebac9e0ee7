"""Microseconds per call of the geometry core, with scipy.optimize.least_squares solving the same
trilateration problems in the same run as the peer.

    .venv/bin/python bench/geometry.py [--problems 300] [--repeat 5]

Prints one table: µs per call (best of ``--repeat`` passes over the problem set) and, for the
trilateration rows, the ratio scipy / ours and the largest disagreement between the two fixes.
"""
from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.localization.frames import SE2, HeadGeometry, T_base_camera, T_map_base  # noqa: E402
from backend.localization.landmark_pose import pose_from_landmark  # noqa: E402
from backend.localization.odometry import OdometryNoise, propagate, step_arc, step_constant_heading  # noqa: E402
from backend.localization.rfid import RfidRead, fix_from_tag_reads, robot_centre_from_tag  # noqa: E402
from backend.localization.trilateration import trilaterate, trilaterate_linear  # noqa: E402

try:
    from scipy.optimize import least_squares
    import scipy
except ImportError:  # pragma: no cover - bench-only dependency
    sys.exit("bench/geometry.py needs scipy (pip install -c requirements.lock scipy==1.17.1)")


def trilateration_problems(rng, count: int, n: int, sigma: float):
    problems = []
    while len(problems) < count:
        robot = rng.uniform(-8, 8, 2)
        bearings = rng.uniform(0, 2 * math.pi) + np.cumsum(rng.uniform(0.6, 1.5, n))
        ranges = rng.uniform(1.0, 6.0, n)
        L = robot + ranges[:, None] * np.c_[np.cos(bearings), np.sin(bearings)]
        sv = np.linalg.svd(L - L.mean(0), compute_uv=False)
        if sv[1] / sv[0] < 0.2:
            continue
        D = np.abs(np.hypot(*(L - robot).T) + rng.normal(0, sigma, n))
        problems.append((L, D, np.full(n, sigma)))
    return problems


def best_time(fn, items, repeat: int) -> float:
    """Best-of-``repeat`` mean seconds per call of ``fn(item)`` over ``items``."""
    return best_times([fn], items, repeat)[0]


def best_times(fns, items, repeat: int) -> list[float]:
    """Like :func:`best_time` for several functions, interleaved pass by pass so a shared
    machine's changing load hits ours and the peer alike."""
    best = [math.inf] * len(fns)
    for _ in range(repeat):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            for it in items:
                fn(it)
            best[k] = min(best[k], (time.perf_counter() - t0) / len(items))
    return best


def scipy_fix(problem, method: str):
    L, D, s = problem
    x0 = trilaterate_linear(L, D)   # same seed as ours, so both solve the same problem from the same start

    def residuals(p):
        return (np.hypot(p[0] - L[:, 0], p[1] - L[:, 1]) - D) / s

    def jac(p):
        diff = p - L
        return diff / np.hypot(diff[:, 0], diff[:, 1])[:, None] / s[:, None]

    return least_squares(residuals, x0, jac=jac, method=method, xtol=1e-12, ftol=1e-12, gtol=1e-12).x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)

    rows = []   # (name, µs, peer µs or None, max disagreement m or None)
    for n in (3, 6):
        probs = trilateration_problems(rng, args.problems, n, 0.02)
        ours_lin, ours_gn, peer_trf, peer_lm = best_times(
            [lambda p: trilaterate_linear(p[0], p[1]), lambda p: trilaterate(p[0], p[1], p[2]),
             lambda p: scipy_fix(p, "trf"), lambda p: scipy_fix(p, "lm")], probs, args.repeat)
        # Same problems, same answers? (largest distance between our GN fix and scipy's)
        gap_trf = max(float(np.hypot(*(trilaterate(*p).xy - scipy_fix(p, "trf")))) for p in probs)
        gap_lm = max(float(np.hypot(*(trilaterate(*p).xy - scipy_fix(p, "lm")))) for p in probs)
        rows += [
            (f"trilaterate_linear, N={n} (eq. 6-8)", ours_lin, peer_trf, None),
            (f"trilaterate Gauss-Newton, N={n}", ours_gn, peer_trf, gap_trf),
            (f"  peer: scipy least_squares trf, N={n}", peer_trf, None, None),
            (f"  vs scipy least_squares lm, N={n}", ours_gn, peer_lm, gap_lm),
            (f"  peer: scipy least_squares lm, N={n}", peer_lm, None, None),
        ]

    head = HeadGeometry((0.0, 0.0, 1.10), (0.05, 0.06, 0.05))
    views = []
    for _ in range(args.problems):
        pose = SE2(*rng.uniform(-8, 8, 2), rng.uniform(-math.pi, math.pi))
        pan, tilt = rng.uniform(-1, 1), rng.uniform(-0.3, 0.5)
        p_cam = np.array([rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), rng.uniform(1, 4)])
        L = (T_map_base(pose) @ T_base_camera(pan, tilt, head)).apply(p_cam)[:2]
        views.append((p_cam, np.diag([1e-4, 1e-4, 4e-4]), L, pan, tilt, pose.yaw))
    rows.append(("pose_from_landmark (eq. 11-13 + cov)",
                 best_time(lambda v: pose_from_landmark(*v, head), views, args.repeat), None, None))

    steps = [(SE2(*rng.uniform(-5, 5, 2), rng.uniform(-3, 3)), *rng.uniform(-0.05, 0.05, 2)) for _ in range(args.problems)]
    P0, noise = np.diag([1e-4, 1e-4, 1e-5]), OdometryNoise()
    rows.append(("step_constant_heading (eq. 19)",
                 best_time(lambda s: step_constant_heading(s[0], s[1], s[2], 0.42), steps, args.repeat), None, None))
    rows.append(("step_arc (exact)", best_time(lambda s: step_arc(s[0], s[1], s[2], 0.42), steps, args.repeat), None, None))
    rows.append(("propagate (arc + 3x3 covariance)",
                 best_time(lambda s: propagate(s[0], P0, s[1], s[2], 0.42, noise), steps, args.repeat), None, None))

    readers = {"left": (0.11951, 0.045), "middle": (0.14951, 0.0), "right": (0.11951, -0.045)}
    windows = []
    for _ in range(args.problems):
        truth = SE2(*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi))
        T, reads = SE2(), []
        for name in ("left", "middle", "right"):
            tag = (truth @ T).apply(np.array(readers[name])) + rng.normal(0, 0.008, 2)
            reads.append(RfidRead(tag, readers[name], T))
            T = T @ SE2(0.08, 0.0, rng.uniform(-0.1, 0.1))
        windows.append(reads)
    rows.append(("robot_centre_from_tag (eq. 24-26)",
                 best_time(lambda r: robot_centre_from_tag(r[0].tag_xy, "left", 1, alpha=0.1), windows, args.repeat),
                 None, None))
    rows.append(("fix_from_tag_reads, 3 reads (x, y, yaw + cov)",
                 best_time(fix_from_tag_reads, windows, args.repeat), None, None))

    print(f"Tableside geometry bench — Python {platform.python_version()}, numpy {np.__version__}, "
          f"scipy {scipy.__version__}, {args.problems} problems, best of {args.repeat}")
    print(f"{'operation':48s} {'µs/call':>9s} {'peer µs':>9s} {'peer/ours':>9s} {'max |Δxy|':>10s}")
    for name, ours, peer, gap in rows:
        peer_s = f"{peer * 1e6:9.1f}" if peer is not None else " " * 9
        ratio = f"{peer / ours:8.2f}x" if peer is not None else " " * 9
        gap_s = f"{gap:10.1e}" if gap is not None else ""
        print(f"{name:48s} {ours * 1e6:9.1f} {peer_s} {ratio} {gap_s}")
    print("peer = scipy.optimize.least_squares (method trf unless noted) on the same problems, "
          "seeded by the same linear solve, with the analytic Jacobian; passes interleaved, best of each.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
