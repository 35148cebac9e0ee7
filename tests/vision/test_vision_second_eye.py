"""The second eye's look: a sign the left image could not read is read in the right image too.

At range most refusals are near ties between small digits; the two eyes see the sign through
independent sensor noise and JPEG blocks, so one eye often reads what the other cannot
(`ocr.second_look`, `locate.read_in_right`). The right eye's reading must pass every rule on
its own and be the left eye's own best guess, and what is on the sign (a letter, a mirror image,
glare, a straw) keeps its refusal whatever the other eye says.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from backend.vision import ocr
from backend.vision.calibration import StereoCalibration
from backend.vision.detect import detect, detect_near
from backend.vision.locate import read_in_right, locate
from backend.vision.synth import Patch, facing_camera, project_point, render_patches, sign_patch, texture_px_for

CALIB = StereoCalibration.ideal()


def _far_scene(rng, number=None, z=None):
    """One sign 3.2–4 m away turned up to ±50°, under a robot camera's ordinary conditions."""
    z = rng.uniform(3.2, 4.0) if z is None else z
    p = np.array([rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.15, 0.15) * z, z])
    number = int(rng.integers(100, 1000)) if number is None else number
    T = facing_camera(p, yaw=rng.uniform(-0.9, 0.9), roll=rng.uniform(-0.08, 0.08), aim=True)
    tex, sigma = texture_px_for(0.3, z, CALIB.fx)
    cond = dict(gain=rng.uniform(0.6, 1.4), gamma=rng.uniform(0.7, 1.4), blur_sigma=rng.uniform(0, 1.0),
                noise_sigma=rng.uniform(1, 4), jpeg_quality=int(rng.integers(70, 95)))
    left, right = render_patches(CALIB, [sign_patch(number, T, 0.3, tex, sigma)], rng=rng, conditions=cond)
    return number, T, cond, project_point(CALIB, p), left, right


def _at(obs, uv):
    near = [o for o in obs if np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]) < 5]
    return near[0] if near else None


@pytest.fixture(scope="module")
def far_signs():
    """(number, T, conditions, uv, left, right, left-only observation, two-eye observation) of 100 far signs."""
    rng = np.random.default_rng(8801)
    out = []
    for _ in range(100):
        number, T, cond, uv, left, right = _far_scene(rng)
        out.append((number, T, cond, uv, left, right, _at(locate(left, right, CALIB, second_eye=False), uv),
                    _at(locate(left, right, CALIB), uv)))
    return out


def _rescued(far_signs):
    return [s for s in far_signs if s[6].number is None and s[7].read_eye == "right"]


def test_the_right_eye_reads_far_signs_the_left_eye_refused_and_never_misreads(far_signs):
    left_reads = two_eye_reads = by_right = 0
    for number, _T, _cond, _uv, _l, _r, one, two in far_signs:
        assert one is not None and two is not None, "the sign was detected"
        assert one.number in (None, number) and two.number in (None, number), (number, one.number, two.number)
        if one.number is not None:
            # what the left eye reads stands as it was
            assert (two.number, two.read_eye, two.score) == (one.number, "left", one.score)
        left_reads += one.number == number
        two_eye_reads += two.number == number
        by_right += two.read_eye == "right"
    assert by_right == two_eye_reads - left_reads
    # far three-digit signs: most are read by one eye, and the other eye adds some of the rest
    assert left_reads >= 60, left_reads
    assert by_right >= 2, (left_reads, two_eye_reads)


def test_an_eye_that_sees_another_number_is_not_believed(far_signs):
    """The right image of each rescued sign swapped for one of the same pose and conditions with a
    one-digit variant on the sign (the hardest case): the left eye refused, and it stays refused."""
    rescued = _rescued(far_signs)
    assert rescued
    for number, T, cond, uv, left, _right, _one, _two in rescued:
        for other in ocr.one_digit_variants(number)[:4]:
            tex, sigma = texture_px_for(0.3, float(T[2, 3]), CALIB.fx)
            _l, right = render_patches(CALIB, [sign_patch(other, T, 0.3, tex, sigma)],
                                       rng=np.random.default_rng(other), conditions=cond)
            o = _at(locate(left, right, CALIB), uv)
            assert o is not None and o.number is None, (number, other, None if o is None else o.number)


