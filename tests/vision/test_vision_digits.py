"""The digit-level reader: digit templates from the printed sign, segmentation, per-digit matching, the decision."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from backend.vision import digits, ocr
from backend.vision.calibration import StereoCalibration
from backend.vision.detect import detect
from backend.vision.signs import render_digit_sign, render_sign
from backend.vision.synth import Conditions, facing_camera, project_point, render_stereo_pair

CALIB = StereoCalibration.ideal()


@pytest.mark.parametrize("number,size", [(7, 64), (40, 64), (918, 64), (306, 200), (11, 97)])
def test_digit_layers_are_exactly_the_printed_ink(number, size):
    """What is printed is what is read: the digit templates' ink adds up to the sign's ink."""
    text = str(number)
    ink = lambda rgba: 255 - rgba[..., 1].astype(int)  # the ring has no green; white paper and black ink do
    yy, xx = np.mgrid[0:size, 0:size]
    inner = np.hypot(xx - (size - 1) / 2, yy - (size - 1) / 2) < 0.68 * size / 2
    layers = sum(ink(render_digit_sign(len(text), j, d, size)) for j, d in enumerate(text))
    assert np.abs(ink(render_sign(number, size)) - layers)[inner].max() <= 1
    assert layers[inner].max() > 200  # and there is ink


@pytest.mark.parametrize("args", [(0, 0, "1", 64), (4, 0, "1", 64), (2, 2, "1", 64), (2, 0, "x", 64), (1, 0, "12", 64)])
def test_digit_sign_rejects_impossible_requests(args):
    with pytest.raises(ValueError):
        render_digit_sign(*args)


def _view(number, z, yaw, rng, cond=None):
    p = np.array([0.05, -0.03, z])
    left, _ = render_stereo_pair(CALIB, [(number, facing_camera(p, yaw=yaw, aim=True), 0.3)], rng=rng,
                                 conditions=cond or Conditions(noise_sigma=2, jpeg_quality=90))
    uv = project_point(CALIB, p)
    (d,) = [d for d in detect(left) if np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]) < 5]
    g = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return g, d


@pytest.mark.parametrize("z", [0.8, 1.8, 3.0])
@pytest.mark.parametrize("yaw", [0.0, 0.9, -1.0])
def test_segmentation_counts_the_digits(z, yaw):
    rng = np.random.default_rng(int(100 * z + 10 * yaw) + 5)
    for number in ((1, 47, 908) if z < 1.0 else (1, 8, 47, 10, 111, 908)):  # close renders are the slow ones
        g, d = _view(number, z, yaw, rng)
        view = ocr.rectify_sign(g, d.center_px, d.shape_matrix())
        count, width = digits.segment(view)
        assert count == len(str(number)), (number, z, yaw, width)


def test_segmentation_of_a_blank_disk_gives_no_count():
    assert digits.segment(np.full((52, 52), 200.0, np.float32)) == (None, 0.0)
    noise = np.random.default_rng(3).normal(200, 2, (52, 52)).astype(np.float32)
    assert digits.segment(noise)[0] is None


@pytest.mark.parametrize("number", [5, 38, 60, 404, 871, 999])
def test_digit_reader_reads_each_digit_and_the_decision_agrees(number):
    rng = np.random.default_rng(number)
    g, d = _view(number, 1.6, 0.5, rng)
    details = ocr.read_details(g, d.center_px, d.shape_matrix(), d.radius_px)
    assert details.seg_count == len(str(number))
    assert details.digit_number == number
    assert all(r.margin > 0 for r in details.digits)
    assert ocr.readers_agree(details)
    assert ocr.decide(details) == number


def _details(**kw):
    good = [digits.DigitRead("4", 0.95, 0.6, "9"), digits.DigitRead("2", 0.95, 0.6, "7")]
    base = dict(radius_px=30.0, whole=42, whole_score=0.97, whole_margin=0.8, seg_count=2, seg_width=28.0,
                digits=good, sigma=0.8)
    base.update(kw)
    return ocr.ReadDetails(**base)


def test_decision_needs_both_readers_to_agree():
    assert ocr.decide(_details()) == 42
    # the whole-sign rule alone is not enough: the digit reading or the digit count disagrees
    assert ocr.decide(_details(digits=[digits.DigitRead("4", 0.95, 0.6, "9"), digits.DigitRead("7", 0.95, 0.6, "2")])) is None
    assert ocr.decide(_details(seg_count=3)) is None
    assert ocr.decide(_details(seg_count=None)) is None
    # nor is an agreeing digit reading whose weakest digit is unsure while the whole-sign margin is small
    weak = [digits.DigitRead("4", 0.95, 0.6, "9"), digits.DigitRead("2", 0.95, 0.1, "7")]
    assert ocr.decide(_details(digits=weak, whole_margin=0.05)) is None
    # an agreeing sure digit reading is enough even when the whole-sign margin is small
    assert ocr.decide(_details(whole_margin=0.05)) == 42
    # far signs need a larger digit margin
    small = _details(radius_px=14.0, whole_margin=0.05,
                     digits=[digits.DigitRead("4", 0.95, 0.3, "9"), digits.DigitRead("2", 0.95, 0.3, "7")])
    assert ocr.required_digit_margin(14.0) > 0.3 and ocr.decide(small) is None
    assert ocr.decide(_details(radius_px=11.0)) is None  # below the reading radius: never
    # sure digits on a view that does not look like the sign (whole-sign S under λ(r)): refused
    assert ocr.decide(_details(radius_px=15.0, whole_score=0.40, whole_margin=0.05,
                               digits=[digits.DigitRead("4", 0.7, 0.6, "9"), digits.DigitRead("2", 0.7, 0.6, "7")])) is None
    # a blurred view needs a larger digit margin than a sharp one
    assert ocr.required_digit_margin(18.0, 1.2) > ocr.required_digit_margin(18.0, 0.45)
    assert ocr.required_digit_margin(18.0, None) == ocr.required_digit_margin(18.0, 1.2)


def test_a_blurred_view_read_by_the_digit_rule_alone_needs_a_clear_digit_margin():
    # A fresh calibration seed read a blurred 750 as 780 (σ 1.2 px, 24 px, whole-sign margin 0.14):
    # its 5's cell, taken for an 8, had a margin of 0.299 over the other digits.
    to_canon = ocr.CANON_RADIUS / 24.0
    blurred = 1.2 * to_canon  # the canonical blur that `image_sigma` maps back to 1.2 px
    def sign(margin):
        cells = [digits.DigitRead("7", 0.93, 0.37, "6"), digits.DigitRead("8", 0.94, margin, "9"),
                 digits.DigitRead("0", 0.85, 0.37, "6")]
        return _details(radius_px=24.0, whole=780, whole_score=0.968, whole_margin=0.141, seg_count=3,
                        digits=cells, sigma=blurred)
    assert sign(0.299).image_sigma == 1.2
    assert ocr.decide(sign(0.299)) is None
    assert ocr.decide(sign(ocr.DIGIT_MARGIN + 0.01)) == 780


def test_glare_on_the_white_disk_refuses_the_read():
    assert ocr.decide(_details(glare=ocr.GLARE_MAX_FRACTION / 2)) == 42
    assert ocr.decide(_details(glare=ocr.GLARE_MAX_FRACTION * 2)) is None


def test_small_or_foreshortened_signs_need_both_rules():
    # effective radius √(a·b) = 12.6 px: the whole-sign rule alone (a small digit margin) is not enough
    assert ocr.decide(_details(radius_px=20.0, minor_px=8.0)) == 42
    weak_digits = [digits.DigitRead("4", 0.95, 0.1, "9"), digits.DigitRead("2", 0.95, 0.1, "7")]
    assert ocr.decide(_details(radius_px=20.0, digits=weak_digits)) == 42            # seen face-on
    assert ocr.decide(_details(radius_px=20.0, minor_px=8.0, digits=weak_digits)) is None  # turned 66°
    # … nor the digit rule alone (a small whole-sign margin)
    assert ocr.decide(_details(radius_px=20.0, whole_margin=0.05)) == 42
    assert ocr.decide(_details(radius_px=20.0, minor_px=8.0, whole_margin=0.05)) is None


def test_a_cell_that_fits_a_letter_or_a_mirrored_digit_better_is_refused():
    def cells(letter_gap=-0.2, mirror_gap=-0.2):
        return [digits.DigitRead("4", 0.95, 0.6, "9"), digits.DigitRead("2", 0.95, 0.6, "7", letter_gap, mirror_gap)]
    assert ocr.decide(_details(digits=cells())) == 42
    assert ocr.decide(_details(digits=cells(letter_gap=0.01))) == 42   # e.g. an "8" next to "B": within the gap
    assert ocr.decide(_details(digits=cells(letter_gap=ocr.LETTER_GAP + 0.01))) is None
    assert ocr.decide(_details(digits=cells(mirror_gap=ocr.MIRRORED_DIGIT_GAP + 0.01))) is None


def test_non_digit_glyph_templates_are_the_letters_and_the_mirrored_digits_of_each_cell():
    glyphs = digits._non_digit_templates(2, 0, 16).T  # stored one template per column
    letters, mirrored = glyphs[:len(digits.NON_DIGIT_LETTERS)], glyphs[len(digits.NON_DIGIT_LETTERS):]
    assert letters.shape[0] == len(digits.NON_DIGIT_LETTERS) and mirrored.shape[0] == 10
    assert np.allclose(np.linalg.norm(letters, axis=1), 1.0, atol=1e-4)
    # the mirror of "2" in cell 0 of a 2-digit sign is the flipped sign with "2" in cell 1
    flipped = digits._glyph_crop(2, 0, "2", True)
    assert np.array_equal(flipped, digits._grey(render_digit_sign(2, 1, "2", digits._SIGN_PX))[
        digits._CROP_OFFSET:digits._CROP_OFFSET + digits._VIEW, ::-1][:, digits._CROP_OFFSET:digits._CROP_OFFSET + digits._VIEW])


def test_far_blurred_signs_are_refused_rather_than_guessed():
    """Harsh blur, noise and JPEG at 4-5.5 m on seeds no threshold saw: whatever is read is right."""
    rng = np.random.default_rng(6061)
    wrong = 0
    for _ in range(14):
        n = int(rng.integers(1, 1000))
        cond = Conditions(gain=rng.uniform(0.5, 1.5), gamma=rng.uniform(0.6, 1.6), blur_sigma=rng.uniform(0.8, 1.6),
                          noise_sigma=rng.uniform(3, 7), jpeg_quality=int(rng.integers(45, 70)))
        try:
            g, d = _view(n, rng.uniform(4.0, 5.5), rng.uniform(-1.0, 1.0), rng, cond)
        except ValueError:
            continue  # not detected at all: nothing to misread
        read = ocr.read_number(g, d.center_px, d.shape_matrix(), d.radius_px)[0]
        wrong += read is not None and read != n
    assert wrong == 0


def test_a_small_sign_whose_digits_are_all_but_indifferent_is_not_read():
    # the whole-sign rule accepts (S 0.96, t 0.7) but the digit reading is nearly a tie: a blurred
    # blob reads as an "8" on its whole; refused below SMALL_SIGN_RADIUS_PX, read above it
    unsure = [digits.DigitRead("4", 0.97, 0.12, "9"), digits.DigitRead("2", 0.97, 0.6, "7")]
    assert ocr.decide(_details(radius_px=19.0, whole_score=0.96, whole_margin=0.7, digits=unsure)) is None
    assert ocr.decide(_details(radius_px=24.0, whole_score=0.96, whole_margin=0.7, digits=unsure)) == 42
    assert ocr.decide(_details(radius_px=13.5)) is None  # below the reading radius


def test_a_view_blurrier_than_the_calibration_saw_is_not_read():
    assert ocr.decide(_details(sigma=ocr.MAX_READ_BLUR_CANON_PX - 0.1)) == 42
    assert ocr.decide(_details(sigma=ocr.MAX_READ_BLUR_CANON_PX)) is None
