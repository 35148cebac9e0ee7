"""Finding signs in one image: HSV segmentation of the ring colour, ellipse fit, ring-structure checks.

Paper §4.2: "find the region of interest by segmenting the picture in the HSI colour space", then
the circle centre. Here the ring's hue band is segmented in HSV (OpenCV's HSI-like space), each
blob's outer boundary is fitted with an ellipse (robust to occlusion: only contour points on the
blob's convex hull are used, so notches and cut-outs do not bias the fit), and a blob becomes a
detection only if it has the sign's structure:

* ellipse fit quality: the hull points lie within a pixel or two of the fitted ellipse and cover
  enough of its perimeter;
* the annulus between 0.82 and 0.95 of the ellipse is ring-coloured around most of the way;
* the inside (< 0.62) is not ring-coloured, mostly bright and unsaturated (the white disk), with
  dark strokes covering a plausible fraction (the number);
* when the ring's inner edge is visible, its ellipse has the design's inner/outer radius ratio.

A red plate, a violet napkin or a violet disk without digits fails one of these.

The image of the circle's true centre is not the ellipse's centre under perspective. With both
edges of the ring fitted, the centre is recovered exactly from the two concentric conics C_out,
C_in: it is the eigenvector of C_in⁻¹·C_out with the isolated eigenvalue (the pole of the vanishing
line common to both conics).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from backend.vision.signs import RING_HUE_OPENCV, RING_INNER_RATIO

# Segmentation band. Hue ±20 OpenCV units (±40°) keeps blue (≤ 120) and red/pink (≥ 165) out
# while tolerating white-balance and gamma shifts of the violet.
HUE_HALF_WIDTH = 19
MIN_SATURATION = 100
MIN_VALUE = 60
MIN_RADIUS_PX = 6.0
MAX_RADIUS_PX = 220.0
STRUCTURE_SAMPLES_ACROSS = 48  # pixels sampled across a sign's diameter for the ring-structure checks
MIN_AXIS_RATIO = 0.33  # a sign turned 60° still shows b/a ≈ 0.5; perspective and blur lower it a bit
# A blob of ring colour is a ring only if it has a hole (the white disk: 0.58 of the outer area,
# at least 0.39 in 463 signs found in crowded, harsh renders) or is open, a C whose area is a small
# part of its hull (at most 0.42 in the same signs). A solid blob with neither — background
# specks, violet things — cannot pass the ring-structure check (its inside is ring-coloured);
# rejecting it before the ellipse fits saves 0.2–0.4 ms a blob (most of a textured frame's).
SOLID_BLOB_SOLIDITY = 0.6
SOLID_BLOB_MAX_HOLE = 0.2
# The white disk's boundary (a hole of the ring's mask) as evidence of where the ring's outer edge
# is (`outer_from_hole`): a hole fitted cleanly (these inlier and coverage shares, as a sign found
# from its hole alone needs), of about the area the outer fit implies, and ignored when it agrees
# with the outer fit to within HOLE_AGREES_PX plus a few per cent.
HOLE_MIN_INLIERS = 0.85
HOLE_MIN_COVERAGE = 0.8
HOLE_AREA_RANGE = (0.4, 1.3)
HOLE_AGREES_PX = 1.0
MENDED_MIN_COVERAGE = 0.75   # … and the mended outer edge must be seen most of the way round,
MENDED_MIN_SUPPORT = 0.5     # by contour points along at least half its length


@dataclass
class Detection:
    """One sign found in an image (pixel coordinates, origin at the top-left pixel's centre)."""
    center_px: tuple[float, float]          # image of the sign's centre (perspective-corrected)
    ellipse_center_px: tuple[float, float]  # centre of the fitted outer ellipse
    axes_px: tuple[float, float]            # semi-axes (a ≥ b) of the sign's outer edge, bias-corrected
    angle: float                            # direction of the major axis, radians from image x
    score: float                            # detection quality in [0, 1]
    inner_ratio: float | None = None        # measured inner/outer radius ratio (None: edge not visible)
    number: int | None = None
    read_score: float = 0.0
    read_margin: float = 0.0
    occluded: float = 0.0                   # fraction of the ring not visible
    inside_ring: float = 0.0                # fraction of the inner disk that is ring-coloured (an overlapping sign)
    in_image: bool = True                   # the whole outer ellipse lies inside the image
    edge_coverage: float = 1.0              # fraction of 24 sectors with points on the ring's inner edge (the
                                            # white disk's boundary; the outer edge when the inner is not fitted)
    read: object | None = field(default=None, repr=False, compare=False)  # ocr.ReadDetails, once read

    @property
    def radius_px(self) -> float:
        return float(self.axes_px[0])

    def shape_matrix(self) -> np.ndarray:
        """S with image point = centre + S·q for q on the unit circle (symmetric, no extra rotation)."""
        c, s = np.cos(self.angle), np.sin(self.angle)
        Rm = np.array([[c, -s], [s, c]])
        return Rm @ np.diag(self.axes_px) @ Rm.T

    def to_json(self) -> dict:
        return {"number": self.number, "center_px": [round(float(self.center_px[0]), 3),
                                                      round(float(self.center_px[1]), 3)],
                "radius_px": round(float(self.radius_px), 3), "score": round(float(self.read_score), 4)}


_RING_LO = np.array([RING_HUE_OPENCV - HUE_HALF_WIDTH, MIN_SATURATION, MIN_VALUE], np.uint8)
_RING_HI = np.array([RING_HUE_OPENCV + HUE_HALF_WIDTH, 255, 255], np.uint8)


def ring_mask(hsv: np.ndarray) -> np.ndarray:
    return cv2.inRange(hsv, _RING_LO, _RING_HI)


def _ellipse_params(box) -> tuple[np.ndarray, float, float, float]:
    (cx, cy), (w, h), ang = box
    a, b = w / 2.0, h / 2.0
    theta = math.radians(ang)  # the same product as np.deg2rad, without numpy's scalar overhead
    if b > a:
        a, b = b, a
        theta += math.pi / 2
    return np.array([cx, cy]), a, b, float((theta + math.pi / 2) % math.pi - math.pi / 2)


def _finite(c, a, b, th) -> bool:
    return math.isfinite(c[0]) and math.isfinite(c[1]) and math.isfinite(a) and math.isfinite(b) and math.isfinite(th)


def _clip(x: float, lo: float, hi: float) -> float:
    """np.clip of one float (np.clip's array machinery costs ~10 µs a call)."""
    return float(min(max(x, lo), hi))


def _sq_below(t: float) -> float:
    """Q with sqrt(q) < t ⟺ q < Q for every double q ≥ 0 (sqrt is correctly rounded and monotonic):
    a radius compared with t is the squared radius compared with Q, without the square root."""
    q = t * t
    while math.sqrt(q) >= t:
        q = float(np.nextafter(q, 0.0))
    while math.sqrt(q) < t:
        q = float(np.nextafter(q, np.inf))
    return q


def _sq_above(t: float) -> float:
    """Q with sqrt(q) > t ⟺ q > Q for every double q ≥ 0."""
    q = t * t
    while math.sqrt(q) <= t:
        q = float(np.nextafter(q, np.inf))
    while math.sqrt(q) > t:
        q = float(np.nextafter(q, 0.0))
    return q


# squared forms of the normalised-radius bands of the inner-edge search and the structure check
_BAND_LO, _BAND_HI = _sq_above(RING_INNER_RATIO - 0.13), _sq_below(RING_INNER_RATIO + 0.12)
_INSIDE = _sq_below(0.62)
_ANNULUS = (_sq_above(0.82), _sq_below(0.95))
_ANNULUS_WIDE = (_sq_above(0.78), _sq_below(0.98))


def _median(x: np.ndarray) -> float:
    """np.median of a 1-D array by partial sort (np.median's generality costs more than the sort here)."""
    x = np.asarray(x, np.float64).ravel()
    n = x.size
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    p = np.partition(x, (h - 1, h))
    return float(0.5 * (p[h - 1] + p[h]))


def _percentile(x: np.ndarray, q: float) -> float:
    """np.percentile (linear interpolation) of a 1-D array by partial sort."""
    x = np.asarray(x, np.float64).ravel()
    pos = (x.size - 1) * q / 100.0
    lo = int(np.floor(pos))
    hi = min(lo + 1, x.size - 1)
    p = np.partition(x, (lo, hi))
    return float(p[lo] + (pos - lo) * (p[hi] - p[lo]))


class _EllipseCoords:
    """Points in an ellipse's own scaled axes (x/a, y/b): the normalised radius and the parametric
    angle both come from these, so a fit's points are transformed once, not once per use."""
    __slots__ = ("xa", "yb", "_rho")

    def __init__(self, pts: np.ndarray, c: np.ndarray, a: float, b: float, theta: float, cols=None):
        # cols: pts' x and y columns as contiguous arrays, when the caller transforms the same
        # points several times (strided column arithmetic costs more)
        px, py = (pts[:, 0], pts[:, 1]) if cols is None else cols
        d0, d1 = px - c[0], py - c[1]
        ct, st = np.cos(theta), np.sin(theta)
        self.xa = (d0 * ct + d1 * st) / a
        self.yb = (d1 * ct - d0 * st) / b  # = (−d0·st + d1·ct)/b exactly: x + (−y) is x − y in IEEE
        self._rho = None

    @property
    def rho(self) -> np.ndarray:
        if self._rho is None:
            self._rho = np.sqrt(self.rho2)
        return self._rho

    @property
    def rho2(self) -> np.ndarray:
        xa, yb = self.xa, self.yb
        return xa * xa + yb * yb

    def angles(self, where=None) -> np.ndarray:
        if where is None:
            return np.arctan2(self.yb, self.xa)
        return np.arctan2(self.yb[where], self.xa[where])


def inner_edge_coverage(pts: np.ndarray, inner, outer_a: float) -> float:
    """The share of 24 sectors of the fitted inner edge (the white disk's boundary) that have contour
    points on it, within the fit's tolerance: how much of that boundary is seen (`edge_coverage`).

    All the blob's contour points count, not only the band (0.63–0.88 of the outer radius) the edge
    was fitted from: blur with a gamma above 1 thickens the ring's mask inwards, its inner edge then
    lies at 0.64–0.66 of the outer radius instead of 0.76, and the sectors where it left the band
    counted as unseen (14 of 300 unoccluded signs at 2–4 m in harsh renders were refused as not
    wholly visible; 2 are now, each for an edge really not seen). A thing covering the white disk's
    rim still leaves its sectors without points on the edge."""
    ci, ai, bi, thi = inner
    on_edge = _EllipseCoords(pts, ci, ai, bi, thi)
    near = np.abs(on_edge.rho - 1.0) * bi <= max(1.2, 0.04 * outer_a)
    return _coverage(on_edge.angles(near))


def _normalized_radius(pts: np.ndarray, c: np.ndarray, a: float, b: float, theta: float) -> np.ndarray:
    return _EllipseCoords(pts, c, a, b, theta).rho


def _param_angles(pts, c, a, b, theta) -> np.ndarray:
    return _EllipseCoords(pts, c, a, b, theta).angles()


def _coverage(angles: np.ndarray, bins: int = 24) -> float:
    if angles.size == 0:
        return 0.0
    idx = ((angles + np.pi) / (2 * np.pi) * bins).astype(int) % bins
    return float(np.count_nonzero(np.bincount(idx, minlength=bins))) / bins


def _fit_robust(pts: np.ndarray, tol_px: float, pts32: np.ndarray | None = None):
    """fitEllipse, then refit on the points within tol of the first fit (drops stray hull points).

    Returns (c, a, b, theta, coords) with `coords` the `_EllipseCoords` of all `pts` in the returned
    fit (computed here anyway whenever the last round kept the fit; otherwise on demand)."""
    if pts.shape[0] < 6:
        return None
    if pts32 is None:
        pts32 = pts.astype(np.float32)
    c, a, b, th = _ellipse_params(cv2.fitEllipse(pts32))
    if not _finite(c, a, b, th) or b <= 0.5:
        return None
    cols = (np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]))
    coords = None
    used, n_used = None, pts.shape[0]  # the points the current fit was made on (None: all of them)
    for _ in range(2):
        coords = _EllipseCoords(pts, c, a, b, th, cols)
        inl = np.abs(coords.rho - 1.0) * b <= tol_px
        n_in = int(np.count_nonzero(inl))
        if n_in < 6 or n_in == inl.size:
            break
        if n_in == n_used and used is not None and np.array_equal(inl, used):
            break  # converged: refitting the same points would return this very fit
        c, a, b, th = _ellipse_params(cv2.fitEllipse(pts32[inl]))
        used, n_used = inl, n_in
        coords = None
        if not _finite(c, a, b, th) or b <= 0.5:
            return None
    if coords is None:
        coords = _EllipseCoords(pts, c, a, b, th, cols)
    return c, a, b, th, coords


