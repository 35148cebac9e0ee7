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

The second eye's look: a sign the left eye could not read (a near tie of small digits at range,
most often) is looked for in the right rectified image where its disparity puts it, found there by
the detector on that region only, and read again (`ocr.second_look`: the right eye's reading must
pass every rule on its own and be the left eye's best guess too). The eyes' sensor noise and JPEG
blocks are independent, so this reads about 3 % more of the signs at 2–4 m
(bench/reports/vision.md) for the cost of reading only the signs the left eye refused.

A near sign by the left image's left edge, which the right image shows cut by its border, is
matched by the part of its window right of its centre (`cut_sign_disparity`).

The other eye's objection: a sign the left eye read is dropped when the right eye's view of it
fits a one-digit variant better (`ocr.other_eye_objects`); glare is
view-dependent, and a stroke whitened to the paper's level in one eye is not in the other.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.lib.stride_tricks import as_strided, sliding_window_view

from backend.vision.calibration import StereoCalibration
from backend.vision.detect import Detection, conic_matrix, detect as _detect_signs, detect_near
from backend.vision.ocr import PROJECTIVE_MIN_RADIUS_PX, confirmation_needed, other_eye_objects, read_detections, \
    read_details, reported_margin, second_look, sign_homography, wholly_visible, worth_a_second_look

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
COARSE_RADIUS_PX = 12.0  # signs larger than 2× this are first searched at reduced resolution
CENTRE_SIGMA_PX = 0.30          # σ of the sign centre (u, v), px (`sign_centre`)
CENTRE_EXCESS_GAIN = 0.7        # … grown by this share of how far the fits disagree on it (`sign_centre`) …
CENTRE_EXCESS_ALLOWANCE_PX = 0.5  # … beyond a clean sign's own noise
DISPARITY_SIGMA_FLOOR = 0.035   # σ of a sign's sub-pixel NCC disparity, px
DISPARITY_SIGMA_PER_NCC = 0.5   # … plus this per unit the NCC peak falls short of 1
DISPARITY_SIGMA_PER_PX = 0.0025 # … plus this per px of radius beyond DISPARITY_CLOSE_RADIUS_PX
DISPARITY_CLOSE_RADIUS_PX = 30.0
MIN_DEPTH_M = 0.40    # nearest range searched (a 0.3 m sign nearer than this fills the frame)
# A sign the right image shows cut by its left border (`cut_sign_disparity`): the right half of its
# window must keep this share of the disk, and the wider window stops this far inside the border.
PART_WINDOW_MIN_SHARE = 0.4
PART_WINDOW_GUARD_PX = 2
# Its disparity's σ, px: √(floor² + (k·(r − r₀)²)²). Measured (seeds 21–22, 300 signs 0.45–2.5 m
# with 26–100 % of the disk in the right image, yaw ±57°, pitch ±17°, half of them harsh): rms
# 0.10 px at radius < 40 px, 0.11 at 40–70, 0.39 at 70–100, 1.3 at 100–140 (the two views of a sign
# this near differ in foreshortening, as for `centre_disparity`).
PART_SIGMA_FLOOR_PX = 0.10
PART_SIGMA_RADIUS_PX = 40.0
PART_SIGMA_PER_PX2 = 1.7e-4
# A close sign whose NCC match fails (its two views differ in foreshortening: at 0.55 m turned 60°
# the disparity changes by ±20 px across it) takes its disparity from where the right image's
# detector finds it: the difference of the two centres, both the image of the sign's centre
# (`centre_disparity`). Measured (seeds 4101–4102, 0.45–1.5 m, turned ≤ 65°, nominal light): on the
# 70 signs the NCC lost, rms 0.4 px, none beyond 1.4 px; a right view cut by the image's border is
# off by up to 23 px, and is not used.
CENTRE_DISPARITY_MIN_RADIUS_PX = 30.0
CENTRE_DISPARITY_SIGMA_PX = 0.6
CENTRE_DISPARITY_ROW_PX = 2.0      # how far apart the two centres' rows may be (rectified: the same row) …
CENTRE_DISPARITY_ROW_PER_PX = 0.02  # … plus this per px of radius
SECOND_LOOK_SEARCH_PX = 2.0      # how far from where its disparity puts it the sign may be found in the right image
SECOND_LOOK_SEARCH_PER_PX = 0.1  # … plus this per px of radius (the centres' fit noise grows with the sign)


@dataclass
class SignObservation:
    """One sign seen by the stereo camera. position/cov are None when no disparity could be measured.

    `center_px` is in the left image as given (DESIGN.md): the raw image, mapped back from the
    rectified one the sign was found in, unless `locate(rectified=True)` was handed rectified
    images. `center_rectified_px` is where it is in the rectified left image."""
    number: int | None
    center_px: tuple[float, float]
    radius_px: float
    score: float
    position: np.ndarray | None
    cov: np.ndarray | None
    disparity: float | None
    read_margin: float = 0.0
    ncc: float = 0.0
    center_rectified_px: tuple[float, float] | None = None
    read_eye: str | None = None   # "left", or "right" when only the second look read it; None: not read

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
    window = _sign_window(left_grey.shape, det)
    if window is None:
        return None, 0.0
    x0, x1, y0, y1, mask = window
    return _match_along_row(left_grey, right_grey, x0, x1, y0, y1, mask, max_disparity, det.radius_px)


def _sign_window(shape, det: Detection):
    """(x0, x1, y0, y1, mask) of the left window matched for a sign: a square of its size about its
    centre (clipped symmetrically by the image's border), masked to its disk; None when too small."""
    h, w = shape
    u, v = det.center_px
    r = math.ceil(det.radius_px) + 1
    x0, x1 = int(round(u)) - r, int(round(u)) + r + 1
    y0, y1 = int(round(v)) - r, int(round(v)) + r + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        # clip symmetrically about the centre so the window stays centred on it
        m = min(int(round(u)), w - 1 - int(round(u)), int(round(v)), h - 1 - int(round(v)), r)
        if m < 4:
            return None
        x0, x1, y0, y1 = int(round(u)) - m, int(round(u)) + m + 1, int(round(v)) - m, int(round(v)) + m + 1
    # |S⁻¹·(x − c)|² ≤ 1 inside the sign's disk; S = R·diag(a, b)·Rᵀ, so S⁻ᵀS⁻¹ = R·diag(1/a², 1/b²)·Rᵀ
    ct, st = math.cos(det.angle), math.sin(det.angle)
    ia, ib = 1.0 / det.axes_px[0] ** 2, 1.0 / det.axes_px[1] ** 2
    q00, q01, q11 = ct * ct * ia + st * st * ib, ct * st * (ia - ib), st * st * ia + ct * ct * ib
    dx = (np.arange(x0, x1) - u)[None, :]
    dy = (np.arange(y0, y1) - v)[:, None]
    mask = (q00 * dx * dx + 2.0 * q01 * dx * dy + q11 * dy * dy <= 1.0).astype(np.uint8)
    if np.count_nonzero(mask) < 20:
        return None
    return x0, x1, y0, y1, mask


def cut_sign_disparity(left_grey: np.ndarray, right_grey: np.ndarray, det: Detection, max_disparity: float):
    """(disparity px, peak NCC) of a sign the right image shows cut by its left border, or
    (None, peak). A near sign by the left image's left edge lies `disparity` px further left in
    the right image, so the whole window (`sign_disparity`) cannot be matched at its disparity.

    The window's part right of the sign's centre is matched over the disparities only it can reach
    (those beyond the whole window's range; one the whole window could have seen and did not is
    refused). That match is the disparity at the part's centroid: on the sign's plane d ∝ 1/Z, the
    third coordinate of the inverse of the sign's homography (`left_to_right_warps`), which carries
    it to the centre. Then every column the right image shows is matched again (more of the sign,
    a centroid nearer the centre), kept when it agrees within 2 px. Measured: `PART_SIGMA_*`."""
    window = _sign_window(left_grey.shape, det)
    if window is None:
        return None, 0.0
    x0, x1, y0, y1, mask = window
    if x0 >= max_disparity:
        return None, 0.0   # the whole window covered every disparity searched
    u, v = det.center_px
    xs = int(round(u))
    part = mask[:, xs - x0:]
    if np.count_nonzero(part) < max(20, PART_WINDOW_MIN_SHARE * np.count_nonzero(mask)):
        return None, 0.0
    d_part, peak = _match_along_row(left_grey, right_grey, xs, x1, y0, y1, part, max_disparity, 0.5 * det.radius_px)
    if d_part is None or d_part < x0 - 1:
        return None, peak
    H = sign_homography(det.center_px, det.shape_matrix(), getattr(det, "ellipse_center_px", None))
    h3 = np.linalg.inv(H)[2]
    at_centre = float(h3 @ (u, v, 1.0))

    def carried(d, x_first, part_mask):
        ys, xs_ = np.nonzero(part_mask)
        at_centroid = float(h3 @ (x_first + float(xs_.mean()), y0 + float(ys.mean()), 1.0))
        return None if at_centroid <= 0.0 or at_centre <= 0.0 else d * at_centre / at_centroid

    d0 = carried(d_part, xs, part)
    if d0 is None:
        return None, peak
    xw = int(math.ceil(d0)) + PART_WINDOW_GUARD_PX
    if x0 < xw < xs:
        wider = mask[:, xw - x0:]
        d_w, p_w = _match_along_row(left_grey, right_grey, xw, x1, y0, y1, wider, max_disparity, det.radius_px)
        d_w0 = carried(d_w, xw, wider) if d_w is not None else None
        if d_w0 is not None and abs(d_w0 - d0) <= 2.0:
            return d_w0, p_w
    return d0, peak


def cut_sign_sigma(radius_px: float) -> float:
    """σ of `cut_sign_disparity`, px (`PART_SIGMA_*`)."""
    grow = PART_SIGMA_PER_PX2 * max(radius_px - PART_SIGMA_RADIUS_PX, 0.0) ** 2
    return float(math.hypot(PART_SIGMA_FLOOR_PX, grow))


def _match_along_row(left_grey, right_grey, x0, x1, y0, y1, mask, max_disparity: float, radius_px: float):
    """(disparity, peak NCC) of the left window [y0:y1, x0:x1] (masked) along the same rows of the
    right image, over disparities 0 … min(max_disparity, x0) (the window wholly in the right
    image), sub-pixel by a parabola; (None, peak) when the peak is weak or at the range's end."""
    templ = left_grey[y0:y1, x0:x1]
    dmax = int(min(math.ceil(max_disparity), x0))
    strip = right_grey[y0:y1, x0 - dmax:x1]
    if strip.shape[1] < templ.shape[1] + 2:
        return None, 0.0
    tw = templ.shape[1]
    n_off = strip.shape[1] - tw + 1
    f = int(radius_px // COARSE_RADIUS_PX)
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
    from three plain correlations. With t the template minus its masked mean (0 off the mask),
    NCC(k) = Σ W_k·t / sqrt((Σ_m W_k² − (Σ_m W_k)²/n) · Σ t²).

    The three correlations come from two matrix products without ever copying the sliding windows:
    with C[j, x] = Σ_i t[i, j]·S[i, x] (template column j against strip column x), Σ W_k·t =
    Σ_j C[j, k + j], a sum along C's diagonals (likewise with the mask for Σ_m W_k and Σ_m W_k²).
    In float64, as the variance is a difference of sums."""
    m = mask.astype(np.float32)
    n = float(np.count_nonzero(mask))
    templ = templ.astype(np.float32)
    t = (templ - float((templ * m).sum()) / n) * m
    st2 = float((t * t).sum())
    S = strip.astype(np.float32)
    S = S - float(S.mean())  # smaller magnitudes: the variance below is a difference of sums
    h, L = S.shape
    w = t.shape[1]
    n_off = L - w + 1
    S = S.astype(np.float64)
    if 2 * n_off < w:
        # Few offsets (the fine pass around a coarse peak): only the band x ∈ [j, j + n_off) of C is
        # needed, one small product per template column over a view of the strip (no copy).
        A = np.empty((w, 2, h))
        A[:, 0] = t.T
        A[:, 1] = m.T
        Sw = sliding_window_view(S, n_off, axis=1).transpose(1, 0, 2)   # Sw[j, i, k] = S[i, j + k]
        num, s1 = np.matmul(A, Sw).sum(axis=0)
        s2 = np.matmul(A[:, 1:], sliding_window_view(S * S, n_off, axis=1).transpose(1, 0, 2)).sum(axis=0)[0]
    else:
        A = np.empty((2 * w, h))
        A[:w] = t.T
        A[w:] = m.T
        C1 = A @ S            # rows < w: t's columns against S's; rows ≥ w: the mask's
        C2 = A[w:] @ (S * S)
        num, s1, s2 = _diagonal_sums(C1[:w], n_off), _diagonal_sums(C1[w:], n_off), _diagonal_sums(C2, n_off)
    var = s2 - s1 * s1 / n
    ok = var > 1e-6 * max(float(var.max()), 1e-6)
    return np.where(ok, num / np.sqrt(np.maximum(var, 1e-12) * max(st2, 1e-12)), -1.0)


def _diagonal_sums(C: np.ndarray, n_off: int) -> np.ndarray:
    """Σ_j C[j, k + j] for k = 0 … n_off − 1 (C of shape (w, n_off + w − 1)), as a strided view."""
    w = C.shape[0]
    return as_strided(C, shape=(n_off, w), strides=(C.strides[1], C.strides[0] + C.strides[1]),
                      writeable=False).sum(axis=1)


def perspective_centres(det: Detection, fx: float, fy: float, cx: float, cy: float) -> list[np.ndarray]:
    """The two images (u, v) the centre of a circle can have whose image is the sign's outer
    ellipse, seen by a camera of focal lengths fx, fy and principal point (cx, cy).

    The ellipse and the camera fix the circle's plane up to a two-fold ambiguity (the circle's
    cone: Q = Kᵀ·C·K with eigenvalues λ1 ≥ λ2 > 0 > λ3 and eigenvectors V; the centre's ray is
    V·(±√(λ3(λ2 − λ1) / (λ1(λ1 − λ3))), 0, √(λ1(λ2 − λ3) / (λ3(λ3 − λ1))))), and so its centre's image
    up to the same two choices; which one, only the inner edge tells (`detect.concentric_centre`).
    Exact to 10⁻¹¹ px on projected circles (tests/vision/test_vision_rim_occluder.py)."""
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    Q = K.T @ conic_matrix(det.ellipse_center_px, det.axes_px[0], det.axes_px[1], det.angle) @ K
    w, V = np.linalg.eigh(Q)          # ascending
    if w[1] < 0.0:                    # two negative, one positive: the same cone, negated
        w, V = -w[::-1], V[:, ::-1]
    l1, l2, l3 = float(w[2]), float(w[1]), float(w[0])
    if not (l1 >= l2 > 0.0 > l3):
        return [np.asarray(det.ellipse_center_px, float)]
    x = math.sqrt(max(l3 * (l2 - l1) / (l1 * (l1 - l3)), 0.0))
    z = math.sqrt(l1 * (l2 - l3) / (l3 * (l3 - l1)))
    rays = K @ (V[:, 2:3] * np.array([[x, -x]]) + V[:, 0:1] * z)   # the two rays, one per column
    return [rays[:2, 0] / rays[2, 0], rays[:2, 1] / rays[2, 1]]


def sign_centre(det: Detection, fx: float, fy: float, cx: float, cy: float) -> tuple[tuple[float, float], float]:
    """(the image (u, v) of a sign's centre, its σ in px) for the back-projection.

    The detector's centre comes from the outer and inner ellipses together (`detect.
    concentric_centre`), which amplifies a fault of either fit about 2.4 times: a stick across the
    rim straightens a stretch of the outer edge by a pixel, and the centre moved 2–3 px while its σ
    said 0.35. With the camera known, the outer ellipse alone puts the centre at one of two points
    (`perspective_centres`; the perspective offset is a second-order quantity, barely moved by such
    a fault), and the detector's centre tells which: the nearer is taken. How far the detector's
    centre lies from it beyond a clean sign's own noise (CENTRE_EXCESS_ALLOWANCE_PX) says the fits
    disagree, and CENTRE_EXCESS_GAIN of it is added to the σ. A sign whose centre the detector took
    from its ellipse alone (no usable inner edge) keeps it, with the σ grown by the larger of the
    two perspective offsets it ignored.

    Measured (seeds 1–2 of a sweep, 1,770 signs 0.45–5 m, turned ≤ 65°, pitched ≤ 26°, a third of
    them with a 2–6 px stick across the rim, 30 % harsh), centre error median / p90, px:
    clean 0.38 / 0.77 → 0.27 / 0.61, with a stick 0.47 / 1.07 → 0.28 / 0.74 (0.44 / 1.98 → 0.25 / 0.65
    within 1 m). Beyond χ²₂'s 99.9 % point (σ 0.35 before, CENTRE_SIGMA_PX now): clean 1.1 % →
    0.7 %, with a stick 6.1 % → 0.8 %. On `bench/vision.py --stereo-noise`'s seeds 3000–3001 the
    centre's rms error is 0.20–0.39 px by size (0.31–0.38 before), hence CENTRE_SIGMA_PX 0.30. In 3-D
    (tests' stick scenes, seeds 1, 7, 13, 100 each), positions beyond χ²₃'s 99 % point went from 9 %,
    10 %, 9 % to 5 %, 2 %, 2 % with a stick, and stay ≤ 2 % without."""
    (u, v), (eu, ev) = det.center_px, det.ellipse_center_px
    candidates = perspective_centres(det, fx, fy, cx, cy)
    distances = [math.hypot(u - float(c[0]), v - float(c[1])) for c in candidates]
    if abs(u - eu) <= 1e-9 and abs(v - ev) <= 1e-9:
        excess, out = max(distances), (u, v)
    else:
        k = distances.index(min(distances))
        excess, out = distances[k], candidates[k]
    sigma = math.hypot(CENTRE_SIGMA_PX, CENTRE_EXCESS_GAIN * max(excess - CENTRE_EXCESS_ALLOWANCE_PX, 0.0))
    return (float(out[0]), float(out[1])), sigma


def measurement_sigmas(radius_px: float, ncc_peak: float) -> tuple[float, float]:
    """(σ of the sign centre's pixel coordinates, σ of its disparity), px, for the covariance.

    Measured on rendered signs with known truth (`bench/vision.py --stereo-noise`, seeds
    3000–3001, 0.6–5 m, ±57°, gain/gamma/blur ≤ 1 px/noise ≤ 5/JPEG 60–95): the centre's error is
    ≈ 0.2–0.4 px rms at every size (`sign_centre`; the ellipse fit averages over the whole edge); the sign's
    disparity error ≈ 0.036 px rms up to 50 px radius, growing for close signs whose two views
    differ in foreshortening (≈ 0.12 px robust σ at 50–200 px), which also lowers the NCC peak.
    """
    sigma_px = CENTRE_SIGMA_PX
    sigma_d = float(np.sqrt(DISPARITY_SIGMA_FLOOR ** 2 + (DISPARITY_SIGMA_PER_NCC * (1.0 - ncc_peak)) ** 2
                            + (DISPARITY_SIGMA_PER_PX * max(radius_px - DISPARITY_CLOSE_RADIUS_PX, 0.0)) ** 2))
    return sigma_px, sigma_d


def locate(left_bgr: np.ndarray, right_bgr: np.ndarray, calib: StereoCalibration, numbers=None,
           rectified: bool = False, second_eye: bool = True) -> list[SignObservation]:
    """Signs in a raw (or, with `rectified`, already rectified) stereo pair, in the left camera frame.

    The position is in the raw left camera's optical frame (x right, y down, z forward), metres; its
    covariance is the first-order propagation of the centre's pixel noise and the disparity noise.
    With `second_eye`, a sign the left image could not read is read in the right image too
    (`ocr.second_look`).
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
    rg = _grey_rows(right_bgr, dets)
    read_detections(left_bgr, dets, numbers, grey=lg)
    fx, fy, cx, cy, b = calib.fx, calib.fy, calib.cx, calib.cy, calib.baseline
    max_disp = fx * b / MIN_DEPTH_M
    R1t = calib.R1.T  # rectified-left → raw-left frame
    refined = [sign_centre(d, fx, fy, cx, cy) for d in dets]   # (centre, its σ) from the outer ellipse and the camera
    centres = [c for c, _s in refined] if rectified else _rectified_to_raw_left(calib, [c for c, _s in refined])
    out = []
    matches = [sign_disparity(lg, rg, det, max_disp) for det in dets]
    by_centre = [False] * len(dets)
    cut = [False] * len(dets)
    for i, (det, (disp, peak)) in enumerate(zip(dets, matches)):
        if disp is None and det.radius_px >= CENTRE_DISPARITY_MIN_RADIUS_PX:
            d_centre = centre_disparity(right_bgr, det, max_disp)
            if d_centre is not None:
                matches[i], by_centre[i] = (d_centre, peak), True
        if matches[i][0] is None:
            d_cut, peak_cut = cut_sign_disparity(lg, rg, det, max_disp)
            if d_cut is not None:
                matches[i], cut[i] = (d_cut, peak_cut), True
    matches = one_sign_per_right_image(dets, matches)
    for det, centre, ((u_c, v_c), sigma_c), (disp, peak), from_centres, from_cut in zip(dets, centres, refined, matches,
                                                                                           by_centre, cut):
        number, score, margin = det.number, det.read_score, det.read_margin
        objected = (number is not None and second_eye and disp is not None
                    and right_eye_objects(right_bgr, det, disp, fx, confirmation_needed(det.read)) is not None)
        if objected:
            number = None   # the eyes disagree: glare or something in front of one eye (ocr.other_eye_objects)
        eye = None if number is None else "left"
        if number is None and not objected and second_eye and disp is not None and det.read is not None \
                and worth_a_second_look(det.read):
            right = read_in_right(right_bgr, det, disp, numbers)
            number = second_look(det.read, right)
            if number is not None and det.read.whole_margin < confirmation_needed(right):
                number = None   # a marginal reading of the right eye that the left did not lean to
            if number is not None:
                score, margin, eye = right.whole_score, reported_margin(right, number), "right"
        pos = cov = None
        if disp is not None and disp > 0.5:
            sigma_px, sigma_d = measurement_sigmas(det.radius_px, peak)
            sigma_px = max(sigma_px, sigma_c)
            if from_centres:
                sigma_d = CENTRE_DISPARITY_SIGMA_PX
            elif from_cut:
                sigma_d = max(sigma_d, cut_sign_sigma(det.radius_px))
            p, C = backproject(u_c, v_c, disp, fx, fy, cx, cy, b,
                               sigma_px=sigma_px, sigma_disparity=sigma_d)
            pos = R1t @ np.asarray(p, float)
            cov = R1t @ np.asarray(C, float) @ R1t.T
        out.append(SignObservation(number=number, center_px=centre, radius_px=det.radius_px,
                                   score=score, position=pos, cov=cov, disparity=disp,
                                   read_margin=margin, ncc=peak, center_rectified_px=(u_c, v_c), read_eye=eye))
    return out


def one_sign_per_right_image(dets, matches):
    """The (disparity, NCC peak) of each left detection, with the disparity dropped (None) where
    another left sign's match lands on the same place of the right image.

    A sign hidden in the right eye (a post, a nearer sign in front) matches whatever looks most
    like it along its row, and that can be another sign: 311 matched the 511 beside it, giving
    0.7 m for a sign 3.5 m away, and the right eye's look then read the 511 there for it. One image
    region is the image of one sign, but which of the two it is cannot be told from the fit: a 118
    fitted its neighbour 218's image better (NCC 0.979) than the 218 itself did (0.973). So neither
    keeps a depth from it, nor a reading by the right eye, in that frame.
    """
    out = list(matches)
    for i, (di, pi) in enumerate(matches):
        if di is None:
            continue
        ui, vi = dets[i].center_px
        for j, (dj, _pj) in enumerate(matches):
            if j == i or dj is None:
                continue
            uj, vj = dets[j].center_px
            if math.hypot((ui - di) - (uj - dj), vi - vj) < 0.5 * min(dets[i].radius_px, dets[j].radius_px):
                out[i] = (None, pi)
                break
    return out


def centre_disparity(right_bgr: np.ndarray, det: Detection, max_disparity: float) -> float | None:
    """The disparity of a sign (left rectified image) from where the right image's detector finds
    it along the same row, within `max_disparity`: the left centre's column minus the right one's.
    None unless exactly one sign of about its size is found there, wholly visible (a view cut by
    the border has its centre fitted to part of the ring)."""
    u, v = det.center_px
    r = det.radius_px
    rows = CENTRE_DISPARITY_ROW_PX + CENTRE_DISPARITY_ROW_PER_PX * r
    found = [f for f in detect_near(right_bgr, (u - max_disparity / 2.0, v), r, max_disparity / 2.0 + rows)
             if abs(f.center_px[1] - v) <= rows and 0.0 < u - f.center_px[0] <= max_disparity]
    if len(found) != 1 or not wholly_visible(found[0]):
        return None   # none, or two signs alike on the row: which is this one cannot be told
    return float(u - found[0].center_px[0])


def read_in_right(right_bgr: np.ndarray, det: Detection, disparity: float, numbers):
    """ocr.ReadDetails of the sign `det` (left rectified image) in the right rectified image, where
    `disparity` puts it, or None when it is not found there wholly visible at about its size."""
    u, v = det.center_px
    search = SECOND_LOOK_SEARCH_PX + SECOND_LOOK_SEARCH_PER_PX * det.radius_px
    found = [d for d in detect_near(right_bgr, (u - disparity, v), det.radius_px, search) if wholly_visible(d)]
    if not found:
        return None
    d = min(found, key=lambda f: math.hypot(f.center_px[0] - (u - disparity), f.center_px[1] - v))
    grey, (x0, y0) = _grey_crop(right_bgr, d.center_px, d.radius_px)
    at = lambda p: (p[0] - x0, p[1] - y0)
    return read_details(grey, at(d.center_px), d.shape_matrix(), d.radius_px, numbers, at(d.ellipse_center_px))


def right_eye_objects(right_bgr: np.ndarray, det: Detection, disparity: float, fx: float,
                      confirm: float = 0.0) -> int | None:
    """The number the right eye's view of a sign the left eye read fits better than the left's
    reading (or, with `confirm`, not worse by that relative margin: `ocr.other_eye_objects`), or
    None. A sign not wholly inside the right image, where its disparity puts it, is not judged."""
    if det.read is None or det.number is None:
        return None
    u, v = det.center_px
    h, w = right_bgr.shape[:2]
    r = det.radius_px
    if u - disparity - r < 0 or u - disparity + r > w - 1 or v - r < 0 or v + r > h - 1:
        return None
    grey, (x0, y0) = _grey_crop(right_bgr, (u - disparity, v), r)
    crop = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    warps = [crop @ W for W in left_to_right_warps(det, disparity, fx)]
    return other_eye_objects(grey, det.center_px, det.shape_matrix(), det.read,
                             getattr(det, "ellipse_center_px", None), warps, confirm)


def left_to_right_warps(det: Detection, disparity: float, fx: float) -> list[np.ndarray]:
    """Hypotheses of the map from left to right rectified pixels over a sign's plane (3×3):
    x_r = x − d(x, y), where d is `disparity` at the sign's centre and changes across a turned sign.

    A sign large enough to be read through its projective view (`ocr.sign_homography`, which knows
    which side of the sign is nearer) has one exact map: the homography's third coordinate is the
    depth, so d = d₀·w(centre)/w(x), i.e. H_right = H − d₀·H₂₂·e_x·e₃ᵀ. Affine ones otherwise: a sign
    turned by θ has its depth change along the ellipse's minor axis m, and d = f·b/Z by
    (d/f)·tan θ per pixel along m (0.15 at 1 m and 52°: 7 px across a 49 px sign); whether it
    nears or recedes along m the ellipse cannot tell, so both signs (one for a facing sign)."""
    S = det.shape_matrix()
    # S's eigenvalues (semi-axes a ≥ b) and the minor axis' direction, in closed form (2×2 symmetric)
    s00, s01, s11 = float(S[0, 0]), float(S[0, 1]), float(S[1, 1])
    mean, half = 0.5 * (s00 + s11), math.hypot(0.5 * (s00 - s11), s01)
    a, b = mean + half, max(mean - half, 1e-6)
    phi = 0.5 * math.atan2(2.0 * s01, s00 - s11) + 0.5 * math.pi   # the minor axis' angle
    minor = (math.cos(phi), math.sin(phi))
    slope = (disparity / fx) * math.sqrt(max(a * a / (b * b) - 1.0, 0.0))
    cx, cy = det.center_px
    ec = getattr(det, "ellipse_center_px", None)
    if ec is not None and det.radius_px >= PROJECTIVE_MIN_RADIUS_PX:
        H = sign_homography(det.center_px, S, ec)
        W = np.eye(3)
        W[0] -= disparity * np.linalg.inv(H / H[2, 2])[2]
        return [W]
    out = []
    # one hypothesis when the gradient moves the sign's edge by under a third of a pixel
    for sign in ((1.0, -1.0) if slope * det.radius_px > 0.3 else (0.0,)):
        gx, gy = sign * slope * minor[0], sign * slope * minor[1]
        out.append(np.array([[1.0 - gx, -gy, gx * cx + gy * cy - disparity], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    return out


def _grey_crop(image_bgr: np.ndarray, centre, radius_px: float):
    """(float32 grey crop around a sign, the crop's top-left corner in the image): the reader needs
    the white disk and a margin, not the whole image."""
    h, w = image_bgr.shape[:2]
    half = int(math.ceil(1.2 * radius_px)) + 3
    x0, y0 = max(int(centre[0]) - half, 0), max(int(centre[1]) - half, 0)
    x1, y1 = min(int(centre[0]) + half + 1, w), min(int(centre[1]) + half + 1, h)
    grey = cv2.cvtColor(image_bgr[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY).astype(np.float32)
    return grey, (x0, y0)


def _grey_rows(image_bgr: np.ndarray, dets) -> np.ndarray:
    """The grey image, converted only in the rows `sign_disparity` reads for these detections (the
    right image is only ever searched along the signs' rows); other rows are 0."""
    h = image_bgr.shape[0]
    lo, hi = h, 0
    for d in dets:
        r = int(np.ceil(d.radius_px)) + 1
        v = int(round(d.center_px[1]))
        lo, hi = min(lo, v - r), max(hi, v + r + 1)
    lo, hi = max(lo, 0), min(hi, h)
    grey = np.zeros(image_bgr.shape[:2], np.uint8)
    if hi > lo:
        grey[lo:hi] = cv2.cvtColor(image_bgr[lo:hi], cv2.COLOR_BGR2GRAY)
    return grey


def _rectified_to_raw_left(calib: StereoCalibration, centres) -> list[tuple[float, float]]:
    """Rectified-left pixels → raw-left pixels: the ray through each (rectified intrinsics),
    rotated back by R1ᵀ, projected with the raw camera's K1 and distortion D1."""
    uv = np.asarray(centres, float).reshape(-1, 2)
    rays = np.column_stack([(uv[:, 0] - calib.cx) / calib.fx, (uv[:, 1] - calib.cy) / calib.fy, np.ones(len(uv))])
    rays = rays @ calib.R1     # (R1ᵀ · ray)ᵀ for each row
    raw, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), calib.K1, calib.D1)
    return [(float(u), float(v)) for u, v in raw.reshape(-1, 2)]
