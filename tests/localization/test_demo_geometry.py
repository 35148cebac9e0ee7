"""The geometry core on the simulator's demo robot and restaurant (drivers.sim.demo), so the
shared robot-file and map-file contracts are exercised end to end, not only our fixtures."""
from __future__ import annotations

import math

import numpy as np
import pytest

demo = pytest.importorskip("drivers.sim.demo")

from backend.localization.frames import SE2, RobotGeometry, T_base_camera, T_map_base  # noqa: E402
from backend.localization.landmark_pose import pose_from_landmark, range_bearing_in_base  # noqa: E402
from backend.localization.heading import heading_from_bearings  # noqa: E402
from backend.localization.rfid import RfidRead, fix_from_tag_reads  # noqa: E402
from backend.localization.trilateration import trilaterate  # noqa: E402


@pytest.fixture(scope="module")
def robot():
    return RobotGeometry.from_robot_file(demo.demo_robot())


@pytest.fixture(scope="module")
def restaurant():
    return demo.demo_map()


def test_demo_robot_parses(robot):
    assert set(robot.readers) == {"left", "middle", "right"}
    assert robot.readers["left"][1] > 0 > robot.readers["right"][1]   # REP 103: left is +y


def test_every_sign_fixes_a_robot_looking_at_it(robot, restaurant):
    rng = np.random.default_rng(2)
    for table in restaurant["tables"]:
        sign = np.array([table["x"], table["y"], table["sign_height"]])
        bearing = rng.uniform(-math.pi, math.pi)
        dist = rng.uniform(1.0, 2.0)
        xy = sign[:2] - dist * np.array([math.cos(bearing), math.sin(bearing)])
        pose = SE2(xy[0], xy[1], bearing + rng.uniform(-0.3, 0.3))
        # Point the head at the sign: pan towards it, tilt to its height.
        in_base = T_map_base(pose).inverse().apply(sign)
        pan = math.atan2(in_base[1], in_base[0])
        tilt = math.atan2(robot.head.base_to_pan[2] - sign[2], math.hypot(in_base[0], in_base[1]))
        T_map_cam = T_map_base(pose) @ T_base_camera(pan, tilt, robot.head)
        p_cam = T_map_cam.inverse().apply(sign)
        assert p_cam[2] > 0.5                                           # in front of the camera
        cov_cam = np.diag([0.005, 0.005, 0.02]) ** 2
        got, cov = pose_from_landmark(p_cam, cov_cam, sign[:2], pan, tilt, pose.yaw, robot.head)
        assert got == pytest.approx(pose.xy, abs=1e-9), table["number"]


def test_three_signs_trilaterate_and_give_heading(robot, restaurant):
    tables = restaurant["tables"]
    signs = np.array([[t["x"], t["y"], t["sign_height"]] for t in tables])
    centre = signs[:, :2].mean(0)
    pose = SE2(centre[0] + 0.3, centre[1] - 0.2, 0.7)
    order = np.argsort(np.hypot(*(signs[:, :2] - pose.xy).T))[:4]
    ranges, bearings = [], []
    for i in order:
        in_base = T_map_base(pose).inverse().apply(signs[i])
        pan = math.atan2(in_base[1], in_base[0])
        p_cam = (T_map_base(pose) @ T_base_camera(pan, 0.0, robot.head)).inverse().apply(signs[i])
        r, b, _ = range_bearing_in_base(p_cam, np.eye(3) * 1e-6, pan, 0.0, robot.head)
        ranges.append(r)
        bearings.append(b)
    fix = trilaterate(signs[order, :2], ranges, sigmas=0.02)
    assert fix.xy == pytest.approx(pose.xy, abs=1e-6)
    yaw, var = heading_from_bearings(fix.xy, signs[order, :2], bearings)
    assert math.isclose(math.remainder(yaw - pose.yaw, 2 * math.pi), 0.0, abs_tol=1e-6)


@pytest.mark.parametrize("lateral, yaw_offset", [(0.0, 0.0), (0.013, 0.04), (-0.021, -0.06)])
def test_driving_over_the_pantry_tags_fixes_the_pose(robot, restaurant, lateral, yaw_offset):
    """Drive the demo robot straight at the pantry's service face over its tag grid. A reader
    reads a tag when its antenna centre is within half a tag (1.4 cm) of the tag centre in both
    axes — so each read's position is off by up to that much, exactly the error the tag-size
    sigma models. The window's fix must land within the paper's ±20 mm and its covariance."""
    tags = np.array([[t["x"], t["y"]] for t in restaurant["tags"]])
    pantry = restaurant["pantry"]
    facing = pantry["yaw"] + math.pi + yaw_offset          # towards the face
    start = SE2(pantry["x"], pantry["y"], pantry["yaw"]) @ SE2(1.3, lateral, math.pi + yaw_offset)
    passes: dict[tuple[str, int], list[int]] = {}
    for k in range(160):                                     # 5 mm steps, 0.8 m
        pose = start @ SE2(0.005 * k, 0.0, 0.0)
        for name, reader in robot.readers.items():
            antenna = pose.apply(np.array(reader))
            for i in np.flatnonzero(np.all(np.abs(tags - antenna) < 0.014, axis=1)):
                passes.setdefault((name, int(i)), []).append(k)
    # One read per pass, at the pass's middle (as the pipeline does): a first-contact read would
    # sit up to half the read window before the tag, the same way for every tag — a bias that
    # no amount of averaging removes.
    reads = [RfidRead(tags[i], robot.readers[name], SE2(0.005 * 0.5 * (ks[0] + ks[-1]), 0.0, 0.0))
             for (name, i), ks in passes.items()]
    assert len(reads) >= 4
    pose, cov = fix_from_tag_reads(reads)
    err = np.array([pose.x - start.x, pose.y - start.y, math.remainder(pose.yaw - start.yaw, 2 * math.pi)])
    assert math.hypot(err[0], err[1]) < 0.020
    assert abs(err[2]) < math.radians(2.0)
    assert float(err @ np.linalg.solve(cov, err)) < 40.0
    assert math.isclose(start.yaw, math.remainder(facing, 2 * math.pi), abs_tol=1e-9)
