"""Something dark lying on a sign is not read through.

A straw, a fork or a cable across the white disk can add a stroke to a digit or cover one: in a
hunt of straws aimed at the digits, 33 was read as 53 and 909 as 989, with scores as sure as clean
reads. Such a view has ink where the number read has none: in the white disk beyond its strokes
(`ocr.stray_ink_fraction`, `ocr.STRAY_INK_MAX_FRACTION`). The straws here lie on the sign's plane
(drawn on its texture), so both eyes see them where the sign is.
"""
from __future__ import annotations

import cv2
import numpy as np

from backend.vision import ocr
from backend.vision.calibration import StereoCalibration
from backend.vision.locate import detect as detect_and_read, locate
from backend.vision.synth import facing_camera, harsh_conditions, project_point, render_patches, sign_patch, texture_px_for

CALIB = StereoCalibration.ideal()
# numbers one stroke away from others (3→5 or 8 with a vertical stroke, 0→8 with a bar, 1→7, 6→8)
LOOK_ALIKES = [1, 3, 6, 9, 10, 13, 16, 31, 33, 36, 39, 60, 63, 66, 90, 93, 96, 99, 101, 131, 303, 606, 909, 969]


def _straw_scene(rng, number=None, straw=True):
    """A sign 1–2.5 m away turned up to ±35°, with (or without) a dark straw 2–5 image px wide
    crossing the white disk vertically or diagonally through the digits."""
    z = rng.uniform(1.0, 2.5)
    p = np.array([rng.uniform(-0.15, 0.15) * z, rng.uniform(-0.1, 0.1) * z, z])
    number = int(rng.choice(LOOK_ALIKES)) if number is None else number
    T = facing_camera(p, yaw=rng.uniform(-0.6, 0.6), aim=True)
    tex, sigma = texture_px_for(0.3, z, CALIB.fx)
    patch = sign_patch(number, T, 0.3, tex, sigma)
    if straw:
        s = patch.texture.shape[0]
        width = rng.uniform(2.0, 5.0) * tex / (CALIB.fx * 0.3 / z)  # image px → texels
        angle = rng.uniform(np.deg2rad(50), np.deg2rad(130))  # vertical ± 40°
        off = rng.uniform(-0.12, 0.12) * s  # through the text (it spans about ±0.28 of the sign across)
        c = s / 2.0 + off
        d = np.array([np.cos(angle), np.sin(angle)]) * 0.4 * s
        p1, p2 = (c - d[0], s / 2.0 - d[1]), (c + d[0], s / 2.0 + d[1])
        colour = tuple(int(v) for v in rng.integers(0, 60, 3)) + (255,)
        alpha = patch.texture[..., 3].copy()
        cv2.line(patch.texture, (int(p1[0] * 16), int(p1[1] * 16)), (int(p2[0] * 16), int(p2[1] * 16)), colour,
                 max(1, int(round(width))), cv2.LINE_AA, 4)
        patch.texture[..., 3] = alpha  # the straw is cut off at the sign's edge
    cond = dict(gain=rng.uniform(0.7, 1.3), blur_sigma=rng.uniform(0, 0.8), noise_sigma=rng.uniform(0, 3),
                jpeg_quality=int(rng.integers(70, 95)))
    left, right = render_patches(CALIB, [patch], rng=rng, conditions=cond)
    return number, project_point(CALIB, p), left, right


def _details(left, uv):
    grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY).astype(np.float32)
    for d in detect_and_read(left):
        if np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]) < 6 and ocr.wholly_visible(d) \
                and d.radius_px >= ocr.READ_MIN_RADIUS_PX:
            return d, ocr.read_details(grey, d.center_px, d.shape_matrix(), d.radius_px, None, d.ellipse_center_px)
    return None, None


def test_a_straw_across_the_digits_is_never_read_as_another_number():
    rng = np.random.default_rng(7402)
    wrong, refused_for_straw, seen = [], 0, 0
    for _ in range(50):
        number, uv, left, right = _straw_scene(rng)
        d, details = _details(left, uv)
        if d is None:
            continue
        seen += 1
        if d.number is not None and d.number != number:
            wrong.append((number, d.number))
        refused_for_straw += details.stray_ink > ocr.STRAY_INK_MAX_FRACTION
    assert seen >= 35
    assert wrong == [], f"straws read as other numbers: {wrong}"
    # the check is what refuses them: most of these straws reach beyond the digits' strokes
    assert refused_for_straw >= 0.6 * seen, (refused_for_straw, seen)
    number, uv, left, right = _straw_scene(np.random.default_rng(7405))
    assert all(o.number in (None, number) for o in locate(left, right, CALIB))


def test_the_same_signs_without_a_straw_are_read_and_show_no_stray_ink():
    rng = np.random.default_rng(7403)
    read, fractions = 0, []
    for _ in range(30):
        number, uv, left, right = _straw_scene(rng, straw=False)
        d, details = _details(left, uv)
        if d is None:
            continue
        fractions.append(details.stray_ink)
        read += d.number == number
    assert len(fractions) >= 25
    assert max(fractions) <= ocr.STRAY_INK_MAX_FRACTION / 2, max(fractions)
    assert read >= 0.9 * len(fractions)


def test_harsh_light_and_far_signs_show_no_stray_ink():
    """Gradients, colour casts, noise, JPEG and blur up to 1.6 px are not taken for something on the sign."""
    rng = np.random.default_rng(7404)
    fractions = []
    for _ in range(40):
        z = rng.uniform(0.7, 4.5)
        p = np.array([rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.15, 0.15) * z, z])
        cond = harsh_conditions(rng)
        number = int(rng.integers(1, 1000))
        T = facing_camera(p, yaw=rng.uniform(-1, 1), aim=True)
        tex, sigma = texture_px_for(0.3, z, CALIB.fx)
        left, _right = render_patches(CALIB, [sign_patch(number, T, 0.3, tex, sigma)], rng=rng, conditions=cond)
        d, details = _details(left, project_point(CALIB, p))
        if details is not None and details.whole == number:
            fractions.append(details.stray_ink)
    assert len(fractions) >= 25
    assert max(fractions) <= ocr.STRAY_INK_MAX_FRACTION / 2, max(fractions)


def test_stray_ink_fraction_of_the_template_itself_and_with_a_bar_across():
    number = 38
    view = ocr._crop(number).astype(np.float32)
    views = np.stack([view] * len(ocr.STAGE2_ROTATIONS))
    centre_row = ocr._CENTRE_VIEW * len(ocr.SHIFTS) ** 2 + (len(ocr.SHIFTS) ** 2) // 2  # no shift
    assert ocr.stray_ink_fraction(views, number, 0.6, centre_row) == 0.0
    barred = views.copy()
    barred[:, 6:46, 24:27] = 30.0  # a dark vertical bar from the top of the white disk to the bottom
    assert ocr.stray_ink_fraction(barred, number, 0.6, centre_row) > ocr.STRAY_INK_MAX_FRACTION
    # measured where the number fits: the same bar, with the view registered one pixel off, still shows
    assert ocr.stray_ink_fraction(barred, number, 0.6, centre_row + 1) > ocr.STRAY_INK_MAX_FRACTION
