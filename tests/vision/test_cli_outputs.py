"""The vision CLI and locate/detect keep DESIGN.md's promises: the files they report, centres in
the left image as given, positions for every observation, signs of any size found."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from backend.cli import main


def test_disparity_writes_exactly_the_out_path_it_reports(tmp_path, capsys):
    rng = np.random.default_rng(4)
    left = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    right = np.roll(left, -6, axis=1)
    for name, img in (("l.png", left), ("r.png", right)):
        assert cv2.imwrite(str(tmp_path / name), img)
    out = tmp_path / "depth_view"  # no .npy suffix: np.save(path) would have written depth_view.npy
    assert main(["disparity", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--out", str(out),
                 "--max-disparity", "16", "--json"]) == 0
    reported = json.loads(capsys.readouterr().out)["out"]
    assert reported == str(out) and out.is_file() and not (tmp_path / "depth_view.npy").exists()
    d = np.load(out)
    assert d.shape == (96, 128) and abs(float(np.nanmedian(d[:, 40:])) - 6.0) < 0.05


def test_sign_and_sheet_pngs_carry_their_physical_size(tmp_path, capsys):
    from PIL import Image  # an independent PNG reader (pillow comes with the pinned tool chain)

    assert main(["sign", "7", "--out", str(tmp_path / "s.png"), "--size", "600", "--diameter", "0.25"]) == 0
    with Image.open(tmp_path / "s.png") as im:
        dpi = im.info["dpi"][0]
        assert im.size == (600, 600) and im.mode == "RGBA"
    assert abs(600 / dpi * 0.0254 - 0.25) < 0.001      # 600 px at that density are 25 cm
    rgba = cv2.imread(str(tmp_path / "s.png"), cv2.IMREAD_UNCHANGED)
    assert rgba.shape == (600, 600, 4) and rgba[0, 0, 3] == 0  # still a valid PNG, corners transparent

    assert main(["sheet", "3", "4", "--out", str(tmp_path / "sheet.png"), "--dpi", "150"]) == 0
    with Image.open(tmp_path / "sheet.png") as im:
        assert abs(im.info["dpi"][0] - 150) < 0.5


def test_sign_refuses_an_impossible_diameter(tmp_path, capsys):
    assert main(["sign", "7", "--out", str(tmp_path / "s.png"), "--diameter", "30"]) == 2
    assert "--diameter" in capsys.readouterr().err and not (tmp_path / "s.png").exists()


def test_locate_centres_are_in_the_raw_left_image_and_unranged_signs_are_left_out(tmp_path, capsys):
    # A lens with strong barrel distortion and a small rotation between the eyes: the rectified
    # image differs from the raw one by pixels, and DESIGN.md's center_px is the raw left image's.
    from backend.localization.frames import rot_y
    from backend.vision.calibration import StereoCalibration
    from backend.vision.locate import locate
    from backend.vision.synth import facing_camera, render_stereo_pair

    ideal = StereoCalibration.ideal()
    calib = StereoCalibration(512, 384, ideal.K1, np.array([-0.25, 0.05, 0, 0, 0]), ideal.K2.copy(),
                              np.array([-0.22, 0.04, 0, 0, 0]), rot_y(0.01), np.array([-0.12, 0.0, 0.0]))
    points = [np.array([-0.55, 0.25, 1.6]), np.array([0.5, -0.2, 1.8])]
    signs = [(n, facing_camera(p), 0.30) for n, p in zip((12, 47), points)]
    left, right = render_stereo_pair(calib, signs, rng=np.random.default_rng(5), conditions={"noise_sigma": 1.0})
    obs = sorted(locate(left, right, calib, numbers=[12, 47]), key=lambda o: o.center_px[0])
    assert [o.number for o in obs] == [12, 47]
    truth, _ = cv2.projectPoints(np.array(points).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), calib.K1, calib.D1)
    for o, uv in zip(obs, truth.reshape(-1, 2)):
        raw_err = np.hypot(*(np.array(o.center_px) - uv))
        rect_err = np.hypot(*(np.array(o.center_rectified_px) - uv))
        assert raw_err < 0.6 and rect_err > 3 * raw_err, (raw_err, rect_err)

    # The CLI prints only ranged signs (DESIGN.md's observation has a position): cover the right
    # eye's view of one sign so no stereo match exists.
    right_blind = right.copy()
    right_blind[:, : 256] = 128
    calib.save(tmp_path / "c.yaml")
    for name, img in (("p_left.png", left), ("p_right.png", right_blind)):
        assert cv2.imwrite(str(tmp_path / name), img)
    assert main(["locate", "--calib", str(tmp_path / "c.yaml"), str(tmp_path / "p_left.png"),
                 str(tmp_path / "p_right.png"), "--json", "--numbers", "12,47"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)["p"]
    assert all(o["position"] is not None and len(o["position"]) == 3 for o in result)
    assert "could not be ranged" in captured.err


@pytest.mark.parametrize("radius", [260, 470])
def test_signs_larger_than_the_fine_pass_are_found_and_read_at_full_resolution(radius):
    # A phone photo of a print or a close-up from a high-resolution camera: beyond the radius a
    # robot's frames ever show (detect.MAX_RADIUS_PX), still found, placed and read.
    from backend.vision.detect import MAX_RADIUS_PX
    from backend.vision.locate import detect
    from backend.vision.signs import render_sign

    assert radius > MAX_RADIUS_PX
    img = np.full((1080, 1440, 3), 120, np.uint8)
    bgra = cv2.cvtColor(render_sign(86, 2 * radius), cv2.COLOR_RGBA2BGRA)
    alpha = bgra[..., 3:4] / 255.0
    cx, cy = 700, 530
    y0, x0 = cy - radius, cx - radius
    patch = img[y0:y0 + 2 * radius, x0:x0 + 2 * radius]
    img[y0:y0 + 2 * radius, x0:x0 + 2 * radius] = (bgra[..., :3] * alpha + patch * (1 - alpha)).astype(np.uint8)
    (det,) = detect(img, numbers=[68, 86, 88, 89])
    assert det.number == 86
    # the sign's centre is the centre of pixels x0 .. x0 + 2r - 1
    assert np.hypot(det.center_px[0] - (x0 + radius - 0.5), det.center_px[1] - (y0 + radius - 0.5)) < 1.0
    assert abs(det.radius_px - radius) < 0.02 * radius
