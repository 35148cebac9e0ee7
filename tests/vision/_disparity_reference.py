"""FROZEN reference copy of backend.vision.locate.sign_disparity and masked_ncc_row at commit
c8d51ba, before the speed work of issue 3 (DETECT). Do not edit: tests/vision/test_detect_equivalence.py
checks that the optimised versions give the same disparities and NCC peaks.
"""
from __future__ import annotations

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

MIN_NCC = 0.6
COARSE_RADIUS_PX = 12.0


def sign_disparity(left_grey: np.ndarray, right_grey: np.ndarray, det: Detection, max_disparity: float):
    """(disparity px, peak NCC) of one detected sign, or (None, peak) when no reliable match."""
    h, w = left_grey.shape
    u, v = det.center_px
    r = int(np.ceil(det.radius_px)) + 1
    x0, x1 = int(round(u)) - r, int(round(u)) + r + 1
    y0, y1 = int(round(v)) - r, int(round(v)) + r + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        # clip symmetrically about the centre so the window stays centred on it
        m = min(int(round(u)), w - 1 - int(round(u)), int(round(v)), h - 1 - int(round(v)), r)
        if m < 4:
            return None, 0.0
        x0, x1, y0, y1 = int(round(u)) - m, int(round(u)) + m + 1, int(round(v)) - m, int(round(v)) + m + 1
    templ = left_grey[y0:y1, x0:x1]
    Si = np.linalg.inv(det.shape_matrix())
    Q = Si.T @ Si  # |S⁻¹·(x − c)|² ≤ 1 inside the sign's disk
    dx = (np.arange(x0, x1) - u)[None, :]
    dy = (np.arange(y0, y1) - v)[:, None]
    mask = (Q[0, 0] * dx * dx + 2.0 * Q[0, 1] * dx * dy + Q[1, 1] * dy * dy <= 1.0).astype(np.uint8)
    if mask.sum() < 20:
        return None, 0.0
    dmax = int(min(np.ceil(max_disparity), x0))
    strip = right_grey[y0:y1, x0 - dmax:x1]
    if strip.shape[1] < templ.shape[1] + 2:
        return None, 0.0
    tw = templ.shape[1]
    n_off = strip.shape[1] - tw + 1
    f = int(det.radius_px // COARSE_RADIUS_PX)
    a0 = 0
    if f >= 2:
        # A large sign: find the peak at 1/f resolution, then the full-resolution masked NCC (the
        # same numbers as over the whole range) only around it.
        hs, ws = templ.shape[0] // f, tw // f
        small = lambda img, w: cv2.resize(img[:hs * f, :w * f], (w, hs), interpolation=cv2.INTER_AREA)
        coarse = masked_ncc_row(small(strip, strip.shape[1] // f), small(templ, ws),
                                (small(mask.astype(np.float32), ws) > 0.5).astype(np.uint8))
        kc = int(np.argmax(coarse)) * f
        a0, a1 = max(0, kc - 2 * f - 2), min(n_off, kc + 2 * f + 3)
        strip = strip[:, a0:a1 + tw - 1]
    res = masked_ncc_row(strip, templ, mask)
    k = int(np.argmax(res))
    peak = float(res[k])
    if peak < MIN_NCC or a0 + k == 0 or a0 + k == n_off - 1:
        return None, peak
    if k == 0 or k == res.size - 1:
        return None, peak  # the coarse peak was not this one's neighbourhood: no reliable match
    a, b, c = res[k - 1], res[k], res[k + 1]
    den = a - 2 * b + c
    off = 0.5 * (a - c) / den if den < 0 else 0.0
    # res index k ↔ right x offset (x0 − dmax + a0 + k) ↔ disparity dmax − (a0 + k)
    return float(dmax - (a0 + k + off)), peak


def masked_ncc_row(strip: np.ndarray, templ: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Zero-mean NCC over the mask's pixels of `templ` at every horizontal offset in `strip` (same
    rows): what TM_CCOEFF_NORMED with a mask computes (OpenCV's masked mode is many times slower),
    from three plain correlations. With t the template minus its masked mean (0
    off the mask), NCC(k) = Σ W_k·t / sqrt((Σ_m W_k² − (Σ_m W_k)²/n) · Σ t²)."""
    m = mask.astype(np.float32)
    n = float(m.sum())
    templ = templ.astype(np.float32)
    t = (templ - float((templ * m).sum()) / n) * m
    st2 = float((t * t).sum())
    S = strip.astype(np.float32)
    S = S - float(S.mean())  # smaller magnitudes: the variance below is a difference of sums
    # Direct sums over the sliding windows: for these small, one-row searches faster than
    # matchTemplate's DFT set-up.
    W = sliding_window_view(S, t.shape)[0]                    # (offsets, h, w), a view
    num = np.tensordot(W, t, axes=([1, 2], [0, 1]))
    s1 = np.tensordot(W, m, axes=([1, 2], [0, 1]))
    s2 = np.tensordot(sliding_window_view(S * S, t.shape)[0], m, axes=([1, 2], [0, 1]))
    var = s2 - s1 * s1 / n
    ok = var > 1e-6 * max(float(var.max()), 1e-6)
    return np.where(ok, num / np.sqrt(np.maximum(var, 1e-12) * max(st2, 1e-12)), -1.0)
