"""FROZEN reference copy of `_render_text_sign` of backend/vision/signs.py as it was at commit
5d2a4ef, before its speed work (the shared blank sign, only the text's blocks resampled). Do not
edit: tests/vision/test_sign_render_equivalence.py checks that the optimised renderer draws exactly
these pixels, so what is printed and the reader's templates are unchanged. The layout helpers
(`_text_canvas`, `text_box`) and constants are imported, not copied."""
from __future__ import annotations

import cv2
import numpy as np

from backend.vision.signs import MAX_NUMBER, RING_INNER_RATIO, RING_RGB, _text_canvas, check_number, text_box


def render_sign(number: int, size_px: int) -> np.ndarray:
    return render_text_sign(str(check_number(number)), size_px)


def render_digit_sign(n_digits: int, position: int, digit: str, size_px: int) -> np.ndarray:
    assert 1 <= n_digits <= len(str(MAX_NUMBER)) and 0 <= position < n_digits
    text = [" "] * int(n_digits)
    text[int(position)] = digit
    return render_text_sign("".join(text), size_px)


def render_text_sign(text: str, size_px: int) -> np.ndarray:
    size = int(size_px)
    ss = int(max(1, min(4, 2048 // size)))
    big = size * ss
    c = (big - 1) / 2.0
    radius = big / 2.0
    rgb = np.full((big, big, 3), 255, np.uint8)
    alpha = np.zeros((big, big), np.uint8)
    shift = 4
    centre = (int(round(c * (1 << shift))), int(round(c * (1 << shift))))
    cv2.circle(alpha, centre, int(round(radius * (1 << shift))), 255, -1, cv2.LINE_AA, shift)
    cv2.circle(rgb, centre, int(round(radius * (1 << shift))), RING_RGB, -1, cv2.LINE_AA, shift)
    cv2.circle(rgb, centre, int(round(RING_INNER_RATIO * radius * (1 << shift))), (255, 255, 255), -1,
               cv2.LINE_AA, shift)

    ink = _text_canvas(text)
    tw, th = text_box(len(text), radius)
    tw_i, th_i = max(1, int(round(tw))), max(1, int(round(th)))
    ink_small = cv2.resize(ink, (tw_i, th_i), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    x0 = int(round(c - tw_i / 2.0 + 0.5))
    y0 = int(round(c - th_i / 2.0 + 0.5))
    region = rgb[y0:y0 + th_i, x0:x0 + tw_i].astype(np.float32)
    region *= (1.0 - ink_small)[..., None]
    rgb[y0:y0 + th_i, x0:x0 + tw_i] = np.clip(region + 0.5, 0, 255).astype(np.uint8)

    rgba = np.dstack([rgb, alpha])
    if ss > 1:
        a = rgba[..., 3:4].astype(np.float32) / 255.0
        pm = rgba[..., :3].astype(np.float32) * a
        pm = cv2.resize(pm, (size, size), interpolation=cv2.INTER_AREA)
        a_small = cv2.resize(a[..., 0], (size, size), interpolation=cv2.INTER_AREA)
        colour = pm / np.maximum(a_small[..., None], 1e-6)
        rgba = np.dstack([np.clip(colour + 0.5, 0, 255), np.clip(a_small * 255.0 + 0.5, 0, 255)]).astype(np.uint8)
    return rgba
