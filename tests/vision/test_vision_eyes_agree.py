"""The other eye's objection: a sign the left eye read is not reported when the right eye's view of
it fits a one-digit variant better (`ocr.other_eye_objects`): the eyes disagree.

Glare is view-dependent. A highlight that whitens part of a stroke to the paper's level is
invisible to the glare check (nothing is brighter than the paper) and turns 808 into a sure 803 in
one eye; the other eye, 12 cm away, sees the highlight elsewhere or not at all. The right eye's
view is found from the left's ellipse and the disparity, with the disparity's gradient over a
turned sign (`locate.left_to_right_warps`), so a sign turned 60° at 0.6 m is compared as well as a
frontal one.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from backend.vision import ocr
from backend.vision.calibration import StereoCalibration
from backend.vision.detect import detect, detect_near
from backend.vision.locate import MIN_DEPTH_M, left_to_right_warps, locate, right_eye_objects, sign_disparity
from backend.vision.synth import Patch, facing_camera, project_point, render_patches, sign_patch, texture_px_for

CALIB = StereoCalibration.ideal()


def _whiten(texture: np.ndarray, centre, axes, strength: float) -> np.ndarray:
    """The texture with an ellipse (fractions of its size) whitened towards paper white: a
    specular highlight on a glossy print that saturates at the paper's level."""
    S = texture.shape[0]
    m = np.zeros(texture.shape[:2], np.float32)
    cv2.ellipse(m, (int(centre[0] * S), int(centre[1] * S)), (max(1, int(axes[0] * S)), max(1, int(axes[1] * S))),
                0, 0, 360, 1.0, -1, cv2.LINE_AA)
    m = cv2.GaussianBlur(m, (0, 0), max(0.5, 0.01 * S)) * strength * (texture[..., 3] > 0)
    out = texture.copy()
    rgb = texture[..., :3].astype(np.float32)
    out[..., :3] = np.clip(rgb + (255 - rgb) * m[..., None] + 0.5, 0, 255).astype(np.uint8)
    return out


def _glare_in_left_eye_only(seed: int):
    """A sign whose ink is partly whitened in the left eye only, 1–4.2 m away, turned up to ±46°."""
    rng = np.random.default_rng(seed)
    number = int(rng.choice([8, 5, 18, 58, 68, 69, 86, 90, 188, 689, 808]))
    z = rng.uniform(1.5, 4.0)
    uv = (rng.uniform(90, 420), rng.uniform(90, 290))
    p = np.array([(uv[0] - CALIB.cx) * z / CALIB.fx, (uv[1] - CALIB.cy) * z / CALIB.fy, z])
    T = facing_camera(p, yaw=rng.uniform(-0.8, 0.8), pitch=rng.uniform(-0.2, 0.2), aim=True)
    tex, sigma = texture_px_for(0.3, z, CALIB.fx)
    sign = sign_patch(number, T, 0.3, tex, sigma)
    ink = np.argwhere((sign.texture[..., 0] < 100) & (sign.texture[..., 3] > 0)) / sign.texture.shape[0]
    y, x = ink[rng.integers(len(ink))]
    glared = _whiten(sign.texture, (x, y), (rng.uniform(0.04, 0.10), rng.uniform(0.03, 0.06)), rng.uniform(0.6, 1.0))
    cond = dict(gain=rng.uniform(0.95, 1.3), noise_sigma=rng.uniform(1, 4), blur_sigma=rng.uniform(0.2, 0.9),
                jpeg_quality=int(rng.integers(70, 95)))
    noise_seed = int(rng.integers(1 << 30))
    left, _ = render_patches(CALIB, [Patch(glared, T, 0.3, 0.3, True, sign.antialias_sigma)],
                             rng=np.random.default_rng(noise_seed), conditions=cond)
    _, right = render_patches(CALIB, [sign], rng=np.random.default_rng(noise_seed), conditions=cond)
    return number, left, right


