"""Robot centre from floor RFID tags: paper §3.2, eq. 20–27, and a multi-read pose fix.

The paper mounts three short-range readers (left, middle, right) under the robot; a tag stores
its own map coordinates, so one read pins the reader's antenna over the tag, and the robot centre
follows from the reader's offset and the robot's deflection angle α from the pantry side's normal
(eq. 20–22 for side n = 0, eq. 24–26 for sides n = 0..3). Offsets (§3.2, mm in the paper):
``l1 = 129.7 + 30 − 20.38/2 = 149.51`` (middle reader, along the robot axis), ``l2 = 129.7 −
20.38/2 = 119.51`` and ``d = 45`` (left/right readers, along and across the axis).

Handedness: read in a right-handed map (REP 103), eq. 24–26 describe a robot whose heading is
``yaw = −π/2 − (nπ/2 + α)`` (side 0: facing −y) with the middle reader at (l1, 0) in base_link
and the paper's *left* reader at (l2, −d) — on the robot's right. The paper's figures use a
mirrored (left-handed, clockwise-angle) frame, as its eq. 9–13 do, so its labels are mirrored
against ours. :func:`robot_centre_from_tag` keeps the equations verbatim;
:func:`paper_equivalent` gives the base_link reader position and yaw at which
:func:`robot_centre_from_tag_general` (what the pipeline uses, with the robot file's reader
positions) reproduces them.

Beyond the paper, :func:`fix_from_tag_reads` solves (x, y, yaw) from two or more reads in a short
window with odometry between them — no gyroscope zero needed. Time each read at the middle of its
pass over the tag: the first read of a pass sits up to half the read window before the tag, on
the same side for every tag, and that bias does not average out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from .frames import SE2, rot2
from .trilateration import GeometryError, InvalidMeasurement, NoIntersection, TooFewLandmarks

#: Standard deviation (m, per axis) of the reader-centre-over-tag-centre assumption. A read
#: happens anywhere the 2.2 cm antenna overlaps the 2.8 cm tag enough (paper §4.1); treating the
#: offset as uniform over the tag's width gives σ = size/√12.
TAG_SIZE = 0.028
TAG_POSITION_SIGMA = TAG_SIZE / math.sqrt(12.0)

#: A read whose residual exceeds this many sigmas cannot belong to one rigid pose.
READ_GATE = 5.0

READERS = ("left", "middle", "right")


@dataclass(frozen=True)
class ReaderOffsets:
    """The paper's reader offsets in metres: ``l1`` (middle reader from the centre along the
    axis), ``l2`` (left/right readers along the axis) and ``d`` (left/right across the axis)."""

    l1: float
    l2: float
    d: float


#: §3.2: l1 = 149.51 mm, l2 = 119.51 mm, d = 45 mm.
PAPER_OFFSETS = ReaderOffsets(l1=(129.7 + 30.0 - 20.38 / 2) / 1000.0,
                              l2=(129.7 - 20.38 / 2) / 1000.0,
                              d=45.0 / 1000.0)


def _xy(name: str, v) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidMeasurement(f"{name} must be (x, y) numbers, got {v!r}") from None
    if a.shape != (2,) or not np.isfinite(a).all():
        raise InvalidMeasurement(f"{name} must be a finite (x, y), got {v!r}")
    return a


def _side(side) -> int:
    if isinstance(side, bool) or not isinstance(side, (int, np.integer)) or not 0 <= int(side) <= 3:
        raise InvalidMeasurement(f"pantry side n must be 0, 1, 2 or 3, got {side!r}")
    return int(side)


def robot_centre_from_tag(tag_xy, reader: str, side: int = 0, offsets: ReaderOffsets = PAPER_OFFSETS,
                          alpha: float = 0.0) -> np.ndarray:
    """Robot centre (x0, y0) from a tag at ``tag_xy`` read by ``reader``, verbatim eq. 24–26
    (eq. 20–22 when n = 0), with φ = nπ/2 + α:

    * middle (eq. 25): ``x0 = x + l1 sin φ``, ``y0 = y + l1 cos φ``
    * left (eq. 24):   ``x0 = x + l2 sin φ + d cos φ``, ``y0 = y + l2 cos φ − d sin φ``
    * right (eq. 26):  ``x0 = x + l2 sin φ − d cos φ``, ``y0 = y + l2 cos φ + d sin φ``

    ``alpha`` is the paper's deflection angle between the robot and the side's normal (rad).
    """
    x, y = _xy("tag_xy", tag_xy)
    n = _side(side)
    a = float(alpha)
    if not math.isfinite(a):
        raise InvalidMeasurement(f"alpha must be finite, got {alpha!r}")
    phi = 0.5 * math.pi * n + a
    s, c = math.sin(phi), math.cos(phi)
    if reader == "middle":
        return np.array([x + offsets.l1 * s, y + offsets.l1 * c])
    if reader == "left":
        return np.array([x + offsets.l2 * s + offsets.d * c, y + offsets.l2 * c - offsets.d * s])
    if reader == "right":
        return np.array([x + offsets.l2 * s - offsets.d * c, y + offsets.l2 * c + offsets.d * s])
    raise InvalidMeasurement(f"reader must be one of {', '.join(READERS)}, got {reader!r}")


def paper_equivalent(reader: str, side: int = 0, alpha: float = 0.0,
                     offsets: ReaderOffsets = PAPER_OFFSETS) -> tuple[np.ndarray, float]:
    """(reader position in base_link, yaw in a right-handed map) at which
    :func:`robot_centre_from_tag_general` equals eq. 24–26 for this reader, side and α."""
    n = _side(side)
    positions = {"middle": (offsets.l1, 0.0), "left": (offsets.l2, -offsets.d), "right": (offsets.l2, offsets.d)}
    if reader not in positions:
        raise InvalidMeasurement(f"reader must be one of {', '.join(READERS)}, got {reader!r}")
    yaw = -0.5 * math.pi - (0.5 * math.pi * n + float(alpha))
    return np.array(positions[reader]), math.remainder(yaw, 2 * math.pi)


def deflection_angle(object_xy, centre_xy, k: int = 1, absolute: bool = False) -> float:
    """The deflection angle β between the robot and the object (eq. 27; eq. 23 when
    ``absolute``): ``β = k·arctan((x_m − x0)/(y_m − y0))`` with k = ±1 chosen by the side.

    A zero denominator gives ±π/2 (the object is straight across); coincident points raise.
    """
    if k not in (1, -1):
        raise InvalidMeasurement(f"k must be 1 or -1, got {k!r}")
    xm, ym = _xy("object_xy", object_xy)
    x0, y0 = _xy("centre_xy", centre_xy)
    dx, dy = xm - x0, ym - y0
    if dx == 0.0 and dy == 0.0:
        raise InvalidMeasurement("the object and the robot centre coincide: the deflection angle is undefined")
    beta = math.copysign(0.5 * math.pi, dx) if dy == 0.0 else math.atan(dx / dy)
    if absolute:
        beta = abs(beta)
    return k * beta


def robot_centre_from_tag_general(tag_xy, reader_xy_base, yaw: float) -> np.ndarray:
    """Robot centre for any heading: the reader at ``reader_xy_base`` (base_link) sits over the
    tag, so ``centre = tag − R(yaw)·reader_xy_base`` (eq. 24–26 for any yaw and reader)."""
    t = _xy("tag_xy", tag_xy)
    r = _xy("reader_xy_base", reader_xy_base)
    yaw = float(yaw)
    if not math.isfinite(yaw):
        raise InvalidMeasurement(f"yaw must be finite, got {yaw!r}")
    return t - rot2(yaw) @ r


def centre_from_tag_with_cov(tag_xy, reader_xy_base, yaw: float, sigma_yaw: float,
                             sigma_tag: float = TAG_POSITION_SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """:func:`robot_centre_from_tag_general` with its 2×2 covariance from the tag size and a
    heading known to ``sigma_yaw`` (e.g. the estimator's heading)."""
    if not (math.isfinite(sigma_yaw) and sigma_yaw >= 0 and math.isfinite(sigma_tag) and sigma_tag >= 0):
        raise InvalidMeasurement("sigma_yaw and sigma_tag must be non-negative")
    centre = robot_centre_from_tag_general(tag_xy, reader_xy_base, yaw)
    j_yaw = -(rot2(float(yaw) + 0.5 * math.pi) @ _xy("reader_xy_base", reader_xy_base))
    cov = sigma_tag ** 2 * np.eye(2) + sigma_yaw ** 2 * np.outer(j_yaw, j_yaw)
    return centre, cov


@dataclass(frozen=True)
class RfidRead:
    """One tag read for :func:`fix_from_tag_reads`: the tag's map position, the reading reader's
    antenna position in base_link, and ``T_ref_base`` — the robot's odometry pose at the read,
    relative to the window's reference time — with its optional 3×3 covariance."""

    tag_xy: tuple[float, float]
    reader_xy: tuple[float, float]
    T_ref_base: SE2 = field(default_factory=SE2.identity)
    cov_ref_base: np.ndarray | None = None


def _as_read(item) -> RfidRead:
    if isinstance(item, RfidRead):
        return item
    if isinstance(item, (tuple, list)) and 2 <= len(item) <= 4:
        return RfidRead(*item)
    raise InvalidMeasurement(f"a tag read must be RfidRead or (tag_xy, reader_xy, T_ref_base[, cov]), got {item!r}")


def fix_from_tag_reads(reads: Iterable, sigma_tag: float = TAG_POSITION_SIGMA, *,
                       gate: float = READ_GATE) -> tuple[SE2, np.ndarray]:
    """Pose ``T_map_ref`` (x, y, yaw at the reference time) and its 3×3 covariance from ≥ 2 reads.

    Each read says ``tag_i = t + R(yaw)·q_i`` with ``q_i = T_ref_base,i · reader_xy,i``, the
    antenna's position in the reference frame. That is a 2D rigid registration: the closed-form
    weighted Procrustes solution seeds two Gauss–Newton steps that use the full per-read
    covariance ``σ_tag² I + R Σ_q,i Rᵀ`` (Σ_q,i from the odometry covariance). The covariance
    is ``(Σ J_iᵀ Σ_i⁻¹ J_i)⁻¹`` scaled by the reduced χ² over 2N − 3 degrees of freedom when the
    reads disagree. Reads whose antenna positions span less than ~2 σ_tag cannot fix the yaw
    (:class:`TooFewLandmarks`); a read that misses the fitted pose by more than ``gate`` sigmas
    raises :class:`NoIntersection`.
    """
    items: Sequence[RfidRead] = [_as_read(r) for r in reads]
    if len(items) < 2:
        raise TooFewLandmarks(f"an RFID pose fix needs at least 2 tag reads, got {len(items)}")
    if not (math.isfinite(sigma_tag) and sigma_tag > 0):
        raise InvalidMeasurement(f"sigma_tag must be positive, got {sigma_tag!r}")
    P = np.array([_xy("tag_xy", r.tag_xy) for r in items])
    Q = np.empty_like(P)
    Sq = np.zeros((len(items), 2, 2))
    for i, r in enumerate(items):
        if not isinstance(r.T_ref_base, SE2):
            raise InvalidMeasurement("T_ref_base must be an SE2")
        reader = _xy("reader_xy", r.reader_xy)
        Q[i] = r.T_ref_base.apply(reader)
        if r.cov_ref_base is not None:
            C = np.asarray(r.cov_ref_base, dtype=float)
            if C.shape != (3, 3) or not np.isfinite(C).all():
                raise InvalidMeasurement("cov_ref_base must be a finite 3×3 matrix")
            G = np.column_stack([np.eye(2), rot2(r.T_ref_base.yaw + 0.5 * math.pi) @ reader])
            Sq[i] = G @ C @ G.T
    n = len(items)
    # Weighted Procrustes with isotropic weights (closed form).
    w = 1.0 / (sigma_tag ** 2 + 0.5 * np.trace(Sq, axis1=1, axis2=2))
    qbar = (w[:, None] * Q).sum(0) / w.sum()
    pbar = (w[:, None] * P).sum(0) / w.sum()
    qc, pc = Q - qbar, P - pbar
    spread = math.sqrt(float((w * np.sum(qc ** 2, axis=1)).sum() / w.sum()))
    if spread < 2.0 * sigma_tag:
        raise TooFewLandmarks(
            f"the reads' antenna positions span only {spread * 1000:.1f} mm (< 2 σ_tag); "
            "they fix the position but not the heading — move between reads or use another reader")
    yaw = math.atan2(float((w * (qc[:, 0] * pc[:, 1] - qc[:, 1] * pc[:, 0])).sum()),
                     float((w * (qc[:, 0] * pc[:, 0] + qc[:, 1] * pc[:, 1])).sum()))
    t = pbar - rot2(yaw) @ qbar

    def normal_equations(t, yaw):
        # All reads at once: S_i = σ²I + R Σ_q,i Rᵀ, W_i = S_i⁻¹ (2×2 closed form),
        # J_i = [I | R'·q_i], H = Σ J_iᵀ W_i J_i, g = Σ J_iᵀ W_i r_i.
        R, dR = rot2(yaw), rot2(yaw + 0.5 * math.pi)
        S = np.einsum("ab,nbc,dc->nad", R, Sq, R)
        S[:, 0, 0] += sigma_tag ** 2
        S[:, 1, 1] += sigma_tag ** 2
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        W = np.empty_like(S)
        W[:, 0, 0], W[:, 1, 1] = S[:, 1, 1] / det, S[:, 0, 0] / det
        W[:, 0, 1], W[:, 1, 0] = -S[:, 0, 1] / det, -S[:, 1, 0] / det
        r = t + Q @ R.T - P                       # (n, 2) residuals
        c = Q @ dR.T                              # (n, 2) ∂r/∂yaw
        Wr, Wc = np.einsum("nab,nb->na", W, r), np.einsum("nab,nb->na", W, c)
        H = np.empty((3, 3))
        H[:2, :2] = W.sum(axis=0)
        H[:2, 2] = H[2, :2] = Wc.sum(axis=0)
        H[2, 2] = float(np.sum(c * Wc))
        g = np.array([*Wr.sum(axis=0), float(np.sum(c * Wr))])
        e = np.sum(r * Wr, axis=1)
        return H, g, float(e.sum()), np.sqrt(e)

    for _ in range(2):
        H, g, chi2, res = normal_equations(t, yaw)
        delta = -np.linalg.solve(H, g)
        t, yaw = t + delta[:2], yaw + float(delta[2])
    H, g, chi2, res = normal_equations(t, yaw)
    worst = int(np.argmax(res))
    if res[worst] > gate:
        raise NoIntersection(
            f"tag read {worst} is {res[worst]:.1f} σ from the pose the other reads imply "
            f"(> {gate:g} σ): a misread tag, wrong map coordinates or odometry slip")
    dof = 2 * n - 3
    try:
        cov = np.linalg.inv(H) * max(1.0, chi2 / dof)
    except np.linalg.LinAlgError:   # pragma: no cover - excluded by the spread check
        raise GeometryError("the tag reads do not determine a pose") from None
    return SE2(float(t[0]), float(t[1]), yaw), 0.5 * (cov + cov.T)
