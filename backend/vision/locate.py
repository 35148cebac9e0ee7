"""From a stereo pair to signs in the camera frame: detect, read, NCC disparity, back-project.

Paper §4.2–4.3: the landmark's region is found by colour segmentation, its number read (§2.4),
then its depth from the stereo disparity by NCC, and its 3D position from the calibration
(eq. 2–4: Z = f·b / d).

Disparity at a sign: the left rectified patch around the sign's centre (a square of the sign's
size, masked to the sign's disk so the background at another depth does not vote) is matched
along the same row of the right rectified image by zero-mean NCC (`cv2.matchTemplate`,
TM_CCOEFF_NORMED with the mask), over the whole disparity range, and the peak is refined to
sub-pixel by a parabola through its neighbours. On a plane the disparity is affine in (u, v), so a
window symmetric about the centre's image measures the disparity at the centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from backend.vision.calibration import StereoCalibration
from backend.vision.detect import Detection, detect as _detect_signs
from backend.vision.ocr import read_detections

try:  # the GEOMETRY engineer's back-projection (paper eq. 2–4 with first-order covariance)
    from backend.localization.stereo import backproject
except ImportError:  # pragma: no cover - only before geometry lands
    def backproject(u, v, disparity, fx, fy, cx, cy, baseline, sigma_px=0.5, sigma_disparity=0.25):
        z = fx * baseline / disparity
        x = (u - cx) * z / fx
        y = (v - cy) * z / fy
        J = np.array([[z / fx, 0, -x / disparity], [0, z / fy, -y / disparity], [0, 0, -z / disparity]])
        C = np.diag([sigma_px ** 2, sigma_px ** 2, sigma_disparity ** 2])
        return np.array([x, y, z]), J @ C @ J.T

MIN_NCC = 0.6         # a weaker peak is not the same sign
COARSE_PEAKS = 3      # coarse (unmasked) NCC peaks refined with the disk mask
REFINE_HALF_WIDTH = 3 # px either side of a coarse peak searched with the mask
MIN_DEPTH_M = 0.40    # nearest range searched (a 0.3 m sign nearer than this fills the frame)


@dataclass
class SignObservation:
    """One sign seen by the stereo camera. position/cov are None when no disparity could be measured."""
    number: int | None
    center_px: tuple[float, float]
    radius_px: float
    score: float
    position: np.ndarray | None
    cov: np.ndarray | None
    disparity: float | None
    read_margin: float = 0.0
    ncc: float = 0.0

    def to_json(self) -> dict:
        return {"number": self.number,
                "center_px": [round(float(self.center_px[0]), 3), round(float(self.center_px[1]), 3)],
                "position": None if self.position is None else [round(float(x), 5) for x in self.position],
                "score": round(float(self.score), 4)}


def detect(image_bgr: np.ndarray, numbers=None) -> list[Detection]:
    """Signs in one image with their numbers read (None when rejected by λ or the margin)."""
    dets = _detect_signs(image_bgr)
    return read_detections(image_bgr, dets, numbers)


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
    yy, xx = np.mgrid[y0:y1, x0:x1]
    S = det.shape_matrix()
    d = np.stack([xx - u, yy - v], axis=-1) @ np.linalg.inv(S).T
    mask = (np.hypot(d[..., 0], d[..., 1]) <= 1.0).astype(np.uint8)
    if mask.sum() < 20:
        return None, 0.0
    dmax = int(min(np.ceil(max_disparity), x0))
    strip = right_grey[y0:y1, x0 - dmax:x1]
    if strip.shape[1] < templ.shape[1] + 2:
        return None, 0.0
    # Coarse: the unmasked square patch over the whole range (OpenCV's fast FFT path); the masked
    # NCC, which ignores the background at another depth, then decides among the coarse peaks only.
    coarse = cv2.matchTemplate(strip, templ, cv2.TM_CCOEFF_NORMED)[0]
    coarse = np.nan_to_num(coarse, nan=-1.0, posinf=-1.0, neginf=-1.0)
    peaks = _local_maxima(coarse, COARSE_PEAKS)
    best = None
    tw = templ.shape[1]
    for k0 in peaks:
        a0, a1 = max(0, k0 - REFINE_HALF_WIDTH), min(coarse.size, k0 + REFINE_HALF_WIDTH + 1)
        res = _masked_ncc(strip[:, a0:a1 + tw - 1], templ, mask)
        k = int(np.argmax(res))
        if best is None or res[k] > best[1]:
            best = (a0 + k, float(res[k]), res, k, a0, a1)
    k_abs, peak, res, k, a0, a1 = best
    if peak < MIN_NCC or k_abs == 0 or k_abs == coarse.size - 1:
        return None, peak
    if k == 0 or k == res.size - 1:  # the peak sits on the refinement window's edge: widen once
        a0, a1 = max(0, k_abs - 2), min(coarse.size, k_abs + 3)
        res = _masked_ncc(strip[:, a0:a1 + tw - 1], templ, mask)
        k = k_abs - a0
        if not 0 < k < res.size - 1 or res[k] < res.max():
            return None, peak
    a, b, c = res[k - 1], res[k], res[k + 1]
    den = a - 2 * b + c
    off = 0.5 * (a - c) / den if den < 0 else 0.0
    # res index k ↔ right x offset (x0 − dmax + a0 + k) ↔ disparity dmax − (a0 + k)
    return float(dmax - (a0 + k + off)), peak


def _masked_ncc(strip: np.ndarray, templ: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Zero-mean NCC over the mask's pixels of `templ` at each horizontal offset in `strip` (same
    rows): TM_CCOEFF_NORMED with a mask, for the few offsets of a refinement window."""
    m = mask.astype(bool)
    t = templ[m].astype(np.float32)
    t = t - t.mean()
    windows = sliding_window_view(strip, templ.shape)[0]          # (offsets, h, w)
    W = windows[:, m].astype(np.float32)                          # (offsets, mask pixels)
    W = W - W.mean(axis=1, keepdims=True)
    den = np.linalg.norm(W, axis=1) * max(float(np.linalg.norm(t)), 1e-6)
    return np.where(den > 1e-6, (W @ t) / np.maximum(den, 1e-6), -1.0)


