"""End to end on a generated log: simulator pixels → vision → estimator → POSES.jsonl → evaluate."""
from __future__ import annotations

import json

import pytest

from backend.cli import main

pytest.importorskip("backend.vision.locate", reason="VISION's locate() is not in the tree yet")

# Real vision on every pair: ≈ 30 s of CPU for the module (much more wall time on a busy machine).
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    from drivers.sim.generate import generate_log
    logdir = tmp_path_factory.mktemp("sim") / "log"
    # A fixed start facing three signs, 6 s at 2 Hz: a global start and some tracking, and few
    # enough pairs that vision (≈ 0.5 s of CPU a pair) keeps the test short.
    generate_log(logdir, seed=7, duration=6.0, frame_rate=2.0, start=(5.0, 4.3, 0.4), image_ext=".jpg")
    return logdir


@pytest.fixture(scope="module")
def replayed(short_log, tmp_path_factory):
    out = tmp_path_factory.mktemp("poses") / "a.jsonl"
    assert main(["replay", str(short_log), "--out", str(out), "--workers", "1"]) == 0
    return out


def test_replay_is_deterministic_and_poses_every_wheels_line(short_log, replayed, tmp_path, capsys):
    out1, out2 = replayed, tmp_path / "b.jsonl"
    assert main(["replay", str(short_log), "--out", str(out2), "--workers", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] > 0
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


def test_evaluate_scores_the_generated_log(short_log, replayed, tmp_path, capsys, artifacts_dir):
    plot = artifacts_dir / "engine_short_log.png"
    assert main(["evaluate", str(short_log), "--poses", str(replayed), "--json", "--plot", str(plot)]) == 0
    out = json.loads(capsys.readouterr().out)
    run = out["runs"][0]
    assert run["localized"] and run["time_to_first_fix_s"] < 6.0
    # Loose bounds: this is one short run, the benchmark holds the real targets.
    assert run["error_m"]["p95"] < 0.25
    assert 0.5 <= run["consistency"]["inside_95"] <= 1.0
    assert plot.is_file() and plot.stat().st_size > 1000


def test_pooled_vision_gives_the_same_poses_as_one_process(short_log, replayed):
    from backend.evaluation import read_poses, replay
    two = replay(short_log, workers=2)
    assert two.frames > 0
    one = read_poses(replayed)
    assert len(one) == len(two.poses)
    for a, b in zip(one, two.poses):
        assert a["t"] == b["t"] and a["mode"] == b["mode"]
        assert abs(a["x"] - b["x"]) < 1e-9 and abs(a["y"] - b["y"]) < 1e-9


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


def test_replay_takes_a_localizer_config(short_log, replayed):
    """The bench compares noise models through replay(config=...): a looser stereo model must
    reach the poses (wider ellipses), not be dropped on the way to the Localizer."""
    from backend.evaluation import read_poses, replay
    from backend.pipeline import LocalizerConfig
    default = read_poses(replayed)
    loose = replay(short_log, workers=1, config=LocalizerConfig(stereo_cov_scale=16.0, min_stereo_sigma=0.02)).poses
    assert loose and default
    var = lambda poses: sum(p["cov"][0] + p["cov"][4] for p in poses) / len(poses)
    assert var(loose) > 2.0 * var(default)