@pytest.fixture(scope="module")
def glare_scenes():
    """(truth, left-eye-only numbers, two-eye numbers) of 240 scenes with glare in the left eye only."""
    out = []
    for seed in range(240):
        number, left, right = _glare_in_left_eye_only(31000 + seed)
        only_left = [o.number for o in locate(left, right, CALIB, second_eye=False) if o.number is not None]
        both = [o.number for o in locate(left, right, CALIB) if o.number is not None]
        out.append((number, only_left, both))
    return out


def test_glare_in_one_eye_is_not_read_as_another_number(glare_scenes):
    misread_by_left = sum(any(n != t for n in only) for t, only, _ in glare_scenes)
    misread = [(t, both) for t, _, both in glare_scenes if any(n != t for n in both)]
    # The scenes are hard for one eye: the left eye alone reports wrong numbers...
    assert misread_by_left >= 3, misread_by_left
    # ...and the other eye's objection refuses every one of them.
    assert misread == []
    # It refuses what is wrong, not everything: most of the left eye's right readings stand.
    kept = sum(any(n == t for n in both) for t, _, both in glare_scenes)
    read_by_left = sum(any(n == t for n in only) for t, only, _ in glare_scenes)
    assert kept >= 0.95 * read_by_left, (kept, read_by_left)


def _clean_pair(rng, z, yaw):
    number = int(rng.integers(1, 1000))
    uv = (rng.uniform(150, 360), rng.uniform(120, 260))
    p = np.array([(uv[0] - CALIB.cx) * z / CALIB.fx, (uv[1] - CALIB.cy) * z / CALIB.fy, z])
    T = facing_camera(p, yaw=yaw, pitch=rng.uniform(-0.15, 0.15), roll=rng.uniform(-0.08, 0.08), aim=True)
    tex, sigma = texture_px_for(0.3, z, CALIB.fx)
    cond = dict(noise_sigma=rng.uniform(0.5, 3), blur_sigma=rng.uniform(0.0, 0.8), jpeg_quality=int(rng.integers(75, 95)))
    left, right = render_patches(CALIB, [sign_patch(number, T, 0.3, tex, sigma)], rng=rng, conditions=cond)
    return number, project_point(CALIB, p), left, right


