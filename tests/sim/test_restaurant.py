"""The live simulated restaurant, read through real drivers over emulated serial ports."""
from __future__ import annotations

import math
import time

import pytest

pytest.importorskip("drivers.devices")
pytest.importorskip("backend.vision.synth")

from drivers.events import GyroYaw, HeadAngles, StereoFrame, TagRead, WheelTicks
from drivers.sim.demo import demo_map
from drivers.sim.restaurant import SimRestaurant
from drivers.sim.route import pantry_lane


def _collect(devices, seconds, until=None):
    events, end = [], time.time() + seconds
    while time.time() < end:
        e = devices.get(timeout=0.05)
        if e is not None:
            events.append(e)
            if until is not None and until(events):
                break
    return events


@pytest.fixture(scope="module")
def pantry_run():
    """One robot starting lined up on the pantry lane: within seconds it crawls over the tags."""
    m = demo_map()
    lineup, _, heading = pantry_lane(m["pantry"])
    sim = SimRestaurant(m, robots=["crawler"], seed=7, frame_rate=2.0, n_tables=0,
                        starts={"crawler": (lineup[0], lineup[1], heading)})
    robot = sim.robot("crawler")
    sim.start()
    devices = robot.devices
    devices.start()
    try:
        # Until a dozen tags are read and frames came in (a loaded machine renders slowly).
        events = _collect(devices, 25.0, until=lambda ev: sum(isinstance(e, TagRead) for e in ev) >= 12
                          and sum(isinstance(e, StereoFrame) for e in ev) >= 2)
        yield sim, robot, devices, events, m
    finally:
        sim.close()


def test_tags_are_read_over_the_pty_where_the_readers_are(pantry_run):
    sim, robot, devices, events, m = pantry_run
    reads = [e for e in events if isinstance(e, TagRead)]
    assert len(reads) >= 6, f"only {len(reads)} tag reads; health {devices.health()}"
    tags = {t["uid"]: t for t in m["tags"]}
    readers = robot.robot_file["rfid_readers"]
    for r in reads:
        assert r.uid in tags
        assert (r.x, r.y) == pytest.approx((tags[r.uid]["x"], tags[r.uid]["y"]), abs=0.0006)
        ox, oy = readers[r.reader]

        def gap(t):
            x, y, yaw = sim.truth_at("crawler", t)
            rx = x + ox * math.cos(yaw) - oy * math.sin(yaw)
            ry = y + ox * math.sin(yaw) + oy * math.cos(yaw)
            return max(abs(rx - r.x), abs(ry - r.y))
        # Shortly before its stamp (poll-to-stamp latency: a loaded machine stalls the emulated
        # devices for up to 0.8 s) the antenna centre was over the tag: within half a tag plus
        # half an antenna, never a neighbour (tags are 5 cm apart).
        closest = min(gap(r.t - k * 0.01) for k in range(80))
        assert closest < 0.027, (r, closest)


def test_wheels_and_gyro_over_the_pty_agree_with_truth(pantry_run):
    sim, robot, devices, events, m = pantry_run
    wheels = [e for e in events if isinstance(e, WheelTicks)]
    gyro = [e for e in events if isinstance(e, GyroYaw)]
    assert len(wheels) > 20 and len(gyro) > 20
    first, last = wheels[0], wheels[-1]
    assert last.left_ticks >= first.left_ticks and last.right_ticks >= first.right_ticks  # forward
    k = 2 * math.pi * robot.robot_file["wheel_radius"] / robot.robot_file["ticks_per_rev"]
    odo = 0.5 * ((last.left_ticks - first.left_ticks) + (last.right_ticks - first.right_ticks)) * k
    a, b = sim.truth_at("crawler", first.t), sim.truth_at("crawler", last.t)
    moved = math.hypot(b[0] - a[0], b[1] - a[1])
    assert moved > 0.2
    assert odo == pytest.approx(moved, rel=0.1, abs=0.03)
    # The BNO055's arbitrary zero aside, its heading follows the true yaw (CCW positive).
    offsets = [math.remainder(g.yaw - sim.truth_at("crawler", g.t)[2], 2 * math.pi) for g in gyro]
    spread = max(abs(math.remainder(o - offsets[0], 2 * math.pi)) for o in offsets)
    assert spread < math.radians(2.0)


def test_camera_frames_and_head_angles_arrive(pantry_run):
    _, _, devices, events, _ = pantry_run
    frames = [e for e in events if isinstance(e, StereoFrame)]
    assert frames and frames[0].left.shape == (384, 512, 3) == frames[0].right.shape
    heads = [e for e in events if isinstance(e, HeadAngles)]
    assert len(heads) > 10
    # The head sweeps by itself to look for signs.
    assert max(h.pan for h in heads) - min(h.pan for h in heads) > math.radians(20)
    health = devices.health()
    assert all(h["connected"] for h in health.values()), health


def test_command_head_reaches_the_simulated_servos(pantry_run):
    sim, robot, devices, _, _ = pantry_run
    while devices.get(timeout=0) is not None:      # drop the backlog of earlier tests
        pass

    def there(e):
        return isinstance(e, HeadAngles) and abs(e.pan - 0.6) < 0.01 and abs(e.tilt - 0.1) < 0.01

    assert devices.command_head(0.6, 0.1)
    events = _collect(devices, 10.0, until=lambda ev: there(ev[-1]))
    assert any(there(e) for e in events), [e for e in events if isinstance(e, HeadAngles)][-3:]


def test_several_robots_have_their_own_devices_and_places():
    m = demo_map()
    sim = SimRestaurant(m, robots=3, seed=1)
    try:
        configs = [sim.device_config(r.name) for r in sim.robots]
        ports = [c["wheels"]["url"] for c in configs] + [c["rfid"]["left"] for c in configs]
        assert len(set(ports)) == len(ports)
        starts = [sim.truth(r.name)[1:3] for r in sim.robots]
        assert min(math.dist(a, b) for i, a in enumerate(starts) for b in starts[i + 1:]) > 1.0
        sim.start()
        time.sleep(0.5)
        assert sim.steps > 10
        moved = [sim.truth(r.name) for r in sim.robots]
        assert len({round(p[1], 6) for p in moved}) == 3
    finally:
        sim.close()
    with pytest.raises(KeyError, match="no simulated robot"):
        sim.device_config("robot-9")
    with pytest.raises(ValueError, match="unique"):
        SimRestaurant(m, robots=["a", "a"])
