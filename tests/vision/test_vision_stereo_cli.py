"""Dense disparity against StereoSGBM on rendered planes with exact ground truth, chessboard
calibration with known intrinsics, and the vision CLI (including users' mistakes).

We cannot download Middlebury here, so the "real pairs with ground truth" are rendered: textured
slanted planes whose per-pixel disparity follows from ray–plane intersection.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from backend.cli import main
from backend.vision.calibration import StereoCalibration
from backend.vision.chessboard import calibrate_stereo, chessboard_texture
from backend.vision.disparity import dense_disparity, sgbm_disparity
from backend.vision.synth import Patch, facing_camera, render_patches, render_stereo_pair

CALIB = StereoCalibration.ideal()


def _texture(rng, n):
    small = rng.uniform(0, 255, (n // 4, n // 4, 3)).astype(np.float32)
    t = cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC) + rng.normal(0, 10, (n, n, 3))
    return np.clip(t, 0, 255).astype(np.uint8)


def _plane_scene(rng):
    patches, planes = [], []
    zb = rng.uniform(3, 5)
    M = facing_camera([0, 0, zb], yaw=rng.uniform(-0.3, 0.3))
    patches.append(Patch(_texture(rng, 512), M, zb * 1.6, zb * 1.3))
    planes.append((M, zb * 1.6, zb * 1.3))
    for _ in range(2):
        z = rng.uniform(1.0, 2.5)
        M = facing_camera([rng.uniform(-0.4, 0.4) * z, rng.uniform(-0.25, 0.25) * z, z],
                          yaw=rng.uniform(-0.7, 0.7), pitch=rng.uniform(-0.3, 0.3))
        s = rng.uniform(0.3, 0.6)
        patches.append(Patch(_texture(rng, 256), M, s, s))
        planes.append((M, s, s))
    left, right = render_patches(CALIB, patches, rng=rng, conditions=dict(noise_sigma=2))
    uu, vv = np.meshgrid(np.arange(512), np.arange(384))
    rays = np.stack([(uu - CALIB.cx) / CALIB.fx, (vv - CALIB.cy) / CALIB.fy, np.ones(uu.shape)], -1)
    zbest = np.full(uu.shape, np.inf)
    for M, sw, sh in planes:
        n, p0 = M[:3, 2], M[:3, 3]
        t = (p0 @ n) / (rays @ n)
        loc = (rays * t[..., None] - p0) @ M[:3, :3]
        inside = (np.abs(loc[..., 0]) <= sw / 2) & (np.abs(loc[..., 1]) <= sh / 2) & (t > 0)
        zbest = np.where(inside & (t < zbest), t, zbest)
    return left, right, CALIB.fx * CALIB.baseline / zbest


def test_dense_ncc_is_at_least_as_accurate_as_sgbm():
    rng = np.random.default_rng(31)
    ours_err, sgbm_err, ours_valid, sgbm_valid = [], [], [], []
    for _ in range(2):
        left, right, gt = _plane_scene(rng)
        for d, errs, valid in ((dense_disparity(left, right, 64), ours_err, ours_valid),
                               (sgbm_disparity(left, right, 64), sgbm_err, sgbm_valid)):
            v = np.isfinite(d) & np.isfinite(gt)
            errs.append(np.abs(d[v] - gt[v]))
            valid.append(v.mean())
    ours, peer = np.concatenate(ours_err), np.concatenate(sgbm_err)
    assert np.median(ours) <= np.median(peer)
    assert ours.mean() <= peer.mean()
    assert np.mean(ours_valid) >= np.mean(sgbm_valid) - 0.02
    assert (ours > 2.0).mean() < 0.02


def test_dense_disparity_marks_untextured_and_occluded_pixels_invalid():
    flat = np.full((120, 160, 3), 128, np.uint8)
    d = dense_disparity(flat, flat, 16)
    assert d.dtype == np.float32 and np.isnan(d).all()
    with pytest.raises(ValueError):
        dense_disparity(flat, flat[:100], 16)


def _chessboard_pairs():
    rng = np.random.default_rng(8)
    board = (9, 6)
    tex = chessboard_texture(board, 40)
    sq = 0.03
    w_m, h_m = tex.shape[1] / 40 * sq, tex.shape[0] / 40 * sq
    pairs = []
    for _ in range(10):
        M = facing_camera([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.7, 1.1)],
                          yaw=rng.uniform(-0.5, 0.5), pitch=rng.uniform(-0.4, 0.4), roll=rng.uniform(-0.2, 0.2))
        # the board's (0,0) inner corner is one square in from the texture's corner
        pairs.append(render_patches(CALIB, [Patch(tex, M, w_m, h_m)], rng=rng,
                                    background=np.full((384, 512, 3), 128, np.uint8),
                                    conditions=dict(noise_sigma=1.0, supersample=2)))
    return pairs


def test_chessboard_calibration_recovers_known_rig():
    calib, report = calibrate_stereo(_chessboard_pairs(), board=(9, 6), square_m=0.03)
    assert report["pairs_used"] >= 8 and report["rms_px"] < 0.5
    assert abs(calib.K1[0, 0] - 420) / 420 < 0.02
    assert abs(report["baseline_m"] - 0.12) < 0.002


def test_cli_calibrate_writes_the_calibration_file(tmp_path, capsys):
    pairs = _chessboard_pairs()
    d = tmp_path / "cb"
    d.mkdir()
    for i, (left, right) in enumerate(pairs):
        _write(d / f"view{i:02d}_left.png", left)
        _write(d / f"view{i:02d}_right.png", right)
    out = tmp_path / "calib.yaml"
    assert main(["calibrate", "--pairs", str(d), "--board", "9x6", "--square", "0.03", "--out", str(out),
                 "--camera-info", str(tmp_path / "ros"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["rms_px"] < 0.5
    calib = StereoCalibration.load(out)
    assert abs(calib.baseline - 0.12) < 0.003
    ros = StereoCalibration.load_camera_info(tmp_path / "ros_left.yaml", tmp_path / "ros_right.yaml")
    assert np.allclose(ros.T, calib.T, atol=1e-6)


def _write(path, img):
    cv2.imwrite(str(path), img)
    return str(path)


def test_cli_sign_sheet_detect_locate(tmp_path, capsys):
    assert main(["sign", "17", "--out", str(tmp_path / "s.png"), "--size", "256"]) == 0
    s = cv2.imread(str(tmp_path / "s.png"), cv2.IMREAD_UNCHANGED)
    assert s.shape == (256, 256, 4) and s[0, 0, 3] == 0
    assert main(["sheet", "1", "2", "--out", str(tmp_path / "sheet.png"), "--diameter", "0.1"]) == 0
    capsys.readouterr()

    left, right = render_stereo_pair(CALIB, [(17, facing_camera([0.1, 0.0, 1.2], yaw=0.3, aim=True), 0.3),
                                             (402, facing_camera([-0.5, 0.1, 2.0], yaw=-0.4, aim=True), 0.3)],
                                     rng=np.random.default_rng(2))
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    _write(pairs / "a_left.png", left)
    _write(pairs / "a_right.png", right)
    CALIB.save(tmp_path / "calib.yaml")
    assert main(["detect", str(pairs / "a_left.png"), "--json", "--numbers", "17,402,5,6"]) == 0
    dets = json.loads(capsys.readouterr().out)
    assert sorted(d["number"] for d in dets) == [17, 402]
    assert main(["locate", "--calib", str(tmp_path / "calib.yaml"), "--pairs", str(pairs), "--json",
                 "--numbers", "17,402,5,6"]) == 0
    res = json.loads(capsys.readouterr().out)
    by_number = {o["number"]: o for o in res["a"]}
    assert np.allclose(by_number[17]["position"], [0.1, 0.0, 1.2], atol=0.02)
    assert np.allclose(by_number[402]["position"], [-0.5, 0.1, 2.0], atol=0.04)

    assert main(["disparity", str(pairs / "a_left.png"), str(pairs / "a_right.png"),
                 "--out", str(tmp_path / "d.npy"), "--max-disparity", "48"]) == 0
    d = np.load(tmp_path / "d.npy")
    assert d.dtype == np.float32 and d.shape == (384, 512)


def test_cli_rejects_bad_images(tmp_path, capsys):
    img = np.zeros((384, 512, 3), np.uint8)
    good = _write(tmp_path / "good.png", img)
    small = _write(tmp_path / "small.png", img[:100])
    data = (tmp_path / "good.png").read_bytes()
    (tmp_path / "trunc.png").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    CALIB.save(tmp_path / "calib.yaml")
    for argv in (["detect", str(tmp_path / "missing.png")],
                 ["detect", str(tmp_path / "trunc.png")],
                 ["detect", str(tmp_path / "junk.png")],
                 ["locate", "--calib", str(tmp_path / "calib.yaml"), good, small],
                 ["locate", "--calib", str(tmp_path / "nope.yaml"), good, good],
                 ["locate", "--calib", str(tmp_path / "calib.yaml"), small, small],
                 ["disparity", good, small, "--out", str(tmp_path / "d.npy")],
                 ["sign", "1000", "--out", str(tmp_path / "x.png")],
                 ["detect", good, "--numbers", "abc"]):
        assert main(argv) != 0, argv
        err = capsys.readouterr().err
        assert "error" in err and "Traceback" not in err
    assert not (tmp_path / "d.npy").exists()


def test_cli_calibrate_reports_too_few_boards(tmp_path, capsys):
    pairs = tmp_path / "cb"
    pairs.mkdir()
    for i in range(2):
        _write(pairs / f"{i}_left.png", np.full((384, 512, 3), 120, np.uint8))
        _write(pairs / f"{i}_right.png", np.full((384, 512, 3), 120, np.uint8))
    assert main(["calibrate", "--pairs", str(pairs), "--out", str(tmp_path / "c.yaml")]) != 0
    assert "at least 4" in capsys.readouterr().err
    assert not (tmp_path / "c.yaml").exists()


@pytest.mark.parametrize("text", [b"%YAML:1.0\n---\nimage_width: [1, 2\n", b"garbage: : : {{\n", b"\x00\xff\xfe binary",
                                  b"%YAML:1.0\n---\nimage_width: .inf\nimage_height: 384\n",
                                  b"%YAML:1.0\n---\nimage_width: .nan\nimage_height: 384\n"])
def test_malformed_calibration_file_is_a_calibration_error(tmp_path, text):
    from backend.vision.calibration import CalibrationError
    path = tmp_path / "calib.yaml"
    path.write_bytes(text)
    with pytest.raises(CalibrationError, match="calib.yaml"):
        StereoCalibration.load(path)
