"""Digit-level reading of a rectified sign: binarise, segment the digits, match each digit.

Paper §2.4, eq. 14–15 applied per character: the character image Y (one digit's cell of the
frontal disk) is correlated with a template T_i per digit class (zero-mean NCC, the gain- and
offset-invariant form of S_i), the best S_i wins if it clears λ and its margin over every other
digit is large enough.

* Templates: `signs.render_digit_sign` prints one digit of a k-digit number with exactly the
  layout, glyphs and resampling of the real sign (Hershey digits are monospaced and the layout
  depends only on the digit count), so a digit's template is that digit's ink on the printed sign.
* Segmentation: the canonical view (the frontal disk of `ocr.rectify_sign`) is binarised by Otsu's
  threshold inside the inner disk, small specks are dropped (connected components), and the
  digit count is the layout whose ink width (measured on the templates) the ink's horizontal
  extent matches; a width that matches no layout is no count at all.
* Matching: each digit cell is matched on its own over the in-plane rotations and ±2 canonical px
  of shift, so residual perspective and centring errors do not have to be explained by one global
  alignment of the whole sign.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from backend.vision.signs import _render_text_sign, render_digit_sign

_SIGN_PX = 64           # templates are rendered at 2·CANON_RADIUS
_CROP_OFFSET = 6        # the 52-px view's pixel 0 is the sign's pixel 6 (see ocr)
_VIEW = 52
_PAD = 2                # shift search ±_PAD view px around the nominal cell
_MARGIN_X, _MARGIN_Y = 1, 2
SEG_BAND_ROWS = 8       # segmentation looks at rows within ±8 px of the centre (text height ≤ 16)
SEG_MAX_X = 20.0        # and columns within ±20 px: the widest number's ink reaches ±19, the white disk ±24 and a close sign's perspective brings the ring nearer on one side
SEG_MIN_SPECK = 4       # ink components smaller than this (px) are noise
SEG_MIN_CONTRAST = 0.2  # ink at least 20 % darker than the paper (gain-invariant); noise on blank paper is not ink
SEG_TOLERANCE_PX = 4.0  # ink width this far outside every layout's range: no count
# Glyphs that are not digits, matched in each cell beside the ten digits: a letter or a symbol in
# the ring ("S", "B", "T", "J" look like 5, 8, 7, 3; far away "#" looks like 8 and "<" like 4) or a
# mirror-image digit (a single-sided print seen from behind, a wall mirror) is no table number.
# All of A–Z, a–z and the font's symbols that are not specks or lines, and each digit mirrored
# where a mirrored number puts it (cell j shows the mirror of cell k−1−j).
NON_DIGIT_LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz" + "#$%&?!@+=<>*/\\()[]{}^~"


def _grey(rgba: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgba[..., :3]), cv2.COLOR_RGB2GRAY).astype(np.float32)


_yy, _xx = np.mgrid[0:_VIEW, 0:_VIEW]
_SEG_BAND = (np.abs(_yy - (_VIEW - 1) / 2.0) <= SEG_BAND_ROWS) & (np.abs(_xx - (_VIEW - 1) / 2.0) <= SEG_MAX_X)
_TEXT_AREA = np.hypot(_xx - (_VIEW - 1) / 2.0, _yy - (_VIEW - 1) / 2.0) <= 22.0  # inside the white disk


@lru_cache(maxsize=64)
def _digit_crop(n_digits: int, position: int, digit: str) -> np.ndarray:
    g = _grey(render_digit_sign(n_digits, position, digit, _SIGN_PX))
    return g[_CROP_OFFSET:_CROP_OFFSET + _VIEW, _CROP_OFFSET:_CROP_OFFSET + _VIEW]


@dataclass(frozen=True)
class Cell:
    y0: int
    y1: int
    x0: int
    x1: int


@lru_cache(maxsize=4)
def layout(n_digits: int) -> tuple[Cell, ...]:
    """Each digit's window in view coordinates: the union of the ten digits' ink plus a margin."""
    cells = []
    for j in range(n_digits):
        ink = np.zeros((_VIEW, _VIEW), bool)
        for d in "0123456789":
            ink |= (_digit_crop(n_digits, j, d) < 200) & _TEXT_AREA
        ys, xs = np.nonzero(ink)
        cells.append(Cell(max(_PAD, ys.min() - _MARGIN_Y), min(_VIEW - _PAD, ys.max() + 1 + _MARGIN_Y),
                          max(_PAD, xs.min() - _MARGIN_X), min(_VIEW - _PAD, xs.max() + 1 + _MARGIN_X)))
    return tuple(cells)


@lru_cache(maxsize=4)
def ink_width_range(n_digits: int) -> tuple[int, int]:
    """(min, max) horizontal ink extent, canonical px, of the printed k-digit numbers."""
    lo = 1 if n_digits == 1 else 10 ** (n_digits - 1)
    widths = []
    for n in range(lo, 10 ** n_digits):
        text = str(n)
        ink = np.zeros((_VIEW, _VIEW), bool)
        for j, d in enumerate(text):
            ink |= (_digit_crop(n_digits, j, d) < 128) & _TEXT_AREA
        xs = np.nonzero(ink.any(axis=0))[0]
        widths.append(xs.max() - xs.min() + 1)
    return int(min(widths)), int(max(widths))


def _percentiles(x: np.ndarray, qs) -> list[float]:
    """np.percentile (linear interpolation) by one partial sort."""
    x = np.asarray(x, np.float64).ravel()
    pos = [(x.size - 1) * q / 100.0 for q in qs]
    idx = sorted({int(np.floor(p)) for p in pos} | {min(int(np.floor(p)) + 1, x.size - 1) for p in pos})
    part = np.partition(x, idx)
    out = []
    for p in pos:
        lo = int(np.floor(p))
        hi = min(lo + 1, x.size - 1)
        out.append(float(part[lo] + (p - lo) * (part[hi] - part[lo])))
    return out


def segment(view: np.ndarray) -> tuple[int | None, float]:
    """(digit count or None, ink width px) of a centred canonical view (float, 52×52)."""
    band = _SEG_BAND
    vals = view[band]
    lo, hi = float(vals.min()), float(vals.max())
    p_ink, p_paper = _percentiles(vals, (1.0, 95.0))
    if p_paper - p_ink < SEG_MIN_CONTRAST * max(float(p_paper), 1.0):
        return None, 0.0  # no ink darker than the paper by more than noise: nothing printed to count
    u8 = np.clip((view - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    thr, _ = cv2.threshold(u8[band].reshape(1, -1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    ink = ((u8 < thr) & band).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(ink, connectivity=8)
    keep = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= SEG_MIN_SPECK]
    if not keep:
        return None, 0.0
    x0 = min(stats[i, cv2.CC_STAT_LEFT] for i in keep)
    x1 = max(stats[i, cv2.CC_STAT_LEFT] + stats[i, cv2.CC_STAT_WIDTH] for i in keep)
    width = float(x1 - x0)
    best, best_dist = None, np.inf
    for k in (1, 2, 3):
        wlo, whi = ink_width_range(k)
        dist = max(wlo - width, width - whi, 0.0)
        if dist < best_dist:
            best, best_dist = k, dist
    return (best if best_dist <= SEG_TOLERANCE_PX else None), width


def centred_norms(G: np.ndarray) -> np.ndarray:
    """‖row − its mean‖ of each row of G (sums in float32, fast; their difference in float64): with
    zero-mean unit-norm templates T, NCC(T, row) = T·row / this, and the rows are never rewritten."""
    s = G.sum(axis=1).astype(np.float64)
    var = np.einsum("ij,ij->i", G, G).astype(np.float64) - s * s / G.shape[1]
    return np.sqrt(np.maximum(var, 0.0))


def _normalise(X: np.ndarray) -> np.ndarray:
    X = X - X.mean(axis=-1, keepdims=True)
    return X / np.maximum(np.linalg.norm(X, axis=-1, keepdims=True), 1e-6)


@lru_cache(maxsize=4096)
def _digit_templates(n_digits: int, position: int, sigma_q: int, leading: bool) -> tuple[str, np.ndarray]:
    """(digits, normalised template vectors) of one cell, blurred by sigma_q/20 canonical px."""
    cell = layout(n_digits)[position]
    digits = "123456789" if leading and n_digits > 1 else "0123456789"
    vecs = []
    for d in digits:
        t = cv2.GaussianBlur(_digit_crop(n_digits, position, d), (0, 0), sigma_q / 20.0)
        vecs.append(t[cell.y0:cell.y1, cell.x0:cell.x1].ravel())
    return digits, _normalise(np.stack(vecs)).astype(np.float32)


@dataclass
class DigitRead:
    digit: str
    score: float        # S of the best digit
    margin: float       # min relative margin over the other digits
    runner_up: str
    letter_gap: float = -1.0   # best letter's S − the digit's S (> 0: a letter fits better)
    mirror_gap: float = -1.0   # best mirror-image digit's S − the digit's S


@lru_cache(maxsize=512)
def _glyph_crop(n_digits: int, position: int, glyph: str, mirrored: bool) -> np.ndarray:
    """A non-digit glyph's view crop in one cell: a letter at `position`, or (mirrored) the mirror
    image of the sign with the digit `glyph` at position k−1−j."""
    text = [" "] * n_digits
    text[n_digits - 1 - position if mirrored else position] = glyph
    g = _grey(_render_text_sign("".join(text), _SIGN_PX))
    if mirrored:
        g = g[:, ::-1]
    return np.ascontiguousarray(g[_CROP_OFFSET:_CROP_OFFSET + _VIEW, _CROP_OFFSET:_CROP_OFFSET + _VIEW])


@lru_cache(maxsize=1024)
def _non_digit_templates(n_digits: int, position: int, sigma_q: int) -> np.ndarray:
    """The letters' then the mirror-image digits' normalised template vectors of one cell at one
    blur, one per column (cell px, len(NON_DIGIT_LETTERS) + 10)."""
    cell = layout(n_digits)[position]
    def vecs(glyphs, mirrored):
        V = [cv2.GaussianBlur(_glyph_crop(n_digits, position, ch, mirrored), (0, 0), sigma_q / 20.0)
             [cell.y0:cell.y1, cell.x0:cell.x1].ravel() for ch in glyphs]
        return _normalise(np.stack(V)).astype(np.float32)
    return np.ascontiguousarray(np.vstack([vecs(NON_DIGIT_LETTERS, False), vecs("0123456789", True)]).T)


@lru_cache(maxsize=64)
def _cell_gather(n_digits: int, position: int) -> np.ndarray:
    """Flat indices into a (52×52) view of the cell's pixels at every shift (±_PAD): (shifts, cell px)."""
    cell = layout(n_digits)[position]
    yy, xx = np.mgrid[cell.y0:cell.y1, cell.x0:cell.x1]
    return np.stack([(yy + dy).ravel() * _VIEW + (xx + dx).ravel()
                     for dy in range(-_PAD, _PAD + 1) for dx in range(-_PAD, _PAD + 1)])


