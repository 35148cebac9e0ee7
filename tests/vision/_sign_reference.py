"""FROZEN reference copy of `_render_text_sign` of backend/vision/signs.py as it was at commit
5d2a4ef, before its speed work (the shared blank sign, only the text's blocks resampled). Do not
edit: tests/vision/test_sign_render_equivalence.py checks that the optimised renderer draws exactly
these pixels, so what is printed and the reader's templates are unchanged. What the speed work
left alone is imported, not copied: the ring and disk drawing (`_draw_blank_sign`) and the
printing of the number on it (`_print_text`), the old function's lines moved unchanged. What is
left here is what changed: a fresh blank sign for every number, and the whole image resampled."""
from __future__ import annotations

import cv2
import numpy as np

from backend.vision.signs import MAX_NUMBER, _draw_blank_sign, _print_text, check_number


def render_sign(number: int, size_px: int) -> np.ndarray:
    return render_text_sign(str(check_number(number)), size_px)


def render_digit_sign(n_digits: int, position: int, digit: str, size_px: int) -> np.ndarray:
    assert 1 <= n_digits <= len(str(MAX_NUMBER)) and 0 <= position < n_digits
    text = [" "] * int(n_digits)
    text[int(position)] = digit
    return render_text_sign("".join(text), size_px)


def render_text_sign(text: str, size_px: int) -> np.ndarray:
    size = int(size_px)
    ss, rgb, alpha = _draw_blank_sign(size)
    _print_text(rgb, text)

    rgba = np.dstack([rgb, alpha])
    if ss > 1:
        a = rgba[..., 3:4].astype(np.float32) / 255.0
        pm = rgba[..., :3].astype(np.float32) * a
        pm = cv2.resize(pm, (size, size), interpolation=cv2.INTER_AREA)
        a_small = cv2.resize(a[..., 0], (size, size), interpolation=cv2.INTER_AREA)
        colour = pm / np.maximum(a_small[..., None], 1e-6)
        rgba = np.dstack([np.clip(colour + 0.5, 0, 255), np.clip(a_small * 255.0 + 0.5, 0, 255)]).astype(np.uint8)
    return rgba
