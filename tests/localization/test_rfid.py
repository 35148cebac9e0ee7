"""RFID fixes: paper eq. 20–27 and the multi-read (x, y, yaw) fix."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, strategies as st

from backend.localization.frames import SE2
from backend.localization.odometry import OdometryNoise, propagate
from backend.localization.rfid import (
    PAPER_OFFSETS, READERS, TAG_POSITION_SIGMA, ReaderOffsets, RfidRead, centre_from_tag_with_cov,
    deflection_angle, fix_from_tag_reads, paper_equivalent, robot_centre_from_tag,
    robot_centre_from_tag_general,
)
from backend.localization.trilateration import InvalidMeasurement, NoIntersection, TooFewLandmarks

from .strategies import se2s

finite = dict(allow_nan=False, allow_infinity=False)
seeds = st.integers(0, 2**32 - 1)
DEMO_READERS = {"left": (0.11951, 0.045), "middle": (0.14951, 0.0), "right": (0.11951, -0.045)}


@given(st.floats(-10, 10, **finite), st.floats(-10, 10, **finite), st.sampled_from(READERS),
       st.integers(0, 3), st.floats(-0.7, 0.7, **finite))
def test_paper_equations_are_the_general_form(x, y, reader, side, alpha):
    got = robot_centre_from_tag([x, y], reader, side, PAPER_OFFSETS, alpha=alpha)
    reader_xy, yaw = paper_equivalent(reader, side, alpha)
    assert got == pytest.approx(robot_centre_from_tag_general([x, y], reader_xy, yaw), abs=1e-12)
    # The reader sits exactly as far from the centre as its offsets say.
    expected = PAPER_OFFSETS.l1 if reader == "middle" else math.hypot(PAPER_OFFSETS.l2, PAPER_OFFSETS.d)
    assert math.hypot(*(got - [x, y])) == pytest.approx(expected)


def test_four_sides_face_the_four_directions():
    """Side n turns the approach by n·90°: the middle reader's centre offset rotates with it."""
    offs = [robot_centre_from_tag([0.0, 0.0], "middle", n) / PAPER_OFFSETS.l1 for n in range(4)]
    assert np.allclose(offs, [[0, 1], [1, 0], [0, -1], [-1, 0]], atol=1e-12)


def test_reader_and_side_validation():
    with pytest.raises(InvalidMeasurement):
        robot_centre_from_tag([0, 0], "centre", 0)
    for bad_side in (4, -1, 1.5, True):
        with pytest.raises(InvalidMeasurement):
            robot_centre_from_tag([0, 0], "left", bad_side)
    with pytest.raises(InvalidMeasurement):
        robot_centre_from_tag([float("nan"), 0], "left", 0)
    with pytest.raises(InvalidMeasurement):
        robot_centre_from_tag([0, 0], "left", 0, alpha=float("inf"))
    custom = ReaderOffsets(0.2, 0.1, 0.05)
    assert robot_centre_from_tag([0, 0], "middle", 0, custom) == pytest.approx([0.0, 0.2])


def test_deflection_angle_eq27():
    assert deflection_angle([1.0, 1.0], [0.0, 0.0]) == pytest.approx(math.pi / 4)
    assert deflection_angle([1.0, 1.0], [0.0, 0.0], k=-1) == pytest.approx(-math.pi / 4)
    assert deflection_angle([-1.0, 1.0], [0.0, 0.0]) == pytest.approx(-math.pi / 4)
    assert deflection_angle([-1.0, 1.0], [0.0, 0.0], absolute=True) == pytest.approx(math.pi / 4)  # eq. 23
    assert deflection_angle([2.0, 0.0], [0.0, 0.0]) == pytest.approx(math.pi / 2)
    with pytest.raises(InvalidMeasurement):
        deflection_angle([1.0, 1.0], [1.0, 1.0])
    with pytest.raises(InvalidMeasurement):
        deflection_angle([1.0, 1.0], [0.0, 0.0], k=2)


@given(se2s(), st.sampled_from(list(DEMO_READERS)))
def test_general_form_inverts_reader_placement(pose, reader):
    tag = pose.apply(np.array(DEMO_READERS[reader]))
    assert robot_centre_from_tag_general(tag, DEMO_READERS[reader], pose.yaw) == pytest.approx(pose.xy, abs=1e-9)
    centre, cov = centre_from_tag_with_cov(tag, DEMO_READERS[reader], pose.yaw, sigma_yaw=0.01)
    assert centre == pytest.approx(pose.xy, abs=1e-9)
    assert np.linalg.eigvalsh(cov).min() >= TAG_POSITION_SIGMA ** 2 * (1 - 1e-9)


@st.composite
def read_windows(draw):
    """A reference pose and 2–6 reads from a short drive (≤ 0.6 m, ≤ ±0.5 rad) over the tags."""
    truth = draw(se2s(extent=8.0))
    n = draw(st.integers(2, 6))
    moves = [SE2()]
    for _ in range(n - 1):
        moves.append(moves[-1] @ SE2(draw(st.floats(0.03, 0.12, **finite)), 0.0,
                                     draw(st.floats(-0.1, 0.1, **finite))))
    readers = [draw(st.sampled_from(list(DEMO_READERS))) for _ in range(n)]
    return truth, moves, readers


