"""FROZEN reference copy of the functions of backend/vision/detect.py that its speed work changed
(issue 3, DETECT), as they were at commit c8d51ba. Do not edit: tests/vision/test_detect_equivalence.py
checks that the optimised detector finds exactly what this copy finds (centre, axes, angle, occlusion,
coverage, inner ratio). What the speed work left alone (the constants, `Detection`, the multi-scale
pass, the image checks, medians, coverage, hull distance, duplicate suppression) is imported, not
copied. Two rules are taken from the current detector on purpose: which concentric-conic centre is
plausible (`_centre_plausible`, changed in 740fa89 to keep a close oblique sign's perspective centre),
how much of the inner edge is seen (`inner_edge_coverage`, changed on 2026-12-15 to count the
edge's points outside the fitting band), and where a closed ring's outer edge is when violet
clutter joins its blob (`mended_candidate`, added on 2026-12-15: the white disk's boundary mends it).
See backend/vision/detect.py for what the algorithm does and why.
"""
from __future__ import annotations


import cv2
import numpy as np

from backend.vision.detect import (HUE_HALF_WIDTH, MAX_RADIUS_PX, MIN_AXIS_RATIO, MIN_RADIUS_PX,  # noqa: F401
                                   MIN_SATURATION, MIN_VALUE,
                                   STRUCTURE_SAMPLES_ACROSS, Detection, _centre_plausible,
                                   _coverage, _ellipse_in_image, _hull_distance, _median, _percentile,
                                   inner_edge_coverage, mended_candidate, HOLE_AREA_RANGE,
                                   _suppress_duplicates, detect_at_scales)
from backend.vision.signs import RING_HUE_OPENCV, RING_INNER_RATIO


def ring_mask(hsv: np.ndarray) -> np.ndarray:
    lo = np.array([RING_HUE_OPENCV - HUE_HALF_WIDTH, MIN_SATURATION, MIN_VALUE], np.uint8)
    hi = np.array([RING_HUE_OPENCV + HUE_HALF_WIDTH, 255, 255], np.uint8)
    return cv2.inRange(hsv, lo, hi)


def _ellipse_params(box) -> tuple[np.ndarray, float, float, float]:
    (cx, cy), (w, h), ang = box
    a, b = w / 2.0, h / 2.0
    theta = np.deg2rad(ang)
    if b > a:
        a, b = b, a
        theta += np.pi / 2
    return np.array([cx, cy]), a, b, float(np.mod(theta + np.pi / 2, np.pi) - np.pi / 2)


def _normalized_radius(pts: np.ndarray, c: np.ndarray, a: float, b: float, theta: float) -> np.ndarray:
    d = pts - c
    ct, st = np.cos(theta), np.sin(theta)
    x = d[:, 0] * ct + d[:, 1] * st
    y = -d[:, 0] * st + d[:, 1] * ct
    return np.sqrt((x / a) ** 2 + (y / b) ** 2)


def _param_angles(pts, c, a, b, theta) -> np.ndarray:
    d = pts - c
    ct, st = np.cos(theta), np.sin(theta)
    x = d[:, 0] * ct + d[:, 1] * st
    y = -d[:, 0] * st + d[:, 1] * ct
    return np.arctan2(y / b, x / a)


def _fit_robust(pts: np.ndarray, tol_px: float):
    """fitEllipse, then refit on the points within tol of the first fit (drops stray hull points)."""
    if pts.shape[0] < 6:
        return None
    box = cv2.fitEllipse(pts.astype(np.float32))
    c, a, b, th = _ellipse_params(box)
    if not np.all(np.isfinite([c[0], c[1], a, b, th])) or b <= 0.5:
        return None
    for _ in range(2):
        rho = _normalized_radius(pts, c, a, b, th)
        inl = np.abs(rho - 1.0) * b <= tol_px
        if inl.sum() < 6 or inl.all():
            break
        box = cv2.fitEllipse(pts[inl].astype(np.float32))
        c, a, b, th = _ellipse_params(box)
        if not np.all(np.isfinite([c[0], c[1], a, b, th])) or b <= 0.5:
            return None
    return c, a, b, th


def conic_matrix(c, a, b, theta) -> np.ndarray:
    ct, st = np.cos(theta), np.sin(theta)
    Rm = np.array([[ct, -st], [st, ct]])
    Q = Rm @ np.diag([1 / a ** 2, 1 / b ** 2]) @ Rm.T
    c = np.asarray(c, float)
    C = np.empty((3, 3))
    C[:2, :2] = Q
    C[:2, 2] = -Q @ c
    C[2, :2] = -Q @ c
    C[2, 2] = c @ Q @ c - 1.0
    return C


