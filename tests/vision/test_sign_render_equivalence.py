"""The sign renderer's speed work (the blank sign drawn once per size, only the text's blocks
resampled) draws exactly the pixels of the straightforward renderer (`_sign_reference.py`): the
printed sign and the reader's 999 templates must not move by a grey level."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from backend.vision import signs


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


REF = _load("_sign_reference")


def test_every_number_at_the_templates_size_is_the_reference():
    different = [n for n in range(1, 1000) if not np.array_equal(signs.render_sign(n, 64), REF.render_sign(n, 64))]
    assert different == []


# Sizes on both sides of every supersampling step (4× up to 512 px, then 3×, 2×, 1×), odd and even.
@pytest.mark.parametrize("size", [16, 17, 31, 100, 255, 512, 513, 683, 1024, 1025, 2049])
def test_other_sizes_are_the_reference(size):
    rng = np.random.default_rng(size)
    for n in [1, 8, 10, 99, 100, 888, 999] + [int(x) for x in rng.integers(1, 1000, 5)]:
        mine, ref = signs.render_sign(n, size), REF.render_sign(n, size)
        assert mine.dtype == ref.dtype and np.array_equal(mine, ref), (n, size)


def test_digit_signs_are_the_reference_and_a_render_can_be_drawn_on():
    for n_digits, position, digit in [(1, 0, "0"), (2, 1, "8"), (3, 0, "1"), (3, 2, "7")]:
        for size in (48, 64, 200):
            assert np.array_equal(signs.render_digit_sign(n_digits, position, digit, size),
                                  REF.render_digit_sign(n_digits, position, digit, size))
    drawn_on = signs.render_sign(5, 64)
    drawn_on[...] = 0  # a caller's own copy, not the shared blank sign
    assert np.array_equal(signs.render_sign(5, 64), REF.render_sign(5, 64))
