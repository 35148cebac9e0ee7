"""Reading the table number: frontal rectification of the detected disk and template matching.

Paper §2.4, eq. 14–15: the number is recognised by correlating the character image Y with a
template T_i per class and taking the best similarity S_i; "if max S_i > λ, Y is T_i, else refuse".
Here the templates are whole signs, one per table number, rendered by `signs.render_sign` (what is
printed is what is read) and the similarity is the zero-mean normalised cross-correlation

    S_i = Σ (Y − Ȳ)(T_i − T̄_i) / sqrt(Σ (Y − Ȳ)² · Σ (T_i − T̄_i)²)

over the inner disk: eq. 15's Σ Y·T_i / Σ T_i made invariant to the image's gain and offset (eq. 15
on binary images scores a blotch of ink as high as the right digits; NCC does not).

Steps:
1. Rectify: the fitted outer ellipse is mapped to a frontal disk of radius `CANON_RADIUS` px by the
   symmetric affine that turns the ellipse into a circle (a sign is a circle; the symmetric map
   adds no rotation). Small in-plane rotations (camera roll, head tilt) and ±1 px registration
   errors are searched.
2. Stage 1: every candidate number, 3 rotations, blurred templates → the 12 best numbers.
3. Stage 2: those 12 and every one-digit variant of the best (the hardest confusers: the digit
   segmentation is the known layout), the 5 rotations (4° apart, within ±12°) around stage 1's best
   × 3×3 shifts, 3 template blurs → S_i.
4. Decide: the best number if S_best ≥ λ(r) (`required_score`) and its relative margin t over every
   rival, t_c = (S_best − S_c)/(1 − NCC(T_best, T_c)), is ≥ μ(radius) (`required_margin`),
   else None (a rejection only waits for the next frame; a misread sends a robot to a wrong table).

Double-sided signs: the back face is printed unmirrored (see `signs`), so both faces read with
the same templates; no mirrored search is needed, which also keeps "12" from matching a mirrored "21".

λ and μ calibration (`bench/vision.py --calibrate-reader --samples 300`, seed 1234): renders of one
sign with a random number 1–999 (all 999 candidates) at 0.5–6 m, ±60° to the line of sight, 30 %
from behind, gain 0.6–1.4, gamma 0.7–1.4, blur ≤ 1 px, noise ≤ 4, JPEG 70–95. Collect (S_best,
margin t, radius) of the top-1 read, correct or not; ship the rule that accepts no wrong top-1 read.
Wrong top-1 reads had S up to 0.97 (S alone cannot separate them) and t up to 0.52, all at
radius < 21 px, so the margin must grow as the sign shrinks.

Round 2 (`bench/vision.py --calibrate-reader --samples 250`, seed 1234 at 0.5–6 m and, with
`--zmin 1.5 --zmax 4.5`, seeds 1234, 4321, 555: 990 detected signs): the wrong top-1 reads' t by
radius is ≤ 0.43 at 15 px, ≤ 0.40 at 16 px, ≤ 0.29 at 21 px, ≤ 0.24 at 27 px, plus one outlier
t = 0.44 at 20 px whose S = 0.82; correct reads at 17–24 px have S ≥ 0.94 (5th percentile), at
< 2 m S ≥ 0.93 (1st percentile). The round-1 ramp (0.30 → 0.60 between 26 and 18 px) lay far
above the t tail at 18–26 px and cost most of the 2–4 m reads. Shipped rule: accept iff radius
≥ 12 px, S ≥ λ(r) (0.85 below 28 px, else 0.60: a close sign turned 60° scores S ≈ 0.82), t ≥ μ(r) = 0.30 + 0.25·clip((22 − r)/6, 0, 1), and the sign is wholly
visible (`wholly_visible`). On that data: 0 misreads (λ = 0.60 with this μ: 1), 2–4 m read
67 % → 77 % under these harsh conditions, < 2 m unchanged at 99 %. The top-1 itself is right for
only 91–97 % of the 2–4 m signs with all 999 candidates, so the 90 % target needs a better
reader (digit-level templates), not a looser rule. The tests check the targets on other seeds and conditions.

Round 3: the digit-level reader (`digits`). The centred canonical view is binarised (Otsu inside
the white disk) and segmented: the ink's horizontal extent gives the digit count (printed ink
widths 12–14, 27–29, 36–38 canonical px for 1, 2, 3 digits; none within 4 px: no count). Each
digit's cell is then matched on its own (its own in-plane rotation, ±2 canonical px of shift and
template blur) against the ten digits' templates, `signs.render_digit_sign`: exactly that digit's
ink on the printed sign. Its margin t_d is the relative margin of the whole-sign rule over the
other nine digits. Both readers work on the views at the sign scale (×0.95, 1, 1.05 of the fitted
ring) whose unrotated view best fits stage 1's best three templates: blur biases the fitted size
by a few per cent, which turned a far "443" into a confident "441" before this search.
`decide`: a number is reported only if the readers agree (digit reading = whole-sign top-1,
digit count = segmentation) and then either the round-2 whole-sign rule or the digit rule
accepts: S_best ≥ λ(r) and every digit's t_d ≥ μ_d(r, σ) = μ₀(σ) + 0.02·clip(22 − r, 0, 10),
with μ₀ = 0.25 (0.35 since round 5) when the best-fitting camera blur σ is 1.2 px and 0.15 when it is ≤ 0.8 px (a
sharper view says more at the same margin), radius ≥ 12 px. Why agreement always: all five
misreads the round-2 rule made on the round-3 calibration data disagreed with the digit reader.
Calibration (`bench/vision.py --calibrate-reader --samples 300 --seeds 2 --dump F`, all 999
candidates): seed 1234 at 0.5–6 m and 4321 at 1.5–4.5 m with half the renders harsh (gain
0.5–1.5, gamma 0.6–1.6, white balance ±20 %, gradient ≤ 40 %, blur 0.3–1.6 px, noise 1–7, JPEG
45–85), and with `--harsh-share 0 --zmin 1.5 --zmax 5` seeds 1236 and 4323: 2295 wholly visible
signs. Agreeing wrong reads that pass λ(r): with σ = 1.2 px t_d ≤ 0.22 (at 26.7 px), ≤ 0.21 (17.9
px), ≤ 0.17 (19.9 px); with σ ≤ 0.8 px ≤ 0.084. (An earlier pass without the scale search also
had a sure-looking digit reading on a view with whole-sign S = 0.33, hence λ(r) in the digit
rule.) μ₀ = 0.20 for blurred views keeps one of them; the shipped rule none: 0 misreads, < 2 m
read 98.7–100 %, 2–4 m 74–87 % (all 999 candidates, half harsh in the first two sets). λ_d: no
digit-S floor separated wrong reads from right ones on those sets. An adversarial set (2026-12-14:
signs rolled 26–40° in their plane, upside down, extreme perspective on other cameras) then read
23 signs as other numbers with the weakest digit at S 0.35–0.61, while correct reads' weakest
digit was ≥ 0.68 on every calibration and held-out set (3000 signs; 0.5 % quantile 0.82): λ_d =
0.65, for either rule, costs none of those reads (re-checked on seeds 9501–9502 and 9601–9603).
Verification on seeds the rule never saw, test-like scenes (tests/vision `_scene`, its 150-number
map), 2–4 m: seeds 9001–9003 94.8 % (229 signs), 9201–9203 93.2 % (234); development seeds
8001–8003 94.4 % (252). Zero misreads in all of them and in harsh scenes 0.6–5 m (seeds
9101–9102 and 9301–9302, 309 signs, 61–66 % read at 2–4 m).

Round 4 (2026-12-15): what the rules above still accepted, and the checks that refuse it.
Data: 786 single signs on seeds 9701–9703 (half harsh, pitch ±20°, roll ±15°, all 999 numbers), an
adversarial set of 1297 signs and non-signs (fresh seeds of the 2026-12-14 hunt: look-alike
numbers, other cameras, upside down and rolled 12–40°, rings around letters and mirrored
numbers), and the simulator's own frames (the engine bench's 60 logs, 3024 reads, truth known).
* The simulator's turning robot blurs signs by 2–4 px; blurred 4s, 5s and 6s read as confident 6s
  and 8s (21 misreads in 3024 reads; S 0.93–0.96, t 0.52–0.68). Refused: a view that a template
  blurred by TOO_BLURRED_SIGMA_PX fits better than every calibrated blur; a sign under
  SMALL_SIGN_RADIUS_PX whose digit reading is all but a tie (margin < SMALL_SIGN_DIGIT_MARGIN);
  a view whose best-fitting blur is MAX_READ_BLUR_CANON_PX or more on the canonical view;
  anything under READ_MIN_RADIUS_PX = 14 px (a 4 at 12.3 px became a sure 6).
* Close oblique signs: the affine view leaves the near half of the sign up to 40 % larger than
  the far half; signs ≥ PROJECTIVE_MIN_RADIUS_PX are rectified projectively (`sign_homography`).
* Not upright: the views turned by 90°, 180°, 270° (UPRIGHT_MARGIN); rings around letters and
  mirror images: letters A–Z, a–z and mirror-image digits matched per digit cell (LETTER_GAP,
  MIRRORED_DIGIT_GAP; `digits.NON_DIGIT_LETTERS`).
* A covered digit (a finger over one cell reads as a blurred "8" at S 0.70): DIGIT_LAMBDA 0.75
  and DIGIT_SPREAD_MAX. A negative whole-sign margin (a variant outside the map fits better)
  vetoes the digit rule (a 16 rolled 24° against tables 1–30 read as 26).
* Small or foreshortened signs (effective radius √(a·b) < BOTH_RULES_RADIUS_PX) need both rules:
  74 read as 79 at 12.3 px (t = 0.94 from nearly equal templates) and 3 as 2 at 16 px turned 60°.
After: zero misreads on valid signs in all three sets (simulator: 21 → 0); non-signs given a
number 43 → 10 of 352 (left: "S" and "B", and mirror images of 8, 88, 868, 6, which look the
same in this font); read rates on seeds 9701–9703 < 2 m 0.870 → 0.875, 2–4 m 0.625 → 0.599;
test-like scenes 2–4 m 104 of 108; the simulator's 60 logs 2805 reads, 0 misreads. Held-out seeds
9501–9502 and 9601–9603 (`--calibrate-reader --samples 300`, 1300 signs, half harsh): 0 misreads,
< 2 m 1.000, 2–4 m 0.75–0.76 (0.80 on 9501–9502 before: mostly the blur and small-sign checks).

Round 5 (2026-12-15): a fresh adversarial hunt (about 9,000 signs on seeds ≥ 100000: glare,
off-hue rings, low light, colour casts, other sign sizes, a tilted rig, crowded and border-cut
signs, straws across the digits, the simulator's frames) and fresh calibration seeds 6363–6666.
* Glare whitening ink read 8 as 3, 9 as 7, 28 as 20: a view with part of its white disk brighter
  than the paper is not read (GLARE_EXCESS, GLARE_MAX_FRACTION). Not caught, and not detectable
  from the pixels: glare on an overexposed sign (paper already at the sensor's maximum) and ink
  whitened only to the paper's level (worn or covered strokes).
* A blurred 750 read as 780 by the digit rule alone (t_d 0.299): DIGIT_MARGIN 0.25 → 0.35.
* Mirrored 6 and 86 at mirror gaps 0.028 and 0.0215: MIRRORED_DIGIT_GAP 0.03 → 0.02.
Left: a dark straw along or across the digits can add or hide a stroke (4 misreads in 3,100
placements aimed at it: 969→989, 606→686, 909→989, 16→26).

Round 6 (2026-12-15): ink where the number read has none. A straw, fork or cable crossing the
white disk reaches beyond the digits' strokes; a view with ink-dark pixels there is not read
(`stray_ink_fraction`, STRAY_INK_MAX_FRACTION). Rendered straws through the digits (tests'
kind): 3 misreads in 150 scenes without the check (60→68, 13→15, 909→989), none with it. The
hunt's straw grid on fresh seeds 204000–204599: 0 misreads. Held-out seeds 9501–9502 unchanged
(< 2 m 1.000, 2–4 m 0.777, 0 misreads). Left: a straw lying along the text line of a three-digit
number (171→121, 969→989) stays within the strokes' reach and is not seen.

Round 7 (2026-12-15): the other eye (`second_look`, called by `locate`). A sign the left image
refused is read in the right image too; the reading counts if it passes `decide` there and is the
left eye's own reading (whole sign and digits agreeing, every cell like its digit), and never when
the left eye refused for what is on the sign (`worth_a_second_look`, `refused_for_the_sign`). A
hunt found the right eye sure of the left's wrong whole-sign guess where the left's digits had read
the true number (898: whole sign 899, digits 898), hence the agreement. Held-out seeds 9501–9502
(`--calibrate-reader --samples 300 --seeds 2`): 2–4 m 0.767 → 0.811; three-digit tables, nominal,
2–4 m: 0.874 → 0.898; 0 misreads. Not caught: ink whitened to the paper's level in one eye. A rule reading what neither eye is sure of but both say (both pass every check but the
λ/μ rules, digit margins ≥ 0.15 in each) added only 0.3–1 % more, and with margins ≥ 0 the two eyes
once agreed on a wrong number (656 read as 686 by both at 23.6 px): not shipped.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from backend.vision import digits as _digits
from backend.vision import signs as _signs
from backend.vision.signs import MAX_NUMBER, MIN_NUMBER, RING_INNER_RATIO, check_number, render_sign, text_box

CANON_RADIUS = 32.0
_HALF = 24  # canonical read window is 48×48, centred on the sign centre
_PAD = 2    # extra pixels for the shift search
READ_RADIUS = 0.745 * CANON_RADIUS  # inside the inner disk with a margin for the ring's blur
READ_LAMBDA = 0.60
READ_LAMBDA_SMALL = 0.85      # λ for signs under READ_LAMBDA_SMALL_RADIUS_PX (far signs' wrong reads reach S 0.82)
READ_LAMBDA_SMALL_RADIUS_PX = 28.0
READ_MARGIN = 0.30
READ_MARGIN_SMALL = 0.25      # extra margin required of small signs (full at radius READ_SMALL_RADIUS_PX − span)
READ_SMALL_RADIUS_PX = 22.0
READ_SMALL_SPAN_PX = 6.0
# Per-digit S floor, for either rule: each digit must look like the digit it is read as. Correct
# reads' weakest digit scored ≥ 0.68 on every calibration and held-out set (0.5 % quantile 0.82);
# signs rolled past ~25° in their plane, upside down or seen at the limit of perspective, read as
# other numbers at 0.35–0.61 (the adversarial set of 2026-12-14). Raised from 0.65 in round 4.
DIGIT_LAMBDA = 0.75
# … and the cells of one sign, printed alike, fit alike: a cell fitting this much worse than the
# best one is covered or soiled (a finger or fork over one digit reads as an "8" at S 0.70–0.71
# beside cells at 0.97–0.98: 11 read as 18, 886 as 888, 74 as 78). Round 4: on 720 correct reads
# the weakest digit scored ≥ 0.82 (λ_d was 0.65 before the blur checks) and the spread ≤ 0.12.
DIGIT_SPREAD_MAX = 0.20
MARGIN_SIMILARITY_FLOOR = 1e-3  # floor of a relative margin's denominator 1 − NCC(T_best, T_rival)
MIRROR_MARGIN = 0.02  # by how much the flipped view must fit better to count as a mirror image
# A sign turned a quarter or half turn in its plane (hung upside down) reads as other numbers
# ("69" upside down fits "99" at S 0.76): when the view turned by 90°, 180° or 270° fits a
# candidate better by this much than the view as it is, the sign is not upright and is not read.
# Upright signs read correctly scored the turned view ≥ 0.03 lower (1200 signs, including 69/96/
# 88/808-like numbers that look alike turned; see the calibration notes above).
UPRIGHT_MARGIN = 0.03
# Per-cell non-digit glyphs (`digits.NON_DIGIT_LETTERS`, mirror-image digits): a read is refused
# when one fits a cell better than its digit by more than this. On 775 correct reads (seeds
# 9701–9703 and an adversarial set) the best letter fitted better by > 0.02 for 8 of them (1 %,
# mostly signs < 19 px or close and oblique: an "8" next to "B"), by > 0.08 for none; rings around
# letters (29) were caught 25 times at 0.02 and 16 at 0.08. Mirror-image digits: correct reads up
# to +0.016 (0, 8 and 1 are nearly symmetric); mirrored numbers 0.03–0.11 unless made of those.
# Round 5: a mirrored 6 and a mirrored 86 (read as 68) showed gaps of 0.028 and 0.0215, mirrored
# 98/688/988 0.019–0.027, while 605 fresh correct reads (seeds 6363–6666) stayed ≤ 0.0158: the
# mirror gap is now 0.02 (a lower gap only refuses more; it cost none of those reads).
LETTER_GAP = 0.02
MIRRORED_DIGIT_GAP = 0.02
# Below this effective radius (√(a·b) of the sign's ellipse: a sign turned 60° shows half its
# width) both rules must accept: the one-digit variants' blurred templates nearly coincide, so
# the whole-sign relative margin t says little ("74" read "79" at 12.3 px with t = 0.94).
BOTH_RULES_RADIUS_PX = 13.0
# A sign smaller than this (px) is not read when its digit reading is all but indifferent (every
# cell's margin over the other nine digits ≥ this floor), whatever the whole-sign rule says: the
# simulator's blurred 5s and 6s at 15–16 px were whole-sign "8"s (S 0.96, t 0.62–0.68) with digit
# margins 0.04–0.13. Costs 11 of 744 correct reads (seeds 9701–9703 and the adversarial set).
SMALL_SIGN_RADIUS_PX = 20.0
SMALL_SIGN_DIGIT_MARGIN = 0.15
# … and no sign is read whose best-fitting camera blur, in canonical px (the 32-px-radius view),
# is this large: a digit ~18 canonical px tall blurred by 2.4 px is a blob that fits the blurred
# "8" best (a simulator 5 at 15 px, σ 1.2 px: 8 at digit S 0.99, margin 0.26). Costs 2 of 721
# correct reads on the round-4 sets (their blur ≤ 1.6 px).
MAX_READ_BLUR_CANON_PX = 2.4
# Specular glare (a glossy print under a lamp) adds light: where it lies on the digits their ink
# turns white and an 8 becomes a 3, a 9 a 7, a 28 a 20 — with digit scores of 0.8–0.93, as sure as
# many clean reads. A sign is not read when part of its white disk is brighter than the paper by
# GLARE_EXCESS (and by GLARE_SIGMAS of the paper's own noise) over more than GLARE_MAX_FRACTION of
# the read disk. On 896 renders without glare (seeds 4242, 5151, 5252; half harsh: gradient,
# white balance, noise ≤ 7, JPEG ≥ 45) the largest such fraction was 0.0006; with added-light glare
# near the digits (seed 4343) 42 % of the signs exceed 0.004 (the rest have the paper itself at the
# sensor's maximum, where no glare can be seen: an overexposed sign hides it).
GLARE_EXCESS = 0.10
GLARE_SIGMAS = 6.0
GLARE_MAX_FRACTION = 0.004
# Something dark lying on the sign (a straw, a fork, a cable, another sign's ring) can add a stroke
# or cover one: a straw across a 33 read 53, across a 909 read 989. Such a view has ink where the
# number read has none. A sign is not read when, in the white disk beyond the read number's strokes
# (grown by STRAY_INK_GROW_PX plus twice the view's blur), more than STRAY_INK_MAX_FRACTION of the
# pixels are darker than halfway from the paper to the ink. On 1,259 renders without anything on
# the sign (seeds 31001–31006, half harsh, 0.5–6 m) no correct read had a single such pixel; of the
# straws aimed at the digits that were read (seed 201000: 225), this refuses 100 % of the vertical,
# 98 % of the diagonal, 79 % of those beside the digits and half of those along the text line.
STRAY_INK_GROW_PX = 1.0
STRAY_INK_MAX_FRACTION = 0.01
# Per-digit relative margin μ_d at radius ≥ DIGIT_MARGIN_RADIUS_PX for blurred views. 0.25 from
# round 3 (wrong digit readings there reached 0.22); raised in round 5 (2026-12-15): a fresh seed of
# the calibration's own generator (6363, 0.6–5 m, half harsh) read a blurred 750 as 780 by the digit
# rule alone, the 5's cell at t_d 0.299 (σ 1.2 px, 24 px). At 0.35, on 1042 fresh signs (seeds
# 6363–6666) 9 of 614 correct reads are lost (2–4 m: 0.730 → 0.708) and none was wrong.
DIGIT_MARGIN = 0.35
DIGIT_MARGIN_SHARP = 0.15     # … and for views sharper than DIGIT_SHARP_SIGMA_PX (calibrated below)
DIGIT_SHARP_SIGMA_PX = 1.0
DIGIT_MARGIN_SLOPE = 0.02     # … growing by this per px below it (blurred: 0.45 at 17 px, 0.55 at 12 px)
DIGIT_MARGIN_RADIUS_PX = 22.0
DIGIT_MARGIN_SPAN_PX = 10.0
READ_MIN_RADIUS_PX = 14.0     # below this the digits are ≤ 8 px tall: never read (the simulator blurred a 4 at 12.3 px into a sure 6)
# Occlusion-aware reading: a sign is read only when it is wholly visible. A partly covered sign can
# look exactly like another number (a "9" whose lower arc is hidden by a nearer sign is a "6"'s
# template minus the same pixels), and no score on the visible part can tell. Clean signs lose at
# most 2 of the 24 ring sectors to blur/JPEG (tests/vision); a third missing sector means something
# stands in front of the ring. A sign cut by the image border is not read either.
READ_MAX_OCCLUDED = 0.10          # ring-colour sectors missing in the annulus (≤ 2 of 24)
READ_MIN_EDGE_COVERAGE = 0.90     # outer-edge sectors carrying edge points (≥ 22 of 24)


def _clip(x: float, lo: float, hi: float) -> float:
    """float(np.clip(x, lo, hi)) for one finite number, without numpy's per-call cost."""
    return min(max(float(x), lo), hi)