def concentric_centre(outer, inner) -> np.ndarray | None:
    """Image of the common centre of two concentric circles from their image ellipses (see module doc)."""
    Co, Ci = conic_matrix(*outer), conic_matrix(*inner)
    try:
        w, V = np.linalg.eig(np.linalg.solve(Ci, Co))
    except np.linalg.LinAlgError:
        return None
    if np.max(np.abs(w.imag)) > 1e-6 * np.max(np.abs(w)):
        return None
    w = w.real
    V = V.real
    # the isolated eigenvalue: farthest from the other two
    gaps = [min(abs(w[i] - w[j]) for j in range(3) if j != i) for i in range(3)]
    k = int(np.argmax(gaps))
    v = V[:, k]
    if abs(v[2]) < 1e-12:
        return None
    return v[:2] / v[2]


def _detect_at_scale(img: np.ndarray, min_radius_px: float, max_radius_px: float, why) -> list[Detection]:
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    mask = ring_mask(hsv)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return []
    hierarchy = hierarchy[0]
    min_area = 0.5 * np.pi * min_radius_px ** 2 * (1 - RING_INNER_RATIO ** 2) * MIN_AXIS_RATIO
    out: list[Detection] = []
    for i, cnt in enumerate(contours):
        if hierarchy[i][3] != -1:
            continue  # a hole; handled with its parent
        if cnt.shape[0] < 12 or cv2.contourArea(cnt) < min_area:
            continue
        holes = []
        j = hierarchy[i][2]
        while j != -1:
            holes.append(contours[j].reshape(-1, 2))
            j = hierarchy[j][0]
        det = _candidate(hsv, mask, cnt.reshape(-1, 2), holes, min_radius_px, max_radius_px, why)
        if det is None:
            # The ring may have merged with violet clutter around it; its inner edge (a hole of the
            # mask around the white disk) is still intact.
            for hole in holes:
                det = (mended_candidate(hsv, mask, cnt.reshape(-1, 2).astype(np.float64), hole, min_radius_px,
                                        max_radius_px)
                       or _candidate_from_hole(hsv, mask, hole, min_radius_px, max_radius_px, why))
                if det is not None:
                    out.append(det)
        else:
            out.append(det)
    return _suppress_duplicates(out)


def _candidate(hsv, mask, pts, holes, min_r, max_r, why=None) -> Detection | None:
    def reject(reason):
        if why is not None:
            why.append(reason)
        return None

    pts = pts.astype(np.float64)
    hull = cv2.convexHull(pts.astype(np.float32))
    # contour points on the hull boundary: the outer edge, minus occlusion notches and inner arcs
    dist = _hull_distance(hull, pts)
    outer_pts = pts[dist > -1.25]
    fit = _fit_robust(outer_pts, tol_px=1.5)
    if fit is None:
        return reject("no ellipse fit")
    c, a, b, th = fit
    if not (min_r * 0.8 <= a <= max_r) or b / a < MIN_AXIS_RATIO:
        return reject(f"size/axis ratio a={a:.1f} b={b:.1f}")
    rho_o = _normalized_radius(outer_pts, c, a, b, th)
    res = np.abs(rho_o - 1.0) * b
    tol = max(1.5, 0.04 * a)
    inl = res <= tol
    coverage = _coverage(_param_angles(outer_pts[inl], c, a, b, th))
    if inl.mean() < 0.6 or coverage < 0.45:
        return reject(f"fit quality inliers={inl.mean():.2f} coverage={coverage:.2f}")
    if holes:  # the outer edge mended from the ring's inner edge: the current detector's rule
        hole = max(holes, key=cv2.contourArea)
        if HOLE_AREA_RANGE[0] <= cv2.contourArea(hole) / (np.pi * a * b * RING_INNER_RATIO ** 2) <= HOLE_AREA_RANGE[1]:
            mended = mended_candidate(hsv, mask, pts, hole, min_r, max_r, outer=(c, a, b, th))
            if mended is not None:
                return mended

    # Inner edge of the ring: hole contours (closed ring) or the concave part of a C-shaped blob.
    cand = [pts] + holes
    allp = np.vstack(cand)
    rho = _normalized_radius(allp, c, a, b, th)
    band = (rho > RING_INNER_RATIO - 0.13) & (rho < RING_INNER_RATIO + 0.12)
    inner_fit = None
    inner_ratio = None
    inner_cov = 0.0
    if band.sum() >= 10:
        inner_fit = _fit_robust(allp[band], tol_px=max(1.2, 0.04 * a))
        if inner_fit is not None:
            ci, ai, bi, thi = inner_fit
            inner_cov = _coverage(_param_angles(allp[band], ci, ai, bi, thi))
            if inner_cov < 0.4 or np.hypot(*(ci - c)) > 0.25 * b:
                inner_fit = None
            else:
                inner_ratio = float(np.sqrt(ai * bi / (a * b)))
                inner_cov = inner_edge_coverage(allp, inner_fit, a)
    if inner_fit is not None:
        # The mask's edges move inwards/outwards by the same blur bias δ: outer = R − δ, inner = 0.7R + δ.
        lo = (RING_INNER_RATIO * a - 1.5) / (a + 1.5) - 0.06
        hi = (RING_INNER_RATIO * a + 2.5) / max(a - 2.5, 1.0) + 0.06
        if not lo <= inner_ratio <= hi:
            return reject(f"inner ratio {inner_ratio:.3f} not in [{lo:.3f}, {hi:.3f}]")
        scale = (np.sqrt(a * b) + np.sqrt(inner_fit[1] * inner_fit[2])) / (1.0 + RING_INNER_RATIO) / np.sqrt(a * b)
        scale = float(np.clip(scale, 0.9, 1.25))
    else:
        scale = float((np.sqrt(a * b) + 0.5) / np.sqrt(a * b))  # typical blur bias of half a pixel

    fit_q = float(np.clip(1.0 - _median(res) / tol, 0, 1))
    edge = inner_cov if inner_fit is not None else coverage
    return _finish(hsv, mask, (c, a, b, th), inner_fit, inner_ratio, scale, fit_q, coverage, why, edge)


