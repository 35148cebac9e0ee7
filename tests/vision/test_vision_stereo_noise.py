"""The covariance `locate` reports is honest: NEES of rendered signs with known truth follows χ²₃.

Seeds 3200–3203 are not those the noise model was measured on (3000–3001, see locate.measurement_sigmas).
"""
from __future__ import annotations

import numpy as np
import pytest

from backend.vision.calibration import StereoCalibration
from backend.vision.locate import locate, measurement_sigmas
from backend.vision.synth import single_sign_samples

CALIB = StereoCalibration.ideal()
CHI2_3_P99 = 11.345


def _signs(seed, count, zmin=0.6, zmax=5.0):
    out = []
    for p, left, right, uv in single_sign_samples(CALIB, seed, count, zmin, zmax):
        for o in locate(left, right, CALIB):
            if o.position is not None and np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]) < 5:
                out.append((p, o))
    return out


@pytest.fixture(scope="module")
def located():
    return _signs(3200, 18) + _signs(3201, 18)


def test_position_nees_follows_chi2_3(located):
    assert len(located) >= 30
    m2 = np.array([float((o.position - p) @ np.linalg.solve(o.cov, o.position - p)) for p, o in located])
    # The mean of N χ²₃ draws: 3 ± 3·sqrt(6/N) (≈ 1.7–4.3 for N = 35).
    half_band = 3.0 * np.sqrt(6.0 / len(m2))
    assert 3.0 - half_band <= m2.mean() <= 3.0 + half_band, m2.mean()
    assert np.median(m2) >= 1.2  # not the old ~2x-in-sigma pessimism (median 1.3 with a heavy tail)
    assert (m2 > CHI2_3_P99).mean() <= 0.05  # and not overconfident: few beyond χ²₃'s 99th percentile


def test_disparity_sigma_matches_the_disparity_error(located):
    fb = CALIB.fx * CALIB.baseline
    z = np.array([(o.disparity - fb / p[2]) / measurement_sigmas(o.radius_px, o.ncc)[1] for p, o in located])
    assert 0.6 <= np.sqrt(np.mean(z ** 2)) <= 1.6


def test_measurement_sigmas_grow_where_the_match_is_worse():
    far, near = measurement_sigmas(15.0, 0.98), measurement_sigmas(120.0, 0.98)
    assert near[1] > 2 * far[1]  # a close, turned sign: the two eyes' foreshortening differs
    assert measurement_sigmas(15.0, 0.80)[1] > measurement_sigmas(15.0, 0.98)[1]
    assert all(s > 0 for s in far + near)
