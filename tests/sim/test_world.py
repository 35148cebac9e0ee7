"""What the simulated sensors see: camera geometry, rendered signs, RFID coverage."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from drivers.sim.demo import ANTENNA_SIZE, TAG_SIZE, demo_map, demo_robot, ideal_calibration
from drivers.sim.world import (RfidField, RoomRenderer, T_base_camera, T_map_camera,
                               overlap_fraction)

ROBOT = demo_robot()


@settings(max_examples=50)
@given(st.floats(-3, 3), st.floats(-0.5, 0.7))
def test_camera_chain_agrees_with_the_geometry_module(pan, tilt):
    # Written independently from DESIGN.md; GEOMETRY's T_base_camera must give the same pose.
    frames = pytest.importorskip("backend.localization.frames")
    head = frames.HeadGeometry(ROBOT["head"]["base_to_pan"], ROBOT["head"]["pan_to_camera"])
    theirs = frames.T_base_camera(pan, tilt, head).as_matrix()
    assert np.allclose(T_base_camera(pan, tilt, ROBOT["head"]), theirs, atol=1e-12)


def test_camera_looks_along_the_head():
    T = T_base_camera(0.0, 0.0, ROBOT["head"])
    assert np.allclose(T[:3, 2], [1, 0, 0])     # optical z = forward
    assert np.allclose(T[:3, 0], [0, -1, 0])    # optical x = right
    T = T_base_camera(math.pi / 2, 0.2, ROBOT["head"])
    assert T[:3, 2] @ [0, 1, 0] > 0.9           # panned left
    assert T[2, 2] < 0                           # positive tilt looks down


@pytest.fixture(scope="module")
def renderer():
    calib = ideal_calibration()
    if calib is None:
        pytest.skip("backend.vision.calibration not available")
    return RoomRenderer(demo_map(), calib, seed=3)


def _facing(m, number, distance, offset_deg=0.0):
    """A robot pose `distance` m in front of table `number`'s sign, looking at it."""
    t = next(t for t in m["tables"] if t["number"] == number)
    a = t["sign_yaw"] + math.radians(offset_deg)
    x, y = t["x"] + distance * math.cos(a), t["y"] + distance * math.sin(a)
    return (x, y, math.atan2(t["y"] - y, t["x"] - x)), t


def test_a_sign_straight_ahead_projects_to_the_image_centre_column(renderer):
    m = demo_map()
    pose, table = _facing(m, 6, 2.0)
    T = T_map_camera(pose, 0.0, 0.0, ROBOT["head"])
    views = {v.number: v for v in renderer.sign_views(T)}
    v = views[6]
    # The left camera sits 6 cm left of the axis, so the sign is 6 cm to its right.
    assert v.position[0] == pytest.approx(0.06, abs=0.02)
    assert v.position[2] == pytest.approx(2.0 - 0.05, abs=0.05)
    assert v.in_image and not v.occluded_by
    assert v.radius_px == pytest.approx(420 * 0.15 / v.position[2], rel=0.01)


def test_signs_behind_the_camera_are_not_drawn(renderer):
    m = demo_map()
    pose, _ = _facing(m, 6, 2.0)
    T = T_map_camera((pose[0], pose[1], pose[2] + math.pi), 0.0, 0.0, ROBOT["head"])
    assert 6 not in {v.number for v in renderer.sign_views(T)}


def test_rendered_pair_shows_the_sign_where_geometry_says(renderer):
    m = demo_map()
    pose, _ = _facing(m, 6, 1.8, offset_deg=150)   # from behind: the back face
    T = T_map_camera(pose, 0.0, 0.0, ROBOT["head"])
    left, right, views = renderer.render(T, rng=np.random.default_rng(0))
    assert left.shape == right.shape == (384, 512, 3)
    v = next(v for v in views if v.number == 6)
    u, w = int(round(v.pixel[0])), int(round(v.pixel[1]))
    # Around the projected centre: the white inner disk (between the number and the ring at
    # 0.70 r) and the violet ring; the right eye sees it shifted left by the disparity f*b/Z.
    assert left[int(round(w - 0.66 * v.radius_px)), u].min() > 180
    ring_row = int(round(w - 0.85 * v.radius_px))     # vertical: not foreshortened by the yaw
    ring = left[ring_row, u].astype(int)
    assert ring[0] > 150 and ring[1] < 90            # BGR violet: blue high, green low
    disparity = 420 * 0.12 / v.position[2]
    u_r = int(round(v.pixel[0] - disparity))
    assert right[ring_row, u_r].astype(int)[1] < 90 and right[ring_row, u_r].astype(int)[0] > 150
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 3   # background has parallax too


