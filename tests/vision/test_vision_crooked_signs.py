"""A sign hung crooked or upside down, a mirror image of a sign, or a ring around letters is never
read as a table number.

The reader searches in-plane rotations of only ±12°; past ~25° a sign's digits, turned, look like
other digits (an adversarial sweep on 2026-12-14 read 838 as 639, 880 as 689, 909 as 607, 65 as
69 with whole-sign scores 0.61–0.84). Each digit must then also look like the digit it is read as
(ocr.DIGIT_LAMBDA), which such views fail; a view that fits better turned by a quarter or half turn
is not upright (ocr.UPRIGHT_MARGIN). Letters and mirror-image digits are matched in every digit
cell beside the digits (digits.NON_DIGIT_LETTERS; ocr.LETTER_GAP, MIRRORED_DIGIT_GAP). A rejection
only waits for a better view.
"""
from __future__ import annotations

import numpy as np
import pytest

from backend.vision.calibration import StereoCalibration
from backend.vision.locate import locate
from backend.vision.synth import Patch, facing_camera, render_stereo_pair, texture_px_for

CALIB = StereoCalibration.ideal()
# Numbers whose digits turn into other digits: 6/9, 0/6/9, 3/8, 5/8, 1/7.
NUMBERS = [838, 65, 68, 880, 909, 960, 606, 5, 18, 69]


@pytest.mark.parametrize("roll_deg", [26, 30, 35, 90, 180])
def test_a_crooked_or_upside_down_sign_is_read_right_or_not_at_all(roll_deg):
    wrong, read = [], 0
    for n in NUMBERS:
        for yaw_deg in (0, 40):
            # seeds of their own (not the sweep's), so this is not its fixture
            rng = np.random.default_rng([n, roll_deg, yaw_deg, 17])
            T = facing_camera([0.05, 0.02, 1.2], yaw=np.deg2rad(yaw_deg), roll=np.deg2rad(roll_deg), aim=True)
            left, right = render_stereo_pair(CALIB, [(n, T, 0.3)], rng=rng,
                                             conditions=dict(blur_sigma=0.5, noise_sigma=2, jpeg_quality=85))
            for o in locate(left, right, CALIB):
                if o.number is not None:
                    read += 1
                    if o.number != n:
                        wrong.append((n, yaw_deg, o.number, round(o.score, 3)))
    assert wrong == [], f"misreads at roll {roll_deg} deg: {wrong} ({read} read)"


# Mirror images of numbers whose digits, flipped, look like other digits or numbers.
MIRRORED = [10, 960, 560, 693, 27, 34, 57, 12, 49, 23]
# In this font a flipped "6" is so like a "6" that the flipped view of 68, 86 or 65 fits another
# number (86, 68) as well as the view itself fits its own: the whole-sign left-right check cannot
# tell; the mirror-image digits matched in each cell can.
MIRROR_LOOKALIKES = [68, 86, 65, 96, 56, 85]


@pytest.mark.parametrize("numbers", [MIRRORED, MIRROR_LOOKALIKES])
def test_a_mirror_image_of_a_sign_is_not_read(numbers):
    # A wall mirror (or a single-sided print seen through) shows the ring as it is and the number
    # flipped; left to right that is some other number's shape. Whatever is read must not be one.
    from backend.vision.locate import detect
    wrong = []
    for n in numbers:
        for yaw_deg in (0, 35):
            rng = np.random.default_rng([n, yaw_deg, 23])
            T = facing_camera([0.0, 0.0, 1.4], yaw=np.deg2rad(yaw_deg), aim=True)
            left, _ = render_stereo_pair(CALIB, [(n, T, 0.3)], rng=rng, conditions=dict(noise_sigma=2, blur_sigma=0.4))
            for d in detect(np.ascontiguousarray(left[:, ::-1])):
                if d.number is not None:
                    wrong.append((n, yaw_deg, d.number, round(d.read_score, 3)))
    assert wrong == [], f"mirror images read as numbers: {wrong}"


# Letters that, in the sign's font and at a few metres, look like digits (J/3, T/7, q/6, b/6, E/5,
# L/1, Z/2, O/0) alone and in strings. Not here: "S" and "B", which in this font fit a 5 and an 8
# within 0.02 of the digits themselves at 2–3 m (no score on the view tells them apart).
LETTER_SIGNS = ["J", "T", "q", "b", "E", "L", "TT", "ZO", "JOD", "OTB", "Lg", "bT"]
# … and symbols: "<" is a 4's open side, "#" and "&" an 8 blurred, "+" a 4's cross, "%" a 0/8
# ("&" and "8&" were read as 8 and 88 before the symbols were matched in each cell). Not here: "?",
# which at 3 m fits a 7 within 0.02 of the "?" itself, as "S" and "B" do 5 and 8.
LETTER_SIGNS += ["<<", "#", "&", "+", "%", "@", "<>", "#4", "8&"]


