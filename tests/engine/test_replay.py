"""End to end on a generated log: simulator pixels → vision → estimator → POSES.jsonl → evaluate."""
from __future__ import annotations

import json

import pytest

from backend.cli import main

pytest.importorskip("backend.vision.locate", reason="VISION's locate() is not in the tree yet")


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    from drivers.sim.generate import generate_log
    logdir = tmp_path_factory.mktemp("sim") / "log"
    # A fixed start in the middle of the room, 12 s: long enough for a global start and tracking.
    generate_log(logdir, seed=7, duration=12.0, frame_rate=3.0, start=(5.0, 4.3, 0.4), image_ext=".jpg")
    return logdir


def test_replay_is_deterministic_and_poses_every_wheels_line(short_log, tmp_path, capsys):
    out1, out2 = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    assert main(["replay", str(short_log), "--out", str(out1), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert main(["replay", str(short_log), "--out", str(out2)]) == 0
    capsys.readouterr()
    assert out1.read_bytes() == out2.read_bytes()
    poses = [json.loads(line) for line in out1.read_text().splitlines()]
    assert poses, summary
    wheels = [json.loads(line)["t"] for line in (short_log / "log.jsonl").read_text().splitlines()
              if '"wheels"' in line]
    after = [t for t in wheels if t >= poses[0]["t"]]
    assert [p["t"] for p in poses] == after
    p = poses[-1]
    assert set(p) == {"t", "x", "y", "yaw", "cov", "mode", "sources"} and len(p["cov"]) == 9
    assert p["mode"] in ("TRACKING", "PRECISE") and "odometry" in p["sources"]


def test_evaluate_scores_the_generated_log(short_log, tmp_path, capsys, artifacts_dir):
    plot = artifacts_dir / "engine_short_log.png"
    assert main(["evaluate", str(short_log), "--json", "--plot", str(plot)]) == 0
    out = json.loads(capsys.readouterr().out)
    run = out["runs"][0]
    assert run["localized"] and run["time_to_first_fix_s"] < 12.0
    assert run["fixes"] > 0 and run["fix_rate_hz"] > 0
    # Loose bounds: this is one short run, the benchmark holds the real targets.
    assert run["error_m"]["p95"] < 0.25
    assert 0.5 <= run["consistency"]["inside_95"] <= 1.0
    assert plot.is_file() and plot.stat().st_size > 1000


def test_pooled_vision_gives_the_same_poses_as_one_process(short_log):
    from backend.evaluation import replay
    one = replay(short_log, workers=1)
    two = replay(short_log, workers=2)
    assert one.frames == two.frames > 0
    assert one.poses == two.poses


def test_missing_frame_is_a_fault_not_the_end(short_log, tmp_path):
    import shutil
    from backend.evaluation import replay
    broken = tmp_path / "broken"
    shutil.copytree(short_log, broken)
    frames = sorted((broken / "frames").iterdir())
    frames[3].unlink()
    (broken / "frames" / frames[5].name).write_bytes(b"not an image")
    res = replay(broken, workers=1)
    assert res.diagnostics["counters"]["faults"] >= 2
    assert res.poses
