"""The fast detector and sign disparity find exactly what the original algorithm found.

The speed work of issue 3 (locate ≤ 10 ms a pair) may only reject non-sign blobs earlier and
compute the same quantities more cheaply. Here the optimised `backend.vision.detect.detect` and
`backend.vision.locate.sign_disparity` are run side by side with frozen copies of the code before
that work (`_detect_reference.py`, `_disparity_reference.py`) on freshly rendered scenes: the
bench's kind of pair, cluttered restaurant backgrounds full of violet and red blobs (partial
rings, violet disks, napkins, stripes), harsh lighting, occluded, overlapping and border-cut
signs, very close and far signs, and a high-resolution frame that needs the coarse passes.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.vision.calibration import StereoCalibration
from backend.vision.detect import detect
from backend.vision.locate import MIN_DEPTH_M, sign_disparity
from backend.vision.signs import RING_HUE_OPENCV
from backend.vision.synth import Conditions, Patch, facing_camera, render_stereo_pair

HERE = Path(__file__).resolve().parent


def _load(name):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up while being built
    spec.loader.exec_module(mod)
    return mod


REF = _load("_detect_reference")
REF_DISP = _load("_disparity_reference")
CALIB = StereoCalibration.ideal()


# ---------------------------------------------------------------- scenes

def _violet_bgr(rng) -> tuple[int, int, int]:
    """A colour inside (mostly) or just outside the ring's segmentation band."""
    h = int(np.clip(rng.normal(RING_HUE_OPENCV, 12), 0, 179))
    s = int(rng.uniform(80, 255))
    v = int(rng.uniform(50, 255))
    return tuple(int(x) for x in cv2.cvtColor(np.uint8([[[h, s, v]]]), cv2.COLOR_HSV2BGR)[0, 0])