def test_rendered_signs_read_back_with_number_and_position(renderer):
    locate = pytest.importorskip("backend.vision.locate").locate
    m = demo_map()
    calib = ideal_calibration()
    for number, dist, off in ((6, 1.6, 20), (2, 2.2, -35), (11, 1.9, 160)):
        pose, _ = _facing(m, number, dist, off)
        T = T_map_camera(pose, 0.0, math.radians(-4), ROBOT["head"])
        left, right, views = renderer.render(T, rng=np.random.default_rng(number),
                                             conditions={"noise_sigma": 2.0})
        truth = next(v for v in views if v.number == number)
        observed = locate(left, right, calib, numbers=[t["number"] for t in m["tables"]])
        found = [o for o in observed if o.number == number]
        assert found, f"sign {number} not read back at {dist} m"
        assert np.linalg.norm(found[0].position - truth.position) < 0.01 + 0.01 * dist
        # Whatever else is read within 4 m is a sign of that number where the world put it.
        where = {v.number: v.position for v in views}
        for o in observed:
            if o.number is not None and o.position is not None and np.linalg.norm(o.position) < 4.0:
                assert o.number in where and np.linalg.norm(o.position - where[o.number]) < 0.05, o


def test_a_nearer_sign_occludes_a_farther_one(renderer):
    m = demo_map()
    a = next(t for t in m["tables"] if t["number"] == 5)
    b = next(t for t in m["tables"] if t["number"] == 6)
    # Stand on the line through both sign centres, beyond sign 5, looking at it.
    d = np.array([a["x"] - b["x"], a["y"] - b["y"], a["sign_height"] - b["sign_height"]])
    d /= np.linalg.norm(d)
    cam = np.array([a["x"], a["y"], a["sign_height"]]) + 1.5 * d
    yaw = math.atan2(-d[1], -d[0])
    # Find the base pose whose camera lands at `cam` with pan = 0 (camera ahead/left of base).
    T0 = T_map_camera((0, 0, yaw), 0.0, 0.0, ROBOT["head"])
    base = cam[:2] - T0[:2, 3]
    tilt = math.atan2(-(a["sign_height"] - cam[2]), 1.5)
    T = T_map_camera((base[0], base[1], yaw), 0.0, tilt, ROBOT["head"])
    views = {v.number: v for v in renderer.sign_views(T)}
    assert 5 in views and 6 in views
    assert views[6].occluded_by == [5]
    assert views[5].occluded_by == []


# -------------------------------------------------------------------- RFID
def test_overlap_fraction_exact_cases():
    assert overlap_fraction((0, 0), 0.0, (0, 0)) == pytest.approx(1.0)       # antenna inside tag
    assert overlap_fraction((0.1, 0), 0.0, (0, 0)) == 0.0
    # Antenna half over the tag edge: centre on the edge -> half the antenna.
    assert overlap_fraction((TAG_SIZE / 2, 0), 0.0, (0, 0)) == pytest.approx(0.5, abs=1e-4)
    # Corner to corner, turned 45 degrees: still symmetric and bounded.
    f = overlap_fraction((TAG_SIZE / 2, TAG_SIZE / 2), math.pi / 4, (0, 0))
    assert 0.0 < f < 0.5


@settings(max_examples=100)
@given(st.floats(-0.04, 0.04), st.floats(-0.04, 0.04), st.floats(-math.pi, math.pi))
def test_read_iff_the_antenna_is_over_the_tag(dx, dy, yaw):
    tag = {"uid": "04AABBCCDDEEFF", "x": 2.0, "y": 3.0}
    field = RfidField({"tags": [tag]}, {"rfid_readers": {"middle": [0.0, 0.0]}})
    got = field.in_field((2.0 + dx, 3.0 + dy, yaw))["middle"]
    # Independent check by sampling the antenna square.
    s = np.linspace(-ANTENNA_SIZE / 2, ANTENNA_SIZE / 2, 41)
    gx, gy = np.meshgrid(s, s)
    c, sn = math.cos(yaw), math.sin(yaw)
    px, py = dx + c * gx - sn * gy, dy + sn * gx + c * gy
    covered = np.mean((np.abs(px) <= TAG_SIZE / 2) & (np.abs(py) <= TAG_SIZE / 2))
    assert overlap_fraction((2.0 + dx, 3.0 + dy), yaw, (2.0, 3.0)) == pytest.approx(covered, abs=0.04)
    if covered > 0.55:
        assert got is tag
    elif covered < 0.45:
        assert got is None
    if abs(dx) > (TAG_SIZE + ANTENNA_SIZE * math.sqrt(2)) / 2:
        assert got is None