def _candidate_from_hole(hsv, mask, hole, min_r, max_r, why=None) -> Detection | None:
    min_inner = min_r * RING_INNER_RATIO
    if hole.shape[0] < 10 or cv2.contourArea(hole) < 0.8 * np.pi * min_inner ** 2 * MIN_AXIS_RATIO:
        return None
    pts = hole.astype(np.float64)
    fit = _fit_robust(pts, tol_px=1.2)
    if fit is None:
        return None
    ci, ai, bi, thi = fit
    if ai / RING_INNER_RATIO > max_r or bi / ai < MIN_AXIS_RATIO:
        return None
    res = np.abs(_normalized_radius(pts, ci, ai, bi, thi) - 1.0) * bi
    tol = max(1.2, 0.04 * ai)
    inl = res <= tol
    coverage = _coverage(_param_angles(pts[inl], ci, ai, bi, thi))
    if inl.mean() < 0.85 or coverage < 0.8:
        if why is not None:
            why.append(f"hole fit quality inliers={inl.mean():.2f} coverage={coverage:.2f}")
        return None
    # the hole's edge sits about half a pixel outside the true inner edge (blur shrinks the mask)
    k = max(ai - 0.5, 1.0) / ai / RING_INNER_RATIO
    outer = (ci, ai * k, bi * k, thi)
    fit_q = float(np.clip(1.0 - _median(res) / tol, 0, 1))
    return _finish(hsv, mask, outer, None, None, 1.0, fit_q, coverage, why, coverage)


def _finish(hsv, mask, outer, inner_fit, inner_ratio, scale, fit_q, coverage, why, edge_coverage=1.0) -> Detection | None:
    c, a, b, th = outer
    struct = _structure(hsv, mask, c, a, b, th, why)
    if struct is None:
        if why is not None:
            why.append("structure")
        return None
    ring_frac, quality, inside_ring = struct
    centre = c
    if inner_fit is not None:
        cc = concentric_centre((c, a, b, th), inner_fit)
        if cc is not None and np.all(np.isfinite(cc)) and _centre_plausible(cc, (c, a, b, th), mask.shape[1]):
            centre = cc
    score = float(np.clip(0.4 * quality + 0.3 * fit_q + 0.3 * coverage, 0, 1))
    return Detection(center_px=(float(centre[0]), float(centre[1])), ellipse_center_px=(float(c[0]), float(c[1])),
                     edge_coverage=float(edge_coverage),
                     axes_px=(float(a * scale), float(b * scale)), angle=float(th), score=score,
                     inner_ratio=inner_ratio, occluded=float(1.0 - ring_frac), inside_ring=inside_ring,
                     in_image=_ellipse_in_image(c, a, b, th, mask.shape))


