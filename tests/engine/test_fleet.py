"""The simulated restaurant's robots, each driven by its pipeline over pty-emulated devices."""
from __future__ import annotations

import threading
import time

from backend.pipeline import start_sim_fleet
from drivers.sim.demo import demo_map


def test_sim_fleet_over_emulated_devices():
    published: dict[str, list] = {}
    lock = threading.Lock()

    def publish(pose):
        with lock:
            published.setdefault(pose["robot"], []).append(pose)

    fleet = start_sim_fleet(demo_map(), publish, robots=1, seed=3)
    try:
        (name, pipe), = fleet.pipelines.items()
        deadline = time.monotonic() + 30.0   # generous: a loaded machine is slow to start ptys
        while pipe.diagnostics()["events_seen"] < 100 and time.monotonic() < deadline:
            time.sleep(0.1)
        truth = fleet.restaurant.truth(name)
        # Staff put the robot where it is; odometry and the gyro carry it from there.
        pipe.set_pose(truth[1], truth[2], truth[3])
        time.sleep(1.5)
        health = pipe.device_health()
        diag = pipe.diagnostics()
        pose = pipe.pose()
        now = fleet.restaurant.truth(name)
    finally:
        fleet.close()
    assert diag["events_seen"] >= 100 and isinstance(diag["events"], list), diag
    assert {"wheels", "gyro"} <= set(health)
    assert health["wheels"]["connected"] and health["gyro"]["connected"]
    assert published.get(name), "no pose published after the set pose"
    assert pose["mode"] in ("TRACKING", "PRECISE")
    assert abs(pose["x"] - now[1]) < 0.3 and abs(pose["y"] - now[2]) < 0.3