def test_second_look_keeps_the_refusals_for_what_is_on_the_sign(far_signs):
    """On real details of a rescued sign: the rule takes the right eye's reading, and not once the
    left eye saw a letter, a mirror image, glare or stray ink, guessed another number, or its two
    readers disagreed."""
    number, _T, _cond, _uv, left, right, _one, _two = _rescued(far_signs)[0]
    first = _details(left, None)
    second = _details(right, None)
    assert ocr.decide(first) is None and ocr.decide(second) == number
    assert ocr.second_look(first, second) == number
    assert ocr.second_look(first, None) is None
    for change in (dict(letter_gap=ocr.LETTER_GAP + 0.01), dict(mirror_gap=ocr.MIRRORED_DIGIT_GAP + 0.01),
                   dict(glare=2 * ocr.GLARE_MAX_FRACTION), dict(stray_ink=2 * ocr.STRAY_INK_MAX_FRACTION),
                   dict(sigma=ocr.MAX_READ_BLUR_CANON_PX), dict(whole=None), dict(whole=number + 1)):
        if "letter_gap" in change or "mirror_gap" in change:
            cell = dataclasses.replace(first.digits[0], **change)
            changed = dataclasses.replace(first, digits=[cell] + list(first.digits[1:]))
        else:
            changed = dataclasses.replace(first, **change)
        assert ocr.second_look(changed, second) is None, change
    # the left eye's digits reading another number than its whole-sign guess (a hunt's 898: whole
    # sign 899, digits 898, and the right eye sure of 899): the other eye does not settle that
    other = str((int(first.digits[-1].digit) + 1) % 10)
    cells = list(first.digits[:-1]) + [dataclasses.replace(first.digits[-1], digit=other)]
    assert not ocr.readers_agree(dataclasses.replace(first, digits=cells))
    assert ocr.second_look(dataclasses.replace(first, digits=cells), second) is None


def _nearest(dets, uv):
    return max(dets, key=lambda d: d.radius_px) if uv is None else \
        min(dets, key=lambda d: np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]))


def _details(image, numbers):
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    d = _nearest([d for d in detect(image) if ocr.wholly_visible(d)], None)
    return ocr.read_details(grey, d.center_px, d.shape_matrix(), d.radius_px, numbers, d.ellipse_center_px)


def test_detect_near_finds_the_same_sign_as_the_whole_image_pass():
    rng = np.random.default_rng(8803)
    for _ in range(12):
        number, _T, _cond, uv, left, right = _far_scene(rng, z=rng.uniform(1.0, 4.0))
        full = [d for d in detect(right) if ocr.wholly_visible(d)]
        assert len(full) == 1
        d = full[0]
        guess = (d.center_px[0] + rng.uniform(-1.5, 1.5), d.center_px[1] + rng.uniform(-1.5, 1.5))
        near = detect_near(right, guess, d.radius_px * rng.uniform(0.9, 1.1), 3.0)
        assert len(near) == 1
        n = near[0]
        assert np.allclose(n.center_px, d.center_px, atol=1e-6) and np.allclose(n.axes_px, d.axes_px, atol=1e-6)
        assert np.allclose(n.ellipse_center_px, d.ellipse_center_px, atol=1e-6) and n.in_image
        # nothing where there is no sign, nor a sign of another size
        assert detect_near(right, (guess[0] + 4 * d.radius_px, guess[1]), d.radius_px, 3.0) == []
        assert detect_near(right, guess, 2.0 * d.radius_px, 3.0) == []


def test_a_sign_cut_by_the_right_images_edge_is_not_read_by_the_right_eye():
    """Near the left edge the right eye sees the sign cut off (its disparity moves it left): the
    second look finds it not wholly visible and reads nothing there. The same sign in mid-image is
    found and read."""
    z = 3.5
    r = 0.15 * CALIB.fx / z
    disparity = CALIB.fx * CALIB.baseline / z
    tex, sigma = texture_px_for(0.3, z, CALIB.fx)
    for u, found in ((r + 0.5 * disparity + 3, False), (CALIB.cx, True)):
        p = np.array([(u - CALIB.cx) * z / CALIB.fx, 0.0, z])
        left, right = render_patches(CALIB, [sign_patch(718, facing_camera(p, yaw=0.5, aim=True), 0.3, tex, sigma)],
                                     rng=np.random.default_rng(8804), conditions=dict(noise_sigma=2, jpeg_quality=85))
        det = _nearest([d for d in detect(left) if ocr.wholly_visible(d)], None)
        got = read_in_right(right, det, disparity, None)
        assert (got is not None) == found
        if found:
            assert got.whole == 718