def _canon_sigma(image_sigma: float, to_canon: float) -> float:
    """A camera blur (image px) on the canonical view (CANON_RADIUS px = the sign's radius)."""
    return _clip(image_sigma * to_canon, 0.4, 4.0)


def required_score(radius_px: float) -> float:
    """λ(r): near signs keep λ = 0.60 (perspective makes a close sign's S lower, ~0.82 at 0.7 m turned
    60°, yet no wrong top-1 read of a sign ≥ 28 px had t ≥ 0.30); small signs need S ≥ 0.85."""
    return READ_LAMBDA_SMALL if radius_px < READ_LAMBDA_SMALL_RADIUS_PX else READ_LAMBDA


def required_margin(radius_px: float) -> float:
    """μ(r): the relative margin a read needs, larger for small (far) signs whose pixels say less."""
    return READ_MARGIN + READ_MARGIN_SMALL * _clip((READ_SMALL_RADIUS_PX - radius_px) / READ_SMALL_SPAN_PX, 0.0, 1.0)
def glare_fraction(view: np.ndarray) -> float:
    """The share of the read disk of a centred canonical view (52×52) brighter than its paper by
    GLARE_EXCESS and GLARE_SIGMAS of the paper's noise. The paper is the 70th percentile of the
    disk (the ink covers well under 30 % of it); its noise, the spread of the disk's upper half
    (the interquartile range of the pixels above the median, as a Gaussian σ)."""
    v = view.reshape(-1)[_STAGE1_MASK_IDX[0]]
    lo, paper, hi = _digits._percentiles(v, (62.5, 70.0, 87.5))
    sigma = (hi - lo) / 1.349
    tau = paper + max(GLARE_EXCESS * paper, GLARE_SIGMAS * sigma)
    return float(np.count_nonzero(v > tau)) / v.size