def clutter_background(rng, h=384, w=512, blobs=14) -> np.ndarray:
    """Wood/skin/red-cloth blocks plus violet things that are not signs: disks, rings with blank or
    violet centres, C-shapes, ellipses, stripes, napkin polygons, speckle."""
    small = np.zeros((h // 16, w // 16, 3), np.float32)
    hues = rng.choice([10, 20, 170, 5, 60, 100, 140], size=small.shape[:2])
    hsv = np.stack([hues, rng.uniform(40, 230, small.shape[:2]), rng.uniform(40, 230, small.shape[:2])], -1)
    bgr = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)
    img = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_NEAREST).astype(np.uint8)
    for _ in range(blobs):
        col = _violet_bgr(rng)
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        r = int(rng.uniform(4, 90))
        kind = rng.integers(0, 7)
        if kind == 0:
            cv2.circle(img, c, r, col, -1, cv2.LINE_AA)
        elif kind == 1:  # a ring with a white, blank or grey centre
            cv2.circle(img, c, r, col, -1, cv2.LINE_AA)
            inner = tuple(int(x) for x in rng.uniform(120, 255, 3))
            cv2.circle(img, c, int(r * rng.uniform(0.6, 0.85)), inner, -1, cv2.LINE_AA)
        elif kind == 2:  # a C shape
            a0 = rng.uniform(0, 360)
            cv2.ellipse(img, c, (r, r), 0, a0, a0 + rng.uniform(120, 330), col, max(2, r // 4), cv2.LINE_AA)
        elif kind == 3:
            cv2.ellipse(img, c, (r, max(3, int(r * rng.uniform(0.2, 1.0)))), rng.uniform(0, 180), 0, 360, col, -1,
                        cv2.LINE_AA)
        elif kind == 4:  # stripes
            for k in range(int(rng.integers(2, 6))):
                y = c[1] + 7 * k
                cv2.line(img, (c[0], y), (c[0] + r * 2, y + int(rng.integers(-10, 10))), col, 3)
        elif kind == 5:  # a napkin polygon
            pts = (np.array(c) + rng.uniform(-r, r, (int(rng.integers(3, 8)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], col)
        else:  # speckle
            for _k in range(40):
                p = (c[0] + int(rng.normal(0, r)), c[1] + int(rng.normal(0, r)))
                cv2.circle(img, p, int(rng.integers(1, 5)), col, -1)
    img = img.astype(np.float32) + rng.normal(0, 6, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def _conditions(rng, hard: bool) -> Conditions:
    if hard:
        return Conditions(gain=rng.uniform(0.5, 1.5), gamma=rng.uniform(0.6, 1.6),
                          white_balance=tuple(rng.uniform(0.8, 1.2, 3)), gradient=rng.uniform(0, 0.4),
                          gradient_angle=rng.uniform(0, 2 * np.pi), blur_sigma=rng.uniform(0.5, 1.5),
                          noise_sigma=rng.uniform(2, 6), jpeg_quality=int(rng.integers(50, 80)),
                          right_gain=rng.uniform(0.9, 1.1))
    return Conditions(gain=rng.uniform(0.7, 1.3), blur_sigma=rng.uniform(0, 0.7), noise_sigma=rng.uniform(0, 3),
                      jpeg_quality=int(rng.integers(75, 95)))


def scene(rng, kind: str, calib: StereoCalibration = CALIB):
    """One stereo pair of `kind`: 'bench' (the bench's pairs), 'clutter', 'hard', 'crowded'
    (overlapping, occluded and border-cut signs), 'close' (radius 60-200 px) or 'far'."""
    W, H = calib.image_width, calib.image_height
    signs, extra = [], []
    if kind == "bench":
        for _ in range(int(rng.integers(1, 4))):
            z = rng.uniform(0.8, 4.0)
            p = [rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.2, 0.2) * z, z]
            signs.append((int(rng.integers(1, 60)), facing_camera(p, yaw=rng.uniform(-0.8, 0.8), aim=True), 0.3))
        return render_stereo_pair(calib, signs, rng=rng, conditions=dict(noise_sigma=2, jpeg_quality=90))
    zr = {"close": (0.35, 1.0), "far": (3.5, 8.0)}.get(kind, (0.6, 5.0))
    n = int(rng.integers(1, 5 if kind == "crowded" else 4))
    for _ in range(n):
        z = rng.uniform(*zr)
        spread = 0.55 if kind == "crowded" else 0.4  # crowded: some signs cut by the image border
        p = [rng.uniform(-spread, spread) * z * W / 512, rng.uniform(-spread, spread) * z * H / 512, z]
        yaw = rng.uniform(-1.1, 1.1) + (np.pi if rng.random() < 0.3 else 0.0)
        signs.append((int(rng.integers(1, 1000)), facing_camera(p, yaw=yaw, roll=rng.uniform(-0.5, 0.5), aim=True),
                      0.3))
    if kind == "crowded":
        for _ in range(int(rng.integers(1, 4))):  # posts, hands, glasses in front
            z = rng.uniform(0.4, 2.0)
            p = [rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.2, 0.2) * z, z]
            col = tuple(int(x) for x in rng.uniform(0, 255, 3))
            extra.append(Patch(np.full((40, 10, 3), col, np.uint8), facing_camera(p), rng.uniform(0.01, 0.08), 0.5))
    bg = clutter_background(rng, H, W) if kind != "far" or rng.random() < 0.5 else None
    cond = _conditions(rng, hard=kind in ("hard", "crowded"))
    return render_stereo_pair(calib, signs, background=bg, rng=rng, conditions=cond, extra_patches=extra)


KINDS = ("bench", "clutter", "hard", "crowded", "close", "far")

# ---------------------------------------------------------------- comparison

FIELDS = ("center_px", "ellipse_center_px", "axes_px", "angle", "score", "inner_ratio", "occluded",
          "inside_ring", "in_image", "edge_coverage")


def _as_row(d) -> list[float]:
    row = []
    for f in FIELDS:
        v = getattr(d, f)
        if v is None:
            row.append(np.nan)
        elif isinstance(v, tuple):
            row.extend(float(x) for x in v)
        else:
            row.append(float(v))
    return row


def assert_same_detections(new, ref, where=""):
    assert len(new) == len(ref), f"{where}: {len(new)} detections, the original found {len(ref)}"
    if not ref:
        return
    a = np.array([_as_row(d) for d in new])
    b = np.array([_as_row(d) for d in ref])
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, equal_nan=True, err_msg=where)


@pytest.mark.parametrize("kind", KINDS)
def test_detections_are_those_of_the_original_algorithm(kind):
    rng = np.random.default_rng(61000 + KINDS.index(kind))
    found = 0
    for i in range(4):
        left, right = scene(rng, kind)
        for img, eye in ((left, "left"), (right, "right")):
            ref = REF.detect(img)
            assert_same_detections(detect(img), ref, f"{kind} scene {i} {eye}")
            found += len(ref)
    assert found >= 4  # the scenes do contain signs (the comparison is not vacuous)


def test_high_resolution_frames_need_the_coarse_passes_and_match():
    """A 1280×960 frame with signs of radius 250-400 px (only the halved/quartered passes see them)
    among smaller ones and clutter."""
    calib = StereoCalibration.ideal(width=1280, height=960, fx=1050.0)
    rng = np.random.default_rng(61100)
    found = 0
    for i in range(2):
        z = rng.uniform(0.4, 0.6)
        signs = [(int(rng.integers(1, 1000)), facing_camera([0.02, 0.01, z], yaw=rng.uniform(-0.6, 0.6), aim=True), 0.3),
                 (int(rng.integers(1, 1000)), facing_camera([1.0, 0.6, 3.0], yaw=0.4, aim=True), 0.3)]
        left, _ = render_stereo_pair(calib, signs, background=clutter_background(rng, 960, 1280, blobs=30), rng=rng,
                                     conditions=_conditions(rng, hard=False))
        ref = REF.detect(left)
        assert_same_detections(detect(left), ref, f"1280x960 scene {i}")
        found += sum(d.radius_px > 220 for d in ref)
    assert found >= 1


def test_greyscale_and_bgra_inputs_match():
    rng = np.random.default_rng(61200)
    left, _ = scene(rng, "clutter")
    grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
    bgra = cv2.cvtColor(left, cv2.COLOR_BGR2BGRA)
    assert_same_detections(detect(grey), REF.detect(grey), "grey")
    assert_same_detections(detect(bgra), REF.detect(bgra), "bgra")


def test_rejection_reasons_still_name_what_failed():
    """`why` still explains the rejections: every blob the original rejected for not being a sign
    is rejected (perhaps earlier, by a test the original's later checks imply) with a reason."""
    rng = np.random.default_rng(61300)
    left, _ = scene(rng, "clutter")
    why_new, why_ref = [], []
    detect(left, why=why_new)
    REF.detect(left, why=why_ref)
    assert why_ref and why_new
    known = ("no ellipse fit", "size/axis ratio", "fit quality", "inner ratio", "hole fit quality", "roi",
             "annulus too small", "inside too small", "inside is ring-coloured", "ring fraction", "inside not bright",
             "white/dark fractions", "structure", "solid blob")
    assert all(isinstance(w, str) and w.startswith(known) for w in why_new), why_new
    # one reason per rejected blob (plus the "structure" tag after a structure check's own reason),
    # and as many blobs rejected as before: a check that now runs earlier names itself instead
    primary = lambda why: [w for w in why if w != "structure"]
    assert len(primary(why_new)) == len(primary(why_ref))


@pytest.mark.parametrize("kind", ("bench", "hard", "close", "far"))
def test_sign_disparity_is_that_of_the_original(kind):
    rng = np.random.default_rng(61400 + ("bench", "hard", "close", "far").index(kind))
    max_disp = CALIB.fx * CALIB.baseline / MIN_DEPTH_M
    compared = 0
    for i in range(6):
        left, right = scene(rng, kind)
        lg = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
        rg = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        for det in REF.detect(left):
            d_new, p_new = sign_disparity(lg, rg, det, max_disp)
            d_ref, p_ref = REF_DISP.sign_disparity(lg, rg, det, max_disp)
            # float32 sums in a different order: the peak NCC to 1e-4, the sub-pixel disparity to 1e-3 px
            assert abs(p_new - p_ref) < 1e-4, (kind, i, p_new, p_ref)
            if d_ref is None or d_new is None:
                # only a peak that sits on MIN_NCC itself may fall either way
                assert d_ref is None and d_new is None or abs(p_ref - REF_DISP.MIN_NCC) < 1e-4, (kind, i, d_new, d_ref)
            else:
                assert abs(d_new - d_ref) < 1e-3, (kind, i, d_new, d_ref)
                compared += 1
    assert compared >= 3


def test_concentric_centre_is_that_of_the_general_eigensolver():
    """The closed-form centre of two concentric circles' images equals numpy's eig route on ellipse
    pairs like a sign's outer and inner edge (noisy fits, exactly concentric, frontal), and both
    refuse the same pairs (complex eigenvalues)."""
    from backend.vision.detect import concentric_centre
    rng = np.random.default_rng(61500)
    compared = refused = 0
    for i in range(3000):
        c = rng.uniform(0, 500, 2)
        a = rng.uniform(5, 200)
        b = a * rng.uniform(0.3, 1.0)
        th = rng.uniform(-1.6, 1.6)
        kind = i % 3
        if kind == 0:
            inner = (c + rng.normal(0, 0.05 * b, 2), 0.76 * a * rng.uniform(0.97, 1.03),
                     0.76 * b * rng.uniform(0.97, 1.03), th + rng.normal(0, 0.05))
        elif kind == 1:
            inner = (c.copy(), 0.76 * a, 0.76 * b, th)
        else:  # not concentric at all
            ai = a * rng.uniform(0.5, 0.9)
            inner = (c + rng.normal(0, 0.3 * b, 2), ai, min(ai, b * rng.uniform(0.5, 0.9)), rng.uniform(-1.6, 1.6))
        new, ref = concentric_centre((c, a, b, th), inner), REF.concentric_centre((c, a, b, th), inner)
        assert (new is None) == (ref is None), (i, new, ref)
        if ref is None:
            refused += 1
        else:
            np.testing.assert_allclose(new, ref, rtol=1e-9, atol=1e-7)
            compared += 1
    assert compared > 2000 and refused > 0


def test_locate_end_to_end_is_that_of_the_original_steps():
    """locate (which now converts only the right image's sign rows to grey) gives the disparities
    and positions of the original detector + original sign disparity on the full grey images (its
    centres those of `sign_centre`, the camera's step after the detector, on the original's)."""
    from backend.vision.locate import locate, sign_centre
    from backend.vision.ocr import read_detections
    rng = np.random.default_rng(61600)
    max_disp = CALIB.fx * CALIB.baseline / MIN_DEPTH_M
    compared = 0
    for i in range(5):
        left, right = scene(rng, ("bench", "hard", "crowded", "close", "far")[i])
        numbers = list(range(1, 60))  # a restaurant's tables (reading all 999 is the slow part)
        obs = locate(left, right, CALIB, numbers=numbers)
        dets = REF.detect(left)
        lg, rg = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        read_detections(left, dets, numbers, grey=lg)
        assert len(obs) == len(dets)
        for o, d in zip(obs, dets):
            assert o.number == d.number
            np.testing.assert_allclose(o.center_rectified_px, sign_centre(d, CALIB.fx, CALIB.fy, CALIB.cx, CALIB.cy)[0],
                                       rtol=1e-9, atol=1e-9)
            disp, peak = REF_DISP.sign_disparity(lg, rg, d, max_disp)
            assert abs(o.ncc - peak) < 1e-4
            if disp is None or o.disparity is None:
                assert disp is None and o.disparity is None or abs(peak - REF_DISP.MIN_NCC) < 1e-4
            else:
                assert abs(o.disparity - disp) < 1e-3
                compared += 1
    assert compared >= 5


def test_hull_nearness_is_that_of_the_all_edges_distance():
    """The contour points kept for the outer fit (within 1.25 px of the convex hull) are exactly
    the original's, for every blob of cluttered and close scenes: long contours take the own-edge
    route, self-touching ones fall back to all edges."""
    import backend.vision.detect as D
    rng = np.random.default_rng(61700)
    long_ones = 0
    for kind in ("close", "clutter", "crowded"):
        for _ in range(2):
            left, _ = scene(rng, kind)
            mask = D.ring_mask(cv2.cvtColor(left, cv2.COLOR_BGR2HSV))
            contours, _h = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
            for cnt in contours:
                if cnt.shape[0] < 12:
                    continue
                p32 = cnt.reshape(-1, 2).astype(np.float32)
                p = p32.astype(np.float64)
                ref = REF._hull_distance(cv2.convexHull(p32), p) > -1.25
                assert np.array_equal(D._near_hull(p, p32, 1.25), ref)
                long_ones += p.shape[0] >= 400  # the own-edge route
    assert long_ones >= 3


def test_squared_radius_thresholds_compare_exactly_like_the_radius():
    """sqrt(q) < t ⟺ q < _sq_below(t) and sqrt(q) > t ⟺ q > _sq_above(t), also for the doubles
    right next to t², so dropping the square root changes no pixel's band."""
    import backend.vision.detect as D
    rng = np.random.default_rng(61800)
    for t in (0.62, 0.82, 0.95, 0.78, 0.98, D.RING_INNER_RATIO - 0.13, D.RING_INNER_RATIO + 0.12):
        near = t * t + np.arange(-200, 201) * np.spacing(t * t)
        q = np.concatenate([rng.uniform(0, 2, 20000), near])
        assert np.array_equal(np.sqrt(q) < t, q < D._sq_below(t))
        assert np.array_equal(np.sqrt(q) > t, q > D._sq_above(t))