def conic_matrix(c, a, b, theta) -> np.ndarray:
    """C with xᵀ·C·x = 0 on the ellipse (x homogeneous): Q = R·diag(1/a², 1/b²)·Rᵀ about centre c."""
    return np.array(_conic_rows(c, a, b, theta))


def _conic_rows(c, a, b, theta) -> list[list[float]]:
    ct, st = math.cos(theta), math.sin(theta)
    ia, ib = 1.0 / (a * a), 1.0 / (b * b)
    q00 = ct * ct * ia + st * st * ib
    q01 = ct * st * (ia - ib)
    q11 = st * st * ia + ct * ct * ib
    cx, cy = float(c[0]), float(c[1])
    l0 = -(q00 * cx + q01 * cy)
    l1 = -(q01 * cx + q11 * cy)
    return [[q00, q01, l0], [q01, q11, l1], [l0, l1, q00 * cx * cx + 2.0 * q01 * cx * cy + q11 * cy * cy - 1.0]]


def concentric_centre(outer, inner) -> np.ndarray | None:
    """Image of the common centre of two concentric circles from their image ellipses (see module doc):
    the eigenvector of C_in⁻¹·C_out with the isolated eigenvalue.

    The 3×3 eigenproblem is solved in closed form (characteristic cubic, then the null vector of
    C_in⁻¹·C_out − λI as a cross product of two of its rows): numpy's general eig costs ten times
    more for one 3×3 matrix. Cases where that is delicate (a complex pair, nearly equal roots) go
    to numpy's eig."""
    Co, Ci = _conic_rows(*outer), _conic_rows(*inner)
    v = _isolated_eigvec(Ci, Co)
    if v is None:
        return _concentric_centre_eig(np.array(Co), np.array(Ci))
    if abs(v[2]) < 1e-12:
        return None
    return np.array([v[0] / v[2], v[1] / v[2]])


