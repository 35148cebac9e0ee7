"""`tableside evaluate` figures on logs whose errors are known exactly, and users' mistakes."""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.cli import main
from backend.evaluation import aggregate, read_truth, score

ROBOT = {"wheel_radius": 0.05, "wheel_base": 0.3, "ticks_per_rev": 4096,
         "rfid_readers": {"left": [0.11951, 0.045], "middle": [0.14951, 0.0], "right": [0.11951, -0.045]},
         "head": {"base_to_pan": [0.0, 0.0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]},
         "map": "map.json"}      # no camera on this strip: naming a calibration it lacks is an error
MAP = {"name": "strip", "sign_diameter": 0.3,
       "tables": [{"number": 1, "x": 0.0, "y": 0.0, "radius": 0.4, "sign_height": 1.2, "sign_yaw": 0.0}],
       "tags": [{"uid": f"04{i:012X}", "x": 4.0 + 0.05 * i, "y": 0.0} for i in range(21)],
       "pantry": {"x": 5.5, "y": 0.0, "yaw": math.pi, "width": 1.0, "depth": 0.6}}


def write_log(logdir: Path, speed=0.5, duration=10.0) -> np.ndarray:
    """A straight run along y = 0 from x = 0 at `speed`, truth every 20 ms."""
    logdir.mkdir(parents=True)
    (logdir / "robot.json").write_text(json.dumps(ROBOT))
    (logdir / "map.json").write_text(json.dumps(MAP))
    rows = []
    with (logdir / "log.jsonl").open("w") as fh:
        for k in range(int(duration / 0.02) + 1):
            t = 0.02 * k
            x = speed * t
            ticks = int(x / (2 * math.pi * 0.05) * 4096)
            fh.write(json.dumps({"t": t, "type": "wheels", "left_ticks": ticks, "right_ticks": ticks}) + "\n")
            fh.write(json.dumps({"t": t, "type": "truth", "x": x, "y": 0.0, "yaw": 0.0}) + "\n")
            rows.append((t, x, 0.0, 0.0))
    return np.array(rows)


def write_poses(path: Path, truth: np.ndarray, dx: float, dy: float, sigma: float, t_first: float) -> None:
    with path.open("w") as fh:
        for t, x, y, yaw in truth:
            if t < t_first:
                continue
            cov = [sigma ** 2, 0, 0, 0, sigma ** 2, 0, 0, 0, 0.01]
            fh.write(json.dumps({"t": t, "x": x + dx, "y": y + dy, "yaw": yaw, "cov": cov,
                                 "mode": "TRACKING", "sources": ["odometry"]}) + "\n")