def test_one_right_image_region_is_the_image_of_one_sign():
    """Two left signs whose disparities put them on the same place of the right image: neither
    keeps its disparity (the better NCC fit is not always the sign's own). Signs elsewhere keep theirs."""
    from backend.vision.detect import Detection
    from backend.vision.locate import one_sign_per_right_image

    def det(u, v, r=20.0):
        return Detection(center_px=(u, v), ellipse_center_px=(u, v), axes_px=(r, r), angle=0.0, score=1.0)

    dets = [det(480.0, 200.0), det(426.0, 200.0), det(300.0, 100.0)]
    matches = [(69.5, 0.80), (14.6, 0.97), (20.0, 0.90)]   # the first lands where the second's image is
    assert one_sign_per_right_image(dets, matches) == [(None, 0.80), (None, 0.97), (20.0, 0.90)]
    # a sign without a disparity claims nothing
    assert one_sign_per_right_image(dets, [(None, 0.3), (14.6, 0.97), (None, 0.2)]) == \
        [(None, 0.3), (14.6, 0.97), (None, 0.2)]
    # 11 px apart in the right image (more than half a radius): two signs, both kept
    assert one_sign_per_right_image(dets, [(58.5, 0.8), (14.6, 0.97), (20.0, 0.9)]) == [(58.5, 0.8), (14.6, 0.97), (20.0, 0.9)]


def test_a_sign_hidden_in_the_right_eye_beside_a_look_alike_gets_no_depth_and_no_reading_from_it():
    """Hunt regression: two signs side by side at one depth, a post nearer the camera over the
    first one in the right eye only. The first sign's NCC matched its look-alike neighbour (311 the
    511 beside it: 0.7 m for a sign 3.5 m away), and the right eye's look then read the neighbour
    for it. Whatever is reported of it now is its own number and, if any, its own depth."""
    wrong = []
    locked = 0
    for seed in range(900280, 900320):
        rng = np.random.default_rng(seed)
        a = int(rng.choice([311, 171, 86, 118, 606, 68, 18, 38, 113, 717]))
        z = rng.uniform(2.4, 4.4)
        r, d = 0.15 * CALIB.fx / z, CALIB.fx * CALIB.baseline / z
        s = 2 * r + rng.uniform(3, 25)
        uA = rng.uniform(s + r + 10, 512 - r - 5)
        v = rng.uniform(r + 5, 384 - r - 5)
        uB = uA - s
        b = int(rng.choice(ocr.one_digit_variants(a)))
        yaw = rng.uniform(-0.6, 0.6)
        signs = []
        for n, u in ((a, uA), (b, uB)):
            p = np.array([(u - CALIB.cx) * z / CALIB.fx, (v - CALIB.cy) * z / CALIB.fy, z])
            tex, sigma = texture_px_for(0.3, z, CALIB.fx)
            signs.append(sign_patch(n, facing_camera(p, yaw=yaw, aim=True), 0.3, tex, sigma))
        # the post: beside the first sign in the left eye, over it in the right eye (parallax)
        wpx = rng.uniform(0.3, 1.0) * r
        do = d + r + wpx / 2 + rng.uniform(2, 10)
        zo = CALIB.fx * CALIB.baseline / do
        uo = uA + (do - d) + rng.uniform(-0.4, 0.4) * r
        tex = np.zeros((64, 8, 4), np.uint8)
        tex[..., :3] = tuple(int(x) for x in rng.integers(20, 140, 3))
        tex[..., 3] = 255
        post = Patch(tex, facing_camera(np.array([(uo - CALIB.cx) * zo / CALIB.fx, (v - CALIB.cy) * zo / CALIB.fy, zo])),
                     wpx * zo / CALIB.fx, 1.0, True, 0.0)
        cond = dict(gain=rng.uniform(0.6, 1.3), noise_sigma=rng.uniform(1, 5), blur_sigma=rng.uniform(0.2, 1.0),
                    jpeg_quality=int(rng.integers(60, 95)))
        left, right = render_patches(CALIB, signs + [post], rng=rng, conditions=cond)
        for o in locate(left, right, CALIB):
            if np.hypot(o.center_px[0] - uA, o.center_px[1] - v) < 0.3 * r + 3:
                bad_depth = o.disparity is not None and abs(o.disparity - d) > 3
                locked += o.disparity is None
                if o.number not in (None, a) or bad_depth:
                    wrong.append((seed, a, b, o.number, o.read_eye, o.disparity, round(d, 1)))
    assert wrong == []
    assert locked >= 5  # the scenes do hide the sign from the right eye (its depth is not measured)
