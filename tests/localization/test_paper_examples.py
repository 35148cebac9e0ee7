"""The paper's worked examples (DESIGN.md), converted from cm and degrees to SI at this edge."""
from __future__ import annotations

import math

import numpy as np
import pytest

from backend.localization.frames import HeadGeometry
from backend.localization.landmark_pose import landmark_in_base, pose_from_landmark
from backend.localization.rfid import PAPER_OFFSETS, robot_centre_from_tag
from backend.localization.trilateration import trilaterate, trilaterate_linear

CM = 0.01
HALF_CM = 0.005

TABLE1_LANDMARKS = np.array([[225.0, 530.0], [284.0, 385.0], [115.0, 356.0]]) * CM
TABLE1_RANGES = np.array([220.0, 120.0, 104.0]) * CM


def test_table1_linear_solve_gives_paper_result():
    """§4.2: eq. 8 on Table 1 → robot (198, 317) cm."""
    xy = trilaterate_linear(TABLE1_LANDMARKS, TABLE1_RANGES)
    assert xy == pytest.approx([1.98, 3.17], abs=HALF_CM)


def test_table1_paper_arithmetic_matches_eq8():
    """The paper's own substituted expression for eq. 8, evaluated literally."""
    x_o = 225 - (-174 * (120**2 - 220**2 - 59**2 - 145**2) + 145 * (104**2 - 220**2 - 110**2 - 174**2)) \
        / (2 * (-174 * 59 - 145 * 110))
    y_o = 530 - (-110 * (120**2 - 220**2 - 59**2 - 145**2) - 59 * (104**2 - 220**2 - 110**2 - 174**2)) \
        / (2 * (110 * 145 + 59 * 174))
    assert trilaterate_linear(TABLE1_LANDMARKS, TABLE1_RANGES) == pytest.approx(
        [x_o * CM, y_o * CM], abs=1e-9)


def test_table1_gauss_newton_lands_elsewhere_and_shows_inconsistency():
    """Range-residual least squares lands ≈ (201.5, 305.5) cm; its residuals (~5 cm) and wider
    covariance are the honest account of ranges that disagree."""
    fix = trilaterate(TABLE1_LANDMARKS, TABLE1_RANGES)
    assert fix.xy == pytest.approx([2.015, 3.055], abs=HALF_CM)
    linear = trilaterate_linear(TABLE1_LANDMARKS, TABLE1_RANGES)
    assert np.hypot(*(fix.xy - linear)) > 0.10          # the two solvers disagree by > 10 cm
    assert np.all(np.abs(fix.residuals) > 0.03) and np.all(np.abs(fix.residuals) < 0.07)
    # Residuals at the linear solution are worse (it minimises squared-range errors instead).
    lin_res = np.hypot(*(linear - TABLE1_LANDMARKS).T) - TABLE1_RANGES
    assert np.sum(lin_res**2) > np.sum(fix.residuals**2)
    # Reduced χ² > 1 with the default 5 cm sigma inflates the covariance above the nominal.
    consistent = TABLE1_RANGES + fix.residuals          # the ranges the fix would explain exactly
    nominal = trilaterate(TABLE1_LANDMARKS, consistent, initial=fix.xy)
    assert np.abs(nominal.residuals).max() < 1e-9
    assert fix.chi2 / (3 - 2) > 2.0
    assert np.trace(fix.cov) == pytest.approx(fix.chi2 * np.trace(nominal.cov), rel=1e-6)


# Paper frames (x right, y forward, z up) → ours (base: x forward, y left; optical: x right,
# y down, z forward).
P_OPTICAL_FROM_PAPER_STEREO = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
PAPER_HEAD = HeadGeometry((0.0, 0.0, 0.0), (0.0, 0.06, 0.0))


def paper_to_yaw(beta_deg: float) -> float:
    """The paper's β turns clockwise from the map's y axis (eq. 11–12); our yaw is CCW from x."""
    return math.pi / 2 - math.radians(beta_deg)


def test_table2_single_landmark():
    """§4.3, Table 2: stereo point (23.1, 175.3, 23) cm, landmark (373, 430) cm, β = 50°,
    α = 15°, θ = 0 → y0 = 330.44 cm as printed; eq. 13 gives x0 = 227.74 cm (the paper's 221.64
    is an arithmetic slip — the equation governs)."""
    p_camera = P_OPTICAL_FROM_PAPER_STEREO @ (np.array([23.1, 175.3, 23.0]) * CM)
    xy, cov = pose_from_landmark(p_camera, np.eye(3) * 1e-6, np.array([373.0, 430.0]) * CM,
                                 pan=-0.0, tilt=math.radians(15.0), yaw=paper_to_yaw(50.0), head=PAPER_HEAD)
    assert xy[1] == pytest.approx(3.3044, abs=HALF_CM)
    assert xy[0] == pytest.approx(2.2774, abs=HALF_CM)
    assert abs(xy[0] - 2.2164) > 0.05                  # not the printed slip
    assert cov.shape == (2, 2) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_table2_landmark_in_rcs():
    p_camera = P_OPTICAL_FROM_PAPER_STEREO @ (np.array([23.1, 175.3, 23.0]) * CM)
    p_base = landmark_in_base(p_camera, 0.0, math.radians(15.0), PAPER_HEAD)
    # Paper RCS (17.1, 175.27, −23.15) cm is base (175.27, −17.1, −23.15) cm.
    assert p_base / CM == pytest.approx([175.27, -17.1, -23.15], abs=0.01)


def test_section32_reader_offsets():
    assert PAPER_OFFSETS.l1 * 1000 == pytest.approx(149.51, abs=1e-9)
    assert PAPER_OFFSETS.l2 * 1000 == pytest.approx(119.51, abs=1e-9)
    assert PAPER_OFFSETS.d * 1000 == pytest.approx(45.0, abs=1e-9)


def test_section32_side0_equations_verbatim():
    """Eq. 20–22 (side n = 0) at α = 10°, in mm as printed, against our metres."""
    x, y, a = 500.0, 300.0, math.radians(10.0)
    l1, l2, d = 149.51, 119.51, 45.0
    expect = {
        "middle": (x + l1 * math.sin(a), y + l1 * math.cos(a)),
        "left": (x + l2 * math.sin(a) + d * math.cos(a), y + l2 * math.cos(a) - d * math.sin(a)),
        "right": (x + l2 * math.sin(a) - d * math.cos(a), y + l2 * math.cos(a) + d * math.sin(a)),
    }
    for reader, (ex, ey) in expect.items():
        got = robot_centre_from_tag([x / 1000, y / 1000], reader, 0, PAPER_OFFSETS, alpha=a)
        assert got * 1000 == pytest.approx([ex, ey], abs=1e-6), reader