@pytest.mark.parametrize("text", LETTER_SIGNS)
def test_a_ring_around_letters_is_not_a_table_number(text):
    from backend.vision import signs
    wrong = []
    for z, yaw_deg in ((1.2, 0), (2.2, 30), (3.0, -20)):
        rng = np.random.default_rng([sum(map(ord, text)), int(z * 10), yaw_deg + 90, 29])
        tex, sigma = texture_px_for(0.3, z, CALIB.fx)
        bgra = np.ascontiguousarray(signs._render_text_sign(text, max(tex, 16))[..., [2, 1, 0, 3]])
        T = facing_camera([0.04, -0.03, z], yaw=np.deg2rad(yaw_deg), aim=True)
        left, right = render_stereo_pair(CALIB, [], rng=rng, conditions=dict(noise_sigma=2, blur_sigma=0.5, jpeg_quality=90),
                                         extra_patches=[Patch(bgra, T, 0.3, 0.3, antialias_sigma=sigma)])
        found = locate(left, right, CALIB)
        assert found, f"the ring around {text!r} at {z} m was not even detected"
        wrong += [(z, yaw_deg, o.number, round(o.score, 3)) for o in found if o.number is not None]
    assert wrong == [], f"{text!r} read as a table number: {wrong}"


@pytest.mark.parametrize("n", [16, 12])
def test_a_crooked_sign_read_against_a_small_map_is_not_taken_for_a_neighbour(n):
    # With few candidates (tables 1-30), a 16 rolled 23-26 deg off to the side of the view read as
    # 26 by the digit rule alone, while a one-digit variant outside the map fitted the whole sign
    # better (whole-sign margin -0.4 to -0.6; an adversarial tester's case, 2026-12-15).
    from test_vision_locate import _textured_background
    p = np.array([-0.82, -0.41, 1.70])
    wrong = []
    for roll_deg in (-26.0, -24.6, -23.0):
        for yaw_deg in (30.0, 34.8, 40.0):
            rng = np.random.default_rng(3)
            T = facing_camera(p, yaw=np.deg2rad(yaw_deg), pitch=np.deg2rad(-7.5), roll=np.deg2rad(roll_deg), aim=True)
            left, right = render_stereo_pair(CALIB, [(n, T, 0.3)], background=_textured_background(rng), rng=rng,
                                             conditions=dict(gain=0.72, gamma=0.86, blur_sigma=0.28, noise_sigma=1.1,
                                                             jpeg_quality=86))
            wrong += [(roll_deg, yaw_deg, o.number) for o in locate(left, right, CALIB, numbers=list(range(1, 31)))
                      if o.number is not None and o.number != n]
    assert wrong == [], f"{n} read as {wrong}"


@pytest.mark.parametrize("n", [11, 14, 74, 886, 171])
def test_a_digit_covered_by_a_dark_object_is_not_read_as_another(n):
    # A finger or a fork over one digit, the ring intact: the covered cell looks like a blurred "8"
    # (11 read as 18, 886 as 888) unless the cells must fit alike (ocr.DIGIT_SPREAD_MAX, DIGIT_LAMBDA).
    canon_m = 0.15 / 32.0  # metres per canonical px (32 px = the sign's radius)
    cells = {2: (-7.0, 8.0), 3: (-12.0, 0.5, 13.0)}[len(str(n))]
    wrong = []
    for j, x_canon in enumerate(cells):
        for z in (1.0, 2.0):
            rng = np.random.default_rng([n, j, int(z * 10), 47])
            T = facing_camera([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.1, 0.1) * z, z], yaw=rng.uniform(-0.5, 0.5), aim=True)
            off = np.eye(4)
            off[0, 3], off[2, 3] = x_canon * canon_m, 0.004   # just in front of the sign, over cell j
            tex = np.full((16, 16, 3), int(rng.uniform(20, 70)), np.uint8)
            patch = Patch(tex, T @ off, 15 * canon_m * rng.uniform(0.8, 1.1), 19 * canon_m * rng.uniform(0.9, 1.2))
            left, right = render_stereo_pair(CALIB, [(n, T, 0.3)], rng=rng, extra_patches=[patch],
                                             conditions=dict(blur_sigma=0.5, noise_sigma=2, jpeg_quality=85))
            wrong += [(j, z, o.number) for o in locate(left, right, CALIB) if o.number is not None and o.number != n]
    assert wrong == [], f"{n} with a covered digit read as {wrong}"
