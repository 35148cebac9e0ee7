"""A sign fix is as confident as it is accurate, on simulator logs nobody tuned on.

Each stereo pair of a generated log goes through VISION's `locate` and the Localizer's own
`sign_observation` (stereo_cov_scale, min_stereo_sigma, head_sigma, the head chain); the fix
it implies with the true heading (paper eq. 13 solved for the robot: xy = L − R(yaw)·p_base)
is compared with the true position by its 2-D NEES.

The errors are heavier-tailed than a Gaussian's (a near sign's centre, a weak match), so the
test holds the NEES's 80 % quantile in a band about χ²₂'s (3.22) rather than its mean. On
pairs of such 20 s logs from seeds 7500–7509 the engine's defaults gave 1.89–3.11, the same
covariance 4× too loose ≤ 0.78 and 4× overconfident ≥ 7.57 (on whole routes of seeds
7100–7127, two at a time: 1.98–3.37); the band [1.3, 5.2] splits both gaps by ~1.5×. The
95 % ellipse must also hold most fixes (0.90–0.97 measured), a gross guard only.
Seeds 7400–7401 are used nowhere else.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("backend.vision.locate", reason="VISION's locate() is not in the tree yet")

SEEDS = (7400, 7401)
DURATION_S = 20.0            # of robot time each: a global start and some service route
CHI2_2_P80, CHI2_2_P95 = 3.219, 5.991
P80_BAND = (0.4 * CHI2_2_P80, 1.6 * CHI2_2_P80)


def _fix_nees(logdir) -> list[tuple[float, float]]:
    """(2-D NEES, range) of every sign fix in one log, through the engine's default config."""
    from backend.evaluation import load_log_files
    from backend.pipeline import Localizer, call_locate
    from backend.vision.locate import locate
    from drivers.log import read_log

    robot, map_file, calib = load_log_files(logdir, require_calibration=True)
    loc = Localizer(robot, map_file, calib, locate=None)     # frames handled below, not by handle()
    truth, out = None, []
    for ev in read_log(logdir, load_images=True):
        name = type(ev).__name__
        if name == "Truth":
            truth = (ev.x, ev.y, ev.yaw)
        elif name == "StereoFrame":
            pan, tilt = loc.head_at(ev.t) or (0.0, 0.0)
            for sign in call_locate(locate, ev.left, ev.right, calib, loc.numbers):
                obs, _ = loc.sign_observation(sign, pan, tilt)
                if obs is None:
                    continue
                c, s = math.cos(truth[2]), math.sin(truth[2])
                R = np.array([[c, -s], [s, c]])
                err = obs.landmark_xy - R @ obs.p_base - np.array(truth[:2])
                out.append((float(err @ np.linalg.solve(R @ obs.cov_base @ R.T, err)), obs.range))
        else:
            loc.handle(ev)
    return out


@pytest.fixture(scope="module")
def fixes(tmp_path_factory):
    from drivers.sim.generate import generate_log
    rows = []
    for seed in SEEDS:
        logdir = tmp_path_factory.mktemp(f"signs{seed}") / "log"
        generate_log(logdir, seed=seed, duration=DURATION_S, frame_rate=2.0, n_tables=1, image_ext=".jpg")
        rows += _fix_nees(logdir)
    return np.array(rows)


def test_sign_fix_nees_is_neither_overconfident_nor_four_times_too_loose(fixes):
    nees, ranges = fixes[:, 0], fixes[:, 1]
    assert len(nees) >= 40, len(nees)
    assert ranges.max() > 2.5 and ranges.min() < 2.5       # near and far signs both in the sample
    p80 = float(np.percentile(nees, 80))
    assert P80_BAND[0] <= p80 <= P80_BAND[1], p80
    assert np.mean(nees <= CHI2_2_P95) >= 0.80, np.mean(nees <= CHI2_2_P95)   # a gross guard; the band is the test
    # The band has the power it claims on these very fixes: the same covariance 4× off either
    # way (NEES × 4 or ÷ 4) falls outside it.
    assert not P80_BAND[0] <= 4.0 * p80 <= P80_BAND[1]
    assert not P80_BAND[0] <= p80 / 4.0 <= P80_BAND[1]
