"""Specular glare on a sign is never read as another number.

A glossy print under a lamp reflects a bright spot or streak. Glare adds light, and where it lies on the
digits their ink turns white: an 8 becomes a 3, a 9 becomes a 7, 28 becomes 20. The cell scores are
0.8–0.93, as sure as many clean reads, so no score can tell. The glare itself can be seen, though: part
of the white disk is brighter than the paper (`ocr.glare_fraction`, `ocr.GLARE_MAX_FRACTION`).
The glare here is physical: light added to the rendered image and clipped at the sensor's maximum,
in both eyes. An overexposed sign, whose paper is already at the maximum, hides glare. These scenes
keep the paper below it (gain ≤ 0.9).
"""
from __future__ import annotations

import cv2
import numpy as np

from backend.vision import ocr
from backend.vision.calibration import StereoCalibration
from backend.vision.locate import detect as detect_and_read, locate
from backend.vision.synth import facing_camera, harsh_conditions, project_point, render_stereo_pair

CALIB = StereoCalibration.ideal()
# numbers whose digits turn into other digits when a stroke is whitened (8→3, 9→7, 8→0, 5→3, 6→0)
LOOK_ALIKES = [5, 8, 9, 18, 28, 29, 38, 50, 55, 66, 88, 99, 351, 564, 606, 808, 898, 969, 989]


def _glare(image: np.ndarray, centre, axes, angle: float, strength: float, soft: float) -> np.ndarray:
    over = np.zeros(image.shape[:2], np.float32)
    cv2.ellipse(over, (int(centre[0] * 16), int(centre[1] * 16)),
                (max(16, int(axes[0] * 16)), max(16, int(axes[1] * 16))), angle, 0, 360, 1.0, -1, cv2.LINE_AA, 4)
    over = cv2.GaussianBlur(over, (0, 0), soft)
    return np.clip(image.astype(np.float32) + 255.0 * strength * over[..., None] + 0.5, 0, 255).astype(np.uint8)


def _glare_scene(rng):
    z = rng.uniform(1.0, 3.0)
    p = np.array([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.1, 0.1) * z, z])
    number = int(rng.choice(LOOK_ALIKES))
    cond = dict(gain=rng.uniform(0.6, 0.9), blur_sigma=rng.uniform(0, 0.8), noise_sigma=rng.uniform(0, 3),
                jpeg_quality=int(rng.integers(70, 95)))
    left, right = render_stereo_pair(CALIB, [(number, facing_camera(p, yaw=rng.uniform(-0.6, 0.6), aim=True), 0.3)],
                                     rng=rng, conditions=cond)
    uv = project_point(CALIB, p)
    r = CALIB.fx * 0.15 / z
    # over the digits (the text spans about ±0.6 r across and ±0.3 r up and down)
    centre = (uv[0] + rng.uniform(-0.35, 0.35) * r, uv[1] + rng.uniform(-0.3, 0.3) * r)
    axes = (rng.uniform(0.05, 0.35) * r, rng.uniform(0.03, 0.12) * r)
    args = (centre, axes, rng.uniform(0, 180), rng.uniform(0.7, 1.0), rng.uniform(0.5, 1.5))
    return number, uv, _glare(left, *args), _glare(right, *args)


def test_glare_over_the_digits_is_never_read_as_another_number():
    rng = np.random.default_rng(7302)
    wrong, refused_for_glare, seen = [], 0, 0
    for _ in range(60):
        number, uv, left, right = _glare_scene(rng)
        dets = [d for d in detect_and_read(left) if np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]) < 6]
        if not dets:
            continue
        d = dets[0]
        seen += 1
        if d.number is not None and d.number != number:
            wrong.append((number, d.number))
        if ocr.wholly_visible(d) and d.radius_px >= ocr.READ_MIN_RADIUS_PX:
            grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY).astype(np.float32)
            details = ocr.read_details(grey, d.center_px, d.shape_matrix(), d.radius_px, None, d.ellipse_center_px)
            refused_for_glare += details.glare > ocr.GLARE_MAX_FRACTION
    assert seen >= 45
    assert wrong == [], f"glare read as other numbers: {wrong}"
    assert refused_for_glare >= 10  # the check is what refuses them (without it 7 of 250 such signs were misread)
    # and the pair as a whole says the same (locate reads the left image of the rectified pair)
    number, uv, left, right = _glare_scene(np.random.default_rng(7305))
    assert all(o.number in (None, number) for o in locate(left, right, CALIB))


def test_signs_without_glare_show_none():
    """Harsh light without glare (gradients, white balance, noise, JPEG) is not taken for glare."""
    rng = np.random.default_rng(7303)
    fractions = []
    for _ in range(40):
        z = rng.uniform(0.7, 4.0)
        p = np.array([rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.15, 0.15) * z, z])
        cond = harsh_conditions(rng)
        left, right = render_stereo_pair(CALIB, [(int(rng.integers(1, 1000)), facing_camera(p, yaw=rng.uniform(-1, 1), aim=True), 0.3)],
                                         rng=rng, conditions=cond)
        grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY).astype(np.float32)
        for d in detect_and_read(left):
            if ocr.wholly_visible(d) and d.radius_px >= ocr.READ_MIN_RADIUS_PX:
                details = ocr.read_details(grey, d.center_px, d.shape_matrix(), d.radius_px, None, d.ellipse_center_px)
                if details.whole is not None:  # a view was read at all
                    fractions.append(details.glare)
    assert len(fractions) >= 30
    assert max(fractions) <= ocr.GLARE_MAX_FRACTION / 2, max(fractions)


def test_glare_fraction_of_a_bright_patch_and_of_clipped_paper():
    rng = np.random.default_rng(7304)
    view = np.full((52, 52), 180.0, np.float32) + rng.normal(0, 2.0, (52, 52)).astype(np.float32)
    view[20:32, 12:40] = 40.0  # ink
    assert ocr.glare_fraction(view) == 0.0
    lit = view.copy()
    lit[22:26, 14:24] = 255.0  # glare over part of the ink and the paper beside it
    assert ocr.glare_fraction(lit) > ocr.GLARE_MAX_FRACTION
    clipped = np.minimum(view + 120.0, 255.0)  # overexposed: paper at the maximum, glare cannot be brighter
    clipped[22:26, 14:24] = 255.0
    assert ocr.glare_fraction(clipped) == 0.0
