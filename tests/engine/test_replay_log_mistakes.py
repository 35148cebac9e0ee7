"""A user's mistakes in a sensor log's files: a clear error, never a silent empty replay."""
from __future__ import annotations

import json
import shutil

import pytest

from backend.cli import main


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory):
    from drivers.sim.generate import generate_log
    logdir = tmp_path_factory.mktemp("sim") / "log"
    generate_log(logdir, seed=11, duration=2.0, frame_rate=1.0, image_ext=".jpg")
    return logdir


def renamed_calibration(tiny_log, tmp_path):
    log = tmp_path / "log"
    shutil.copytree(tiny_log, log)
    robot = json.loads((log / "robot.json").read_text())
    assert robot.get("calibration"), "the simulator names its calibration"
    robot["calibration"] = "calib_typo.yaml"
    (log / "robot.json").write_text(json.dumps(robot))
    return log


def test_a_missing_calibration_is_an_error_not_a_replay_without_the_camera(tiny_log, tmp_path, capsys):
    log = renamed_calibration(tiny_log, tmp_path)
    out = tmp_path / "poses.jsonl"
    assert main(["replay", str(log), "--out", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "calib_typo.yaml" in err and "--no-vision" in err, err
    assert not out.exists()


def test_no_vision_replays_a_log_whose_calibration_is_missing(tiny_log, tmp_path):
    log = renamed_calibration(tiny_log, tmp_path)
    out = tmp_path / "poses.jsonl"
    assert main(["replay", str(log), "--out", str(out), "--no-vision"]) == 0
    assert out.exists()


def test_a_corrupt_calibration_is_an_error_naming_it(tiny_log, tmp_path, capsys):
    log = tmp_path / "log"
    shutil.copytree(tiny_log, log)
    robot = json.loads((log / "robot.json").read_text())
    (log / robot["calibration"]).write_text("%YAML:1.0\nK1: [not, a, matrix\n")
    assert main(["replay", str(log), "--out", str(tmp_path / "p.jsonl"), "--workers", "1"]) == 2
    assert robot["calibration"] in capsys.readouterr().err


# ---- the pooled replay (the default on a machine with several cores) reports what one process does

def _replay_both(log, caplog):
    """replay() with one process and with a pool of two: each result and the warnings it logged."""
    import logging

    from backend.evaluation import replay
    out = []
    for workers in (1, 2):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            res = replay(log, workers=workers)
        out.append((res, [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]))
    return out


def test_a_calibration_for_another_image_size_warns_every_frame_pooled_too(tiny_log, tmp_path, caplog):
    log = tmp_path / "log"
    shutil.copytree(tiny_log, log)
    robot = json.loads((log / "robot.json").read_text())
    calib = log / robot["calibration"]
    text = calib.read_text()
    width = int(text.split("image_width:")[1].split()[0])
    calib.write_text(text.replace(f"image_width: {width}", f"image_width: {width + 128}"))
    (one, warn1), (two, warn2) = _replay_both(log, caplog)
    frames = sum(1 for line in (log / "log.jsonl").read_text().splitlines() if '"stereo"' in line)
    assert frames > 0
    for res, warnings in ((one, warn1), (two, warn2)):
        assert res.diagnostics["counters"]["vision_errors"] == frames
        assert res.frames == frames
        failed = [w for w in warnings if "vision failed" in w]
        assert len(failed) == frames and f"calibration is for {width + 128}x" in failed[0], warnings
    assert warn1 == warn2


def test_missing_and_unreadable_frames_count_the_same_pooled(tiny_log, tmp_path, caplog, capfd):
    log = tmp_path / "log"
    shutil.copytree(tiny_log, log)
    frames = sorted((log / "frames").iterdir())
    frames[0].write_bytes(b"not an image")
    frames[-1].unlink()
    (one, _), (two, _) = _replay_both(log, caplog)
    assert one.extra == two.extra and one.extra["camera_faults"] == 2
    assert one.diagnostics["counters"] == two.diagnostics["counters"]
    assert one.poses == two.poses
    # and the CLI's warning, with no raw OpenCV line from the workers
    capfd.readouterr()
    assert main(["replay", str(log), "--out", str(tmp_path / "p.jsonl"), "--workers", "2", "--json"]) == 0
    cap = capfd.readouterr()
    assert json.loads(cap.out.strip().splitlines()[-1])["camera_faults"] == 2
    assert "2 stereo frame(s)" in cap.err and "imread" not in cap.err, cap.err
