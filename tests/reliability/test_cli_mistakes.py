"""A user's mistakes and a failing disk on the command line: one clear error line, no traceback, no
half-written file (regressions from a read-only tester's hunt, 2026-12-15)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.cli import main
from backend.commands import emit
from backend.commands.vision import _pairs_in, _read_image
from backend.commands import CliError
from backend.evaluation import EvaluationError, read_poses
from backend.vision.calibration import CalibrationError, StereoCalibration

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory):
    from drivers.sim.generate import generate_log
    logdir = tmp_path_factory.mktemp("sim") / "log"
    generate_log(logdir, seed=12, duration=2.0, frame_rate=2.0, image_ext=".png")
    return logdir


def pair_files(tmp_path) -> tuple[Path, Path]:
    rng = np.random.default_rng(1)
    img = (rng.random((96, 128, 3)) * 255).astype(np.uint8)
    left, right = tmp_path / "L.png", tmp_path / "R.png"
    cv2.imwrite(str(left), img)
    cv2.imwrite(str(right), np.roll(img, -3, axis=1))
    return left, right


def test_a_write_that_fails_half_way_leaves_the_old_file_and_no_partial(tmp_path):
    # A real file-size limit (ulimit -f): the write fails with EFBIG part-way through the .npy.
    left, right = pair_files(tmp_path)
    out = tmp_path / "d.npy"
    out.write_bytes(b"the previous, good result")
    script = (f"ulimit -f 20; trap '' XFSZ; exec {sys.executable} -m backend.cli disparity {left} {right} "
              f"--out {out} --max-disparity 16")
    proc = subprocess.run(["bash", "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "error" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert out.read_bytes() == b"the previous, good result"
    assert [p.name for p in tmp_path.iterdir() if "partial" in p.name] == []


def test_disparity_writes_a_whole_file_when_it_succeeds(tmp_path):
    left, right = pair_files(tmp_path)
    out = tmp_path / "d.npy"
    assert main(["disparity", str(left), str(right), "--out", str(out), "--max-disparity", "16"]) == 0
    assert np.load(out).shape == (96, 128)
    assert [p.name for p in tmp_path.iterdir() if "partial" in p.name] == []


@pytest.mark.parametrize("flag", ["--out", "--camera-info"])
def test_calibrate_checks_every_output_before_it_starts(tmp_path, capsys, flag):
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    good = tmp_path / "c.yaml"
    args = ["calibrate", "--pairs", str(pairs), "--board", "9x6", "--square", "0.03", "--out", str(good)]
    bad = str(tmp_path / "no" / "such" / "dir" / "x.yaml")
    if flag == "--out":
        args[args.index("--out") + 1] = bad
    else:
        args += ["--camera-info", bad]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err
    assert not good.exists()                  # nothing written when a later output would fail


def test_detect_on_an_image_too_small_for_a_sign_is_a_clear_error(tmp_path, capsys):
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((5, 7, 3), np.uint8))
    assert main(["detect", str(tiny), "--json"]) == 2
    err = capsys.readouterr().err
    assert "too small" in err and "Traceback" not in err


def test_a_png_with_bytes_after_iend_is_read_and_a_truncated_one_is_refused(tmp_path):
    ok, buf = cv2.imencode(".png", np.full((40, 50, 3), 200, np.uint8))
    data = buf.tobytes()
    tail = tmp_path / "tail.png"
    tail.write_bytes(data + b"\0" * 64)
    assert _read_image(str(tail)).shape == (40, 50, 3)
    cut = tmp_path / "cut.png"
    cut.write_bytes(data[: len(data) - 20])
    with pytest.raises(CliError, match="truncated"):
        _read_image(str(cut))


def test_pairs_are_matched_by_image_name_only_and_ambiguity_is_an_error(tmp_path):
    d = tmp_path / "p"
    d.mkdir()
    for name in ("a_left.png", "a_right.png", "a_right.bak", "a_left.json", "[1]_left.png", "[1]_right.png"):
        (d / name).write_bytes(b"x")
    assert _pairs_in(str(d)) == [("[1]", str(d / "[1]_left.png"), str(d / "[1]_right.png")),
                                 ("a", str(d / "a_left.png"), str(d / "a_right.png"))]
    (d / "a_left.jpg").write_bytes(b"x")
    with pytest.raises(CliError, match="2 left images"):
        _pairs_in(str(d))


def test_evaluate_refuses_a_plot_name_it_cannot_write_before_replaying(tiny_log, tmp_path, capsys):
    start = time.monotonic()
    assert main(["evaluate", str(tiny_log), "--plot", str(tmp_path / "p.txt")]) == 2
    assert ".png" in capsys.readouterr().err
    assert main(["evaluate", str(tiny_log), "--plot", str(tmp_path)]) == 2
    assert time.monotonic() - start < 30       # refused up front, not after a replay


@pytest.mark.parametrize("line,what", [
    ('{"t": 1, "x": NaN, "y": 0, "yaw": 0, "cov": [1,0,0,0,1,0,0,0,1]}', "x must be a finite number"),
    ('{"t": 1, "x": 0, "y": 0, "yaw": 0, "cov": ["a",0,0,0,1,0,0,0,1]}', "cov must be a finite number"),
    ('{"t": 1, "x": 0, "y": 0, "yaw": true, "cov": [1,0,0,0,1,0,0,0,1]}', "yaw must be a finite number"),
    ('[1, 2]', "JSON object"),
])
def test_pose_files_with_bad_numbers_are_refused_with_the_line(tmp_path, line, what):
    f = tmp_path / "poses.jsonl"
    f.write_text('{"t": 0, "x": 0, "y": 0, "yaw": 0, "cov": [1,0,0,0,1,0,0,0,1]}\n' + line + "\n")
    with pytest.raises(EvaluationError, match=f"poses.jsonl:2: .*{what}"):
        read_poses(f)


def test_json_output_never_holds_nan(capsys):
    emit({"rmse": float("nan"), "runs": [float("inf"), 1.5]}, True)
    out = capsys.readouterr().out
    assert json.loads(out) == {"rmse": None, "runs": [None, 1.5]}


def test_absurd_sign_and_sheet_sizes_are_refused(tmp_path, capsys):
    assert main(["sign", "17", "--out", str(tmp_path / "s.png"), "--size", "200000"]) == 2
    assert "at most" in capsys.readouterr().err
    assert main(["sheet", "1", "2", "--out", str(tmp_path / "s.png"), "--columns", "0"]) == 2
    assert "columns" in capsys.readouterr().err
    assert not (tmp_path / "s.png").exists()


def _calib_file(tmp_path, **change) -> Path:
    c = StereoCalibration.ideal()
    for k, v in change.items():
        setattr(c, k, v)
    path = tmp_path / "c.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k in ("image_width", "image_height"):
        fs.write(k, getattr(c, k))
    for k in ("K1", "D1", "K2", "D2", "R", "T"):
        fs.write(k, np.asarray(getattr(c, k), float))
    fs.release()
    return path


@pytest.mark.parametrize("change,what", [
    (dict(R=np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])), "not a rotation"),   # a shear, det 1
    (dict(T=np.array([-120.0, 0.0, 0.0])), "in metres"),                                        # millimetres
])
def test_calibrations_that_cannot_be_a_stereo_rig_are_refused_naming_the_file(tmp_path, change, what):
    path = _calib_file(tmp_path, **change)
    with pytest.raises(CalibrationError, match=what) as err:
        StereoCalibration.load(path)
    assert str(path) in str(err.value)


def test_an_empty_calibration_file_says_so(tmp_path):
    (tmp_path / "c.yaml").write_text("")
    with pytest.raises(CalibrationError, match="is empty"):
        StereoCalibration.load(tmp_path / "c.yaml")


def test_replay_says_how_many_frames_were_missing(tiny_log, tmp_path, capfd):
    log = tmp_path / "log"
    shutil.copytree(tiny_log, log)
    frames = sorted((log / "frames").iterdir())
    for f in frames[: len(frames) // 2]:
        f.unlink()
    assert main(["replay", str(log), "--out", str(tmp_path / "p.jsonl"), "--workers", "1", "--json"]) == 0
    captured = capfd.readouterr()           # fd level: OpenCV's own warnings go straight to fd 2
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["camera_faults"] > 0
    assert "missing or unreadable" in captured.err and "[ WARN" not in captured.err


def test_a_recording_stopped_by_sigterm_is_a_log_replay_can_read(tmp_path):
    out = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "backend.cli", "record", "--sim", "--duration", "60", "--out",
                             str(out), "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log = out / "log.jsonl"
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None and not (log.exists() and log.stat().st_size > 2000):
            time.sleep(0.5)
        assert (out / "calib.yaml").exists()          # written up front
        proc.send_signal(signal.SIGTERM)              # what docker stop sends
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr[-800:]
    assert json.loads(stdout.strip().splitlines()[-1])["lines"]   # the summary was printed
    assert main(["replay", str(out), "--out", str(tmp_path / "p.jsonl"), "--workers", "1"]) == 0


@pytest.mark.parametrize("number,size", [(17, 1024), (738, 256), (5, 64)])
def test_detect_reads_the_sign_file_that_sign_wrote(tmp_path, capsys, number, size):
    # The first thing a user tries: the printable sign touches its image's edges, and a sign
    # touching the edge counts as cut off. A cut-out (transparent border) is read on a margin.
    png = tmp_path / "s.png"
    assert main(["sign", str(number), "--out", str(png), "--size", str(size)]) == 0
    capsys.readouterr()
    assert main(["detect", str(png), "--json"]) == 0
    (det,) = json.loads(capsys.readouterr().out)
    assert det["number"] == number
    assert det["center_px"] == pytest.approx([(size - 1) / 2] * 2, abs=0.05 * size / 64)
    # The same pixels without the alpha channel: a sign cut by the frame for all detect knows.
    opaque = tmp_path / "o.png"
    cv2.imwrite(str(opaque), cv2.imread(str(png), cv2.IMREAD_COLOR))
    assert main(["detect", str(opaque), "--json"]) == 0
    assert all(d["number"] is None for d in json.loads(capsys.readouterr().out))
