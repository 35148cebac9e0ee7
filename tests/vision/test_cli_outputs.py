"""The vision CLI writes exactly the files it reports."""
from __future__ import annotations

import json

import cv2
import numpy as np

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
