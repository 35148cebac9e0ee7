"""`tableside tag-write` and `tableside record` against emulated devices, and users' mistakes."""
from __future__ import annotations

import json

import pytest

from backend.cli import main
from drivers import tag_format
from drivers.log import read_log
from drivers.sim.emulators.bno055 import BNO055Emulator
from drivers.sim.emulators.pn532 import PN532Emulator, ntag213_memory

UID = bytes.fromhex("04CAFEBABE0001")


def test_tag_write_programs_the_tag_on_the_reader(capsys):
    blank = ntag213_memory(UID)
    with PN532Emulator(lambda: blank) as emu:
        code = main(["tag-write", "--port", emu.port, "--map-id", "903", "--x", "2.345", "--y", "-1.5", "--json"])
        out = json.loads(capsys.readouterr().out)
        written = emu.tag_memory(UID)
    assert code == 0
    assert out == {"uid": UID.hex().upper(), "map_id": 903, "x": 2.345, "y": -1.5, "pages": [4, 5, 6, 7],
                   "previous": {"reason": "not_ndef"}}
    assert tag_format.read_record(written[16:32], 903) == tag_format.TagRecord(903, 2.345, -1.5)


def test_tag_write_reports_what_it_overwrote(capsys):
    old = ntag213_memory(UID, tag_format.encode_record(5, 1.0, 2.0))
    with PN532Emulator(lambda: old) as emu:
        assert main(["tag-write", "--port", emu.port, "--map-id", "5", "--x", "1.5", "--y", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["previous"] == {"map_id": 5, "x": 1.0, "y": 2.0}


def test_tag_write_accepts_a_map_name(capsys):
    blank = ntag213_memory(UID)
    with PN532Emulator(lambda: blank) as emu:
        assert main(["tag-write", "--port", emu.port, "--map-id", "demo", "--x", "1", "--y", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["map_id"] == tag_format.map_id_for("demo")


@pytest.mark.parametrize("argv,needle", [
    (["--map-id", "70000", "--x", "1", "--y", "1"], "outside 0..65535"),
    (["--map-id", "1", "--x", "40", "--y", "1"], "does not fit"),
    (["--map-id", "1", "--x", "nan", "--y", "1"], "finite"),
])
def test_tag_write_refuses_bad_values_before_touching_the_tag(argv, needle, capsys):
    blank = ntag213_memory(UID)
    with PN532Emulator(lambda: blank) as emu:
        assert main(["tag-write", "--port", emu.port] + argv) == 2
        assert emu.tag_memory(UID) is None  # nothing written
    assert needle in capsys.readouterr().err


def test_tag_write_without_a_tag_or_reader(tmp_path, capsys):
    with PN532Emulator(lambda: None) as emu:
        assert main(["tag-write", "--port", emu.port, "--map-id", "1", "--x", "1", "--y", "1", "--wait", "0.3"]) == 2
    assert "no tag on the reader" in capsys.readouterr().err
    assert main(["tag-write", "--port", str(tmp_path / "ttyNONE"), "--map-id", "1", "--x", "1", "--y", "1"]) == 2
    assert "cannot open" in capsys.readouterr().err


@pytest.mark.parametrize("wait", ["nan", "inf", "-1"])
def test_tag_write_refuses_a_wait_that_is_not_a_number_of_seconds(capsys, wait):
    # before the port is opened: nan used to wait for ever, -1 said "within -1 s"
    assert main(["tag-write", "--port", "/nonexistent/tty", "--map-id", "903", "--x", "1", "--y", "2",
                 "--wait", wait]) == 2
    err = capsys.readouterr().err
    assert "--wait must be a finite number of seconds, 0 or more" in err and "cannot open" not in err, err


def test_record_writes_a_log(tmp_path, capsys):
    with BNO055Emulator(lambda: 180.0) as emu:
        config = tmp_path / "devices.json"
        config.write_text(json.dumps({"gyro": {"url": emu.port}}))
        robot = tmp_path / "robot.json"
        robot.write_text(json.dumps({"wheel_radius": 0.08}))
        code = main(["record", "--config", str(config), "--out", str(tmp_path / "log"), "--duration", "0.5",
                     "--robot", str(robot), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    events = list(read_log(tmp_path / "log"))
    assert summary["lines"]["gyro"] == len(events) > 5
    assert summary["devices"]["gyro"]["connected"] is True
    assert json.loads((tmp_path / "log/robot.json").read_text()) == {"wheel_radius": 0.08}
    # Recording again into the same directory would mix two runs: refused.
    assert main(["record", "--config", str(config), "--out", str(tmp_path / "log"), "--duration", "0.1"]) == 2
    assert "already holds a log" in capsys.readouterr().err


@pytest.mark.parametrize("content,needle", [("{bad", "not JSON"), ('{"sonar": {}}', "unknown sections"),
                                            ("{}", "configures no devices"),
                                            ('{"camera": [1]}', "device config 'camera' must be an object")])
def test_record_bad_config(tmp_path, capsys, content, needle):
    config = tmp_path / "c.json"
    config.write_text(content)
    assert main(["record", "--config", str(config), "--out", str(tmp_path / "log"), "--duration", "0.1"]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "log" / "log.jsonl").exists()


def test_record_sim_writes_a_complete_simulated_log(tmp_path, capsys):
    pytest.importorskip("drivers.sim.restaurant")
    out = tmp_path / "simlog"
    assert main(["record", "--sim", "--no-camera", "--seed", "3", "--out", str(out), "--duration", "1.5", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert {"robot.json", "map.json", "calib.yaml", "log.jsonl"} <= {p.name for p in out.iterdir()}
    events = list(read_log(out))
    kinds = {type(e).__name__ for e in events}
    assert {"WheelTicks", "GyroYaw", "HeadAngles", "Truth"} <= kinds
    assert summary["lines"]["truth"] == summary["lines"]["wheels"]
    assert all(a.t <= b.t for a, b in zip(events, events[1:]))


def test_record_sim_refuses_a_negative_seed(tmp_path, capsys):
    assert main(["record", "--sim", "--no-camera", "--seed", "-1", "--out", str(tmp_path / "x"), "--duration", "1"]) == 2
    assert "--seed must be a non-negative integer" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_record_needs_exactly_one_source(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["record", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit):
        main(["record", "--sim", "--config", "c.json", "--out", str(tmp_path / "x")])


def test_record_warns_about_a_device_that_delivered_nothing(tmp_path, capsys):
    with BNO055Emulator(lambda: 180.0) as emu:
        config = tmp_path / "devices.json"
        config.write_text(json.dumps({"gyro": {"url": emu.port}, "wheels": {"url": str(tmp_path / "ttyACM9")}}))
        robot = tmp_path / "robot.json"
        robot.write_text(json.dumps({"wheel_radius": 0.08}))
        code = main(["record", "--config", str(config), "--out", str(tmp_path / "log"), "--duration", "0.5",
                     "--robot", str(robot), "--json"])
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert code == 0 and summary["lines"]["gyro"] > 5 and "wheels" not in summary["lines"]
    assert summary["devices"]["wheels"]["frames"] == 0
    assert "no such device" in summary["devices"]["wheels"]["last_error"]
    assert f"warning: wheels delivered nothing: cannot open {tmp_path / 'ttyACM9'}" in captured.err
    assert "gyro delivered nothing" not in captured.err
