"""Stage 1 of the whole-sign reader over a large bank (all 999 numbers) multiplies the views
through the bank's low-rank factors (`ocr.low_rank_factors`): a sign's template is its digits'
glyphs in fixed slots, so 999 templates span a few dozen dimensions. That is a shortcut, not a new
rule: every reading must be what the direct product says, on signs near and far, turned, rolled,
mirrored and under harsh light, or the reader's calibration no longer holds."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from backend.vision import ocr
from backend.vision.calibration import StereoCalibration
from backend.vision.detect import detect
from backend.vision.synth import facing_camera, harsh_conditions, render_stereo_pair

CALIB = StereoCalibration.ideal()


def _scene(rng: np.random.Generator):
    """One sign with a random number 1–999, 0.5–6 m away, turned up to ±60° (a third seen from
    behind: a mirror image), under nominal or harsh conditions."""
    z = rng.uniform(0.5, 6.0)
    u, v = rng.uniform(60, 452), rng.uniform(60, 324)
    p = np.array([(u - CALIB.cx) * z / CALIB.fx, (v - CALIB.cy) * z / CALIB.fy, z])
    yaw = rng.uniform(-1.05, 1.05) + (np.pi if rng.random() < 0.3 else 0.0)
    number = int(rng.integers(1, 1000))
    if rng.random() < 0.5:
        cond = dict(gain=rng.uniform(0.6, 1.4), gamma=rng.uniform(0.7, 1.4), blur_sigma=rng.uniform(0, 1.0),
                    noise_sigma=rng.uniform(0, 4), jpeg_quality=int(rng.integers(70, 95)))
    else:
        cond = harsh_conditions(rng)
    pose = facing_camera(p, yaw=yaw, roll=rng.uniform(-0.3, 0.3), aim=True)
    left, _ = render_stereo_pair(CALIB, [(number, pose, 0.3)], rng=rng, conditions=cond)
    return left


def _signs(seed: int, scenes: int):
    rng = np.random.default_rng(seed)
    for _ in range(scenes):
        left = _scene(rng)
        grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY).astype(np.float32)
        for d in detect(left):
            if ocr.wholly_visible(d) and d.radius_px >= ocr.READ_MIN_RADIUS_PX:
                yield grey, d


def _key(d: ocr.ReadDetails):
    return (d.whole, round(d.whole_score, 6), round(d.whole_margin, 6), d.scale, d.rotation,
            d.digit_number, ocr.decide(d))


def test_only_a_large_bank_is_factored_and_its_factors_rebuild_every_template():
    bank = ocr.template_bank(None)
    assert bank.stage1_factors is not None
    C, B = bank.stage1_factors
    assert len(B) < len(bank.stage1) // 10  # the point: far fewer dimensions than templates
    np.testing.assert_allclose(B @ B.T, np.eye(len(B)), atol=1e-5)
    assert float(np.linalg.norm(bank.stage1 - C @ B, axis=1).max()) <= ocr.FACTOR_TOLERANCE
    assert ocr.template_bank(range(1, 60)).stage1_factors is None  # a restaurant's tables: direct


def test_low_rank_factors_finds_the_rank_and_refuses_full_rank():
    rng = np.random.default_rng(5)
    T = rng.standard_normal((300, 7)) @ rng.standard_normal((7, 400))
    C, B = ocr.low_rank_factors(T / np.linalg.norm(T, axis=1, keepdims=True))
    assert B.shape == (7, 400)
    assert ocr.low_rank_factors(rng.standard_normal((300, 400))) is None  # nothing to gain
    # Rows nearly in a small span but not within the tolerance are not approximated.
    noisy = T / np.linalg.norm(T, axis=1, keepdims=True) + 1e-3 * rng.standard_normal((300, 400))
    assert ocr.low_rank_factors(noisy) is None


@pytest.mark.parametrize("seed", [61001, 61002])
def test_the_factored_stage_1_reads_what_the_direct_product_reads(seed, monkeypatch):
    factored, direct = [], []
    signs = list(_signs(seed, 70))
    for grey, d in signs:
        factored.append(_key(ocr.read_details(grey, d.center_px, d.shape_matrix(), d.radius_px, None, d.ellipse_center_px)))
    monkeypatch.setattr(ocr.template_bank(None), "stage1_factors", None)
    for grey, d in signs:
        direct.append(_key(ocr.read_details(grey, d.center_px, d.shape_matrix(), d.radius_px, None, d.ellipse_center_px)))
    assert len(signs) >= 45
    assert sum(k[-1] is not None for k in direct) >= 15  # real reads among them, not only refusals
    assert factored == direct


def test_the_factored_scores_are_the_direct_ones_on_real_views():
    """Stronger than equal answers: on every rendered sign's stage-1 rows (each rotation as seen,
    mirrored and turned) the factored NCC of all 999 templates is the direct one within 1e-4."""
    bank = ocr.template_bank(None)
    checked = 0
    for grey, d in _signs(61003, 40):
        ellipse_center = d.ellipse_center_px if d.radius_px >= ocr.PROJECTIVE_MIN_RADIUS_PX else None
        views = ocr.rectify_views(grey, d.center_px, d.shape_matrix(), ocr._STAGE1_VIEWS, ellipse_center)
        blurred = np.stack([cv2.GaussianBlur(v, (0, 0), ocr.STAGE1_SIGMA) for v in views])
        G, norms = ocr._gather(blurred, ocr._STAGE1_TRANSFORM_IDX)
        direct = ocr._ncc(bank.stage1, G, norms)
        assert float(np.abs(ocr._stage1_scores(bank, G, norms) - direct).max()) < 1e-4
        checked += 1
    assert checked >= 25