def stray_ink_fraction(views: np.ndarray, number: int, sigma: float, row: int) -> float:
    """The share of the white disk beyond `number`'s strokes that is ink-dark, in the view and
    shift where its template fits best (`row` of `_whole_sign`'s gathered rows: view, shift).

    Paper and ink levels are the view's own (the median of that zone, the 10th percentile where
    the template has ink), so light, gain and blur do not move the threshold."""
    k = len(SHIFTS) ** 2
    v, s = divmod(int(row), k)
    dy, dx = SHIFTS[s // len(SHIFTS)], SHIFTS[s % len(SHIFTS)]
    zone, ink = _stray_zones(int(number), int(round(sigma * 20.0)))
    if zone.size < 30 or ink.size == 0:
        return 0.0
    w = views[v, dy:dy + 2 * _HALF, dx:dx + 2 * _HALF].reshape(-1)
    z = w[zone]
    on = w[ink]
    paper = float(np.partition(z, z.size // 2)[z.size // 2])  # the median (of a levels' threshold: no interpolation)
    ink_level = float(np.partition(on, on.size // 10)[on.size // 10])  # the 10th percentile
    if paper - ink_level <= 0.0:
        return 0.0
    return float(np.count_nonzero(z < 0.5 * (paper + ink_level))) / z.size


@lru_cache(maxsize=4096)
def _stray_zones(number: int, sigma_q: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices into a 48×48 window: (the white disk away from the ring and from the number's
    grown strokes, the number's strokes) at template blur sigma_q/20 canonical px."""
    sigma = sigma_q / 20.0
    t = cv2.GaussianBlur(_crop(number), (0, 0), sigma)[_PAD:-_PAD, _PAD:-_PAD] if sigma > 0 else _crop(number)[_PAD:-_PAD, _PAD:-_PAD]
    r = np.hypot(_xx - (_HALF - 0.5), _yy - (_HALF - 0.5))
    disk = r <= RING_INNER_RATIO * CANON_RADIUS - 1.0 - 2.0 * sigma  # the ring's blurred edge stays out
    paper, darkest = float(np.percentile(t[disk], 90.0)), float(t[disk].min())
    strokes = t < 0.5 * (paper + darkest)
    grow = int(np.ceil(STRAY_INK_GROW_PX + 2.0 * sigma))
    near = cv2.dilate(strokes.astype(np.uint8), np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)) > 0
    out = np.flatnonzero((disk & ~near).ravel()), np.flatnonzero((disk & strokes).ravel())
    for a in out:
        a.flags.writeable = False
    return out


STAGE1_SIGMA = 1.4
# In-plane rotations searched: stage 1 at −8°, 0°, 8°; stage 2 every 4° over the five nearest
# stage 1's best, so ±12° is reached at the cost of ±8°. A sign turned and seen from above or below
# has its view rotated even when it stands upright: the ellipse fixes the sign's plane only up to a
# rotation, and the symmetric map taken for it is off by ≈ atan(sin(yaw)·sin(pitch)/(cos(yaw) +
# cos(pitch))), 11° at yaw 40°, pitch 30°; add a sign standing a little crooked. On a tester's own
# renderer (tilt ≤ 55° split between yaw and pitch, roll ±10°, 2–3.5 m) ±8° read 0.947 and 0.953
# of 150 signs, ±12° 0.973 and 0.967 (6° steps over ±12° read as well there, but 0.894 instead of
# 0.903 on the held-out seeds). Past ~25° digits turn into other digits
# (tests/vision/test_vision_crooked_signs.py).
STAGE1_ROTATIONS = np.deg2rad([-8.0, 0.0, 8.0])
STAGE2_ROTATIONS = np.deg2rad([-12.0, -8.0, -4.0, 0.0, 4.0, 8.0, 12.0])
STAGE2_WINDOW = 5
UPRIGHT_BASE_MIN = np.deg2rad(6.0)  # base rotations of the search (`upright_bases`) closer than this to 0 are not searched
STAGE2_TOP = 12
SIGMA_TRIAL_TOP = 3                # the template blur is chosen on stage 1's best 3 (the rival search then covers all)
IMAGE_SIGMAS = (0.45, 0.8, 1.2)    # candidate camera blurs, image px
# A view that a template blurred by this much (image px) fits better than every candidate blur is
# not read: the calibration saw camera blur ≤ 1.6 px; the simulator's turning robot blurs up to
# 3–4 px, which turned blurred 5s and 6s into confident 8s (S 0.93–0.95, t 0.52–0.58).
TOO_BLURRED_SIGMA_PX = 2.0
# Signs at least this large (image px) are read from their projective rectification
# (`sign_homography`); below it the affine map's error is under a pixel (0.6 px at 30 px radius
# turned 55°) and the true centre's estimate, from the fitted inner edge, is noisier than that.
PROJECTIVE_MIN_RADIUS_PX = 30.0
TOO_BLURRED_MIN_CANON_PX = 3.5  # … and at least this, canonical px (a large sign blurred 2 px still reads)
READ_SCALES = (1.0, 0.95, 1.05)    # candidate corrections of the fitted sign size
SCALE_TRIAL_SIGMA = 0.8            # image px: the template blur the scale is judged with
SHIFTS = (_PAD - 1, _PAD, _PAD + 1)  # ±1 canonical px of registration search
_STAGE1_VIEWS = [int(np.argmin(np.abs(STAGE2_ROTATIONS - r))) for r in STAGE1_ROTATIONS]
_CENTRE_VIEW = int(np.argmin(np.abs(STAGE2_ROTATIONS)))
# Stage 2's views for each stage-1 best view: the STAGE2_WINDOW rotations nearest it, in order.
_STAGE2_WINDOWS = {k: sorted(np.argsort(np.abs(STAGE2_ROTATIONS - STAGE2_ROTATIONS[k]), kind="stable")[:STAGE2_WINDOW].tolist())
                   for k in _STAGE1_VIEWS}
_ROTATION_CS = [(float(np.cos(r)), float(np.sin(r))) for r in STAGE2_ROTATIONS]
# `_whole_sign` reuses stage 1's unrotated view as the fitted scale's: both must hold.
assert READ_SCALES[0] == 1.0 and _CENTRE_VIEW in _STAGE1_VIEWS
assert all(_CENTRE_VIEW in w for w in _STAGE2_WINDOWS.values())  # the read's centred view is among them


def _mm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A·Bᵀ in blocks of 12 rows: each block is small enough for BLAS's single-threaded path, so
    the product never waits on a thread pool fighting other processes for a shared machine's cores."""
    A = np.ascontiguousarray(A, np.float32)
    Bt = np.ascontiguousarray(B, np.float32).T
    if len(A) <= 12:
        return A @ Bt
    return np.vstack([A[i:i + 12] @ Bt for i in range(0, len(A), 12)])


_yy, _xx = np.mgrid[0:2 * _HALF, 0:2 * _HALF]
_MASK = np.hypot(_xx - (_HALF - 0.5), _yy - (_HALF - 0.5)) <= READ_RADIUS
_MASK_IDX = np.flatnonzero(_MASK.ravel())
# The read mask's pixels in a (52×52) view for each registration shift (dy, dx): one gather per view.
_SHIFTED_MASK_IDX = np.stack([(np.nonzero(_MASK)[0] + dy) * (2 * (_HALF + _PAD)) + np.nonzero(_MASK)[1] + dx
                              for dy in SHIFTS for dx in SHIFTS])


def _disk_transform_idx(size: int, radius: float) -> np.ndarray:
    """Flat indices (5, P) of a centred disk in a size×size window: the window as it is, flipped
    left-right, and turned by 90°, 180° and 270° (the disk is symmetric under all of them)."""
    yy, xx = np.mgrid[0:size, 0:size]
    mask = np.hypot(xx - (size / 2 - 0.5), yy - (size / 2 - 0.5)) <= radius
    idx = np.flatnonzero(mask.ravel())
    pos = {(int(y), int(x)): k for k, (y, x) in enumerate(zip(*np.nonzero(mask)))}
    last = size - 1
    maps = (lambda y, x: (y, x), lambda y, x: (y, last - x), lambda y, x: (x, last - y),
            lambda y, x: (last - y, last - x), lambda y, x: (last - x, y))
    return np.stack([idx[np.array([pos[f(int(y), int(x))] for y, x in zip(*np.nonzero(mask))])] for f in maps])


# Stage 1's gather of the read disk in a blurred (52×52) view as it is, flipped left-right and
# turned, in one index array (transform, px): each transform is a permutation of the same pixels.
_idx48 = _disk_transform_idx(2 * _HALF, READ_RADIUS)
_STAGE1_TRANSFORM_IDX = (_idx48 // (2 * _HALF) + _PAD) * (2 * (_HALF + _PAD)) + _idx48 % (2 * _HALF) + _PAD
_STAGE1_MASK_IDX = _STAGE1_TRANSFORM_IDX[:1]


# Stage 1 over a large bank (all 999 numbers) was one product of the bank with the views' 15 rows
# (3 rotations × as seen, mirrored, turned three ways): 27 M multiply-adds, most of a read's cost.
# But a sign's template is its digits' glyphs in fixed slots, so the 999 templates span only 55
# dimensions: the bank is stored as (N, k) coefficients on a (k, P) orthonormal basis and the
# product is taken through the basis, exactly (`low_rank_factors`), with a twentieth of the work.
FACTOR_MIN_BANK = 150     # smaller banks (a restaurant's tables) are multiplied directly
FACTOR_TOLERANCE = 1e-4   # the largest error of a unit-norm template rebuilt from its factors


def low_rank_factors(T: np.ndarray, tolerance: float = FACTOR_TOLERANCE) -> tuple[np.ndarray, np.ndarray] | None:
    """(C, B) with T ≈ C·B, B's k rows orthonormal and every row of T − C·B of norm ≤ `tolerance`,
    or None when that takes more than half of T's rows (then the direct product is cheaper).
    From the eigenvectors of the rows' Gram matrix (N×N, N ≤ 1000: a quarter of a second)."""
    T64 = np.asarray(T, np.float64)
    w, U = np.linalg.eigh(T64 @ T64.T)
    k = int(np.count_nonzero(w > w[-1] * 1e-12))
    if k > len(T) // 2:
        return None
    U, w = U[:, -k:], w[-k:]
    B = (U.T @ T64) / np.sqrt(w)[:, None]  # orthonormal rows spanning T's
    C = T64 @ B.T
    if float(np.linalg.norm(T64 - C @ B, axis=1).max()) > tolerance:
        return None
    return np.ascontiguousarray(C, np.float32), np.ascontiguousarray(B, np.float32)


def _normalise_rows(X: np.ndarray) -> np.ndarray:
    X = X - X.mean(axis=1, keepdims=True)
    n = np.linalg.norm(X, axis=1, keepdims=True)
    return X / np.maximum(n, 1e-6)


class TemplateBank:
    """Canonical grey crops of every candidate sign (rendered once, lazily, thread-safe)."""

    def __init__(self, numbers=None):
        nums = range(MIN_NUMBER, MAX_NUMBER + 1) if numbers is None else sorted({check_number(n) for n in numbers})
        self.numbers = np.array(list(nums), dtype=np.int32)
        if self.numbers.size == 0:
            raise ValueError("no candidate numbers")
        size = int(2 * CANON_RADIUS)
        o = int(CANON_RADIUS) - _HALF - _PAD
        crops = [_render_crop(int(n)) for n in self.numbers]
        self.allowed = frozenset(int(n) for n in self.numbers)
        self.crops = np.stack(crops)  # (N, 36, 36), sign centre at (17.5, 17.5)
        s1 = np.stack([cv2.GaussianBlur(c, (0, 0), STAGE1_SIGMA)[_PAD:-_PAD, _PAD:-_PAD] for c in self.crops])
        self.stage1 = np.ascontiguousarray(_normalise_rows(s1.reshape(len(s1), -1)[:, _MASK_IDX]), np.float32)
        # A large bank's stage-1 templates as factors (`low_rank_factors`), or None: multiplied directly.
        self.stage1_factors = low_rank_factors(self.stage1) if len(self.numbers) > FACTOR_MIN_BANK else None

    def stage2(self, idx: np.ndarray, sigma: float) -> np.ndarray:
        t = np.stack([cv2.GaussianBlur(self.crops[i], (0, 0), sigma)[_PAD:-_PAD, _PAD:-_PAD] for i in idx])
        return _normalise_rows(t.reshape(len(t), -1)[:, _MASK_IDX]).astype(np.float32)


_BANKS: dict[tuple | None, TemplateBank] = {}
_BANK_LOCK = threading.Lock()


def template_bank(numbers=None) -> TemplateBank:
    key = None if numbers is None else tuple(sorted({int(n) for n in numbers}))
    with _BANK_LOCK:
        bank = _BANKS.get(key)
        if bank is None:
            bank = TemplateBank(key)
            _BANKS[key] = bank
        return bank


def rectify_sign(grey: np.ndarray, center, shape_matrix: np.ndarray, rotation: float = 0.0,
                 pad: int = _PAD) -> np.ndarray:
    """The canonical frontal view (float32, (2·(16+pad))² px) of a detected sign, rotated in-plane by `rotation`."""
    c, s = np.cos(rotation), np.sin(rotation)
    A = shape_matrix @ np.array([[c, -s], [s, c]]) / CANON_RADIUS
    n = 2 * (_HALF + pad)
    mid = n / 2.0 - 0.5
    M = np.hstack([A, (np.asarray(center, float) - A @ np.array([mid, mid])).reshape(2, 1)])
    return cv2.warpAffine(grey, M, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def sign_homography(center, shape_matrix: np.ndarray, ellipse_center=None) -> np.ndarray:
    """H (3×3): points q of the sign's unit disk (its centre at 0) → image pixels, H·(q, 1).

    The outer edge's ellipse (centre e, symmetric shape S: image = e + S·u for u on the unit
    circle) and the image c of the sign's true centre fix the sign's plane up to a rotation about
    its centre: H = [S e; 0 1]·B(p), with B(p) the projective map of the unit disk onto itself (a
    Lorentz boost of x² + y² − w²) taking 0 to p = S⁻¹(c − e). Under perspective the near half of
    a sign is larger than the far half — by 40 % at 0.7 m turned 50°, 12 % at 2 m — which the
    affine map (c = e, B = I) leaves in the view as a distortion of the digits.
    """
    # In plain floats (2×2 and 3×3): numpy's per-call cost was most of this function's.
    (s00, s01), (s10, s11) = [[float(x) for x in row] for row in np.asarray(shape_matrix, float)]
    cx, cy = float(center[0]), float(center[1])
    ex, ey = (cx, cy) if ellipse_center is None else (float(ellipse_center[0]), float(ellipse_center[1]))
    det = s00 * s11 - s01 * s10
    dx, dy = cx - ex, cy - ey
    px, py = (s11 * dx - s01 * dy) / det, (s00 * dy - s10 * dx) / det  # p = S⁻¹(c − e)
    v2 = px * px + py * py
    B = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    if 1e-12 < v2 < 0.5:  # |p| ≥ 0.7 would be a sign seen nearly edge-on: no such detection
        g = 1.0 / math.sqrt(1.0 - v2)
        k = (g - 1.0) / v2
        B = [[1.0 + k * px * px, k * px * py, g * px], [k * py * px, 1.0 + k * py * py, g * py], [g * px, g * py, g]]
    A = [[s00, s01, ex], [s10, s11, ey], [0.0, 0.0, 1.0]]
    return np.array([[sum(A[i][m] * B[m][j] for m in range(3)) for j in range(3)] for i in range(3)])


def rectify_views(grey: np.ndarray, center, shape_matrix: np.ndarray, which=None,
                  ellipse_center=None, out: np.ndarray | None = None, warp: np.ndarray | None = None) -> np.ndarray:
    """The canonical views (len(STAGE2_ROTATIONS), 52, 52) of a detected sign, one per in-plane
    rotation (or only the rotations indexed by `which`). With the outer ellipse's centre the view
    is the sign's projective rectification (`sign_homography`), without it the affine one.

    With `out` ((len(STAGE2_ROTATIONS), 52, 52) float32), view k is written to out[k] and the
    others are left as they are (the reader fills the rotations it needs as it needs them).

    With `warp` (3×3 affine), the sign was found in another image and `grey` is an image whose
    pixels are `warp` of that one's (the other eye's, `other_eye_objects`)."""
    n = 2 * (_HALF + _PAD)
    rots = range(len(_ROTATIONS)) if which is None else which
    if out is None:
        out = np.empty((len(rots), n, n), np.float32)
        slots = range(len(rots))
    else:
        slots = rots
    if ellipse_center is None:
        S = np.asarray(shape_matrix, float)
        c0 = np.asarray(center, float)
        if warp is not None:
            S, c0 = warp[:2, :2] @ S, warp[:2, :2] @ c0 + warp[:2, 2]
        M = np.empty((2, 3))
        for i, k in zip(slots, rots):
            A = S @ _ROTATIONS[k] / CANON_RADIUS
            M[:, :2] = A
            M[:, 2] = c0 - A @ _VIEW_MID
            cv2.warpAffine(grey, M, (n, n), dst=out[i], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_REPLICATE)
    else:
        H = sign_homography(center, shape_matrix, ellipse_center)
        if warp is not None:
            H = warp @ H
        for i, k in zip(slots, rots):
            cv2.warpPerspective(grey, H @ _VIEW_FROM_UNIT_DISK[k], (n, n), dst=out[i],
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return out


_ROTATIONS = [np.array([[c, -s], [s, c]]) for c, s in _ROTATION_CS]
_VIEW_MID = np.array([_HALF + _PAD - 0.5, _HALF + _PAD - 0.5])  # the view's centre pixel


def _view_from_unit_disk(rotation: np.ndarray) -> np.ndarray:
    """The view's pixels → the sign's unit disk, turned by `rotation` (3×3, homogeneous)."""
    R = rotation / CANON_RADIUS
    P = np.eye(3)
    P[:2, :2] = R
    P[:2, 2] = -R @ _VIEW_MID
    return P


_VIEW_FROM_UNIT_DISK = [_view_from_unit_disk(R) for R in _ROTATIONS]


def _crop(number: int) -> np.ndarray:
    """The canonical grey crop of one number's sign (the full bank's pixels when it is built)."""
    full = _BANKS.get(None)
    if full is not None:
        return full.crops[int(number) - MIN_NUMBER]
    return _render_crop(int(number))


@lru_cache(maxsize=4096)
def _render_crop(number: int) -> np.ndarray:
    size = int(2 * CANON_RADIUS)
    o = int(CANON_RADIUS) - _HALF - _PAD
    rgba = render_sign(int(number), size)
    grey = cv2.cvtColor(np.ascontiguousarray(rgba[..., :3]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    return grey[o:o + 2 * (_HALF + _PAD), o:o + 2 * (_HALF + _PAD)]


def one_digit_variants(number: int) -> list[int]:
    """Every valid table number that differs from `number` in exactly one digit (the hardest confusers)."""
    text = str(number)
    out = []
    for j in range(len(text)):
        for d in "0123456789":
            if d == text[j] or (j == 0 and d == "0"):
                continue
            out.append(int(text[:j] + d + text[j + 1:]))
    return out


@lru_cache(maxsize=16384)
def _template_vec(number: int, sigma_q: int) -> np.ndarray:
    t = cv2.GaussianBlur(_crop(number), (0, 0), sigma_q / 20.0)[_PAD:-_PAD, _PAD:-_PAD]
    return _normalise_rows(t.reshape(1, -1)[:, _MASK_IDX]).astype(np.float32)[0]


def _templates(numbers, sigma: float) -> np.ndarray:
    """Normalised, blurred template vectors (sigma quantised to 0.05 px so repeated frames hit the cache)."""
    return _template_stack(tuple(int(n) for n in numbers), int(round(sigma * 20.0)))


@lru_cache(maxsize=64)  # ≤ 64 × ~40 rivals × 1788 px × 4 B ≈ 18 MB
def _template_stack(numbers: tuple, sigma_q: int) -> np.ndarray:
    # A sign seen frame after frame asks for the same rivals at the same blur: one stacked matrix.
    out = np.stack([_template_vec(n, sigma_q) for n in numbers])
    out.flags.writeable = False
    return out


def read_number(grey: np.ndarray, center, shape_matrix: np.ndarray, radius_px: float,
                numbers=None, ellipse_center=None) -> tuple[int | None, float, float]:
    """(number or None, S_best, margin) of one detected sign in a grey image (float32 or uint8).

    The number is None (rejected) unless `decide` accepts what the two readers say.
    """
    if radius_px < READ_MIN_RADIUS_PX:
        return None, 0.0, 0.0
    details = read_details(grey, center, shape_matrix, radius_px, numbers, ellipse_center)
    number = decide(details)
    return number, details.whole_score, reported_margin(details, number)


def decide_whole(d: "ReadDetails") -> int | None:
    """The round-2 whole-sign rule: S_best ≥ λ(r) and relative margin ≥ μ(r)."""
    if d.whole is None or d.radius_px < READ_MIN_RADIUS_PX:
        return None
    if d.whole_score < required_score(d.radius_px) or d.whole_margin < required_margin(d.radius_px):
        return None
    return d.whole


def readers_agree(d: "ReadDetails") -> bool:
    """The digit reading is the whole-sign top-1 and its digit count is the segmentation's."""
    return (d.whole is not None and bool(d.digits) and d.digit_number == d.whole
            and d.seg_count == len(str(d.whole)))


def required_digit_margin(radius_px: float, image_sigma: float | None = None) -> float:
    """μ_d(r, σ): the margin every digit needs over the other nine, larger for small (far) signs and
    for blurred views (σ: the camera blur, image px, the whole-sign templates fitted best; None =
    assume blurred)."""
    base = DIGIT_MARGIN_SHARP if image_sigma is not None and image_sigma < DIGIT_SHARP_SIGMA_PX else DIGIT_MARGIN
    return base + DIGIT_MARGIN_SLOPE * _clip(DIGIT_MARGIN_RADIUS_PX - radius_px, 0.0, DIGIT_MARGIN_SPAN_PX)


def decide_digits(d: "ReadDetails") -> int | None:
    """Both readers agree and every digit clears λ_d and its margin over the other nine clears μ_d(r)."""
    if d.radius_px < READ_MIN_RADIUS_PX or not readers_agree(d):
        return None
    if d.whole_score < required_score(d.radius_px) or d.digit_score < DIGIT_LAMBDA:
        return None  # the view must look like the sign at all (λ(r) of the whole-sign rule)
    if d.digit_margin < required_digit_margin(d.radius_px, d.image_sigma):
        return None
    return d.whole


def looks_like_digits(d: "ReadDetails") -> bool:
    """Every cell looks like its digit (S ≥ λ_d) and like no letter or mirror-image digit more."""
    return (bool(d.digits) and d.digit_score >= DIGIT_LAMBDA and d.digit_spread <= DIGIT_SPREAD_MAX
            and d.letter_gap <= LETTER_GAP
            and d.mirror_gap <= MIRRORED_DIGIT_GAP)


def decide(d: "ReadDetails") -> int | None:
    """The number reported for a sign, or None. The readers must agree (number and digit count)
    and every cell must look like its digit (`looks_like_digits`); a sign under
    SMALL_SIGN_RADIUS_PX needs a digit reading that is not a near tie, no view blurrier than
    MAX_READ_BLUR_CANON_PX or with glare on its white disk (GLARE_MAX_FRACTION) is read, and no rival may fit the whole sign better (margin ≥ 0). Then
    either the whole-sign rule (λ(r), μ(r)) or the digit rule (λ_d, μ_d(r)) accepts — both of them
    for a small or foreshortened sign (effective radius < BOTH_RULES_RADIUS_PX)."""
    if d.radius_px < READ_MIN_RADIUS_PX or not readers_agree(d) or not looks_like_digits(d):
        return None
    if d.radius_px < SMALL_SIGN_RADIUS_PX and d.digit_margin < SMALL_SIGN_DIGIT_MARGIN:
        return None
    if d.sigma >= MAX_READ_BLUR_CANON_PX:
        return None
    if d.glare > GLARE_MAX_FRACTION:
        return None  # glare may have whitened ink: the digits seen are not all the digits printed
    if d.stray_ink > STRAY_INK_MAX_FRACTION:
        return None  # something lies on the sign: it may add a stroke or hide one
    if d.whole_margin < 0.0:
        # Some rival (a one-digit variant, maybe outside the map's numbers) fits the whole sign
        # better than the number read: the digit rule must not outvote that. A sign rolled 24°
        # read 16 as 26 so (digit margin 0.3, whole-sign margin −0.4 to −0.6).
        return None
    whole, by_digits = decide_whole(d) is not None, decide_digits(d) is not None
    if d.effective_radius_px < BOTH_RULES_RADIUS_PX:
        return d.whole if whole and by_digits else None
    return d.whole if whole or by_digits else None


def refused_for_the_sign(d: "ReadDetails") -> bool:
    """Whether what is printed or lying on the sign (not the camera's noise) made the reader refuse:
    no whole-sign reading at all (a mirror image, a sign turned, a blank or blurred disk), a letter
    or mirror-image digit in some cell, glare or stray ink on the white disk, blur beyond the
    calibrated range. The other eye sees the same sign, so its reading must not overrule these."""
    return (d.whole is None or d.radius_px < READ_MIN_RADIUS_PX or d.letter_gap > LETTER_GAP
            or d.mirror_gap > MIRRORED_DIGIT_GAP or d.glare > GLARE_MAX_FRACTION
            or d.stray_ink > STRAY_INK_MAX_FRACTION or d.sigma >= MAX_READ_BLUR_CANON_PX)


def worth_a_second_look(first: "ReadDetails") -> bool:
    """Whether the other eye may read a sign this eye refused: this eye's two readers agree (the
    whole-sign top-1 is the digits' reading, with the segmentation's digit count), every cell
    looks like its digit, and the refusal was not for what is on the sign (`refused_for_the_sign`).
    What is left is a reading this eye was not sure enough of. (When the digits here read another
    number than the whole sign, it is that disagreement the other eye would settle, and something
    seen by one eye only — a post in front, glare — made the other eye sure of the wrong one:
    311 read as 313, 86 as 84, 171 as 173 in a hunt, this eye's digits reading them right.)"""
    return not refused_for_the_sign(first) and readers_agree(first) and looks_like_digits(first)


def second_look(first: "ReadDetails", second: "ReadDetails | None") -> int | None:
    """The number of a sign the first eye refused, read by the other eye of the stereo pair, or None.

    The two eyes see the sign through independent sensor noise and JPEG blocks (and a different
    pixel phase), so at range, where most refusals are near ties of small digits, one eye often
    reads what the other cannot. The second eye's reading must pass every rule of `decide` on its
    own, and it is taken only when it is the first eye's own reading too (whole sign and digits,
    `worth_a_second_look`)."""
    if second is None or not worth_a_second_look(first):
        return None
    number = decide(second)
    return number if number is not None and number == first.whole else None


# How much better the other eye's view must fit a one-digit variant than the number read for the
# reading to be dropped (the relative margin t of `_whole_sign`, variant over number): 0, the eyes
# disagree on which fits better. Calibration (seeds 7101, 0.5–6 m, 290 nominal and 211 harsh
# correct left-eye reads): the highest t was −0.085; of 28 left-eye misreads under glare stronger
# in the left eye than in the right (a hunt, seeds 500000–500699), 22 had t > 0 (20 of them ≥ 0.3).
OTHER_EYE_MARGIN = 0.0
# A reading the digit rule does not accept (the whole-sign rule alone took it: the digits' own
# margins, each cell against the nine other digits, stay under μ_d) is the weaker kind — a blurred
# 5 is an 8 to the whole-sign templates before it is to its cell's. For it the other eye must do
# more than not object: its view must prefer the number over every one-digit variant by
# OTHER_EYE_CONFIRM·μ(r), half the margin a reading needs. Calibration (an independent renderer's
# nominal, harsh, blur, glare and crowd families, 1000 scenes, 809 reads): of 686 left-eye reads the
# right eye judged, a 5 read as 8 under low light and defocus (digits refusing, left margin 0.31,
# μ 0.30) had the right eye's margin 0.14 (0.45 μ); every correct reading under 0.5 μ (8, from
# glare in one eye or a sign 0.5 m away whose right view the warp renders imperfectly) was one the
# digits accepted too. A second look (`second_look`) of that kind needs the eye that refused to
# have leant the same way by 0.5 μ: a 57 the left eye could not tell from 87 (margin 0.045) was read
# 87 by the right eye's whole-sign rule alone (margin 0.35, digits 0.20).
OTHER_EYE_CONFIRM = 0.5


def confirmation_needed(d: "ReadDetails") -> float:
    """The margin the other eye's view must prefer a reading by (`other_eye_objects`): 0 (only not
    to object) when the digit rule accepts it, OTHER_EYE_CONFIRM·μ(r) when it does not."""
    return 0.0 if decide_digits(d) is not None else OTHER_EYE_CONFIRM * required_margin(d.radius_px)


def other_eye_objects(grey: np.ndarray, center, shape_matrix: np.ndarray, first: "ReadDetails",
                      ellipse_center=None, warps=(), confirm: float = 0.0) -> int | None:
    """A one-digit variant of the number `first` read that the other eye's view of the sign fits
    better than that number (by OTHER_EYE_MARGIN), or None when the other eye does not object.
    With `confirm` > 0 (`confirmation_needed`), the other eye also objects unless its view prefers
    the number over every variant by more than that relative margin. The sign (`center`, `shape_matrix`, `ellipse_center`) is where
    the first eye found it; `warps` are the hypotheses (3×3 affine) of how the other eye's image is
    related to it there (the disparity and its gradient over the sign's plane); the one that fits
    the number read best is judged.

    Glare is view-dependent: a highlight that whitens part of a stroke to the paper's level in one
    eye (so the glare check cannot see it, and 808 reads as a sure 803) lies elsewhere, or is
    weaker, in the other, which then fits the printed number better. In a hunt of such scenes,
    every one of 17 left-eye misreads was one the right eye read confidently as the truth, a
    one-digit variant. The test is the reader's stage 2 on the other view at the first eye's
    scale, blur and rotation, so it costs a fraction of a read."""
    if first.whole is None or first.rotation < 0 or not warps:
        return None
    number = int(first.whole)
    rots = [first.rotation]   # rectified eyes see the sign at one roll
    if grey.dtype != np.float32:
        grey = grey.astype(np.float32)
    if first.radius_px < PROJECTIVE_MIN_RADIUS_PX:
        ellipse_center = None   # as the first eye read it (`_whole_sign`)
    S_matrix = np.asarray(shape_matrix, float) @ _rotation(first.base_rotation) * first.scale
    candidates = [number] + one_digit_variants(number)
    T = _templates(candidates, first.sigma)
    best = None
    for warp in warps:
        views = rectify_views(grey, center, S_matrix, rots, ellipse_center, warp=np.asarray(warp, float))
        O, norms = _gather(views, _SHIFTED_MASK_IDX)
        S = _ncc(T, O, norms).max(axis=1)
        if best is None or S[0] > best[0]:
            best = S
    t = (best[1:] - best[0]) / np.maximum(1.0 - T[1:] @ T[0], MARGIN_SIMILARITY_FLOOR)
    # Only a view that reads as some sign may object: one the variant fits with the score a
    # reading needs (λ). A view that fits nothing (the sign hidden from that eye, S 0.52) has no say.
    t[best[1:] < required_score(first.radius_px)] = -np.inf
    k = int(np.argmax(t))
    if confirm > 0.0:
        return candidates[k + 1] if -float(t[k]) <= confirm else None
    return candidates[k + 1] if float(t[k]) >= OTHER_EYE_MARGIN else None


def reported_margin(d: "ReadDetails", number: int | None) -> float:
    """The margin reported with a read: the whole-sign one, or the digits' when they read it and say more."""
    margin = d.whole_margin
    if number is not None and d.digit_number == number:
        margin = max(margin, d.digit_margin)
    return margin


def best_candidate(grey: np.ndarray, center, shape_matrix: np.ndarray, radius_px: float,
                   numbers=None, ellipse_center=None) -> tuple[int | None, float, float]:
    """The top-1 number with its S_best and relative margin, before the λ/μ decision."""
    number, best, margin, *_rest = _whole_sign(grey, center, shape_matrix, radius_px, numbers, ellipse_center)
    return number, best, margin


@dataclass
class ReadDetails:
    """Everything both readers say about one sign, before the decision (`decide`)."""
    radius_px: float
    whole: int | None           # whole-sign top-1
    whole_score: float
    whole_margin: float
    seg_count: int | None       # digit count from segmentation
    seg_width: float
    digits: list                # digits.DigitRead per digit of the whole-sign number's layout (or seg's)
    sigma: float = 0.0          # the whole-sign template blur that fitted best, canonical px
    minor_px: float = 0.0       # the sign ellipse's minor semi-axis (0: unknown, taken as radius_px)
    glare: float = 0.0          # `glare_fraction` of the centred view
    stray_ink: float = 0.0      # `stray_ink_fraction` of the best-fitting view of the number read
    scale: float = 1.0          # the READ_SCALES correction of the fitted size the number was read at
    rotation: int = -1          # … and the STAGE2_ROTATIONS view it fitted best (-1: none),
    base_rotation: float = 0.0  # … about this base rotation, radians (`upright_bases`)

    @property
    def effective_radius_px(self) -> float:
        """√(a·b): the radius of the disk with the sign image's area (foreshortening halves a
        sign's width at 60°, and its digits' pixels with it)."""
        b = self.minor_px if self.minor_px > 0.0 else self.radius_px
        return float(np.sqrt(self.radius_px * min(b, self.radius_px)))

    @property
    def image_sigma(self) -> float | None:
        """That blur in image px (which of IMAGE_SIGMAS it was), None when nothing was matched."""
        if self.sigma <= 0.0:
            return None
        to_canon = CANON_RADIUS / max(self.radius_px, 1.0)
        return min(IMAGE_SIGMAS, key=lambda s: abs(_canon_sigma(s, to_canon) - self.sigma))

    @property
    def digit_number(self) -> int | None:
        if not self.digits:
            return None
        return int("".join(d.digit for d in self.digits))

    @property
    def digit_score(self) -> float:
        return min((d.score for d in self.digits), default=0.0)

    @property
    def digit_margin(self) -> float:
        return min((d.margin for d in self.digits), default=0.0)

    @property
    def digit_spread(self) -> float:
        """Best cell's S minus the weakest cell's."""
        return max((d.score for d in self.digits), default=0.0) - self.digit_score

    @property
    def letter_gap(self) -> float:
        """How much better the best letter fits some cell than that cell's digit (> 0: better)."""
        return max((d.letter_gap for d in self.digits), default=-1.0)

    @property
    def mirror_gap(self) -> float:
        """The same for mirror-image digits."""
        return max((d.mirror_gap for d in self.digits), default=-1.0)


def read_details(grey: np.ndarray, center, shape_matrix: np.ndarray, radius_px: float,
                 numbers=None, ellipse_center=None) -> ReadDetails:
    """Both readers on one detected sign: the whole-sign matcher and the digit-level reader."""
    if grey.dtype != np.float32:
        grey = grey.astype(np.float32)
    number, best, margin, views, sigma, row, scale, window, base = _whole_sign(grey, center, shape_matrix, radius_px,
                                                                               numbers, ellipse_center)
    (s00, s01), (_s10, s11) = np.asarray(shape_matrix, float)  # S = R·diag(a, b)·Rᵀ: its smaller eigenvalue
    minor = max(0.5 * (s00 + s11) - float(np.hypot(0.5 * (s00 - s11), s01)), 0.0)
    if views is None:
        return ReadDetails(radius_px, None, 0.0, 0.0, None, 0.0, [], 0.0, minor)
    centred = views[window.index(_CENTRE_VIEW)]  # rotation 0
    seg, width = _digits.segment(centred)
    k = seg if seg is not None else (len(str(number)) if number is not None else None)
    to_canon = CANON_RADIUS / max(radius_px, 1.0)
    sigmas = [_canon_sigma(s, to_canon) for s in IMAGE_SIGMAS]
    reads = _digits.read_digits(views, k, sigmas) if k is not None else []
    stray = stray_ink_fraction(views, number, sigma, row) if number is not None else 0.0
    return ReadDetails(radius_px, number, best, margin, seg, width, reads, sigma, minor, glare_fraction(centred), stray,
                       scale, window[row // len(SHIFTS) ** 2], base)


def _gather(views: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of `views` (V, P) at the pixel indices `idx` (K, M): (V·K, M) float32, not centred,
    and each row's centred norm ‖G − Ḡ‖ (V·K,). Every template is zero-mean and unit-norm, so
    T·(G − Ḡ) = T·G and the NCC is T·G / ‖G − Ḡ‖ (`_ncc`): the rows are never rewritten (the
    reader's cost is in these small array passes, not in the products)."""
    G = np.take(views.reshape(len(views), -1), idx, axis=1).reshape(-1, idx.shape[-1])
    return G, _digits.centred_norms(G)


def _ncc(T: np.ndarray, G: np.ndarray, norms: np.ndarray) -> np.ndarray:
    """NCC of zero-mean unit-norm templates T (rows) with the raw rows G: (len(T), len(G))."""
    return _mm(T, G) / np.maximum(norms, 1e-6).astype(np.float32)


def _stage1_scores(bank: TemplateBank, G: np.ndarray, norms: np.ndarray) -> np.ndarray:
    """Stage 1's NCC of every bank template with the gathered rows G: (N, len(G)); through the
    bank's factors when it has them (C·(B·Gᵀ), the same numbers to within FACTOR_TOLERANCE)."""
    if bank.stage1_factors is None:
        return _ncc(bank.stage1, G, norms)
    C, B = bank.stage1_factors
    return (C @ (B @ G.T)) / np.maximum(norms, 1e-6).astype(np.float32)


def _rotation(angle: float) -> np.ndarray:
    c, s_ = math.cos(angle), math.sin(angle)
    return np.array([[c, -s_], [s_, c]])


def upright_bases(shape_matrix: np.ndarray) -> list[float]:
    """The base rotations (radians) the reader's rotation search is centred on, for a sign whose
    outer edge's ellipse has the symmetric shape matrix S (image = centre + S·q).

    An ellipse fixes the sign's plane only up to a rotation about its centre: the view S⁻¹ gives
    is the sign turned in its plane by the rotation of A = S·R in the sign's true affine map. For
    a sign turned about two axes that is far from none: 20° at yaw 46°, pitch 25° (≈ atan(sin ψ·
    sin θ / (cos ψ + cos θ))), more than the ±12° search reaches; a 163 read as 162 at S 0.82 fits
    the view turned 20° at S 0.997. A sign that stands or leans upright keeps one axis in the image's
    axis: its horizontal one when it leans back before a level camera (A's first column
    horizontal), its vertical one when it stands and the camera looks down at it (A's second
    column vertical). Those two rotations, besides 0, are the bases searched when they differ from
    0 by UPRIGHT_BASE_MIN (a nearly round ellipse needs none); a sign rolled on top of them is still
    searched ±12° about each."""
    S = np.asarray(shape_matrix, float)
    phi_h = math.atan2(-S[1, 0], S[1, 1])   # S·R(φ)·e1 horizontal
    phi_v = math.atan2(S[0, 1], S[0, 0])    # S·R(φ)·e2 vertical
    out = [0.0]
    for phi in (phi_h, phi_v):
        phi = (phi + math.pi / 2) % math.pi - math.pi / 2   # the sign's axis either way along the image's
        if abs(phi) >= UPRIGHT_BASE_MIN and all(abs(phi - o) >= UPRIGHT_BASE_MIN for o in out):
            out.append(phi)
    return out


def _stage1(bank, grey, center, shape_matrix, ellipse_center, which):
    """Stage 1 on the views `which` (indices of STAGE2_ROTATIONS) of a sign: (views, with those
    filled; scores (candidates, views, transforms); the views' norms)."""
    views = np.empty((len(_ROTATIONS), 2 * (_HALF + _PAD), 2 * (_HALF + _PAD)), np.float32)
    rectify_views(grey, center, shape_matrix, which, ellipse_center, out=views)
    # blurred, centred (one multi-channel blur)
    blurred = np.empty((len(which),) + views.shape[1:], np.float32)
    for i, k in enumerate(which):
        cv2.GaussianBlur(views[k], (0, 0), STAGE1_SIGMA, dst=blurred[i])
    O1, norms1 = _gather(blurred, _STAGE1_TRANSFORM_IDX)  # rows: (view, transform); a transform keeps the norm
    S1 = _stage1_scores(bank, O1, norms1).reshape(len(bank.stage1), -1, len(_STAGE1_TRANSFORM_IDX))
    return views, S1, norms1


def _whole_sign(grey, center, shape_matrix, radius_px, numbers, ellipse_center=None):
    bank = template_bank(numbers)
    if grey.dtype != np.float32:
        grey = grey.astype(np.float32)
    if radius_px < PROJECTIVE_MIN_RADIUS_PX:
        ellipse_center = None  # the affine view is as good as the projective one, and less noisy
    # The views are made as they are needed: stage 1's three rotations now, the other two once the
    # sign's scale is known (at that scale), so a scale other than the fitted one costs no extra views.
    views, S1, norms1 = _stage1(bank, grey, center, shape_matrix, ellipse_center, _STAGE1_VIEWS)
    if float(norms1.max()) < 2.0 * np.sqrt(_MASK_IDX.size):
        return None, 0.0, 0.0, None, None, None, 1.0, None, 0.0  # a blank disk (grey-level σ < 2): nothing printed to read
    # The other base rotations the sign may be seen at (`upright_bases`), judged on their centre view
    # alone; the read goes on from the base that fits some candidate best, its shape matrix turned.
    base, best = 0.0, float(S1[:, :, 0].max())
    for b_rot in upright_bases(shape_matrix)[1:]:
        _v, S1_b, _n = _stage1(bank, grey, center, np.asarray(shape_matrix, float) @ _rotation(b_rot), ellipse_center,
                               [_CENTRE_VIEW])
        if float(S1_b[:, :, 0].max()) > best:
            base, best = b_rot, float(S1_b[:, :, 0].max())
    if base != 0.0:
        shape_matrix = np.asarray(shape_matrix, float) @ _rotation(base)
        views, S1, norms1 = _stage1(bank, grey, center, shape_matrix, ellipse_center, _STAGE1_VIEWS)
    # A mirror image of a sign (a wall mirror, a single-sided print seen through) has a valid ring
    # and digits that are some other number's, turned: the same view flipped left-right then fits a
    # candidate better than the view itself does. Such a view is not read. The read mask is
    # symmetric, so the flipped view is a permutation of the same normalised pixels.
    s1 = S1[:, :, 0].max(axis=1)
    if float(S1[:, :, 1].max()) > float(s1.max()) + MIRROR_MARGIN:
        return None, 0.0, 0.0, None, None, None, 1.0, None, base
    # A sign turned a quarter or half turn fits better turned back (the same permutation trick).
    if float(S1[:, :, 2:].max()) > float(s1.max()) + UPRIGHT_MARGIN:
        return None, 0.0, 0.0, None, None, None, 1.0, None, base
    top = np.argsort(-s1)[:min(STAGE2_TOP, len(s1))]
    # Stage 2 looks at the rotations around stage 1's best one.
    window = _STAGE2_WINDOWS[_STAGE1_VIEWS[int(np.argmax(S1[:, :, 0].max(axis=0)))]]

    # Stage 2: sharper templates matched to the observation's resolution, rotations × shifts.
    top_numbers = [int(bank.numbers[i]) for i in top]
    # The sign's scale first: the fitted ring's size is biased by blur by a few per cent, enough to
    # turn a far "3" into a "1". Judged on the unrotated view (±1 px shifts) with stage 1's best few.
    to_canon = CANON_RADIUS / max(radius_px, 1.0)
    T_scale = _templates(top_numbers[:SIGMA_TRIAL_TOP], _canon_sigma(SCALE_TRIAL_SIGMA, to_canon))
    at_scale = np.empty((len(READ_SCALES),) + views.shape[1:], np.float32)  # the unrotated view per scale
    at_scale[0] = views[_CENTRE_VIEW]  # READ_SCALES[0] is the fitted scale
    for i, scale in enumerate(READ_SCALES[1:], 1):
        at_scale[i] = rectify_views(grey, center, shape_matrix * scale, (_CENTRE_VIEW,), ellipse_center)[0]
    O0, norms0 = _gather(at_scale, _SHIFTED_MASK_IDX)
    per_scale = _ncc(T_scale, O0, norms0).reshape(len(T_scale), len(READ_SCALES), -1).max(axis=(0, 2))
    b_scale = int(np.argmax(per_scale))  # the first of equals, in READ_SCALES' order
    if b_scale == 0:
        rest = [k for k in window if k not in _STAGE1_VIEWS]
    else:
        rest = [k for k in window if k != _CENTRE_VIEW]
        views[_CENTRE_VIEW] = at_scale[b_scale]
    rectify_views(grey, center, shape_matrix * READ_SCALES[b_scale], rest, ellipse_center, out=views)
    views = views[window]   # from here on, the window's views only (the rows: window view, shift)
    O2, norms2 = _gather(views, _SHIFTED_MASK_IDX)
    # The template blur that best matches the observation (the camera's blur in canonical pixels),
    # judged on stage 1's best few; the rival search below then runs at that blur over all of them.
    trial = top_numbers[:SIGMA_TRIAL_TOP]
    sigmas = [_canon_sigma(s, to_canon) for s in IMAGE_SIGMAS]
    blurred = _clip(TOO_BLURRED_SIGMA_PX * to_canon, TOO_BLURRED_MIN_CANON_PX, 8.0)
    sc = _ncc(np.vstack([_templates(trial, sig) for sig in sigmas + [blurred]]), O2, norms2).max(axis=1).reshape(-1, len(trial))
    if float(sc[-1].max()) > float(sc[:-1].max()):
        # Blurrier than any camera blur the rules were calibrated for (motion, defocus): a blob of
        # ink fits the blurred "8" best. Nothing sure can be read from it.
        return None, 0.0, 0.0, None, None, None, 1.0, None, base
    sc = sc[:-1]
    b = int(np.argmax(sc.max(axis=1)))  # the first of equals, in IMAGE_SIGMAS' order
    sigma, s2 = sigmas[b], sc[b]
    number = top_numbers[int(np.argmax(s2))]
    # Relative margin against every competitor c (the other top numbers and all one-digit variants):
    # t_c = (S_best − S_c) / (1 − NCC(T_best, T_c)); 1 = the view is exactly the best template,
    # 0 = halfway between the two, so a fixed threshold means the same whether the two templates
    # differ a lot ("1" vs "888") or little ("180" vs "186"). If a variant beats the current best
    # (stage 1 can miss it), it becomes the best and its own variants are checked in turn.
    allowed = bank.allowed
    for _ in range(4):
        rivals = sorted((set(top_numbers) | set(one_digit_variants(number))) - {number})
        T = _templates([number] + rivals, sigma)
        R = _ncc(T, O2, norms2)
        S = R.max(axis=1)
        k = int(np.argmax(S))
        if k == 0:
            break
        if rivals[k - 1] not in allowed:
            # a number outside the candidates fits better: this is not confidently any candidate
            return (number, float(S[0]), float((S[0] - S[k]) / max(1.0 - float(T[k] @ T[0]), MARGIN_SIMILARITY_FLOOR)),
                    views, sigma, int(np.argmax(R[0])), READ_SCALES[b_scale], window, base)
        number = rivals[k - 1]
    best = float(S[0])
    sim = T[1:] @ T[0]
    t = (S[0] - S[1:]) / np.maximum(1.0 - sim, MARGIN_SIMILARITY_FLOOR)
    margin = float(np.min(t)) if t.size else 1.0
    return number, best, margin, views, sigma, int(np.argmax(R[0])), READ_SCALES[b_scale], window, base


def read_detections(image_bgr: np.ndarray, detections, numbers=None, grey: np.ndarray | None = None):
    """Fill `number`, `read_score`, `read_margin` and `read` (the ReadDetails, None when not
    read at all) of each detection in place; returns them."""
    if grey is None:
        grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    g = grey.astype(np.float32)
    for d in detections:
        d.read = None
        if not wholly_visible(d) or d.radius_px < READ_MIN_RADIUS_PX:
            d.number, d.read_score, d.read_margin = None, 0.0, 0.0
            continue
        d.read = read_details(g, d.center_px, d.shape_matrix(), d.radius_px, numbers,
                              getattr(d, "ellipse_center_px", None))
        d.number = decide(d.read)
        d.read_score, d.read_margin = d.read.whole_score, reported_margin(d.read, d.number)
    return detections


def wholly_visible(det) -> bool:
    """Whether a detection may be read: its ring and outer edge visible all around, inside the image."""
    return (bool(getattr(det, "in_image", True)) and float(getattr(det, "occluded", 0.0)) <= READ_MAX_OCCLUDED
            and float(getattr(det, "edge_coverage", 1.0)) >= READ_MIN_EDGE_COVERAGE)