@pytest.mark.parametrize("z,yaw", [(0.8, 0.9), (0.8, -0.9), (1.0, 0.9), (1.0, -0.9), (2.5, 1.0), (3.5, -1.0), (2.0, 0.0)])
def test_the_left_to_right_warp_puts_the_sign_where_the_right_eye_sees_it(z, yaw):
    """One of the hypotheses maps the left ellipse onto the ellipse the right eye sees to within
    1.5 % of the radius on average (both eyes' fits and the disparity are that noisy), where a
    plain shift by the disparity is pixels off on a turned near sign."""
    rng = np.random.default_rng(int(1000 * z + 100 * yaw) % 2 ** 31)
    _number, uv, left, right = _clean_pair(rng, z, yaw)
    det = min(detect(left), key=lambda d: np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]))
    disp, _ = sign_disparity(cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(right, cv2.COLOR_BGR2GRAY), det,
                             CALIB.fx * CALIB.baseline / MIN_DEPTH_M)
    assert disp is not None
    found = detect_near(right, (det.center_px[0] - disp, det.center_px[1]), det.radius_px, 3 + 0.1 * det.radius_px)
    assert found
    other = min(found, key=lambda d: np.hypot(d.center_px[0] - det.center_px[0] + disp, d.center_px[1] - det.center_px[1]))
    angles = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    unit = np.stack([np.cos(angles), np.sin(angles)])
    left_pts = np.asarray(det.ellipse_center_px)[:, None] + det.shape_matrix() @ unit   # its outer edge

    def error(W):
        h = W @ np.vstack([left_pts, np.ones(left_pts.shape[1])])
        mapped = h[:2] / h[2]
        # mean distance of the mapped points to the right ellipse (via its inverse shape matrix), px
        q = np.linalg.solve(other.shape_matrix(), mapped - np.asarray(other.ellipse_center_px)[:, None])
        return float(np.mean(np.abs(np.linalg.norm(q, axis=0) - 1.0)) * other.radius_px)

    best = min(error(W) for W in left_to_right_warps(det, disp, CALIB.fx))
    shift = np.array([[1.0, 0.0, -disp], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert best < max(0.5, 0.015 * det.radius_px), (best, det.radius_px)
    if abs(yaw) > 0.8 and z <= 1.0:
        assert error(shift) > 3 * best, (error(shift), best)


def _left_readings_with_disparity(rng, cases):
    """(left detection read, its disparity, the right image) of each clean pair's signs the left
    eye read and the NCC matched, for `cases` of (distance m, yaw rad)."""
    for z, yaw in cases:
        _number, _uv, left, right = _clean_pair(rng, z, yaw)
        lg, rg = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        for det in ocr.read_detections(left, detect(left)):
            if det.number is None:
                continue
            disp, _ = sign_disparity(lg, rg, det, CALIB.fx * CALIB.baseline / MIN_DEPTH_M)
            if disp is not None:
                yield det, disp, right


def test_the_right_eye_does_not_object_to_clean_signs_near_or_far_turned_or_not():
    cases = [(z, yaw) for z in (0.6, 1.0, 1.8, 3.0, 4.0) for yaw in (-1.0, -0.5, 0.0, 0.5, 1.0)] * 2
    judged = objected = 0
    for det, disp, right in _left_readings_with_disparity(np.random.default_rng(4242), cases):
        judged += 1
        objected += right_eye_objects(right, det, disp, CALIB.fx) is not None
    assert judged >= 35
    assert objected == 0


def test_a_reading_the_digits_do_not_accept_needs_the_other_eye_to_lean_to_it():
    """`confirmation_needed`: a reading the digit rule accepts only needs the other eye not to
    object; one the whole-sign rule alone took needs the other eye's view to prefer it by half the
    margin a reading needs, and a right view that prefers it by less then objects. Clean signs read
    by both rules, judged with that stricter margin, are still all confirmed by their right view."""
    cases = [(z, yaw) for z in (1.0, 1.8, 3.0) for yaw in (-0.6, 0.0, 0.6)]
    judged = 0
    for det, disp, right in _left_readings_with_disparity(np.random.default_rng(4343), cases):
        judged += 1
        assert ocr.confirmation_needed(det.read) == 0.0   # clean: the digits accept it
        mu = ocr.required_margin(det.radius_px)
        assert right_eye_objects(right, det, disp, CALIB.fx, ocr.OTHER_EYE_CONFIRM * mu) is None
        # asked for more than any view can give (the margin is at most 1), the right eye objects
        assert right_eye_objects(right, det, disp, CALIB.fx, 1.5) is not None
    assert judged >= 6


def test_only_a_reading_the_digit_rule_refuses_needs_confirmation():
    from backend.vision import digits
    sure = [digits.DigitRead("4", 0.95, 0.6, "9"), digits.DigitRead("2", 0.95, 0.6, "7")]
    unsure = [digits.DigitRead("4", 0.95, 0.6, "9"), digits.DigitRead("2", 0.95, 0.05, "7")]
    def details(cells, radius=30.0):
        return ocr.ReadDetails(radius_px=radius, whole=42, whole_score=0.97, whole_margin=0.8, seg_count=2,
                               seg_width=28.0, digits=cells, sigma=0.8)
    assert ocr.decide(details(sure)) == 42 and ocr.confirmation_needed(details(sure)) == 0.0
    assert ocr.decide(details(unsure)) == 42   # the whole-sign rule alone accepts it
    assert ocr.confirmation_needed(details(unsure)) == pytest.approx(ocr.OTHER_EYE_CONFIRM * ocr.required_margin(30.0))
    assert ocr.confirmation_needed(details(unsure, 18.0)) > ocr.confirmation_needed(details(unsure))   # μ(r) grows
