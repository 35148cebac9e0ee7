"""Done-when of issue 4: a run recorded from the simulated restaurant's emulated serial devices
(`record`) replays through the ENGINE's Localizer to the same poses twice, and those poses
follow the simulated robot."""
from __future__ import annotations

import math

import pytest

from drivers.devices import DeviceSet, LogDeviceSet, record
from drivers.events import Truth, WheelTicks
from drivers.log import LogWriter, read_log

pipeline = pytest.importorskip("backend.pipeline")
restaurant_mod = pytest.importorskip("drivers.sim.restaurant")
demo = pytest.importorskip("drivers.sim.demo")


def _replay(logdir, robot_file, map_file):
    localizer = pipeline.Localizer(robot_file, map_file, None)
    devices = LogDeviceSet(logdir)
    poses = []
    started = False
    for event in devices:
        if isinstance(event, Truth):
            if not started:  # staff set the robot where it stands, as in the service
                localizer.set_pose(event.t, event.x, event.y, event.yaw)
                started = True
            continue
        if not started:
            continue
        localizer.handle(event)
        if isinstance(event, WheelTicks):
            p = localizer.pose()
            poses.append((p["t"], p["x"], p["y"], p["yaw"], tuple(p["cov"])))
    return poses


def test_sim_run_recorded_over_ptys_replays_to_the_same_poses_twice(tmp_path):
    map_file = demo.demo_map()
    sim = restaurant_mod.SimRestaurant(map_file, robots=["r1"], seed=11)
    robot_file = demo.demo_robot("r1")
    sim.start()
    try:
        devices = DeviceSet.from_config(sim.device_config("r1"))  # serial devices only: fast
        samples = []

        class TruthTap:
            """Stamps the simulator's truth into the log as a simulated log carries it."""

            def __init__(self, writer):
                self.writer = writer

            def __call__(self, event):
                if isinstance(event, WheelTicks):
                    x, y, yaw = sim.truth_at("r1", event.t)
                    truth = Truth(event.t, x, y, yaw)
                    samples.append(truth)
                    self.writer.write(truth)

        with devices, LogWriter(tmp_path / "log", robot_file=robot_file) as writer:
            counts = record(devices, writer, duration=2.5, on_event=TruthTap(writer))
    finally:
        sim.close()
    assert counts["wheels"] > 50 and counts["gyro"] > 50 and counts["head"] > 20
    assert len(list(read_log(tmp_path / "log"))) == sum(counts.values())

    first = _replay(tmp_path / "log", robot_file, map_file)
    second = _replay(tmp_path / "log", robot_file, map_file)
    assert first == second and len(first) > 50
    # The replayed track follows the simulated robot (odometry + gyro over 2.5 s).
    end = samples[-1]
    travelled = math.hypot(end.x - samples[0].x, end.y - samples[0].y)
    assert travelled > 0.2  # it drove: following it is not trivial
    t, x, y, yaw, _ = first[-1]
    assert math.hypot(x - end.x, y - end.y) < 0.1 * max(1.0, travelled)