def test_readers_turn_with_the_robot():
    m = demo_map()
    field = RfidField(m, ROBOT)
    pos = field.reader_positions((1.0, 1.0, math.pi / 2))
    assert np.allclose(pos["middle"], [1.0, 1.0 + 0.14951])
    assert np.allclose(pos["left"], [1.0 - 0.045, 1.0 + 0.11951])


def test_driving_down_the_pantry_lane_reads_tags_with_every_reader():
    m = demo_map()
    field = RfidField(m, ROBOT)
    from drivers.sim.route import pantry_lane
    for lateral in (-0.02, 0.013, 0.031):
        lineup, stop, heading = pantry_lane(m["pantry"], lateral)
        seen = {"left": set(), "middle": set(), "right": set()}
        for s in np.linspace(0.3, 1, 250):      # the grid starts 0.8 m out of 1.25 m
            p = lineup + s * (stop - lineup)
            for reader, tag in field.in_field((p[0], p[1], heading)).items():
                if tag:
                    seen[reader].add(tag["uid"])
        assert all(len(v) >= 3 for v in seen.values()), (lateral, {k: len(v) for k, v in seen.items()})


def test_a_tables_own_sign_diameter_is_drawn(renderer):
    m = demo_map()
    m["tables"][5]["sign_diameter"] = 0.45
    calib = ideal_calibration()
    big = RoomRenderer(m, calib, seed=3)
    pose, _ = _facing(m, 6, 2.0)
    T = T_map_camera(pose, 0.0, 0.0, ROBOT["head"])
    r_big = next(v for v in big.sign_views(T) if v.number == 6).radius_px
    r_std = next(v for v in renderer.sign_views(T) if v.number == 6).radius_px
    assert r_big == pytest.approx(r_std * 1.5, rel=1e-6)


def test_a_bare_map_without_walls_tags_or_pantry_still_works():
    from drivers.sim.route import plan_service_route
    m = {"name": "bare", "sign_diameter": 0.3, "tags": [], "pantry": None,
         "tables": [{"number": n, "x": x, "y": y, "radius": 0.4, "sign_height": 1.3, "sign_yaw": 0.0}
                    for n, (x, y) in enumerate([(0, 0), (3, 0), (0, 3), (3, 3)], start=1)]}
    start, legs = plan_service_route(m, np.random.default_rng(0), n_tables=2)
    assert [l.label for l in legs][-1].startswith("table")
    field = RfidField(m, ROBOT)
    assert all(v is None for v in field.in_field(tuple(start)).values())
    calib = ideal_calibration()
    left, right, views = RoomRenderer(m, calib).render(
        T_map_camera((1.5, -3.0, math.pi / 2), 0.0, 0.0, ROBOT["head"]), rng=np.random.default_rng(0))
    assert left.shape == (384, 512, 3) and {v.number for v in views} >= {1, 2}


def test_the_detector_finds_every_clear_sign_and_nothing_else(renderer):
    detect = pytest.importorskip("backend.vision.detect").detect
    m = demo_map()
    for k, (pose, pan) in enumerate((((5.0, 0.9, math.pi / 2), 0.3), ((2.3, 2.4, 0.2), -0.4),
                                     ((8.0, 6.3, -2.5), 0.0))):
        T = T_map_camera(pose, pan, math.radians(-4), ROBOT["head"])
        left, _, views = renderer.render(T, rng=np.random.default_rng(k), conditions={"noise_sigma": 1.5})
        found = [np.asarray(d.center_px) for d in detect(left)]
        touching = {n for v in views for n in v.occluded_by} | {v.number for v in views if v.occluded_by}
        clear = [v for v in views if v.in_image and v.number not in touching and v.radius_px >= 10
                 and 2 * v.radius_px < v.pixel[0] < 512 - 2 * v.radius_px
                 and 2 * v.radius_px < v.pixel[1] < 384 - 2 * v.radius_px
                 and abs(v.T_camera_sign[2, 2]) > 0.5]          # not seen nearly edge-on
        assert clear, "pose chosen badly: no clear sign in view"
        for v in clear:
            assert any(np.linalg.norm(f - v.pixel) < 3.0 for f in found), (k, v.number, v.pixel, found)
        # Posters (violet ones too), carpets and tables are not signs: each detection is a sign.
        for f in found:
            assert any(np.linalg.norm(f - v.pixel) < max(4.0, v.radius_px) for v in views), (k, f)
