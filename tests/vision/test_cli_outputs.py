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
