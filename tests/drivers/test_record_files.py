"""`tableside record --config` writes a sensor log DESIGN.md's way: robot.json and the files it
names travel with log.jsonl, so `tableside replay` reads it back."""
from __future__ import annotations

import json

import pytest

from backend.cli import main
from drivers.log import read_log
from drivers.sim.emulators.bno055 import BNO055Emulator


@pytest.fixture
def gyro():
    with BNO055Emulator(lambda: 90.0) as emu:
        yield emu


def config_for(tmp_path, emu):
    config = tmp_path / "devices.json"
    config.write_text(json.dumps({"gyro": {"url": emu.port}}))
    return config


def robot_folder(tmp_path, robot: dict, files: dict[str, str]):
    folder = tmp_path / "robot"
    (folder / "cal").mkdir(parents=True)
    for name, text in files.items():
        (folder / name).write_text(text)
    (folder / "robot.json").write_text(json.dumps(robot))
    return folder / "robot.json"


def test_the_calibration_and_map_the_robot_file_names_are_stored_with_the_log(tmp_path, gyro, capsys):
    robot = {"wheel_radius": 0.08, "wheel_base": 0.4, "ticks_per_rev": 2000, "calibration": "cal/left_right.yaml",
             "map": "map.json"}
    path = robot_folder(tmp_path, robot, {"cal/left_right.yaml": "%YAML:1.0\nimage_width: 512\n",
                                          "map.json": '{"name": "r", "tables": []}'})
    out = tmp_path / "log"
    assert main(["record", "--config", str(config_for(tmp_path, gyro)), "--robot", str(path), "--out", str(out),
                 "--duration", "0.4"]) == 0
    stored = json.loads((out / "robot.json").read_text())
    assert stored == {**robot, "calibration": "left_right.yaml"}
    assert (out / "left_right.yaml").read_text() == "%YAML:1.0\nimage_width: 512\n"
    assert json.loads((out / "map.json").read_text()) == {"name": "r", "tables": []}
    assert len(list(read_log(out))) > 2
    assert path.read_text() == json.dumps(robot)  # the user's robot file is left alone


def test_config_recording_without_a_robot_file_is_refused_before_recording(tmp_path, gyro, capsys):
    out = tmp_path / "log"
    assert main(["record", "--config", str(config_for(tmp_path, gyro)), "--out", str(out), "--duration", "0.2"]) == 2
    assert "--robot" in capsys.readouterr().err
    assert not (out / "log.jsonl").exists()


def test_a_named_file_that_is_missing_is_refused_before_recording(tmp_path, gyro, capsys):
    path = robot_folder(tmp_path, {"wheel_radius": 0.08, "calibration": "calib.yaml"}, {})
    out = tmp_path / "log"
    assert main(["record", "--config", str(config_for(tmp_path, gyro)), "--robot", str(path), "--out", str(out),
                 "--duration", "0.2"]) == 2
    err = capsys.readouterr().err
    assert "calib.yaml" in err and "cannot be read" in err
    assert not (out / "log.jsonl").exists()