def _structure(hsv, mask, c, a, b, th, why=None):
    """Ring-structure checks on pixels sampled from the fitted ellipse; (ring fraction, quality) or None."""
    H, W = mask.shape
    r = int(np.ceil(a)) + 2
    x0, x1 = int(max(0, np.floor(c[0]) - r)), int(min(W, np.ceil(c[0]) + r + 1))
    y0, y1 = int(max(0, np.floor(c[1]) - r)), int(min(H, np.ceil(c[1]) + r + 1))
    if x1 - x0 < 4 or y1 - y0 < 4:
        if why is not None:
            why.append(f"roi ring={locals().get('ring_frac')} white={locals().get('white_frac')} dark={locals().get('dark_frac')}")
        return None
    # A large sign's fractions are measured on every k-th pixel (≥ STRUCTURE_SAMPLES_ACROSS across
    # the sign): the same statistics at a fraction of the cost.
    k = max(1, int(2 * a // STRUCTURE_SAMPLES_ACROSS))
    # the ellipse's own coordinates of the sampled grid, by broadcasting (no point list)
    dx = (np.arange(x0, x1, k, dtype=np.float64) - c[0])[None, :]
    dy = (np.arange(y0, y1, k, dtype=np.float64) - c[1])[:, None]
    ct, st = np.cos(th), np.sin(th)
    ex = (dx * ct + dy * st) / a
    ey = (dy * ct - dx * st) / b
    rho = np.sqrt(ex * ex + ey * ey)
    m = mask[y0:y1:k, x0:x1:k] > 0
    s = hsv[y0:y1:k, x0:x1:k, 1].astype(np.float32)
    v = hsv[y0:y1:k, x0:x1:k, 2].astype(np.float32)

    annulus = (rho > 0.82) & (rho < 0.95)
    if annulus.sum() < 8:
        annulus = (rho > 0.78) & (rho < 0.98)
    if annulus.sum() < 6:
        if why is not None:
            why.append(f"annulus too small ring={locals().get('ring_frac')} white={locals().get('white_frac')} dark={locals().get('dark_frac')}")
        return None
    # ring fraction by angle bins: occlusion removes whole sectors
    bins = 24
    # angles only of the annulus pixels (the ROI's other pixels never need one)
    ang_annulus = np.arctan2(ey[annulus], ex[annulus])
    idx = ((ang_annulus + np.pi) / (2 * np.pi) * bins).astype(int) % bins
    hits = np.bincount(idx, weights=m[annulus].astype(np.float64), minlength=bins)
    counts = np.bincount(idx, minlength=bins)
    ok_bins = counts > 0
    ring_bins = (hits[ok_bins] / counts[ok_bins]) > 0.5
    ring_frac = float(ring_bins.mean()) if ok_bins.any() else 0.0
    if ring_frac < 0.5:
        if why is not None:
            why.append(f"ring fraction ring={locals().get('ring_frac')} white={locals().get('white_frac')} dark={locals().get('dark_frac')}")
        return None

    inside = rho < 0.62
    n_in = int(inside.sum())
    if n_in < 10:
        if why is not None:
            why.append(f"inside too small ring={locals().get('ring_frac')} white={locals().get('white_frac')} dark={locals().get('dark_frac')}")
        return None
    if m[inside].mean() > 0.12:
        if why is not None:
            why.append(f"inside is ring-coloured ring={locals().get('ring_frac')} white={locals().get('white_frac')} dark={locals().get('dark_frac')}")
        return None  # a violet disk, not a ring
    v_in = v[inside]
    s_in = s[inside]
    v_ring = _median(v[annulus & m]) if (annulus & m).any() else 255.0
    v_ref = _percentile(v_in, 90.0)
    if v_ref < 0.55 * v_ring:
        if why is not None:
            why.append(f"inside not bright ring={locals().get('ring_frac')} white={locals().get('white_frac')} dark={locals().get('dark_frac')}")
        return None  # the inside is not the bright white disk
    white = (s_in < 90) & (v_in > 0.65 * v_ref)
    dark = v_in < 0.5 * v_ref
    white_frac = float(white.mean())
    dark_frac = float(dark.mean())
    if white_frac < 0.35 or not 0.02 <= dark_frac <= 0.55:
        if why is not None:
            why.append(f"white/dark fractions ring={locals().get('ring_frac')} white={locals().get('white_frac')} dark={locals().get('dark_frac')}")
        return None
    quality = float(np.clip(ring_frac, 0, 1) * np.clip(white_frac / 0.6, 0, 1))
    return ring_frac, quality, float(m[inside].mean())


def detect(image_bgr: np.ndarray, min_radius_px: float = MIN_RADIUS_PX,
           max_radius_px: float = MAX_RADIUS_PX, why: list | None = None) -> list[Detection]:
    """The frozen single-scale detector run through the current multi-scale pass."""
    return detect_at_scales(_detect_at_scale, image_bgr, min_radius_px, max_radius_px, why)
