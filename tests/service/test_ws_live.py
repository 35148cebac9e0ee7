"""The WebSocket over a real socket (uvicorn on loopback): a client that stops reading gets the
latest pose when it resumes, and what the server holds for it stays bounded meanwhile."""
from __future__ import annotations

import json
import socket
import threading
import time

import pytest
import uvicorn

from backend.app import create_app
from backend.settings import Settings
from service_support import make_pose


@pytest.fixture
def live_server(tmp_path):
    app = create_app(Settings(db_path=tmp_path / "live.db", sim=False, viz_enabled=False, seed_demo=False))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.time() + 10
    while not server.started and time.time() < deadline:
        time.sleep(0.02)
    assert server.started
    yield app, port
    server.should_exit = True
    thread.join(timeout=10)


def test_slow_client_is_coalesced_not_queued(live_server):
    from websockets.sync.client import connect

    app, port = live_server
    bus = app.state.runtime.bus
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # a client on a poor link
    with connect(f"ws://127.0.0.1:{port}/api/ws", sock=sock, max_size=2 ** 20) as ws:
        deadline = time.time() + 5
        while bus.subscriber_count < 2 and time.time() < deadline:   # the recorder + this client
            time.sleep(0.01)
        subs = [s for s in bus._subs if s is not app.state.runtime.recorder._sub]
        assert len(subs) == 1
        n = 20000
        for i in range(n):              # the client reads nothing meanwhile
            bus.publish_pose({**make_pose("r1", stamp=float(i)), "sources": ["odometry"] * 20})
            assert subs[0].pending() <= 1
        time.sleep(0.3)
        received = []
        while True:
            msg = json.loads(ws.recv(timeout=5))
            received.append(msg["data"]["stamp"])
            if msg["data"]["stamp"] == n - 1:
                break
    assert received == sorted(received) and received[-1] == n - 1
    assert len(received) < n / 2 and subs[0].coalesced_poses > n / 2


def test_the_edit_map_example_moves_a_table_and_names_refusals(live_server, tmp_path):
    """examples/edit_map.py against a real server: a move lands; an overlapping move is refused."""
    import importlib.util
    from pathlib import Path

    from backend.store import maps as map_repo
    from backend.store import users as user_repo
    from service_support import room_map

    app, port = live_server
    db = app.state.runtime.db
    with db.write() as conn:
        token = user_repo.add_user(conn, "planner", "editor")
        map_repo.save_version(conn, room_map(), author="t")
    spec = importlib.util.spec_from_file_location(
        "edit_map", Path(__file__).resolve().parents[2] / "examples" / "edit_map.py")
    edit_map = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(edit_map)
    base = f"http://127.0.0.1:{port}"
    moved = edit_map.move_table(base, token, 7, 0.25, 0.0)
    assert moved["x"] == pytest.approx(6.45)
    with pytest.raises(SystemExit, match="overlap"):
        edit_map.move_table(base, token, 7, 1.5, 0.0)     # onto table 8


def test_clients_that_come_and_go_leave_no_subscriptions_behind(live_server):
    from websockets.sync.client import connect

    app, port = live_server
    bus = app.state.runtime.bus
    baseline = bus.subscriber_count
    for i in range(30):
        ws = connect(f"ws://127.0.0.1:{port}/api/ws")
        bus.publish_pose(make_pose("r1", stamp=float(i)))
        if i % 2:
            assert json.loads(ws.recv(timeout=5))["type"] == "pose"
        ws.close()
    deadline = time.time() + 5
    while bus.subscriber_count != baseline and time.time() < deadline:
        time.sleep(0.02)
    assert bus.subscriber_count == baseline



def _server_send_queue(port: int) -> int:
    """Bytes the server's sockets on `port` hold unsent or unacknowledged (ss's Send-Q)."""
    import subprocess
    out = subprocess.run(["ss", "-tnH", "state", "established", f"( sport = :{port} )"],
                         capture_output=True, text=True, timeout=10).stdout
    return sum(int(line.split()[1]) for line in out.splitlines() if line.split())


def test_a_stalled_client_has_little_in_flight_and_then_gets_a_recent_pose(live_server):
    """A client stops reading while big poses stream at 50 Hz (~2.5 MB/s offered): the server's socket
    holds only kilobytes for it (the bus keeps the newest pose instead), and when the client resumes a
    pose published after the resume reaches it within a bounded time. (The client's own buffers are
    its own: a 16 KiB receive buffer and a one-frame queue here.)"""
    import shutil
    from websockets.sync.client import connect

    if shutil.which("ss") is None:
        pytest.skip("ss (iproute2) is needed to read the server's send queue")
    app, port = live_server
    bus = app.state.runtime.bus
    stop = threading.Event()

    def publish():
        while not stop.is_set():
            bus.publish_pose({**make_pose("r1", stamp=time.time()), "sources": ["odometry"] * 5000})
            time.sleep(0.02)

    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
    with connect(f"ws://127.0.0.1:{port}/api/ws", sock=sock, max_size=2 ** 24, max_queue=1) as ws:
        deadline = time.time() + 5
        while bus.subscriber_count < 2 and time.time() < deadline:
            time.sleep(0.01)
        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        try:
            time.sleep(3.0)                   # the client reads nothing: ~150 poses of ~50 kB offered
            in_flight = _server_send_queue(port)
            resumed = time.time()
            while True:
                msg = json.loads(ws.recv(timeout=10))
                if msg.get("type") == "pose" and msg["data"]["stamp"] >= resumed:
                    break
            reached = time.time() - resumed
        finally:
            stop.set()
            publisher.join(timeout=5)
    # Unbounded, the kernel autotunes the send buffer to megabytes: seconds of backlog for this client.
    assert in_flight <= 256 * 1024, in_flight
    assert reached < 3.0, reached
