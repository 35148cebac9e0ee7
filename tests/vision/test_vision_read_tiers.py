"""Stage 1 of the whole-sign reader over a large bank (all 999 numbers) scores a coarse,
half-resolution tier first and only its best candidates in full (`ocr._stage1_candidates`). That
is a shortcut, not a new rule: every reading must be what the exhaustive stage 1 says, on signs
near and far, turned, rolled, mirrored and under harsh light, or the reader's calibration no longer
holds."""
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


def test_only_a_large_bank_takes_the_coarse_tier():
    assert ocr.template_bank(None).half_t is not None
    assert ocr.template_bank(range(1, 60)).half_t is None  # a restaurant's tables are scored in full


@pytest.mark.parametrize("seed", [61001, 61002])
def test_the_coarse_tier_reads_what_the_exhaustive_stage_1_reads(seed, monkeypatch):
    tiered, exhaustive = [], []
    signs = list(_signs(seed, 70))
    for grey, d in signs:
        tiered.append(_key(ocr.read_details(grey, d.center_px, d.shape_matrix(), d.radius_px, None, d.ellipse_center_px)))
    monkeypatch.setattr(ocr, "_stage1_candidates", lambda bank, blurred: None)
    for grey, d in signs:
        exhaustive.append(_key(ocr.read_details(grey, d.center_px, d.shape_matrix(), d.radius_px, None, d.ellipse_center_px)))
    assert len(signs) >= 45
    assert sum(k[-1] is not None for k in exhaustive) >= 15  # real reads among them, not only refusals
    assert tiered == exhaustive


def test_the_candidates_hold_the_exhaustive_top_and_every_transform_best():
    """Stronger than equal answers: the full-resolution top STAGE2_TOP and the best mirrored and
    turned fits over all 999 numbers are all among the coarse tier's candidates."""
    bank = ocr.template_bank(None)
    checked = 0
    for grey, d in _signs(61003, 40):
        ellipse_center = d.ellipse_center_px if d.radius_px >= ocr.PROJECTIVE_MIN_RADIUS_PX else None
        views = ocr.rectify_views(grey, d.center_px, d.shape_matrix(), ocr._STAGE1_VIEWS, ellipse_center)
        blurred = np.stack([cv2.GaussianBlur(v, (0, 0), ocr.STAGE1_SIGMA) for v in views])
        cand = set(ocr._stage1_candidates(bank, blurred).tolist())
        G, norms = ocr._gather(blurred, ocr._STAGE1_TRANSFORM_IDX)
        S = ocr._ncc(bank.stage1, G, norms).reshape(len(bank.stage1), len(blurred), -1).max(axis=1)
        assert set(np.argsort(-S[:, 0])[:ocr.STAGE2_TOP].tolist()) <= cand
        assert all(int(np.argmax(S[:, k])) in cand for k in range(1, S.shape[1]))
        checked += 1
    assert checked >= 25
