"""SE(2)/SE(3), the head chain (paper eq. 9–10) and the robot file geometry."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from backend.localization.frames import (
    SE2, SE3, HeadGeometry, RobotGeometry, T_base_camera, T_map_base, rot_x, rot_y, rot_z, rot2,
    wrap_angle,
)

from .strategies import angles, coords, se2s, se3s, wild_angles

PAPER_HEAD = HeadGeometry((0.0, 0.0, 0.0), (0.0, 0.06, 0.0))


def paper_T(theta: float, alpha: float) -> np.ndarray:
    """Paper eq. 9, in metres: T = T_z,θ T_x,α T_x,−6 with its clockwise matrices."""
    c, s = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([[c, s * ca, s * sa, -0.06 * c],
                     [-s, c * ca, c * sa, 0.06 * s],
                     [0.0, -sa, ca, 0.0],
                     [0.0, 0.0, 0.0, 1.0]])


# Paper frames (x right, y forward, z up for both RCS and its stereo frame) → ours.
P_BASE_FROM_PAPER_RCS = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
P_OPTICAL_FROM_PAPER_STEREO = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@given(wild_angles)
def test_wrap_angle_range_and_equivalence(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)
    assert np.isclose(wrap_angle(np.array([a]))[0], w, atol=1e-12)


def test_wrap_angle_edges():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(0.3) == 0.3
    assert np.all(wrap_angle(np.array([-math.pi, math.pi])) == math.pi)


@given(se2s(), se2s(), se2s())
def test_se2_group_laws(a, b, c):
    lhs, rhs = (a @ b) @ c, a @ (b @ c)
    assert np.allclose(lhs.as_matrix(), rhs.as_matrix(), atol=1e-9)
    ident = a @ a.inverse()
    assert np.allclose(ident.as_matrix(), np.eye(3), atol=1e-9)
    assert np.allclose((a @ b).as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-9)
    m = SE2.from_matrix(a.as_matrix())
    assert np.allclose(m.as_array(), a.as_array(), atol=1e-12) or math.isclose(abs(m.yaw), math.pi)


@given(se2s(), st.lists(st.tuples(coords, coords), min_size=1, max_size=5))
def test_se2_apply_matches_matrix(a, pts):
    p = np.array(pts)
    homo = np.c_[p, np.ones(len(p))] @ a.as_matrix().T
    assert np.allclose(a.apply(p), homo[:, :2], atol=1e-9)
    assert np.allclose(a.inverse().apply(a.apply(p)), p, atol=1e-8)


@given(se3s(), se3s(), se3s())
def test_se3_group_laws(a, b, c):
    assert np.allclose(((a @ b) @ c).as_matrix(), (a @ (b @ c)).as_matrix(), atol=1e-8)
    assert np.allclose((a @ a.inverse()).as_matrix(), np.eye(4), atol=1e-9)
    assert np.allclose(SE3.from_matrix(a.as_matrix()).as_matrix(), a.as_matrix())
    p = np.array([[0.1, -2.0, 3.0], [4.0, 5.0, -6.0]])
    assert np.allclose(a.inverse().apply(a.apply(p)), p, atol=1e-8)


def test_rotation_senses():
    # REP 103: yaw CCW turns x into y; positive tilt about y turns x (forward) downwards.
    assert np.allclose(rot_z(math.pi / 2) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(rot_y(0.3) @ [1, 0, 0], [math.cos(0.3), 0, -math.sin(0.3)])
    assert np.allclose(rot_x(math.pi / 2) @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(rot2(0.7), rot_z(0.7)[:2, :2])


def test_se3_rejects_bad_rotation_and_nan():
    with pytest.raises(ValueError):
        SE3(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(ValueError):
        SE3(np.eye(3) * 2, np.zeros(3))
    with pytest.raises(ValueError):
        SE3(np.eye(3), [0.0, float("nan"), 0.0])
    with pytest.raises(ValueError):
        SE2(0.0, float("inf"), 0.0)


def test_t_map_base_matches_se2():
    pose = SE2(1.5, -2.0, 2.5)
    T = T_map_base(pose, z=0.2)
    assert np.allclose(T.apply([1.0, 2.0, 0.0])[:2], pose.apply([1.0, 2.0]))
    assert T.apply([0.0, 0.0, 0.0])[2] == pytest.approx(0.2)
    assert T.to_se2().as_array() == pytest.approx(pose.as_array())


def test_camera_optical_axes_at_rest():
    head = HeadGeometry((0.1, 0.0, 1.0), (0.05, 0.06, 0.05))
    T = T_base_camera(0.0, 0.0, head)
    assert np.allclose(T.t, [0.15, 0.06, 1.05])
    assert np.allclose(T.R @ [0, 0, 1], [1, 0, 0])    # optical z looks forward
    assert np.allclose(T.R @ [1, 0, 0], [0, -1, 0])   # optical x is the robot's right
    assert np.allclose(T.R @ [0, 1, 0], [0, 0, -1])   # optical y is down


def test_pan_left_and_tilt_down():
    head = HeadGeometry((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    # Pan +90°: the camera looks along base +y (left).
    assert np.allclose(T_base_camera(math.pi / 2, 0.0, head).R @ [0, 0, 1], [0, 1, 0], atol=1e-12)
    # Tilt +30°: the optical axis points forward and down.
    z = T_base_camera(0.0, math.radians(30), head).R @ [0, 0, 1]
    assert z[2] < 0 and z[0] > 0 and math.isclose(math.atan2(-z[2], z[0]), math.radians(30))


@given(angles, st.floats(-1.2, 1.2, allow_nan=False))
def test_paper_eq9_is_a_special_case(theta, alpha):
    """Our chain with pan = −θ, tilt = α and the camera 6 cm left reproduces eq. 9 exactly."""
    T_paper = paper_T(theta, alpha)
    T_ours = T_base_camera(-theta, alpha, PAPER_HEAD)
    p_stereo = np.array([0.231, 1.753, 0.23])
    p_rcs = (T_paper @ np.r_[p_stereo, 1.0])[:3]
    p_base = T_ours.apply(P_OPTICAL_FROM_PAPER_STEREO @ p_stereo)
    assert np.allclose(p_base, P_BASE_FROM_PAPER_RCS @ p_rcs, atol=1e-12)


def test_paper_table2_point_in_rcs():
    """§4.3: the stereo point (23.1, 175.3, 23) cm with α = 15° is (17.1, 175.27, −23.15) cm in RCS."""
    p_opt = P_OPTICAL_FROM_PAPER_STEREO @ np.array([0.231, 1.753, 0.23])
    p_base = T_base_camera(0.0, math.radians(15.0), PAPER_HEAD).apply(p_opt)
    p_rcs_cm = 100 * (P_BASE_FROM_PAPER_RCS.T @ p_base)
    assert p_rcs_cm == pytest.approx([17.1, 175.27, -23.15], abs=0.01)


ROBOT_FILE = {
    "wheel_radius": 0.075, "wheel_base": 0.42, "ticks_per_rev": 2000,
    "rfid_readers": {"left": [0.11951, 0.045], "middle": [0.14951, 0.0], "right": [0.11951, -0.045]},
    "head": {"base_to_pan": [0.0, 0.0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]},
    "calibration": "calib.yaml", "map": "map.json",
}


def test_robot_geometry_from_file():
    g = RobotGeometry.from_robot_file(ROBOT_FILE)
    assert g.wheel_base == 0.42 and g.ticks_per_rev == 2000.0
    assert g.readers["left"] == (0.11951, 0.045)
    assert g.head.pan_to_camera == (0.05, 0.06, 0.05)
    assert np.allclose(g.T_base_camera(0.2, 0.1).as_matrix(), T_base_camera(0.2, 0.1, g.head).as_matrix())


@pytest.mark.parametrize("mutate, needle", [
    (lambda r: r.pop("wheel_base"), "wheel_base"),
    (lambda r: r.update(wheel_radius=-0.1), "wheel_radius"),
    (lambda r: r.update(ticks_per_rev="many"), "ticks_per_rev"),
    (lambda r: r.update(wheel_base=float("nan")), "wheel_base"),
    (lambda r: r["rfid_readers"].update(left=[0.1]), "left"),
    (lambda r: r["rfid_readers"].update(middle="front"), "middle"),
    (lambda r: r.update(head={"base_to_pan": [0, 0, 1]}), "head"),
    (lambda r: r.update(head={"base_to_pan": [0, 0], "pan_to_camera": [0, 0, 0]}), "base_to_pan"),
])
def test_robot_file_mistakes_name_the_field(mutate, needle):
    import copy
    robot = copy.deepcopy(ROBOT_FILE)
    mutate(robot)
    with pytest.raises(ValueError, match=needle):
        RobotGeometry.from_robot_file(robot)
    with pytest.raises(ValueError):
        RobotGeometry.from_robot_file([1, 2, 3])
