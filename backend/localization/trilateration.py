"""Global position from ranges to known landmarks: paper §2.2, eq. 5–8, and the two-landmark
update of §2.2 (continuity with a prior pose).

Three solvers over the same circle equations (eq. 5):

* :func:`trilaterate_linear` — the paper's differenced linear solve (eq. 6–8), generalised from
  three landmarks to N ≥ 3 by least squares. It is exact for consistent ranges but weights the
  *squared* ranges, so inconsistent ranges pull it off the range-residual optimum.
* :func:`trilaterate` — Gauss–Newton on the range residuals ``‖p − L_i‖ − D_i`` weighted by
  ``1/σ_i``, seeded by the linear solve; it returns a covariance and the residuals, and refuses a
  fix whose residuals no intersection can explain.
* :func:`two_landmark_update` — both intersections of two circles; the one nearest the prior.

Degenerate input never yields a pose: it raises a :class:`GeometryError` subclass.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Range standard deviation (m) assumed when the caller gives none: the paper's landmark fixes
#: are good to ±3 cm within 2 m, and stereo range error grows with range, so 5 cm is a
#: deliberately cautious default. Callers with a stereo model should pass their own sigmas.
DEFAULT_RANGE_SIGMA = 0.05

#: Singular-value ratio of the centred landmark layout below which it counts as collinear.
#: Relative, so the same layout is accepted or refused whatever its size or units.
COLLINEAR_TOL = 1e-3

#: A residual beyond this many sigmas means the ranges describe no common point.
RESIDUAL_GATE = 5.0


class GeometryError(ValueError):
    """A geometric problem has no trustworthy answer for the given input."""


class TooFewLandmarks(GeometryError):
    """Fewer independent landmarks (or reads) than the problem needs."""


class CollinearLandmarks(GeometryError):
    """The landmarks lie on (or very near) one line, so the fix is not determined."""


class InvalidMeasurement(GeometryError):
    """A measurement is NaN, infinite, negative, or has the wrong shape."""


class NoIntersection(GeometryError):
    """The measured ranges are inconsistent: the circles cannot meet."""


@dataclass(frozen=True)
class TrilaterationFix:
    """A position fix in ``map``: ``xy`` (m), ``cov`` (2×2, m²), signed range ``residuals`` (m),
    Gauss–Newton ``iterations`` and the weighted sum of squared residuals ``chi2``."""

    xy: np.ndarray
    cov: np.ndarray
    residuals: np.ndarray
    iterations: int
    chi2: float = 0.0


@dataclass(frozen=True)
class TwoLandmarkFix:
    """The chosen circle intersection ``xy`` with ``cov``; ``other_xy`` is the rejected one and
    ``ambiguous`` says the prior could not tell them apart (see :func:`two_landmark_update`)."""

    xy: np.ndarray
    cov: np.ndarray
    ambiguous: bool
    other_xy: np.ndarray


def _as_landmarks(landmarks, ranges, min_count: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        L = np.asarray(landmarks, dtype=float)
        D = np.asarray(ranges, dtype=float)
    except (TypeError, ValueError):
        raise InvalidMeasurement("landmarks and ranges must be numbers") from None
    if L.ndim != 2 or L.shape[1] != 2:
        raise InvalidMeasurement(f"landmarks must have shape (N, 2), got {L.shape}")
    if D.shape != (L.shape[0],):
        raise InvalidMeasurement(f"need one range per landmark: {L.shape[0]} landmarks, ranges shape {D.shape}")
    if L.shape[0] < min_count:
        raise TooFewLandmarks(f"need at least {min_count} landmarks, got {L.shape[0]}")
    if not np.isfinite(L).all():
        raise InvalidMeasurement("landmark coordinates must be finite")
    if not np.isfinite(D).all():
        raise InvalidMeasurement(f"ranges must be finite, got {D.tolist()}")
    if (D < 0.0).any():
        raise InvalidMeasurement(f"ranges must be non-negative, got {D.tolist()}")
    return L, D


def _as_sigmas(sigmas, n: int) -> np.ndarray:
    if sigmas is None:
        return np.full(n, DEFAULT_RANGE_SIGMA)
    s = np.asarray(sigmas, dtype=float)
    s = np.full(n, float(s)) if s.ndim == 0 else s.copy()
    if s.shape != (n,):
        raise InvalidMeasurement(f"need one range sigma per landmark ({n}), got shape {s.shape}")
    if not np.isfinite(s).all() or (s <= 0.0).any():
        raise InvalidMeasurement(f"range sigmas must be positive and finite, got {s.tolist()}")
    return s


def _spread_ratio(L: np.ndarray) -> float:
    """Smallest over largest singular value of the centred landmark layout (0 = on one line).

    The 2×2 scatter matrix's eigenvalues in closed form: cheaper than an SVD for N points.
    """
    c = L - L.mean(axis=0)
    sxx, syy, sxy = float(c[:, 0] @ c[:, 0]), float(c[:, 1] @ c[:, 1]), float(c[:, 0] @ c[:, 1])
    half_tr = 0.5 * (sxx + syy)
    root = math.hypot(0.5 * (sxx - syy), sxy)
    lam_max, lam_min = half_tr + root, max(half_tr - root, 0.0)
    return 0.0 if lam_max <= 0.0 else math.sqrt(lam_min / lam_max)


def _check_not_collinear(L: np.ndarray, tol: float) -> None:
    ratio = _spread_ratio(L)
    if ratio < tol:
        raise CollinearLandmarks(
            f"landmarks are collinear (spread ratio {ratio:.2e} < {tol:.0e}); "
            "a position needs three landmarks off one line")


def _check_pairwise_meet(L: np.ndarray, D: np.ndarray, sig: np.ndarray, gate: float) -> None:
    """Two circles meet iff |D_i − D_j| ≤ ‖L_i − L_j‖ ≤ D_i + D_j (within ``gate`` sigmas)."""
    i, j = np.triu_indices(len(D), 1)
    dx, dy = L[i, 0] - L[j, 0], L[i, 1] - L[j, 1]
    sep = np.sqrt(dx * dx + dy * dy)
    tol = gate * np.sqrt(sig[i] ** 2 + sig[j] ** 2)
    apart = sep > D[i] + D[j] + tol
    inside = sep < np.abs(D[i] - D[j]) - tol
    if apart.any():
        k = int(np.argmax(apart))
        raise NoIntersection(
            f"ranges {D[i[k]]:.3f} m and {D[j[k]]:.3f} m cannot reach landmarks {sep[k]:.3f} m apart")
    if inside.any():
        k = int(np.argmax(inside))
        raise NoIntersection(
            f"ranges {D[i[k]]:.3f} m and {D[j[k]]:.3f} m differ by more than the "
            f"{sep[k]:.3f} m between their landmarks (one circle inside the other)")


def trilaterate_linear(landmarks, ranges, collinear_tol: float = COLLINEAR_TOL) -> np.ndarray:
    """The paper's differenced linear solve (eq. 6–8) for N ≥ 3 landmarks.

    Subtracting the first circle from the others (eq. 6) leaves, with x = x_O1 − x_O,
    ``2Δx_i·x + 2Δy_i·y = D_i² − D_1² − Δx_i² − Δy_i²``; for N = 3 this is eq. 7 solved by
    Cramer's rule and eq. 8 gives ``x_O = x_O1 − x``. For N > 3 the rows are solved by least
    squares. The landmarks are centred first so large map coordinates lose no precision.
    """
    L, D = _as_landmarks(landmarks, ranges, 3)
    _check_not_collinear(L, collinear_tol)
    origin = L.mean(axis=0)
    Lc = L - origin
    delta = Lc[1:] - Lc[0]
    A = 2.0 * delta
    rhs = D[1:] ** 2 - D[0] ** 2 - np.sum(delta ** 2, axis=1)
    # Normal equations of the differenced rows (exactly eq. 7's Cramer solution when N = 3).
    axx, axy, ayy = float(A[:, 0] @ A[:, 0]), float(A[:, 0] @ A[:, 1]), float(A[:, 1] @ A[:, 1])
    bx, by = float(A[:, 0] @ rhs), float(A[:, 1] @ rhs)
    det = axx * ayy - axy * axy
    sol = np.array([(ayy * bx - axy * by) / det, (axx * by - axy * bx) / det])
    return Lc[0] - sol + origin


def trilaterate(landmarks, ranges, sigmas=None, initial=None, *, gate: float = RESIDUAL_GATE,
                collinear_tol: float = COLLINEAR_TOL, max_iterations: int = 50) -> TrilaterationFix:
    """Weighted range-residual least squares over eq. 5 (Gauss–Newton), N ≥ 3.

    Minimises ``Σ ((‖p − L_i‖ − D_i)/σ_i)²`` from ``initial`` (default: the linear solve of
    eq. 6–8). The covariance is ``(JᵀWJ)⁻¹`` at the optimum, scaled by the reduced χ²
    ``χ²/(N − 2)`` when that exceeds 1, so ranges that disagree (like the paper's Table 1) widen
    the fix instead of hiding in it. Raises :class:`NoIntersection` when two circles cannot
    meet or a residual exceeds ``gate`` sigmas — such ranges describe no point.
    """
    L, D = _as_landmarks(landmarks, ranges, 3)
    sig = _as_sigmas(sigmas, len(D))
    _check_not_collinear(L, collinear_tol)
    _check_pairwise_meet(L, D, sig, gate)
    origin = L.mean(axis=0)
    Lc = L - origin
    if initial is None:
        p = trilaterate_linear(L, D, collinear_tol) - origin
    else:
        p0 = np.asarray(initial, dtype=float).reshape(-1)
        if p0.shape != (2,) or not np.isfinite(p0).all():
            raise InvalidMeasurement(f"initial must be a finite (x, y), got {initial!r}")
        p = p0 - origin
    w2 = 1.0 / (sig * sig)
    lx, ly = Lc[:, 0], Lc[:, 1]
    scale = max(float(D.max()), float(np.abs(Lc).max()), 1e-9)
    tiny = 1e-12 * scale

    def evaluate(q):
        dx, dy = q[0] - lx, q[1] - ly
        dist = np.sqrt(dx * dx + dy * dy)
        r = dist - D
        return dx, dy, np.maximum(dist, tiny), r, float(w2 @ (r * r))

    def normal_equations(dx, dy, dist):
        # J rows are unit vectors from each landmark to p; H = JᵀWJ as three sums.
        ux, uy = dx / dist, dy / dist
        return ux, uy, float(w2 @ (ux * ux)), float(w2 @ (ux * uy)), float(w2 @ (uy * uy))

    dx, dy, dist, r, cost = evaluate(p)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        ux, uy, hxx, hxy, hyy = normal_equations(dx, dy, dist)
        wr = w2 * r
        gx, gy = float(ux @ wr), float(uy @ wr)
        det = hxx * hyy - hxy * hxy
        if det <= 1e-18 * (hxx + hyy) ** 2:
            break
        step = np.array([-(hyy * gx - hxy * gy) / det, -(hxx * gy - hxy * gx) / det])
        # Backtrack so each accepted step lowers the cost (GN can overshoot far from the optimum).
        t = 1.0
        while True:
            cand = evaluate(p + t * step)
            if cand[4] <= cost or t < 1e-6:
                break
            t *= 0.5
        moved = t * math.hypot(step[0], step[1])
        decrease = cost - cand[4]
        if cand[4] <= cost:
            p = p + t * step
            dx, dy, dist, r, cost = cand
        if moved < 1e-10 * scale or t < 1e-6 or decrease <= 1e-15 * max(cost, 1e-300):
            break

    ux, uy, hxx, hxy, hyy = normal_equations(dx, dy, dist)
    det = hxx * hyy - hxy * hxy
    if det <= 1e-12 * (hxx + hyy) ** 2:
        raise CollinearLandmarks("the robot and landmarks are aligned: the fix is undetermined")
    n = len(D)
    reduced_chi2 = cost / (n - 2) if n > 2 else 0.0
    cov = np.array([[hyy, -hxy], [-hxy, hxx]]) / det * max(1.0, reduced_chi2)
    worst = float((np.abs(r) / sig).max())
    if worst > gate:
        i = int(np.argmax(np.abs(r) / sig))
        raise NoIntersection(
            f"ranges are inconsistent: landmark {i} misses the best fit by {r[i]:+.3f} m "
            f"({worst:.1f} σ > {gate:g} σ)")
    return TrilaterationFix(xy=p + origin, cov=cov, residuals=r, iterations=iterations,
                            chi2=cost)


def circle_intersections(c1, r1: float, c2, r2: float, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Both intersections of two circles (equal when tangent). Circles that miss by up to ``tol``
    are treated as tangent at the point between them; beyond that :class:`NoIntersection`."""
    c1, c2 = np.asarray(c1, dtype=float), np.asarray(c2, dtype=float)
    base = c2 - c1
    sep = float(np.hypot(*base))
    if sep == 0.0:
        raise CollinearLandmarks("the two landmarks coincide: their circles give no fix")
    if sep > r1 + r2 + tol:
        raise NoIntersection(f"ranges {r1:.3f} m and {r2:.3f} m cannot reach landmarks {sep:.3f} m apart")
    if sep < abs(r1 - r2) - tol:
        raise NoIntersection(
            f"ranges {r1:.3f} m and {r2:.3f} m differ by more than the {sep:.3f} m between the landmarks")
    u = base / sep
    a = (r1 * r1 - r2 * r2 + sep * sep) / (2.0 * sep)
    h2 = r1 * r1 - a * a
    if h2 < 0.0:
        # Near miss within tol: take the point halfway between the circles' closest points,
        # all of which lie on the line through the centres (offsets ±r1 and sep ± r2 along u).
        pairs = [(abs(s1 - s2), 0.5 * (s1 + s2)) for s1 in (r1, -r1) for s2 in (sep + r2, sep - r2)]
        a = min(pairs)[1]
        h2 = 0.0
    h = math.sqrt(h2)
    foot = c1 + a * u
    perp = np.array([-u[1], u[0]])
    return foot + h * perp, foot - h * perp


def two_landmark_update(landmarks, ranges, prior_xy, sigmas=None, *, prior_sigma: float | None = None,
                        gate: float = RESIDUAL_GATE) -> TwoLandmarkFix:
    """Position from two landmarks and a prior (paper §2.2: "update the current position of the
    mobile robot with only two detected landmarks" using the continuity of the coordinates).

    Two circles (eq. 5 with two rows) meet in two mirror points across the line through the
    landmarks; the one nearest ``prior_xy`` is returned. Ambiguity rule: with ``d_near`` and
    ``d_far`` the prior's distances to the two candidates, the choice is ``ambiguous`` when
    ``d_far − d_near < margin`` where ``margin = 3·prior_sigma`` if the prior's standard deviation
    is given, else a quarter of the candidates' separation. (``d_far − d_near`` is 0 for a prior on
    the landmark line and reaches the separation for a prior beyond a candidate.) Candidates closer
    together than the range noise are one fix, never ambiguous. Circles that miss each other by
    more than ``gate`` combined sigmas raise :class:`NoIntersection`; nearer misses are treated as
    tangent.
    """
    L, D = _as_landmarks(landmarks, ranges, 2)
    if L.shape[0] != 2:
        raise InvalidMeasurement(f"two_landmark_update takes exactly 2 landmarks, got {L.shape[0]}")
    sig = _as_sigmas(sigmas, 2)
    prior = np.asarray(prior_xy, dtype=float).reshape(-1)
    if prior.shape != (2,) or not np.isfinite(prior).all():
        raise InvalidMeasurement(f"prior_xy must be a finite (x, y), got {prior_xy!r}")
    if prior_sigma is not None and not (math.isfinite(prior_sigma) and prior_sigma > 0):
        raise InvalidMeasurement(f"prior_sigma must be positive, got {prior_sigma!r}")
    tol = gate * math.hypot(sig[0], sig[1])
    p1, p2 = circle_intersections(L[0], D[0], L[1], D[1], tol)
    d1, d2 = float(np.hypot(*(p1 - prior))), float(np.hypot(*(p2 - prior)))
    near, far, d_near, d_far = (p1, p2, d1, d2) if d1 <= d2 else (p2, p1, d2, d1)
    separation = float(np.hypot(*(p1 - p2)))
    margin = 3.0 * prior_sigma if prior_sigma is not None else 0.25 * separation
    ambiguous = separation > math.hypot(sig[0], sig[1]) and (d_far - d_near) < margin

    # Linearised covariance (JᵀWJ)⁻¹; near tangency J is singular along the landmark line's
    # normal, so a weak prior of one range's size bounds that direction instead of inf.
    diff = near - L
    dist = np.maximum(np.hypot(diff[:, 0], diff[:, 1]), 1e-12)
    J = diff / dist[:, None]
    info = (J / (sig ** 2)[:, None]).T @ J + np.eye(2) / max(float(np.max(D)), 1e-3) ** 2
    cov = np.linalg.inv(info)
    return TwoLandmarkFix(xy=near, cov=0.5 * (cov + cov.T), ambiguous=bool(ambiguous), other_xy=far)
