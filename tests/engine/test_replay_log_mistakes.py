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