@lru_cache(maxsize=4096)
def _stacked_templates(n_digits: int, position: int, sigma_qs: tuple, leading: bool) -> tuple[str, np.ndarray]:
    """The cell's digit templates at each blur of `sigma_qs`, one per column (px, len(sigma_qs)·digits),
    contiguous: the products run as O·Tᵀ, BLAS's faster shape here."""
    parts = [_digit_templates(n_digits, position, q, leading) for q in sigma_qs]
    return parts[0][0], np.ascontiguousarray(np.vstack([p[1] for p in parts]).T)


def read_digits(views: np.ndarray, n_digits: int, sigmas) -> list[DigitRead]:
    """Each digit of an `n_digits` layout in the canonical views (R, 52, 52): best digit, S, margin.

    margin = min over rivals c of (S_best − S_c) / (1 − NCC(T_best, T_c)), as for whole signs (ocr).
    `sigmas`: candidate template blurs (canonical px); each cell takes the one its best digit fits best.
    """
    flat = views.reshape(len(views), -1)
    qs = tuple(int(round(s * 20.0)) for s in sigmas)
    out = []
    for j in range(n_digits):
        # The cell's pixels at every shift and rotation, one row each (view, shift). The rows are not
        # centred or scaled: the templates are zero-mean and unit-norm, so NCC = O·T / ‖O − Ō‖
        # (the reader's cost is in these array passes, not in the products).
        idx = _cell_gather(n_digits, j)
        O = np.take(flat, idx, axis=1).reshape(-1, idx.shape[1])
        inv = (1.0 / np.maximum(centred_norms(O), 1e-6)).astype(np.float32)[:, None]
        digits, Tt_all = _stacked_templates(n_digits, j, qs, j == 0)
        nd = len(digits)
        S_all = ((O @ Tt_all) * inv).max(axis=0).reshape(len(qs), nd)
        b = int(np.argmax(S_all.max(axis=1)))  # the blur whose best digit fits best
        S = S_all[b]
        T = Tt_all[:, b * nd:(b + 1) * nd].T
        k = int(np.argmax(S))
        rivals = np.arange(nd) != k
        t = (S[k] - S[rivals]) / np.maximum(1.0 - T[rivals] @ T[k], 1e-3)
        r = int(np.flatnonzero(rivals)[int(np.argmin(t))])
        # The non-digit glyphs at the blur the digits chose: does something else fit better, in any
        # rotation and shift? (Judged in the digit's best rotation only, a "T" passed as a 7.)
        G_max = ((O @ _non_digit_templates(n_digits, j, qs[b])) * inv).max(axis=0)
        letter_gap = float(G_max[:len(NON_DIGIT_LETTERS)].max()) - float(S[k])
        mirror_gap = float(G_max[len(NON_DIGIT_LETTERS):].max()) - float(S[k])
        out.append(DigitRead(digits[k], float(S[k]), float(t.min()), digits[r], letter_gap, mirror_gap))
    return out
