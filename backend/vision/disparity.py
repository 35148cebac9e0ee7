"""Dense disparity for the dashboard's depth view: NCC block matching with a left-right check.

Paper §4.3 computes "the depth map of the picture by the NCC method". For every disparity d the
zero-mean NCC of a (block × block) window is computed for the whole image at once from box
filters of shifted products (O(1) per pixel and disparity, vectorised):

    NCC(x, d) = (⟨L·R_d⟩ − ⟨L⟩⟨R_d⟩) / sqrt(var L · var R_d),   R_d(x) = R(x − d)

The best d per left pixel is refined to sub-pixel by a parabola through its neighbours. The same
cost volume, re-indexed by right pixel, gives the right image's disparities; a left pixel is kept
only if the right pixel it lands on points back to within `lr_tolerance` px (occlusions and
mismatches fail this), its window has texture, and its NCC peak is strong. Invalid pixels are NaN.
"""
from __future__ import annotations

import cv2
import numpy as np


def _grey(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img.astype(np.float32)


def dense_disparity(left: np.ndarray, right: np.ndarray, max_disparity: int = 64, block: int = 9,
                    min_ncc: float = 0.5, min_texture: float = 4.0, lr_tolerance: float = 1.0) -> np.ndarray:
    """Disparity (float32 px, NaN invalid) of the rectified left image against the right one."""
    if left.shape[:2] != right.shape[:2]:
        raise ValueError("left and right images differ in size")
    max_disparity = int(max_disparity)
    if not 1 <= max_disparity < left.shape[1]:
        raise ValueError("max_disparity must be between 1 and the image width")
    if block < 3 or block % 2 == 0:
        raise ValueError("block must be odd and ≥ 3")
    L, R = _grey(left), _grey(right)
    h, w = L.shape
    D = max_disparity + 1
    ksize = (block, block)

    def box(x):
        return cv2.boxFilter(x, cv2.CV_32F, ksize, normalize=True, borderType=cv2.BORDER_REFLECT)

    mu_l = box(L)
    var_l = np.maximum(box(L * L) - mu_l * mu_l, 0.0)
    mu_r = box(R)
    var_r = np.maximum(box(R * R) - mu_r * mu_r, 0.0)
    cost = np.full((D, h, w), -1.0, np.float32)
    for d in range(D):
        # R shifted right by d: Rs[:, x] = R[:, x − d]
        Rs = np.empty_like(R)
        Rs[:, d:] = R[:, :w - d] if d else R
        Rs[:, :d] = R[:, :1]
        prod = box(L * Rs)
        mrs = np.empty_like(mu_r)
        vrs = np.empty_like(var_r)
        mrs[:, d:] = mu_r[:, :w - d] if d else mu_r
        vrs[:, d:] = var_r[:, :w - d] if d else var_r
        mrs[:, :d] = 0.0
        vrs[:, :d] = 0.0
        den = np.sqrt(var_l * vrs)
        c = (prod - mu_l * mrs) / np.maximum(den, 1e-3)
        c[den < 1e-3] = -1.0
        c[:, :d] = -1.0  # the match would fall outside the right image
        cost[d] = c
    best = np.argmax(cost, axis=0)
    peak = np.take_along_axis(cost, best[None], 0)[0]
    # sub-pixel: parabola through (d−1, d, d+1)
    bm = np.clip(best - 1, 0, D - 1)
    bp = np.clip(best + 1, 0, D - 1)
    cm = np.take_along_axis(cost, bm[None], 0)[0]
    cp = np.take_along_axis(cost, bp[None], 0)[0]
    den = cm - 2 * peak + cp
    off = np.where((den < -1e-6) & (best > 0) & (best < D - 1), 0.5 * (cm - cp) / np.where(den < -1e-6, den, -1.0), 0.0)
    disp = best.astype(np.float32) + off.astype(np.float32)

    # right-image disparities from the same volume: costR[d, y, xr] = cost[d, y, xr + d]
    cost_r = np.full_like(cost, -1.0)
    for d in range(D):
        cost_r[d, :, :w - d] = cost[d, :, d:]
    best_r = np.argmax(cost_r, axis=0)
    xs = np.arange(w)[None, :].repeat(h, 0)
    xr = np.clip(np.round(xs - disp).astype(int), 0, w - 1)
    back = np.take_along_axis(best_r, xr, axis=1)
    ok = (np.abs(back - disp) <= lr_tolerance) & (peak >= min_ncc) & (np.sqrt(var_l) >= min_texture)
    ok &= xs - disp >= 0
    half = block // 2
    ok[:half] = ok[-half:] = False
    ok[:, :half] = ok[:, -half:] = False
    return np.where(ok, disp, np.nan).astype(np.float32)


def sgbm_disparity(left: np.ndarray, right: np.ndarray, max_disparity: int = 64, block: int = 5) -> np.ndarray:
    """OpenCV's StereoSGBM, the peer the dense matcher is compared with (float32 px, NaN invalid)."""
    nd = int(np.ceil((max_disparity + 1) / 16.0) * 16)
    L, R = _grey(left).astype(np.uint8), _grey(right).astype(np.uint8)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=nd, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=1,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM)
    d = sgbm.compute(L, R).astype(np.float32) / 16.0
    d[d < 0] = np.nan
    return d
