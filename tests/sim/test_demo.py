"""The demo restaurant fixture shared by the tests and the running service."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivers.sim.demo import (ANTENNA_SIZE, ROBOT_RADIUS, TAG_SIZE, demo_map,
                              map_bounds, wall_segments, write_demo_files)
from drivers.sim.route import pantry_corners


def test_dining_room_layout_is_realistic():
    m = demo_map()
    tables = m["tables"]
    assert len(tables) >= 12
    assert len({t["number"] for t in tables}) == len(tables)
    x0, y0, x1, y1 = map_bounds(m, margin=0.0)
    for t in tables:
        assert 1.2 <= t["sign_height"] <= 1.5
        assert x0 + t["radius"] + 2 * ROBOT_RADIUS < t["x"] < x1 - t["radius"] - 2 * ROBOT_RADIUS or \
               y0 + t["radius"] + 2 * ROBOT_RADIUS < t["y"] < y1 - t["radius"] - 2 * ROBOT_RADIUS
        assert -math.pi < t["sign_yaw"] <= math.pi
    # Aisles: a robot fits between any two tables.
    for i, a in enumerate(tables):
        for b in tables[i + 1:]:
            gap = math.hypot(a["x"] - b["x"], a["y"] - b["y"]) - a["radius"] - b["radius"]
            assert gap > 2 * ROBOT_RADIUS + 0.2, (a["number"], b["number"], gap)
    assert len(wall_segments(m)) == 4


def test_tag_grid_lies_in_the_pantry_approach_lane():
    m = demo_map()
    p = m["pantry"]
    n = np.array([math.cos(p["yaw"]), math.sin(p["yaw"])])
    face = np.array([p["x"], p["y"]]) + n * p["depth"] / 2
    xy = np.array([[t["x"], t["y"]] for t in m["tags"]])
    out = (xy - face) @ n                       # metres out from the service face
    across = (xy - face) @ np.array([-n[1], n[0]])
    assert out.min() > 0.1 and out.max() < 1.0
    assert np.abs(across).max() < p["width"] / 2
    # Tags never touch: centre spacing beyond the tag size, in the paper's "a few cm".
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(len(xy))
    assert TAG_SIZE + ANTENNA_SIZE / 2 <= d.min() + 1e-9 and d.min() < 0.06
    assert len({t["uid"] for t in m["tags"]}) == len(m["tags"])
    assert all(len(bytes.fromhex(t["uid"])) == 7 for t in m["tags"])
    # The pantry stands inside the room.
    x0, y0, x1, y1 = map_bounds(m, margin=0.0)
    c = pantry_corners(p)
    assert c[:, 0].min() >= x0 and c[:, 0].max() <= x1 and c[:, 1].min() >= y0 and c[:, 1].max() <= y1


def test_every_tag_fits_the_tag_record():
    from drivers.tag_format import decode_record, encode_record, map_id_for
    m = demo_map()
    map_id = map_id_for(m["name"])
    for t in m["tags"]:
        rec = decode_record(encode_record(map_id, t["x"], t["y"]))
        assert (rec.map_id, rec.x, rec.y) == (map_id, pytest.approx(t["x"], abs=5e-4), pytest.approx(t["y"], abs=5e-4))


def test_store_validator_accepts_the_demo_map():
    validation = pytest.importorskip("backend.store.validation")
    assert validation.validate_map(demo_map()) == []


def test_written_files_are_what_the_readers_expect(tmp_path):
    robot_path = write_demo_files(tmp_path, name="robot-7")
    robot = json.loads(robot_path.read_text())
    assert robot["name"] == "robot-7"
    assert json.loads((tmp_path / robot["map"]).read_text()) == demo_map()
    frames = pytest.importorskip("backend.localization.frames")
    geo = frames.RobotGeometry.from_robot_file(robot)
    assert set(geo.readers) == {"left", "middle", "right"}
    assert geo.readers["middle"] == pytest.approx((0.14951, 0.0))     # paper §3.2 l1
    calibration = pytest.importorskip("backend.vision.calibration")
    calib = calibration.StereoCalibration.load(tmp_path / robot["calibration"])
    assert (calib.image_width, calib.image_height) == (512, 384)
    assert calib.baseline == pytest.approx(0.12) and calib.fx == pytest.approx(420.0)


def test_wall_shapes_the_store_accepts_all_read_the_same():
    square = [(0.0, 0.0, 4.0, 0.0), (4.0, 0.0, 4.0, 3.0), (4.0, 3.0, 0.0, 3.0), (0.0, 3.0, 0.0, 0.0)]
    forms = [
        [list(s) for s in square],
        [[[s[0], s[1]], [s[2], s[3]]] for s in square],
        [{"x0": s[0], "y0": s[1], "x1": s[2], "y1": s[3]} for s in square],
        [[0, 0], [4, 0], [4, 3], [0, 3]],
    ]
    for walls in forms:
        assert wall_segments({"walls": walls}) == square
    with pytest.raises(ValueError, match="wall 0"):
        wall_segments({"walls": [[1, 2, 3]]})