@given(read_windows(), st.floats(0.5, 1.5, **finite), seeds)
def test_multi_read_fix_recovers_pose_within_covariance(window, noise_scale, seed):
    truth, moves, readers = window
    rng = np.random.default_rng(seed)
    sigma = TAG_POSITION_SIGMA * noise_scale
    reads = []
    for T_ref_base, reader in zip(moves, readers):
        tag = (truth @ T_ref_base).apply(np.array(DEMO_READERS[reader])) + rng.normal(0, sigma, 2)
        reads.append(RfidRead(tag, DEMO_READERS[reader], T_ref_base))
    spread = np.ptp(np.array([m.apply(np.array(DEMO_READERS[r])) for m, r in zip(moves, readers)]), axis=0)
    assume(np.hypot(*spread) > 4 * TAG_POSITION_SIGMA)
    try:
        # gate=8 so honest 5 σ tails over 1,000 examples × 6 reads cannot fail the run; the
        # default gate is tested with a real misread below.
        pose, cov = fix_from_tag_reads(reads, sigma_tag=sigma, gate=8.0)
    except TooFewLandmarks:
        return  # reads too close together to fix the heading: refusing is correct
    err = np.array([pose.x - truth.x, pose.y - truth.y, math.remainder(pose.yaw - truth.yaw, 2 * math.pi)])
    assert float(err @ np.linalg.solve(cov, err)) < 50.0   # 3-D χ² tail ≈ 1e-10
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_multi_read_fix_exact_and_with_odometry_covariance():
    truth = SE2(2.0, 1.0, -2.5)
    noise = OdometryNoise(1e-4, 1e-4)
    reads, pose, P = [], SE2(), np.zeros((3, 3))
    for i, reader in enumerate(["left", "middle", "right", "middle"]):
        tag = (truth @ pose).apply(np.array(DEMO_READERS[reader]))
        reads.append(RfidRead(tag, DEMO_READERS[reader], pose, P.copy()))
        pose, P = propagate(pose, P, 0.10, 0.12, 0.42, noise)
    fix, cov = fix_from_tag_reads(reads)
    assert fix.as_array() == pytest.approx(truth.as_array(), abs=1e-9)
    fix0, cov0 = fix_from_tag_reads([RfidRead(r.tag_xy, r.reader_xy, r.T_ref_base) for r in reads])
    assert np.trace(cov) > np.trace(cov0)          # odometry doubt widens the fix
    # Tuples work too, as (tag_xy, reader_xy, T_ref_base).
    fix_t, _ = fix_from_tag_reads([(r.tag_xy, r.reader_xy, r.T_ref_base) for r in reads])
    assert fix_t.as_array() == pytest.approx(truth.as_array(), abs=1e-9)


def test_multi_read_degenerate_and_inconsistent():
    truth = SE2(1.0, 1.0, 0.3)
    r = DEMO_READERS["middle"]
    one = RfidRead(truth.apply(np.array(r)), r, SE2())
    with pytest.raises(TooFewLandmarks):
        fix_from_tag_reads([one])
    with pytest.raises(TooFewLandmarks, match="heading"):
        fix_from_tag_reads([one, one])                  # the robot never moved
    T = SE2(0.3, 0.0, 0.0)
    second = RfidRead((truth @ T).apply(np.array(r)), r, T)
    fix_from_tag_reads([one, second])
    misread = RfidRead(second.tag_xy + np.array([0.0, 0.25]), r, T)   # wrong tag coordinates
    third = RfidRead((truth @ SE2(0.6, 0.0, 0.0)).apply(np.array(r)), r, SE2(0.6, 0.0, 0.0))
    with pytest.raises(NoIntersection, match="read"):
        fix_from_tag_reads([one, misread, third])
    with pytest.raises(InvalidMeasurement):
        fix_from_tag_reads([one, RfidRead([float("nan"), 0.0], r, T)])
    with pytest.raises(InvalidMeasurement):
        fix_from_tag_reads([one, "tag 7"])
    with pytest.raises(InvalidMeasurement):
        fix_from_tag_reads([one, second], sigma_tag=0.0)


def test_multi_read_covariance_matches_monte_carlo_spread():
    rng = np.random.default_rng(9)
    truth = SE2(1.0, -0.5, 0.8)
    moves = [SE2(), SE2(0.08, 0.0, 0.05), SE2(0.16, 0.01, 0.1), SE2(0.24, 0.02, 0.15)]
    names = ["left", "middle", "right", "middle"]
    exact = [(truth @ m).apply(np.array(DEMO_READERS[r])) for m, r in zip(moves, names)]
    _, nominal = fix_from_tag_reads([RfidRead(t, DEMO_READERS[r], m) for t, r, m in zip(exact, names, moves)])
    est = []
    for _ in range(1500):
        reads = [RfidRead(t + rng.normal(0, TAG_POSITION_SIGMA, 2), DEMO_READERS[r], m)
                 for t, r, m in zip(exact, names, moves)]
        pose, _ = fix_from_tag_reads(reads, gate=10.0)
        est.append([pose.x, pose.y, math.remainder(pose.yaw - truth.yaw, 2 * math.pi)])
    est = np.array(est)
    assert est[:, :2].mean(0) == pytest.approx(truth.xy, abs=2e-3)
    assert np.sqrt(np.diag(np.cov(est.T))) == pytest.approx(np.sqrt(np.diag(nominal)), rel=0.12)
