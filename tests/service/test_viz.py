"""The viser scene: starts on a free port bound to loopback, has the map and robot nodes, paces updates."""
from __future__ import annotations

import socket
import time
import urllib.request

import numpy as np
import pytest

from backend.bus import Bus
from backend.viz import VizScene, camera_in_base, covariance_ellipse
from service_support import FakeFleet, make_pose, room_map


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def scene():
    bus = Bus()
    fleet = FakeFleet()
    m = {**room_map(), "version": 1}
    v = VizScene("127.0.0.1", _free_port(), bus, map_provider=lambda: m, fleet=lambda: fleet, rate_hz=30,
                 robots_provider=lambda: {"r1": {"head": {"base_to_pan": [0, 0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]}}})
    v.start()
    yield v, bus
    v.close()


def test_scene_serves_and_has_map_nodes(scene):
    v, _ = scene
    with urllib.request.urlopen(f"http://127.0.0.1:{v.port}/", timeout=5) as r:
        assert r.status == 200
    for n in ("/map/walls", "/map/floor", "/map/pantry", "/map/tags", "/map/tables/1", "/map/signs/12",
              "/map/labels/12"):
        assert n in v.nodes, n
    assert v.server.get_host() == "127.0.0.1"


def test_robot_nodes_follow_poses_at_a_paced_rate(scene):
    v, bus = scene
    t0 = time.monotonic()
    for i in range(400):
        bus.publish_pose(make_pose("r1", stamp=float(i), x=1.0 + 0.005 * i))
        time.sleep(0.001)
    last_x = 1.0 + 0.005 * 399

    def drawn_last():
        node = v.nodes.get("/robots/r1")
        return "/trails/r1" in v.nodes and node is not None and node.position[0] == pytest.approx(last_x)

    deadline = time.monotonic() + 10   # until the last pose is drawn (a loaded machine paces slower)
    while time.monotonic() < deadline and not drawn_last():
        time.sleep(0.02)
    elapsed = time.monotonic() - t0
    for n in ("/robots/r1", "/ellipses/r1", "/trails/r1", "/robots/r1/camera", "/robots/r1/camera/rays"):
        assert n in v.nodes, n
    assert v.nodes["/robots/r1"].position[0] == pytest.approx(last_x)
    # 400 poses, but never more than 30 frames a second of the whole time (unpaced: one per pose)
    assert v.frames_drawn <= 30 * (elapsed + 0.5) + 2 and v.frames_drawn < 400


def test_map_event_redraws_the_plan(scene):
    v, bus = scene
    m2 = {**room_map(), "version": 2}
    m2["tables"] = m2["tables"][:3]
    v.map_provider = lambda: m2
    bus.publish_event("map", {"version": 2})
    deadline = time.time() + 5
    while time.time() < deadline and v.map_version != 2:
        time.sleep(0.05)
    assert v.map_version == 2 and "/map/tables/3" in v.nodes and "/map/tables/4" not in v.nodes


def test_covariance_ellipse_axes():
    pts = covariance_ellipse(1.0, 2.0, np.array([[4.0, 0.0], [0.0, 1.0]]), n_sigma=2.0)
    assert pts[:, 0].max() == pytest.approx(1.0 + 4.0, abs=1e-6)
    assert pts[:, 1].max() == pytest.approx(2.0 + 2.0, abs=0.01)


def test_camera_looks_along_the_pan_direction():
    R, t = camera_in_base(np.pi / 2, 0.0, {"base_to_pan": [0, 0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]})
    assert R[:, 2] == pytest.approx([0, 1, 0], abs=1e-9)     # optical z along base +y after a 90° pan
    assert t == pytest.approx([-0.06, 0.05, 1.15], abs=1e-9)


def test_predicted_signs_in_view_follow_the_pose_and_head():
    v = VizScene("127.0.0.1", 0, Bus(), map_provider=lambda: None)
    v._map = room_map()
    head = {"base_to_pan": [0, 0, 1.1], "pan_to_camera": [0.05, 0.06, 0.05]}
    R, t = camera_in_base(0.0, 0.0, head)
    # standing at (1.6, 0.6) facing +y: tables 1 (1 m ahead) and 5 (3.4 m ahead) straight on
    ahead = v._signs_in_view(1.6, 0.6, np.pi / 2, R, t)
    assert len(ahead) >= 2 and np.all(ahead[:, 2] > 0)
    assert np.min(np.linalg.norm(ahead, axis=1)) == pytest.approx(1.0, abs=0.1)
    # facing the south wall (−y) nothing is in view
    assert len(v._signs_in_view(1.6, 0.6, -np.pi / 2, R, t)) == 0
    # the head panned by 180° sees them again
    R2, t2 = camera_in_base(np.pi, 0.0, head)
    assert len(v._signs_in_view(1.6, 0.6, -np.pi / 2, R2, t2)) == len(ahead)


def test_a_lost_robot_loses_its_marker_and_ellipse_and_gets_them_back(scene):
    v, bus = scene
    bus.publish_pose(make_pose("r1", stamp=1.0, x=1.0))
    bus.publish_pose(make_pose("r10", stamp=1.0, x=2.0))

    def wait(cond):
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not cond():
            time.sleep(0.02)
        return cond()

    assert wait(lambda: "/robots/r1" in v.nodes and "/robots/r10" in v.nodes)
    bus.mark_lost("r1", 1.5, "no pose")
    assert wait(lambda: "/robots/r1" not in v.nodes and "/ellipses/r1" not in v.nodes)
    assert "/robots/r10" in v.nodes and "/ellipses/r10" in v.nodes   # another robot whose name starts alike stays
    bus.publish_pose(make_pose("r1", stamp=2.0, x=1.2))
    assert wait(lambda: "/robots/r1" in v.nodes and v.nodes["/robots/r1"].position[0] == pytest.approx(1.2))
