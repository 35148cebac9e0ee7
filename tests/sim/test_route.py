"""The service route: never through a table, always ends on the pantry's tag grid."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.demo import ROBOT_RADIUS, demo_map
from drivers.sim.kinematics import DiffDriveRobot, DriveTruth
from drivers.sim.route import (PANTRY_SPEED, FreeSpace, HeadSweep, RouteError, RouteFollower,
                               pantry_corners, pantry_lane, plan_service_route)


def _body_gap(m: dict, x: float, y: float) -> float:
    """Smallest distance between the robot body and any table or the pantry (exact, not grid)."""
    gaps = [math.hypot(x - t["x"], y - t["y"]) - t["radius"] - ROBOT_RADIUS for t in m["tables"]]
    # Pantry rectangle: signed distance from the point to the polygon (negative inside).
    import cv2
    corners = pantry_corners(m["pantry"]).astype(np.float32).reshape(-1, 1, 2)
    d = cv2.pointPolygonTest(corners, (float(x), float(y)), True)   # positive inside
    gaps.append(-d - ROBOT_RADIUS)
    walls = min(x, y, 10.0 - x, 8.0 - y) - ROBOT_RADIUS
    return min(min(gaps), walls)


def _drive(m, seed, dt=0.02, limit=400.0):
    rng = np.random.default_rng(seed)
    start, legs = plan_service_route(m, rng)
    robot = DiffDriveRobot(*start, 0.05, 0.30, 4096, DriveTruth.perturbed(0.05, 0.30, rng), rng)
    follower = RouteFollower(legs)
    trace, t = [], 0.0
    while not follower.done and t < limit:
        v, w = follower.update(robot.pose(), dt)
        robot.command(v, w)
        robot.step(dt)
        t += dt
        trace.append((t, robot.x, robot.y, robot.yaw, robot.v, follower.current.label if follower.current else "done"))
    return start, legs, follower, trace


@pytest.fixture(scope="module")
def demo():
    return demo_map()


@pytest.mark.parametrize("seed", [0, 1, 2, 7, 11])
def test_route_never_touches_a_table_and_ends_on_the_tag_grid(demo, seed):
    start, legs, follower, trace = _drive(demo, seed)
    assert follower.done, f"route not finished; stuck at {trace[-1]}"
    labels = [label for label, _ in follower.events]
    assert labels[-1] == "pantry" and labels[0].startswith("table")
    worst = min(_body_gap(demo, x, y) for _, x, y, *_ in trace)
    assert worst > 0.0, f"robot body overlaps an obstacle by {-worst:.3f} m"
    # Ends at the pantry's stop point facing the service face.
    _, stop, heading = pantry_lane(demo["pantry"])
    _, x, y, yaw, *_ = trace[-1]
    assert math.hypot(x - stop[0], y - stop[1]) < 0.05
    assert abs(math.remainder(yaw - heading, 2 * math.pi)) < math.radians(8)
    # Over the tag grid it crawls at the pantry speed.
    tags = np.array([[t["x"], t["y"]] for t in demo["tags"]])
    over = [v for _, x, y, _, v, label in trace
            if label == "pantry" and np.min(np.linalg.norm(tags - [x, y], axis=1)) < 0.15]
    assert over and max(over) < PANTRY_SPEED * 1.1


def test_starts_are_random_but_seeded(demo):
    a = plan_service_route(demo, np.random.default_rng(4))[0]
    b = plan_service_route(demo, np.random.default_rng(4))[0]
    c = plan_service_route(demo, np.random.default_rng(5))[0]
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    space = FreeSpace(demo)
    for seed in range(10):
        s = plan_service_route(demo, np.random.default_rng(seed), n_tables=0)[0]
        assert space.is_free(s[0], s[1])


def test_a_start_inside_a_table_is_refused(demo):
    t = demo["tables"][0]
    with pytest.raises(RouteError, match="not in free space"):
        plan_service_route(demo, np.random.default_rng(0), start=(t["x"], t["y"], 0.0))


def test_a_walled_in_goal_is_unreachable():
    m = demo_map()
    # A ring of tables around the pantry line-up point closes it off.
    lineup, _, _ = pantry_lane(m["pantry"])
    for k in range(12):
        a = 2 * math.pi * k / 12
        m["tables"].append({"number": 100 + k, "x": lineup[0] + 0.9 * math.cos(a),
                            "y": lineup[1] + 0.9 * math.sin(a), "radius": 0.3,
                            "sign_height": 1.3, "sign_yaw": 0.0})
    with pytest.raises(RouteError):
        plan_service_route(m, np.random.default_rng(0), start=(1.0, 0.6, 0.0), n_tables=0)


def test_head_steps_and_stares_and_holds_a_command():
    head = HeadSweep(amplitude=1.0, stops=5, dwell=1.0)
    pans = [head.target(t)[0] for t in np.arange(0, head.period, 0.1)]
    # Visits -1, -0.5, 0, 0.5, 1 and back, holding each stop for a whole dwell.
    assert sorted(set(np.round(pans, 6))) == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert pans[:10] == [pans[0]] * 10 and pans[10] != pans[0]
    assert head.target(0.5) == head.target(0.5 + head.period)
    head.command(0.3, 0.1, t=10.0)
    assert head.target(11.0) == (0.3, 0.1)
    assert head.target(10.0 + head.hold + 0.1) != (0.3, 0.1)


def test_maps_with_nothing_to_serve_or_drive_around():
    from drivers.sim.body import SimBody
    from drivers.sim.demo import demo_robot
    empty = {"name": "empty", "tables": [], "tags": [], "pantry": None,
             "walls": [[0, 0, 4, 0], [4, 0, 4, 3], [4, 3, 0, 3], [0, 3, 0, 0]]}
    body = SimBody(empty, demo_robot(), np.random.default_rng(0), loop=True)
    for _ in range(50):
        body.step(0.01)          # no legs: the robot idles instead of replanning every step
    assert not body.loop and body.drive.v == 0.0
    with pytest.raises(RouteError, match="nothing|no walls"):
        plan_service_route({"tables": [], "pantry": None}, np.random.default_rng(0))
    with pytest.raises(ValueError, match="n_tables"):
        plan_service_route(demo_map(), np.random.default_rng(0), n_tables=-1)


def test_a_named_route_serves_those_tables_in_order(demo):
    start, legs = plan_service_route(demo, np.random.default_rng(2), table_numbers=[9, 3])
    assert [l.label for l in legs] == ["table 9", "table 3", "pantry line-up", "pantry"]
    with pytest.raises(ValueError, match=r"tables \[42\]"):
        plan_service_route(demo, np.random.default_rng(2), table_numbers=[3, 42])
