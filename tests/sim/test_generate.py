"""Generated sensor logs: valid per DESIGN.md, deterministic, and true to the world."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("backend.vision.synth")

from drivers.events import GyroYaw, HeadAngles, StereoFrame, TagRead, Truth, WheelTicks
from drivers.log import read_log
from drivers.sim.generate import LogExistsError, generate_log


@pytest.fixture(scope="module")
def full_route(tmp_path_factory):
    """One whole service route (start -> tables -> pantry), few frames to stay fast."""
    out = tmp_path_factory.mktemp("route")
    summary = generate_log(out, seed=21, frame_rate=0.25, n_tables=1)
    return out, summary, list(read_log(out))


def test_log_directory_holds_the_contract_files(full_route):
    out, summary, events = full_route
    robot = json.loads((out / "robot.json").read_text())
    assert (out / robot["calibration"]).is_file() and (out / robot["map"]).is_file()
    from backend.vision.calibration import StereoCalibration
    calib = StereoCalibration.load(out / robot["calibration"])
    assert (calib.image_width, calib.image_height) == (512, 384)
    assert json.loads((out / "sim.json").read_text())["seed"] == 21


def test_rates_and_order(full_route):
    _, summary, events = full_route
    ts = [e.t for e in events]
    assert ts == sorted(ts)
    wheels = [e for e in events if isinstance(e, WheelTicks)]
    span = wheels[-1].t - wheels[0].t
    assert len(wheels) / span >= 49.0
    assert len([e for e in events if isinstance(e, GyroYaw)]) / span >= 49.0
    assert len([e for e in events if isinstance(e, HeadAngles)]) / span >= 19.0
    frames = [e for e in events if isinstance(e, StereoFrame)]
    assert frames and frames[0].left.shape == (384, 512, 3)
    assert summary["counts"]["stereo"] == len(frames)


def test_route_ends_at_the_pantry_with_tag_reads_where_the_readers_were(full_route):
    out, summary, events = full_route
    labels = [a["label"] for a in summary["route"]]
    assert labels[0].startswith("table") and labels[-1] == "pantry"
    robot = json.loads((out / "robot.json").read_text())
    truth = [e for e in events if isinstance(e, Truth)]
    tt = np.array([e.t for e in truth])
    reads = [e for e in events if isinstance(e, TagRead)]
    assert {r.reader for r in reads} == {"left", "middle", "right"}
    uids = {t["uid"]: t for t in json.loads((out / "map.json").read_text())["tags"]}
    for r in reads:
        assert r.uid in uids and abs(uids[r.uid]["x"] - r.x) <= 0.0005
        i = int(np.argmin(np.abs(tt - r.t)))
        x, y, yaw = truth[i].x, truth[i].y, truth[i].yaw
        ox, oy = robot["rfid_readers"][r.reader]
        rx = x + ox * math.cos(yaw) - oy * math.sin(yaw)
        ry = y + ox * math.sin(yaw) + oy * math.cos(yaw)
        # The antenna centre lies within the tag's square grown by half the antenna.
        assert abs(rx - r.x) < 0.025 and abs(ry - r.y) < 0.025, (r, rx, ry)
    # All reads happen on the last (pantry) leg, at crawling speed.
    pantry_lineup = next(a["t"] for a in summary["route"] if a["label"] == "pantry line-up")
    assert min(r.t for r in reads) > pantry_lineup


def test_odometry_and_gyro_follow_truth_with_realistic_errors(full_route):
    out, _, events = full_route
    robot = json.loads((out / "robot.json").read_text())
    wheels = [e for e in events if isinstance(e, WheelTicks)]
    truth = [e for e in events if isinstance(e, Truth)]
    gyro = [e for e in events if isinstance(e, GyroYaw)]
    k = 2 * math.pi * robot["wheel_radius"] / robot["ticks_per_rev"]
    odo = 0.5 * (wheels[-1].left_ticks + wheels[-1].right_ticks) * k
    path = sum(math.hypot(b.x - a.x, b.y - a.y) for a, b in zip(truth, truth[1:]))
    assert path > 5.0
    assert odo != pytest.approx(path, rel=1e-4)            # wheels are not perfect...
    assert odo == pytest.approx(path, rel=0.05)            # ...but not broken either
    # The gyro's zero is arbitrary; its changes track the true heading to within drift.
    offset = math.remainder(gyro[0].yaw - truth[0].yaw, 2 * math.pi)
    err = [abs(math.remainder(g.yaw - t.yaw - offset, 2 * math.pi)) for g, t in zip(gyro, truth)]
    assert max(err) < math.radians(5)
    assert max(err) > math.radians(1 / 16)


def test_same_seed_same_bytes_other_seed_other_run(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for d, seed in ((a, 5), (b, 5), (c, 6)):
        generate_log(d, seed=seed, duration=1.0, frame_rate=2.0, n_tables=0)
    assert (a / "log.jsonl").read_bytes() == (b / "log.jsonl").read_bytes()
    assert sorted(p.name for p in (a / "frames").iterdir()) == sorted(p.name for p in (b / "frames").iterdir())
    for p in (a / "frames").iterdir():
        assert p.read_bytes() == (b / "frames" / p.name).read_bytes()
    assert (a / "log.jsonl").read_bytes() != (c / "log.jsonl").read_bytes()


def test_duration_beyond_the_route_keeps_serving(tmp_path):
    from drivers.sim.demo import demo_map
    from drivers.sim.route import pantry_lane
    lineup, _, heading = pantry_lane(demo_map()["pantry"])
    # From the pantry line-up the first route is over in ~15 s; the log goes on past it.
    s = generate_log(tmp_path / "long", seed=3, duration=20.0, frame_rate=0.2, n_tables=0,
                     start=(lineup[0], lineup[1], heading))
    assert s["duration"] == pytest.approx(20.0)
    labels = [a["label"] for a in s["route"]]
    assert labels[:2] == ["pantry line-up", "pantry"]
    assert s["pantry_stop"]["t"] < 20.0


def test_refuses_to_append_to_an_existing_log(tmp_path):
    generate_log(tmp_path, seed=1, duration=0.5, frame_rate=2.0)
    before = (tmp_path / "log.jsonl").read_bytes()
    with pytest.raises(LogExistsError, match="already holds a sensor log"):
        generate_log(tmp_path, seed=2, duration=0.5, frame_rate=2.0)
    assert (tmp_path / "log.jsonl").read_bytes() == before
    with pytest.raises(ValueError, match="duration"):
        generate_log(tmp_path / "x", seed=1, duration=-1.0)


def test_hard_conditions_are_harder(tmp_path):
    normal = generate_log(tmp_path / "n", seed=8, duration=30.0, frame_rate=0.1, n_tables=1)
    hard = generate_log(tmp_path / "h", seed=8, duration=30.0, frame_rate=0.1, n_tables=1,
                        difficulty="hard")
    assert (normal["difficulty"], hard["difficulty"]) == ("normal", "hard")
    assert normal["slip_bursts"] == 0 and hard["slip_bursts"] >= 1
    with pytest.raises(ValueError, match="difficulty"):
        generate_log(tmp_path / "x", seed=8, duration=1.0, difficulty="nightmare")
    with pytest.raises(ValueError, match="probability"):
        generate_log(tmp_path / "y", seed=8, duration=1.0, rfid_miss=1.5)