def _local_maxima(x: np.ndarray, count: int) -> list[int]:
    """Indices of the `count` highest local maxima of a 1-D curve."""
    if x.size < 3:
        return [int(np.argmax(x))]
    inner = (x[1:-1] >= x[:-2]) & (x[1:-1] >= x[2:])
    idx = np.flatnonzero(inner) + 1
    edges = [i for i in (0, x.size - 1) if x[i] >= x[min(max(i + (1 if i == 0 else -1), 0), x.size - 1)]]
    idx = np.concatenate([idx, np.array(edges, int)])
    return [int(i) for i in idx[np.argsort(-x[idx])][:count]]


def locate(left_bgr: np.ndarray, right_bgr: np.ndarray, calib: StereoCalibration, numbers=None,
           rectified: bool = False) -> list[SignObservation]:
    """Signs in a raw (or, with `rectified`, already rectified) stereo pair, in the left camera frame.

    The position is in the raw left camera's optical frame (x right, y down, z forward), metres; its
    covariance is the first-order propagation of the centre's pixel noise and the disparity noise.
    """
    if left_bgr is None or right_bgr is None:
        raise ValueError("both images are required")
    if left_bgr.shape[:2] != right_bgr.shape[:2]:
        raise ValueError(f"left and right images differ in size: {left_bgr.shape[1]}x{left_bgr.shape[0]} "
                         f"vs {right_bgr.shape[1]}x{right_bgr.shape[0]}")
    calib.check_image_size(left_bgr, "left image")
    if not rectified:
        left_bgr, right_bgr = calib.rectify(left_bgr, right_bgr)
    dets = _detect_signs(left_bgr)
    if not dets:
        return []
    lg = cv2.cvtColor(left_bgr, cv2.COLOR_BGR2GRAY)
    rg = cv2.cvtColor(right_bgr, cv2.COLOR_BGR2GRAY)
    read_detections(left_bgr, dets, numbers, grey=lg)
    fx, fy, cx, cy, b = calib.fx, calib.fy, calib.cx, calib.cy, calib.baseline
    max_disp = fx * b / MIN_DEPTH_M
    R1t = calib.R1.T  # rectified-left → raw-left frame
    out = []
    for det in dets:
        disp, peak = sign_disparity(lg, rg, det, max_disp)
        pos = cov = None
        if disp is not None and disp > 0.5:
            # centre noise grows with blur/size; disparity noise from the NCC peak's sharpness
            sigma_px = 0.15 + 0.01 * det.radius_px
            sigma_d = float(np.clip(0.05 + 0.5 * (1.0 - peak), 0.05, 0.5))
            p, C = backproject(det.center_px[0], det.center_px[1], disp, fx, fy, cx, cy, b,
                               sigma_px=sigma_px, sigma_disparity=sigma_d)
            pos = R1t @ np.asarray(p, float)
            cov = R1t @ np.asarray(C, float) @ R1t.T
        out.append(SignObservation(number=det.number, center_px=det.center_px, radius_px=det.radius_px,
                                   score=det.read_score, position=pos, cov=cov, disparity=disp,
                                   read_margin=det.read_margin, ncc=peak))
    return out