def _concentric_centre_eig(Co, Ci) -> np.ndarray | None:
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


def _isolated_eigvec(A, B):
    """Unit eigenvector of A⁻¹·B (3×3 nested lists) for its isolated eigenvalue, or None when the
    closed form is not clearly well conditioned (the caller then uses numpy's eig)."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = A
    c00, c01, c02 = a11 * a22 - a12 * a21, a02 * a21 - a01 * a22, a01 * a12 - a02 * a11
    c10, c11, c12 = a12 * a20 - a10 * a22, a00 * a22 - a02 * a20, a02 * a10 - a00 * a12
    c20, c21, c22 = a10 * a21 - a11 * a20, a01 * a20 - a00 * a21, a00 * a11 - a01 * a10
    det = a00 * c00 + a01 * c10 + a02 * c20
    if det == 0.0 or not math.isfinite(det):
        return None
    adj = ((c00, c01, c02), (c10, c11, c12), (c20, c21, c22))
    M = [[sum(adj[i][k] * B[k][j] for k in range(3)) / det for j in range(3)] for i in range(3)]
    # characteristic polynomial λ³ − t·λ² + s·λ − d
    t = M[0][0] + M[1][1] + M[2][2]
    s_ = (M[0][0] * M[1][1] - M[0][1] * M[1][0] + M[0][0] * M[2][2] - M[0][2] * M[2][0]
          + M[1][1] * M[2][2] - M[1][2] * M[2][1])
    d = (M[0][0] * (M[1][1] * M[2][2] - M[1][2] * M[2][1]) - M[0][1] * (M[1][0] * M[2][2] - M[1][2] * M[2][0])
         + M[0][2] * (M[1][0] * M[2][1] - M[1][1] * M[2][0]))
    # depressed cubic x³ + p·x + q = 0 with λ = x + t/3
    p = s_ - t * t / 3.0
    q = -2.0 * t ** 3 / 27.0 + t * s_ / 3.0 - d
    scale = max(abs(t), abs(s_) ** 0.5, abs(d) ** (1.0 / 3.0), 1e-300)
    if not (p < -1e-6 * scale * scale) and not (p > 1e-6 * scale * scale):
        return None  # (nearly) a triple root: leave it to the general solver
    disc = q * q / 4.0 + p ** 3 / 27.0
    if disc > 0.0:
        # one real root and a complex pair (Cardano). numpy's eig rejects the pair when its imaginary
        # part exceeds 1e-6 of the largest |eigenvalue|; near that threshold numpy decides.
        sq = math.sqrt(disc)
        u = math.copysign(abs(-q / 2.0 + sq) ** (1.0 / 3.0), -q / 2.0 + sq)
        v = math.copysign(abs(-q / 2.0 - sq) ** (1.0 / 3.0), -q / 2.0 - sq)
        x = u + v
        imag = math.sqrt(3.0) / 2.0 * abs(u - v)
        lam = x + t / 3.0
        pair = -x / 2.0 + t / 3.0
        biggest = max(abs(lam), math.hypot(pair, imag))
        if imag > 0.5e-6 * biggest:
            return None  # a genuine complex pair (or too close to call)
        if abs(lam - pair) < 1e-6 * biggest:
            return None
    else:
        r = 2.0 * math.sqrt(-p / 3.0)
        arg = min(1.0, max(-1.0, 3.0 * q / (p * r)))
        phi = math.acos(arg) / 3.0
        roots = [r * math.cos(phi - 2.0 * math.pi * k / 3.0) + t / 3.0 for k in range(3)]
        gaps = sorted((min(abs(roots[i] - roots[j]) for j in range(3) if j != i), i) for i in range(3))
        biggest = max(abs(x) for x in roots)
        if gaps[2][0] - gaps[1][0] < 1e-6 * biggest:
            return None  # no clearly isolated eigenvalue
        lam = roots[gaps[2][1]]
    N = [[M[i][j] - (lam if i == j else 0.0) for j in range(3)] for i in range(3)]
    best, best_n = None, 0.0
    for i, j in ((0, 1), (0, 2), (1, 2)):
        u, w = N[i], N[j]
        c = (u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0])
        n = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
        if n > best_n:
            best, best_n = c, n
    if best is None or not math.isfinite(best_n):
        return None
    return (best[0] / best_n, best[1] / best_n, best[2] / best_n)


def detect(image_bgr: np.ndarray, min_radius_px: float = MIN_RADIUS_PX,
           max_radius_px: float = MAX_RADIUS_PX, why: list | None = None) -> list[Detection]:
    """All signs in one BGR image (numbers not read yet: see `ocr.read_detections` / `locate.detect`).

    `why`, if given, collects the reason each rejected blob was rejected (for diagnostics).

    Signs larger than `max_radius_px` (a photo of a print, a high-resolution camera close up) are
    found on the image halved, quartered, ... as long as one could fit in it wholly, and mapped
    back to full resolution; a robot's 512×384 frames never need that pass.
    """
    return detect_at_scales(_detect_at_scale, image_bgr, min_radius_px, max_radius_px, why)


def detect_at_scales(at_scale, image_bgr: np.ndarray, min_radius_px: float, max_radius_px: float,
                     why: list | None = None) -> list[Detection]:
    """`detect`'s multi-scale pass around one single-scale detector `at_scale(img, min_r, max_r,
    why)` (the tests' frozen reference detector runs through it too)."""
    img = _check_image(image_bgr)
    out = at_scale(img, min_radius_px, max_radius_px, why)
    f = 2
    while min(img.shape[:2]) >= 2 * max_radius_px * f / 2:
        small = cv2.resize(img, (img.shape[1] // f, img.shape[0] // f), interpolation=cv2.INTER_AREA)
        for det in at_scale(small, max(min_radius_px, max_radius_px / f), max_radius_px, why):
            if det.radius_px * f > max_radius_px:       # the finer passes could not see this one
                out.append(_scaled(det, f))
        f *= 2
    return _suppress_duplicates(out) if f > 2 else out


def _scaled(det: Detection, f: int) -> Detection:
    """A detection on the image shrunk by `f` (INTER_AREA) in full-resolution pixels: coarse pixel
    i covers full pixels f·i … f·i + f − 1, so a coordinate maps to f·u + (f − 1)/2."""
    up = lambda p: (f * float(p[0]) + (f - 1) / 2.0, f * float(p[1]) + (f - 1) / 2.0)
    return replace(det, center_px=up(det.center_px), ellipse_center_px=up(det.ellipse_center_px),
                   axes_px=(f * det.axes_px[0], f * det.axes_px[1]))


def detect_near(image_bgr: np.ndarray, center, radius_px: float, search_px: float) -> list[Detection]:
    """Signs of about `radius_px` (within 25 %) centred within `search_px` of `center`, in the
    whole image's pixels. Only that region is segmented: this is the second eye's look at a sign
    the first eye found (`locate`), a fraction of a millisecond instead of a whole image's pass.
    A sign cut by the region's edge counts as not wholly in the image, as one cut by the image's."""
    img = _check_image(image_bgr)
    H, W = img.shape[:2]
    half = 1.25 * radius_px + search_px + 3.0
    x0, y0 = max(int(math.floor(center[0] - half)), 0), max(int(math.floor(center[1] - half)), 0)
    x1, y1 = min(int(math.ceil(center[0] + half)) + 1, W), min(int(math.ceil(center[1] + half)) + 1, H)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return []
    found = _detect_at_scale(img[y0:y1, x0:x1], max(MIN_RADIUS_PX, radius_px / 1.25), radius_px * 1.25, None,
                             image_width=W)
    out = []
    for det in found:
        moved = replace(det, center_px=(det.center_px[0] + x0, det.center_px[1] + y0),
                        ellipse_center_px=(det.ellipse_center_px[0] + x0, det.ellipse_center_px[1] + y0))
        # (a ring found from its white disk's edge alone is not held to the size range above)
        if (math.hypot(moved.center_px[0] - center[0], moved.center_px[1] - center[1]) <= search_px
                and radius_px / 1.25 <= moved.radius_px <= radius_px * 1.25):
            out.append(moved)
    return out


def _detect_at_scale(img: np.ndarray, min_radius_px: float, max_radius_px: float, why,
                     image_width: int | None = None) -> list[Detection]:
    """`image_width`: the full image's width when `img` is a region of it (the centre's
    plausibility check bounds the focal length by it)."""
    width = img.shape[1] if image_width is None else image_width
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    mask = ring_mask(hsv)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return []
    hierarchy = hierarchy[0].tolist()  # plain ints: numpy scalar indexing costs more than the checks
    min_area = 0.5 * np.pi * min_radius_px ** 2 * (1 - RING_INNER_RATIO ** 2) * MIN_AXIS_RATIO
    out: list[Detection] = []
    for i, cnt in enumerate(contours):
        if hierarchy[i][3] != -1:
            continue  # a hole; handled with its parent
        area = cv2.contourArea(cnt)
        if cnt.shape[0] < 12 or area < min_area:
            continue
        holes = []
        j = hierarchy[i][2]
        while j != -1:
            holes.append(contours[j])
            j = hierarchy[j][0]
        if _solid_blob(cnt, area, holes):
            if why is not None:
                why.append("solid blob: no white disk")
            det = None
        else:
            det = _candidate(hsv, mask, cnt.reshape(-1, 2), [h.reshape(-1, 2) for h in holes],
                             min_radius_px, max_radius_px, why, width)
        if det is None:
            # The ring may have merged with violet clutter around it; its inner edge (a hole of the
            # mask around the white disk) is still intact.
            pts = cnt.reshape(-1, 2).astype(np.float64)
            for hole in holes:
                det = _candidate_from_white_disk(hsv, mask, pts, hole.reshape(-1, 2), min_radius_px, max_radius_px,
                                                 why, width)
                if det is not None:
                    out.append(det)
        else:
            out.append(det)
    return _suppress_duplicates(out)


def _solid_blob(cnt: np.ndarray, area: float, holes) -> bool:
    """A blob that is neither a closed ring (no hole of white-disk size) nor an open one (its area
    most of its convex hull): see SOLID_BLOB_SOLIDITY."""
    if area < SOLID_BLOB_SOLIDITY * cv2.contourArea(cv2.convexHull(cnt)):
        return False  # a C: perhaps a ring cut open by an occluder
    return not any(cv2.contourArea(h) >= SOLID_BLOB_MAX_HOLE * area for h in holes)


def _check_image(image) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise ValueError("expected a uint8 BGR image")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError("expected an H×W×3 BGR image")
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if min(image.shape[:2]) < 8:
        raise ValueError("image too small")
    return image


def _candidate(hsv, mask, pts, holes, min_r, max_r, why=None, image_width=None) -> Detection | None:
    """A blob's outer contour (and its holes) → a Detection, or None with the reason in `why`.

    The checks are those of the module doc; the cheap ones run first. The ring-structure check
    depends only on the outer fit, so it runs before the inner edge is fitted: most non-signs (violet
    disks, napkins) fail it, and then never cost the inner fit."""
    def reject(reason):
        if why is not None:
            why.append(reason)
        return None

    pts32 = pts.astype(np.float32)
    pts = pts.astype(np.float64)
    # contour points on the hull boundary: the outer edge, minus occlusion notches and inner arcs
    on_hull = _near_hull(pts, pts32, 1.25)
    outer_pts = pts[on_hull]
    fit = _fit_robust(outer_pts, tol_px=1.5, pts32=pts32[on_hull])
    if fit is None:
        return reject("no ellipse fit")
    c, a, b, th, coords = fit
    if not (min_r * 0.8 <= a <= max_r) or b / a < MIN_AXIS_RATIO:
        return reject(f"size/axis ratio a={a:.1f} b={b:.1f}")
    res = np.abs(coords.rho - 1.0) * b
    tol = max(1.5, 0.04 * a)
    inl = res <= tol
    inl_frac = np.count_nonzero(inl) / inl.size
    if inl_frac < 0.6:
        coverage = _coverage(coords.angles(inl)) if why is not None else float("nan")
        return reject(f"fit quality inliers={inl_frac:.2f} coverage={coverage:.2f}")
    coverage = _coverage(coords.angles(inl))
    if coverage < 0.45:
        return reject(f"fit quality inliers={inl_frac:.2f} coverage={coverage:.2f}")
    if holes:
        hole = max(holes, key=cv2.contourArea)
        if HOLE_AREA_RANGE[0] <= cv2.contourArea(hole) / (np.pi * a * b * RING_INNER_RATIO ** 2) <= HOLE_AREA_RANGE[1]:
            mended = mended_candidate(hsv, mask, pts, hole, min_r, max_r, image_width, outer=(c, a, b, th))
            if mended is not None:
                return mended
    return _candidate_from_outer(hsv, mask, pts, holes, (c, a, b, th), res, coverage, why, image_width)


def _candidate_from_outer(hsv, mask, pts, holes, outer, res, coverage, why=None, image_width=None) -> Detection | None:
    """The checks of `_candidate` after the outer fit `outer` (`res`: the residuals, px, of the points it
    was judged on; `coverage`: the share of its perimeter they cover): ring structure, inner edge."""
    def reject(reason):
        if why is not None:
            why.append(reason)
        return None

    c, a, b, th = outer
    tol = max(1.5, 0.04 * a)
    struct = _structure(hsv, mask, c, a, b, th, why)
    if struct is None:
        return reject("structure")

    # Inner edge of the ring: hole contours (closed ring) or the concave part of a C-shaped blob.
    allp = np.vstack([pts] + holes) if holes else pts
    rho2 = _EllipseCoords(allp, c, a, b, th).rho2
    band = (rho2 > _BAND_LO) & (rho2 < _BAND_HI)  # 0.63 < rho < 0.88
    inner_fit = None
    inner_ratio = None
    inner_cov = 0.0
    if np.count_nonzero(band) >= 10:
        fit_in = _fit_robust(allp[band], tol_px=max(1.2, 0.04 * a))
        if fit_in is not None:
            ci, ai, bi, thi, coords_in = fit_in
            inner_cov = _coverage(coords_in.angles())
            if not (inner_cov < 0.4 or np.hypot(*(ci - c)) > 0.25 * b):
                inner_fit = (ci, ai, bi, thi)
                inner_ratio = float(np.sqrt(ai * bi / (a * b)))
                inner_cov = inner_edge_coverage(allp, inner_fit, a)
    if inner_fit is not None:
        # The mask's edges move inwards/outwards by the same blur bias δ: outer = R − δ, inner = 0.7R + δ.
        lo = (RING_INNER_RATIO * a - 1.5) / (a + 1.5) - 0.06
        hi = (RING_INNER_RATIO * a + 2.5) / max(a - 2.5, 1.0) + 0.06
        if not lo <= inner_ratio <= hi:
            return reject(f"inner ratio {inner_ratio:.3f} not in [{lo:.3f}, {hi:.3f}]")
        scale = (np.sqrt(a * b) + np.sqrt(inner_fit[1] * inner_fit[2])) / (1.0 + RING_INNER_RATIO) / np.sqrt(a * b)
        scale = _clip(float(scale), 0.9, 1.25)
    else:
        scale = float((np.sqrt(a * b) + 0.5) / np.sqrt(a * b))  # typical blur bias of half a pixel

    fit_q = _clip(1.0 - _median(res) / tol, 0.0, 1.0)
    edge = inner_cov if inner_fit is not None else coverage
    return _finish(hsv, mask, (c, a, b, th), inner_fit, inner_ratio, scale, fit_q, coverage, why, edge, struct,
                   image_width)


def _perimeter(a: float, b: float) -> float:
    """An ellipse's perimeter, px (Ramanujan's approximation)."""
    return math.pi * (3.0 * (a + b) - math.sqrt((3.0 * a + b) * (a + 3.0 * b)))


def _hole_too_small(hole: np.ndarray, min_r: float) -> bool:
    """Whether a hole of the mask is too small to be the white disk of a sign of radius ≥ min_r."""
    return hole.shape[0] < 10 or cv2.contourArea(hole) < 0.8 * np.pi * (min_r * RING_INNER_RATIO) ** 2 * MIN_AXIS_RATIO


def _hole_fit(hole: np.ndarray, min_r: float):
    """The robust ellipse fit (c, a, b, theta, coords) of a hole of the ring mask, or None (also
    when the hole is too small to be a white disk)."""
    if _hole_too_small(hole, min_r):
        return None
    return _fit_robust(hole.astype(np.float64), tol_px=1.2)


def _hole_fit_quality(fit) -> tuple[float, float, np.ndarray]:
    """(inlier share, coverage, residuals px) of a hole's fit: a clean closed curve has most of its
    points on the fit all the way round (HOLE_MIN_INLIERS, HOLE_MIN_COVERAGE) — the white disk's
    boundary does, unless something covers the disk's rim."""
    ci, ai, bi, thi, coords = fit
    res = np.abs(coords.rho - 1.0) * bi
    inl = res <= max(1.2, 0.04 * ai)
    return float(np.count_nonzero(inl) / inl.size), _coverage(coords.angles(inl)), res


def _outer_agrees(outer, c_pred, a_pred: float, b_pred: float) -> bool:
    """Whether an outer fit is where a hole predicts the outer edge (centre, semi-axes), within
    HOLE_AGREES_PX plus a few per cent of its size."""
    c, a, b, _th = outer
    return (math.hypot(c_pred[0] - c[0], c_pred[1] - c[1]) <= HOLE_AGREES_PX + 0.02 * a
            and abs(a_pred - a) <= HOLE_AGREES_PX + 0.03 * a and abs(b_pred - b) <= HOLE_AGREES_PX + 0.03 * b)


def _hole_agrees(hole: np.ndarray, outer) -> bool:
    """`_outer_agrees` for the ellipse of the hole's area moments: a few microseconds, where the
    robust fit of the hole costs a tenth of a millisecond. (A hole bitten by an occluder has its
    moments moved; it then gets the robust fit, which decides.)"""
    m = cv2.moments(hole)
    if m["m00"] <= 0.0:
        return False
    cx, cy = m["m10"] / m["m00"], m["m01"] / m["m00"]
    p, q, r = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
    half_gap = math.sqrt(max(0.25 * (p - q) ** 2 + r * r, 0.0))
    l1, l2 = 0.5 * (p + q) + half_gap, 0.5 * (p + q) - half_gap
    if l2 <= 0.0:
        return False
    ai, bi = 2.0 * math.sqrt(l1), 2.0 * math.sqrt(l2)   # an ellipse's variance along an axis is (semi-axis)²/4
    k = max(ai - 0.5, 1.0) / ai / RING_INNER_RATIO
    return _outer_agrees(outer, (cx, cy), ai * k, bi * k)


def _candidate_from_white_disk(hsv, mask, pts, hole, min_r, max_r, why=None, image_width=None) -> Detection | None:
    """A sign found from one hole of a blob that is not a sign as a whole (`_candidate` refused it):
    its outer edge mended from the hole (`mended_candidate`), else the hole alone
    (`_candidate_from_hole`). The hole is fitted once for both."""
    fit = _hole_fit(hole, min_r)
    if fit is None:
        return None
    return (mended_candidate(hsv, mask, pts, hole, min_r, max_r, image_width, fit_in=fit)
            or _candidate_from_hole(hsv, mask, hole, min_r, max_r, why, image_width, fit=fit))


def mended_candidate(hsv, mask, pts, hole, min_r, max_r, image_width=None, outer=None, fit_in=None) -> Detection | None:
    """The Detection of a closed ring whose outer edge is found from where its inner edge (`hole`,
    a hole of the ring's mask in the blob of contour `pts`) puts it, or None. With `outer` (the
    blob's own outer fit), only when that fit is not where the hole says and the mended one
    explains more of the contour.

    Violet clutter touching the ring (a wall, a napkin, a sign behind) joins its blob and becomes
    part of the outer contour and its hull, and the outer fit follows it: a 58-px sign was fitted
    70 px with its centre 9 px off, a quarter of its ring then counted as hidden and it went
    unread; a large one fitted 221 px failed the size check and was found from its hole alone,
    without the perspective centre (12 px off for a sign 0.5 m away, turned 40°) it is read from.
    The white disk's boundary is untouched by what lies outside the ring. The outer edge it
    predicts (RING_INNER_RATIO, the mask's half-pixel blur bias) selects the contour points near it
    and the outer ellipse is refitted on those; every later check is `_candidate`'s. Where the
    blob's own fit was right (a clean ring, or a hole bitten by an occluder) more of the contour's
    points lie on it than on the mended one (same tolerance), and it is kept. Perspective moves
    concentric circles' ellipses apart (a few px for a close turned sign), hence the wider band the
    points are selected in; the refit settles on the edge itself. `fit_in`: the hole's fit
    (`_hole_fit`), when the caller has it."""
    if outer is not None and _hole_agrees(hole, outer):
        return None   # the outer fit is where the hole says: nothing to mend (the common case, cheaply)
    if fit_in is None:
        fit_in = _hole_fit(hole, min_r)
        if fit_in is None:
            return None
    inl_frac, coverage, _res = _hole_fit_quality(fit_in)
    if inl_frac < HOLE_MIN_INLIERS or coverage < HOLE_MIN_COVERAGE:
        return None
    ci, ai, bi, thi, _ = fit_in
    k = max(ai - 0.5, 1.0) / ai / RING_INNER_RATIO
    pa, pb = ai * k, bi * k
    if not (min_r * 0.8 <= pa <= max_r) or pb / pa < MIN_AXIS_RATIO:
        return None
    if outer is not None:
        c, a, b, th = outer
        if _outer_agrees(outer, ci, pa, pb):
            return None
    near = np.abs(_EllipseCoords(pts, ci, pa, pb, thi).rho - 1.0) * pb <= max(2.0, 0.06 * pa)
    if np.count_nonzero(near) < 12:
        return None
    fit = _fit_robust(pts[near], tol_px=1.5)
    if fit is None:
        return None
    c2, a2, b2, th2, coords_near = fit
    if not (min_r * 0.8 <= a2 <= max_r) or b2 / a2 < MIN_AXIS_RATIO:
        return None
    tol = max(1.5, 0.04 * a2)
    coords = _EllipseCoords(pts, c2, a2, b2, th2)
    inl = np.abs(coords.rho - 1.0) * b2 <= tol
    if outer is not None:
        on_outer = np.abs(_EllipseCoords(pts, c, a, b, th).rho - 1.0) * b <= max(1.5, 0.04 * a)
        if np.count_nonzero(inl) <= np.count_nonzero(on_outer):
            return None
    coverage = _coverage(coords.angles(inl))
    support = np.count_nonzero(inl) / _perimeter(a2, b2)
    if coverage < MENDED_MIN_COVERAGE or support < MENDED_MIN_SUPPORT:
        return None   # too little of the outer edge is seen (a ring on a violet wall): the hole alone tells more
    res = np.abs(coords_near.rho - 1.0) * b2
    # Only the contour near the ring matters from here on (its inner edge lies at 0.63-0.88 of the
    # outer one); a wall's contour can be thousands of points.
    ring_pts = pts[coords.rho2 < 1.44]
    return _candidate_from_outer(hsv, mask, ring_pts, [hole], (c2, a2, b2, th2), res, coverage, None, image_width)


def _candidate_from_hole(hsv, mask, hole, min_r, max_r, why=None, image_width=None, fit=None) -> Detection | None:
    """A sign found from its white disk alone (`hole`; `fit`: its `_hole_fit`, when known)."""
    if fit is None:
        fit = _hole_fit(hole, min_r)
        if fit is None:
            return None
    ci, ai, bi, thi, coords = fit
    if ai / RING_INNER_RATIO > max_r or bi / ai < MIN_AXIS_RATIO:
        return None
    res = np.abs(coords.rho - 1.0) * bi
    tol = max(1.2, 0.04 * ai)
    inl = res <= tol
    inl_frac = np.count_nonzero(inl) / inl.size
    coverage = _coverage(coords.angles(inl))
    if inl_frac < 0.85 or coverage < 0.8:
        if why is not None:
            why.append(f"hole fit quality inliers={inl_frac:.2f} coverage={coverage:.2f}")
        return None
    # the hole's edge sits about half a pixel outside the true inner edge (blur shrinks the mask)
    k = max(ai - 0.5, 1.0) / ai / RING_INNER_RATIO
    outer = (ci, ai * k, bi * k, thi)
    fit_q = _clip(1.0 - _median(res) / tol, 0.0, 1.0)
    return _finish(hsv, mask, outer, None, None, 1.0, fit_q, coverage, why, coverage, None, image_width)


def _finish(hsv, mask, outer, inner_fit, inner_ratio, scale, fit_q, coverage, why, edge_coverage=1.0,
            struct=None, image_width=None) -> Detection | None:
    """The Detection of an accepted outer ellipse; `struct` is its `_structure` result when the
    caller has already checked it."""
    c, a, b, th = outer
    if struct is None:
        struct = _structure(hsv, mask, c, a, b, th, why)
        if struct is None:
            if why is not None:
                why.append("structure")
            return None
    ring_frac, quality, inside_ring = struct
    centre = c
    if inner_fit is not None:
        cc = concentric_centre((c, a, b, th), inner_fit)
        if (cc is not None and math.isfinite(cc[0]) and math.isfinite(cc[1])
                and _centre_plausible(cc, (c, a, b, th), mask.shape[1] if image_width is None else image_width)):
            centre = cc
    score = _clip(0.4 * quality + 0.3 * fit_q + 0.3 * coverage, 0.0, 1.0)
    return Detection(center_px=(float(centre[0]), float(centre[1])), ellipse_center_px=(float(c[0]), float(c[1])),
                     edge_coverage=float(edge_coverage),
                     axes_px=(float(a * scale), float(b * scale)), angle=float(th), score=score,
                     inner_ratio=inner_ratio, occluded=float(1.0 - ring_frac), inside_ring=inside_ring,
                     in_image=_ellipse_in_image(c, a, b, th, mask.shape))


def _centre_plausible(cc, outer, image_width: int) -> bool:
    """Whether the concentric-conic centre can be the image of the sign's centre, given how far
    perspective can move it from the outer ellipse's centre.

    A circle of image semi-axes a ≥ b, seen by a camera of focal length f, has its centre's image
    about ½·a·√(a² − b²)/f from its ellipse's centre — 22 px for a sign 0.65 m away turned 65° on
    a 900-px lens, where reading from the ellipse's centre drops a digit ("121" read as "21"); a
    fixed guard of 0.2·b threw those centres away. f is not known here: half the image width (a
    90° field of view, wider than a robot's stereo head) bounds it from below, and the offset may
    be twice the estimate plus a pixel. The old guard still admits any centre within 0.2·b (a
    small sign's centre noise); beyond both, the inner edge's fit is corrupt (clutter touching
    the white disk moved one by 5 px) and the ellipse's centre is kept.
    """
    c, a, b, _th = outer
    offset = math.hypot(cc[0] - c[0], cc[1] - c[1])
    if offset < 0.2 * b:
        return True
    expected = 0.5 * a * math.sqrt(max(a * a - b * b, 0.0)) / (0.5 * image_width)
    return offset <= 2.0 * expected + 1.0


def _ellipse_in_image(c, a, b, th, shape) -> bool:
    """Whether the ellipse's bounding box lies inside the image (a sign cut by the border is not wholly seen)."""
    H, W = shape
    ct, st = np.cos(th), np.sin(th)
    hx = np.hypot(a * ct, b * st)
    hy = np.hypot(a * st, b * ct)
    return bool(c[0] - hx >= 0.5 and c[1] - hy >= 0.5 and c[0] + hx <= W - 1.5 and c[1] + hy <= H - 1.5)


def _hull_distance(hull, pts) -> np.ndarray:
    """Signed distance of points to a convex polygon (negative inside), vectorised over hull edges."""
    h = hull.reshape(-1, 2).astype(np.float64)
    p0, p1 = h, np.roll(h, -1, axis=0)
    e = p1 - p0
    L = np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-9)
    # Every contour point is inside its own hull, and inside a convex polygon the distance to the
    # boundary is the smallest distance to an edge's line.
    d = np.abs((pts[:, None, 0] - p0[None, :, 0]) * e[None, :, 1] - (pts[:, None, 1] - p0[None, :, 1]) * e[None, :, 0]) / L
    return -np.min(d, axis=1)


def _near_hull(pts: np.ndarray, pts32: np.ndarray, within: float) -> np.ndarray:
    """Which contour points lie within `within` px of their convex hull's boundary: exactly
    `_hull_distance(hull, pts) > -within`, in fewer passes.

    Contour and hull points are integer pixels, so every cross product (p − p0)×e = p×e − p0×e is
    an exact integer in float64 in any order of evaluation (and the same for either direction of
    an edge). A long contour is first measured against its own edge only — the hull edge joining
    the hull vertices before and after it along the contour, which the minimum over all edges can
    only undercut — and only the points far from their own edge against every edge."""
    if pts.shape[0] < 400:  # a short contour: all edges at once is cheaper than the bookkeeping
        return _near_any_edge(pts, cv2.convexHull(pts32).reshape(-1, 2).astype(np.float64), within)
    idx = cv2.convexHull(pts32, returnPoints=False).reshape(-1)
    if idx.size >= 3:
        near = _near_own_edge(pts, idx, within)
        if near is not None:
            far = np.flatnonzero(~near)
            if far.size:
                near[far] = _near_any_edge(pts[far], pts[idx], within)
            return near
    return _near_any_edge(pts, pts[idx], within)


def _near_any_edge(pts: np.ndarray, h: np.ndarray, within: float) -> np.ndarray:
    """min over the polygon h's edges of each point's distance to the edge's line < within."""
    e = np.empty_like(h)
    e[:-1] = h[1:] - h[:-1]
    e[-1] = h[0] - h[-1]
    L = np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-9)
    normal = np.empty((2, h.shape[0]))
    normal[0] = e[:, 1]
    normal[1] = -e[:, 0]
    cross = pts @ normal
    cross -= h[:, 0] * e[:, 1] - h[:, 1] * e[:, 0]
    np.abs(cross, out=cross)
    cross /= L
    return cross.min(axis=1) < within


def _near_own_edge(pts: np.ndarray, idx: np.ndarray, within: float) -> np.ndarray | None:
    """Each contour point's distance to its own hull edge < within, or None when the hull's vertices
    are not met in hull order along the contour (a self-touching contour)."""
    n, m = pts.shape[0], idx.size
    if np.count_nonzero(np.diff(idx) < 0) + (idx[0] < idx[-1]) == 1:
        s = np.roll(idx, -int(np.argmin(idx)))            # increasing along the contour
    elif np.count_nonzero(np.diff(idx) > 0) + (idx[0] > idx[-1]) == 1:
        s = np.roll(idx[::-1], -int(np.argmin(idx[::-1])))
    else:
        return None
    lens = np.empty(m, np.intp)
    lens[:-1] = np.diff(s)
    lens[-1] = s[0] + n - s[-1]
    if np.any(lens <= 0):
        return None
    edge = np.repeat(np.arange(m), lens)                  # own edge of points s[0], s[0] + 1, … (cyclic)
    hv = pts[s]
    e = np.empty_like(hv)
    e[:-1] = hv[1:] - hv[:-1]
    e[-1] = hv[0] - hv[-1]
    L = np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-9)
    P = np.roll(pts, -int(s[0]), axis=0)
    A, E = hv[edge], e[edge]
    d = np.abs((P[:, 0] - A[:, 0]) * E[:, 1] - (P[:, 1] - A[:, 1]) * E[:, 0]) / L[edge]
    return np.roll(d < within, int(s[0]))


def _structure(hsv, mask, c, a, b, th, why=None):
    """Ring-structure checks on pixels sampled from the fitted ellipse; (ring fraction, quality,
    inside ring fraction) or None.

    Only pixels within 0.98 of the ellipse are ever looked at, so the sampled grid is cropped to the
    bounding box of that ellipse (same grid, same pixels, fewer to transform), and the checks that
    need only the mask run first: most blobs that are not signs fail them."""
    def reject(reason):
        if why is not None:
            why.append(reason)
        return None

    H, W = mask.shape
    r = int(np.ceil(a)) + 2
    x0, x1 = int(max(0, np.floor(c[0]) - r)), int(min(W, np.ceil(c[0]) + r + 1))
    y0, y1 = int(max(0, np.floor(c[1]) - r)), int(min(H, np.ceil(c[1]) + r + 1))
    if x1 - x0 < 4 or y1 - y0 < 4:
        return reject("roi")
    # A large sign's fractions are measured on every k-th pixel (≥ STRUCTURE_SAMPLES_ACROSS across
    # the sign): the same statistics at a fraction of the cost.
    k = max(1, int(2 * a // STRUCTURE_SAMPLES_ACROSS))
    ct, st = np.cos(th), np.sin(th)
    # grid columns/rows of x0 + j·k that can hold a point with rho < 0.98 (one pixel to spare)
    hx = 0.98 * math.hypot(a * ct, b * st) + 1.0
    hy = 0.98 * math.hypot(a * st, b * ct) + 1.0
    jx0 = max(0, math.ceil((c[0] - hx - x0) / k))
    jx1 = min(-(-(x1 - x0) // k), math.floor((c[0] + hx - x0) / k) + 1)
    jy0 = max(0, math.ceil((c[1] - hy - y0) / k))
    jy1 = min(-(-(y1 - y0) // k), math.floor((c[1] + hy - y0) / k) + 1)
    if jx1 <= jx0 or jy1 <= jy0:
        return reject("annulus too small")
    xs, xe = x0 + jx0 * k, x0 + jx1 * k
    ys, ye = y0 + jy0 * k, y0 + jy1 * k
    # the ellipse's own coordinates of the sampled grid, by broadcasting (no point list)
    dx = (np.arange(xs, xe, k, dtype=np.float64) - c[0])[None, :]
    dy = (np.arange(ys, ye, k, dtype=np.float64) - c[1])[:, None]
    ex = (dx * ct + dy * st) / a
    ey = (dy * ct - dx * st) / b
    rho2 = ex * ex + ey * ey  # the squared normalised radius, compared via _sq_below/_sq_above
    m = mask[ys:ye:k, xs:xe:k] > 0

    inside = rho2 < _INSIDE  # rho < 0.62
    n_in = int(np.count_nonzero(inside))
    if n_in < 10:
        return reject("inside too small")
    m_inside = m & inside
    inside_ring = np.count_nonzero(m_inside) / n_in
    if inside_ring > 0.12:
        return reject(f"inside is ring-coloured ({inside_ring:.2f})")  # a violet disk, not a ring

    annulus = (rho2 > _ANNULUS[0]) & (rho2 < _ANNULUS[1])  # 0.82 < rho < 0.95
    if np.count_nonzero(annulus) < 8:
        annulus = (rho2 > _ANNULUS_WIDE[0]) & (rho2 < _ANNULUS_WIDE[1])  # 0.78 < rho < 0.98
    if np.count_nonzero(annulus) < 6:
        return reject("annulus too small")
    # ring fraction by angle bins: occlusion removes whole sectors
    bins = 24
    # angles only of the annulus pixels (the ROI's other pixels never need one)
    m_annulus = m[annulus]
    idx = ((np.arctan2(ey[annulus], ex[annulus]) + np.pi) / (2 * np.pi) * bins).astype(int) % bins
    hits = np.bincount(idx[m_annulus], minlength=bins)
    counts = np.bincount(idx, minlength=bins)
    ok_bins = counts > 0
    ring_bins = (hits[ok_bins] / counts[ok_bins]) > 0.5
    ring_frac = np.count_nonzero(ring_bins) / ring_bins.size if ring_bins.size else 0.0
    if ring_frac < 0.5:
        return reject(f"ring fraction {ring_frac:.2f}")

    hsv_roi = hsv[ys:ye:k, xs:xe:k]
    v_roi = hsv_roi[..., 2]
    v_in = v_roi[inside].astype(np.float32)
    s_in = hsv_roi[..., 1][inside].astype(np.float32)
    ring_px = v_roi[annulus][m_annulus]
    v_ring = _median(ring_px) if ring_px.size else 255.0
    v_ref = _percentile(v_in, 90.0)
    if v_ref < 0.55 * v_ring:
        return reject(f"inside not bright ({v_ref:.0f} vs ring {v_ring:.0f})")  # not the white disk
    white = (s_in < 90) & (v_in > 0.65 * v_ref)
    dark = v_in < 0.5 * v_ref
    white_frac = float(np.count_nonzero(white) / white.size)
    dark_frac = float(np.count_nonzero(dark) / dark.size)
    if white_frac < 0.35 or not 0.02 <= dark_frac <= 0.55:
        return reject(f"white/dark fractions white={white_frac:.2f} dark={dark_frac:.2f}")
    quality = _clip(ring_frac, 0.0, 1.0) * _clip(white_frac / 0.6, 0.0, 1.0)
    return ring_frac, quality, float(inside_ring)


def _suppress_duplicates(dets: list[Detection]) -> list[Detection]:
    dets = sorted(dets, key=lambda d: -d.radius_px)
    kept: list[Detection] = []
    for d in dets:
        if any(np.hypot(d.center_px[0] - k.center_px[0], d.center_px[1] - k.center_px[1]) < 0.5 * k.radius_px
               for k in kept):
            continue
        kept.append(d)
    return kept
