"""Mistakes given to the vision commands (sign, sheet, detect): a clear one-line error, checked
before any large allocation or file is made."""
from __future__ import annotations

import pytest

from backend.cli import main
from backend.vision import signs


def test_a_sheet_too_large_is_refused_before_it_is_allocated(monkeypatch):
    # A small cap so a refused sheet costs nothing if the check were missing (the real one is A0).
    monkeypatch.setattr(signs, "MAX_SHEET_PX", 2_000_000)
    signs.render_sheet([1], diameter_m=0.05, dpi=300)             # 1.3 Mpx: fine
    with pytest.raises(ValueError, match=r"Mpx.*put fewer numbers on a sheet or lower the dpi"):
        signs.render_sheet([1, 2], diameter_m=0.1, dpi=300)        # 5.5 Mpx


def test_a_sign_too_large_for_the_sheet_is_refused_first(capsys, tmp_path):
    # 2 m at 1200 dpi is a 94488 px sign: 26 GiB of sheet; refused by arithmetic alone.
    assert main(["sheet", "1", "--diameter", "2.0", "--dpi", "1200", "--out", str(tmp_path / "s.png")]) == 2
    err = capsys.readouterr().err
    assert "94488 px" in err and "lower the dpi" in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_sixty_signs_at_600_dpi_are_refused(capsys, tmp_path):
    numbers = [str(n) for n in range(1, 61)]
    assert main(["sheet", *numbers, "--dpi", "600", "--out", str(tmp_path / "s.png")]) == 2
    assert "more than 140 Mpx" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["sign", "7"], ["sheet", "7"]])
@pytest.mark.parametrize("name", ["s7.jpg", "s7", "s7.PNG.txt"])
def test_sign_and_sheet_write_png_only(capsys, tmp_path, command, name):
    assert main([*command, "--out", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err
    assert "give a file name ending in .png" in err and repr(name) in err
    assert not list(tmp_path.iterdir())


def test_sign_out_in_upper_case_png_is_fine(tmp_path):
    assert main(["sign", "7", "--out", str(tmp_path / "S7.PNG"), "--size", "64"]) == 0
    assert (tmp_path / "S7.PNG").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_detect_on_a_directory_says_so(capsys, tmp_path):
    assert main(["detect", str(tmp_path), "--json"]) == 2
    err = capsys.readouterr().err
    assert "is a directory, not an image file" in err and "does not exist" not in err
