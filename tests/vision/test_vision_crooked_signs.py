"""A sign hung crooked or upside down is never read as another number.

The reader searches in-plane rotations of only ±8°; past ~25° a sign's digits, turned, look like
other digits (an adversarial sweep on 2026-12-14 read 838 as 639, 880 as 689, 909 as 607, 65 as
69 with whole-sign scores 0.61–0.84). Each digit must then also look like the digit it is read as
(ocr.DIGIT_LAMBDA), which such views fail. A rejection only waits for a straighter view.
"""
from __future__ import annotations

import numpy as np
import pytest

from backend.vision.calibration import StereoCalibration
from backend.vision.locate import locate
from backend.vision.synth import facing_camera, render_stereo_pair

CALIB = StereoCalibration.ideal()
# Numbers whose digits turn into other digits: 6/9, 0/6/9, 3/8, 5/8, 1/7.
NUMBERS = [838, 65, 68, 880, 909, 960, 606, 5, 18, 69]


@pytest.mark.parametrize("roll_deg", [26, 30, 180, pytest.param(35, marks=pytest.mark.xfail(
    strict=True, reason="known (issue 3 note): a lone 5 rolled 35 deg and turned 40 deg reads as 8 through the "
                        "whole-sign rule (digit margin 0.19); needs an uprightness check"))])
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
# number (86, 68) as well as the view itself fits its own: the left-right check cannot tell.
MIRROR_LOOKALIKES = [68, 86, 65]


@pytest.mark.parametrize("numbers", [MIRRORED, pytest.param(MIRROR_LOOKALIKES, marks=pytest.mark.xfail(
    strict=True, reason="known (issue 3 note): mirrored 68/86/65 read as 86/68; needs a handedness check"))])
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