def test_figures_match_the_known_errors(tmp_path, capsys, artifacts_dir):
    runs = []
    for i, (dx, dy, sigma) in enumerate([(0.03, -0.04, 0.05), (-0.006, 0.008, 0.002)]):
        logdir = tmp_path / f"log{i}"
        truth = write_log(logdir)
        write_poses(tmp_path / f"poses{i}.jsonl", truth, dx, dy, sigma, t_first=3.0)
        runs.append(logdir)
    plot = artifacts_dir / "engine_evaluate_known.png"
    rc = main(["evaluate", str(runs[0]), str(runs[1]), "--poses", str(tmp_path / "poses0.jsonl"),
               str(tmp_path / "poses1.jsonl"), "--json", "--plot", str(plot)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    r0, r1 = out["runs"]
    assert r0["error_m"]["p95"] == pytest.approx(0.05, abs=1e-9)
    assert r1["error_m"]["max"] == pytest.approx(0.01, abs=1e-9)
    assert r0["time_to_first_fix_s"] == pytest.approx(3.0)
    # 0.05 m off with σ = 0.05 m: NEES 1 → inside; 0.01 m off with σ = 2 mm: NEES 25 → outside.
    assert r0["consistency"]["inside_95"] == 1.0 and r0["consistency"]["mean_nees"] == pytest.approx(1.0)
    assert r1["consistency"]["inside_95"] == 0.0 and r1["consistency"]["mean_nees"] == pytest.approx(25.0)
    # Near the sign at the origin means truth x ≤ 2 m: after t_first = 3 s that is x ∈ [1.5, 2].
    assert r0["error_near_sign_m"]["n"] == 51   # t = 3.00 … 4.00 s in 20 ms steps
    assert r0["final"]["at_pantry"] and r0["final"]["dx"] == pytest.approx(0.03)
    assert r0["mean_velocity_mps"] == pytest.approx(0.5, rel=1e-6)
    s = out["summary"]
    assert s["final_at_pantry"]["runs"] == 2
    assert s["final_at_pantry"]["repeatability_x_m"] == pytest.approx(np.std([0.03, -0.006]))
    assert s["final_at_pantry"]["repeatability_y_m"] == pytest.approx(np.std([-0.04, 0.008]))
    assert s["consistency"]["inside_95"] == pytest.approx(0.5)
    img = cv2.imread(str(plot))
    assert img is not None and img.shape[0] > 50 and img.shape[1] > 300
    # The truth line (green) is drawn where the path is.
    assert np.any(np.all(img == (120, 200, 120), axis=2))


def test_score_rejects_a_log_without_truth(tmp_path):
    from backend.evaluation import EvaluationError
    with pytest.raises(EvaluationError, match="truth"):
        score([], np.zeros((0, 4)), MAP)


def test_evaluate_users_mistakes(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nope")]) != 0
    assert "not a directory" in capsys.readouterr().err
    logdir = tmp_path / "log"
    truth = write_log(logdir, duration=1.0)
    write_poses(tmp_path / "p.jsonl", truth, 0, 0, 0.01, 0)
    assert main(["evaluate", str(logdir), "--poses", str(tmp_path / "p.jsonl"), str(tmp_path / "p.jsonl")]) != 0
    assert "one file per LOGDIR" in capsys.readouterr().err
    (tmp_path / "bad.jsonl").write_text('{"t": 0, "x": 1}\n')
    assert main(["evaluate", str(logdir), "--poses", str(tmp_path / "bad.jsonl")]) != 0
    assert "bad.jsonl:1" in capsys.readouterr().err
    # A malformed log line is named by its number.
    with (logdir / "log.jsonl").open("a") as fh:
        fh.write('{"t": 99, "type": "wheels", "left_ticks": "x"}\n')
    assert main(["replay", str(logdir), "--out", str(tmp_path / "o.jsonl")]) != 0
    err = capsys.readouterr().err
    assert "log.jsonl:" in err and "left_ticks" in err


def test_replay_without_fixes_stays_lost_and_writes_no_pose(tmp_path, capsys):
    logdir = tmp_path / "log"
    write_log(logdir, duration=2.0)
    out = tmp_path / "poses.jsonl"
    assert main(["replay", str(logdir), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["mode"] == "LOST" and summary["poses"] == 0
    assert out.read_text() == ""
    assert read_truth(logdir).shape == (101, 4)


def test_simulate_writes_a_log_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "--seed", "3", "--out", str(out), "--duration", "1.0", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["seed"] == 3 and (out / "log.jsonl").is_file() and (out / "robot.json").is_file()
    assert read_truth(out).shape[0] >= 50
    assert main(["simulate", "--seed", "3", "--out", str(out)]) != 0
    assert "not empty" in capsys.readouterr().err
    assert main(["simulate", "--seed", "3", "--out", str(tmp_path / "x"), "--duration", "-1"]) != 0
    assert "positive" in capsys.readouterr().err


# ---- mistakes in the files evaluate and replay read: one line on stderr, never a traceback

def _one_line_error(capsys, needle):
    err = capsys.readouterr().err
    assert "Traceback" not in err and needle in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_a_pose_line_without_a_mode_is_named(tmp_path, capsys):
    logdir = tmp_path / "log"
    truth = write_log(logdir, duration=1.0)
    write_poses(tmp_path / "p.jsonl", truth, 0, 0, 0.01, 0)
    lines = (tmp_path / "p.jsonl").read_text().splitlines()
    pose = json.loads(lines[2])
    del pose["mode"]
    lines[2] = json.dumps(pose)
    (tmp_path / "p.jsonl").write_text("\n".join(lines) + "\n")
    assert main(["evaluate", str(logdir), "--poses", str(tmp_path / "p.jsonl")]) == 2
    _one_line_error(capsys, "p.jsonl:3: not a pose line (field 'mode' is missing)")
    pose["mode"] = 3
    lines[2] = json.dumps(pose)
    (tmp_path / "p.jsonl").write_text("\n".join(lines) + "\n")
    assert main(["evaluate", str(logdir), "--poses", str(tmp_path / "p.jsonl")]) == 2
    _one_line_error(capsys, "mode must be a string")


def test_evaluate_poses_of_a_log_with_a_malformed_line(tmp_path, capsys):
    logdir = tmp_path / "log"
    truth = write_log(logdir, duration=1.0)
    write_poses(tmp_path / "p.jsonl", truth, 0, 0, 0.01, 0)
    with (logdir / "log.jsonl").open("a") as fh:
        fh.write('{"t": 99, "type": "wheels", "left_ticks": "x"}\n')
    assert main(["evaluate", str(logdir), "--poses", str(tmp_path / "p.jsonl")]) == 2
    _one_line_error(capsys, "log.jsonl:")


@pytest.mark.parametrize("robot,map_text,needle", [
    ([1, 2], None, "robot.json must hold a JSON object, not a list"),
    (dict(ROBOT, map=5), None, "'map' must be a file name, got 5"),
    (dict(ROBOT, calibration=5), None, "'calibration' must be a file name, got 5"),
    (ROBOT, "[1]", "map.json must hold a JSON object, not a list"),
])
def test_robot_and_map_files_of_the_wrong_json_type(tmp_path, capsys, robot, map_text, needle):
    logdir = tmp_path / "log"
    truth = write_log(logdir, duration=1.0)
    (logdir / "robot.json").write_text(json.dumps(robot))
    if map_text is not None:
        (logdir / "map.json").write_text(map_text)
    assert main(["replay", str(logdir), "--out", str(tmp_path / "o.jsonl"), "--no-vision"]) == 2
    _one_line_error(capsys, needle)
    write_poses(tmp_path / "p.jsonl", truth, 0, 0, 0.01, 0)
    assert main(["evaluate", str(logdir), "--poses", str(tmp_path / "p.jsonl")]) == 2
    _one_line_error(capsys, needle)


@pytest.mark.parametrize("args,needle", [
    (["--duration", "nan"], "--duration must be a positive number"),
    (["--duration", "inf"], "--duration must be a positive number"),
    (["--seed", "-1", "--duration", "0.5"], "--seed must be a non-negative integer"),
])
def test_simulate_refuses_bad_numbers(tmp_path, capsys, args, needle):
    assert main(["simulate", "--out", str(tmp_path / "sim"), *args]) == 2
    _one_line_error(capsys, needle)
    assert not (tmp_path / "sim").exists()


def test_one_pose_without_a_proper_covariance_does_not_poison_the_run():
    truth = np.array([(0.02 * k, 0.01 * k, 0.0, 0.0) for k in range(101)])
    good = [{"t": float(t), "x": float(x) + 0.05, "y": float(y), "yaw": 0.0,
             "cov": [0.05 ** 2, 0, 0, 0, 0.05 ** 2, 0, 0, 0, 0.01], "mode": "TRACKING", "sources": ["odometry"]}
            for t, x, y, _ in truth[::10]]
    run = score(good, truth, MAP)
    assert run["consistency"] == {"inside_95": 1.0, "mean_nees": pytest.approx(1.0), "n": 11, "singular": 0}
    bad = [dict(good[0], t=0.01, cov=[0.0] * 9), dict(good[0], t=0.03, cov=[1e-4, 0, 0, 0, -1e-4, 0, 0, 0, 0.01])]
    run = score(sorted(good + bad, key=lambda p: p["t"]), truth, MAP)
    # the two count as outside their (missing) ellipse, and are counted; the others keep their NEES
    assert run["consistency"] == {"inside_95": pytest.approx(11 / 13), "mean_nees": pytest.approx(1.0),
                                  "n": 13, "singular": 2}
    s = aggregate([run])["consistency"]
    assert s["inside_95"] == pytest.approx(11 / 13) and s["mean_nees"] == pytest.approx(1.0) and s["singular"] == 2
    json.dumps(aggregate([run]), allow_nan=False)
