"""The WebSocket over a real socket (uvicorn on loopback, run as `tableside serve` runs it): a client
that stops reading gets a current pose soon after it resumes, what the server holds for it stays
bounded meanwhile, and the other clients keep their rate."""
from __future__ import annotations

import asyncio
import json
import socket
import threading
import time

import httpx
import pytest
import uvicorn

from backend.api.ws_ping import uvicorn_config
from backend.app import create_app
from backend.settings import Settings
from service_support import make_pose


def _serve(tmp_path, uvicorn_options=None, **overrides):
    app = create_app(Settings(db_path=tmp_path / "live.db", sim=False, viz_enabled=False, seed_demo=False,
                              **overrides))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn_config(app, host="127.0.0.1", port=port, log_level="warning",
                                           **(uvicorn_options or {})))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.time() + 10
    while not server.started and time.time() < deadline:
        time.sleep(0.02)
    assert server.started
    return app, port, server, thread


@pytest.fixture
def live_server_with(tmp_path):
    running = []

    def start(**overrides):
        app, port, server, thread = _serve(tmp_path, **overrides)
        running.append((server, thread))
        return app, port

    yield start
    for server, thread in running:
        server.should_exit = True
        thread.join(timeout=10)


@pytest.fixture
def live_server(live_server_with):
    return live_server_with()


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
            received.append(msg["stamp"])
            if msg["stamp"] == n - 1:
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




ROBOTS = ("r1", "r2")
PUBLISH_HZ = 62.5          # the pipelines' schedule
SLOW_CLIENT_QUEUE = 1      # frames the slow client's library queues before it stops reading its socket
STALE_S = 0.5              # a pose older than this when read is a stale one


class Publisher:
    """Both robots on the pipelines' 16 ms schedule, stamped with the wall clock (so age = now - stamp)."""

    def __init__(self, bus):
        self.bus, self.stop = bus, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        next_t = time.monotonic()
        while not self.stop.is_set():
            now = time.time()
            for robot in ROBOTS:
                self.bus.publish_pose(make_pose(robot, stamp=now))
            next_t += 1.0 / PUBLISH_HZ
            self.stop.wait(max(0.0, next_t - time.monotonic()))

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(timeout=5)


def _stall_scenario(app, port, stall_s=4.0, slow_query="", normal_query=""):
    """A slow client (the ordinary `websockets` asyncio client; its own queue is one frame, so what piles
    up is what the server sent) reads for a moment, stops reading for `stall_s`, then reads again, while
    a normal client on the same server reads all along. Returns what each saw."""
    from websockets.asyncio.client import connect

    base = f"ws://127.0.0.1:{port}/api/ws"

    async def main():
        # close_timeout: leaving with frames unread, the slow client's library cannot read the close reply.
        async with connect(base + slow_query, max_queue=SLOW_CLIENT_QUEUE, close_timeout=0.5) as slow, \
                connect(base + normal_query) as normal:
            normal_seen = []

            async def read_normal():
                while True:
                    msg = json.loads(await normal.recv())
                    if msg["type"] == "pose":
                        normal_seen.append((time.time(), msg["robot"], msg["stamp"]))

            normal_reader = asyncio.ensure_future(read_normal())
            warm_until = time.time() + 0.5
            while time.time() < warm_until:
                await asyncio.wait_for(slow.recv(), timeout=5)
            stalled = time.time()
            await asyncio.sleep(stall_s / 2)           # the slow client reads nothing
            health = await asyncio.to_thread(lambda: httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=5).json())
            await asyncio.sleep(stall_s / 2)
            resumed = time.time()
            stale, fresh_after = 0, None
            while fresh_after is None:
                msg = json.loads(await asyncio.wait_for(slow.recv(), timeout=10))
                if msg["type"] != "pose":
                    continue
                age = time.time() - msg["stamp"]
                if age > STALE_S:
                    stale += 1                         # from before the stall, waiting in some buffer
                else:
                    fresh_after, fresh_age = time.time() - resumed, age
            normal_reader.cancel()
            return {"stale": stale, "fresh_after": fresh_after, "fresh_age": fresh_age,
                    "normal": [e for e in normal_seen if stalled <= e[0] <= resumed], "stalled": stalled,
                    "streams": health["streams"],
                    "resumed": resumed}

    bus = app.state.runtime.bus
    with Publisher(bus):
        return asyncio.run(main())


def test_a_stalled_client_gets_a_current_pose_once_it_reads_again_and_others_keep_their_rate(live_server):
    """Flow control: the server sends a batch, pings, and sends nothing more until the pong. A client that
    stops reading stops ponging, so at most one batch waits in buffers the server cannot see (the client's
    kernel and its library's one-frame queue) and the bus keeps the newest pose meanwhile.
    With flow control off (Settings.ws_flow_control=False, as in the test below) this fails: the 4 s stall
    leaves ~160 rate-capped poses queued in the client's socket, all read before a current one."""
    app, port = live_server
    seen = _stall_scenario(app, port)
    # What the slow client still reads from before the stall: its library's queue (it stops reading its
    # socket once past SLOW_CLIENT_QUEUE frames, after parsing at most one batch and its ping in that read)
    # and the one batch the server sent on that ping's pong. A batch is at most a pose per robot.
    assert seen["stale"] <= SLOW_CLIENT_QUEUE + 2 * len(ROBOTS), seen["stale"]
    assert seen["fresh_after"] < 0.5 and seen["fresh_age"] < 0.5, seen
    # Mid-stall, /api/health shows both clients paced by pings and the slow one waiting for its pong.
    streams = seen["streams"]
    assert streams["clients"] == 2 and streams["by_flow"] == {"ping": 2}, streams
    assert streams["waiting_over_1s"] == 1 and streams["longest_wait_s"] > 1.0, streams
    # The normal client kept the capped rate (20 Hz per robot) through the stall, with no pause.
    span = seen["resumed"] - seen["stalled"]
    cap = app.state.settings.ws_rate_hz
    for robot in ROBOTS:
        times = [t for t, r, _ in seen["normal"] if r == robot]
        assert 0.6 * cap * span <= len(times) <= cap * span + 2, (robot, len(times))
        assert max(b - a for a, b in zip(times, times[1:])) < 0.5
    ages = sorted(t - stamp for t, _, stamp in seen["normal"])
    assert ages[len(ages) // 2] < 0.1, ages[len(ages) // 2]


def test_without_flow_control_the_same_stall_leaves_a_backlog(live_server_with):
    """The control for the test above: the scenario really does pile poses up where the server cannot see
    them, so the bound above is flow control's doing, not the scenario's."""
    app, port = live_server_with(ws_flow_control=False)
    seen = _stall_scenario(app, port, stall_s=2.0)      # half the stall already leaves ~80 (2 s x 20 Hz x 2)
    assert seen["stale"] > 40, seen["stale"]
    assert seen["streams"]["by_flow"] == {"rate": 2} and seen["streams"]["waiting_over_1s"] == 0


def test_rate_query_parameter_paces_one_client_and_bad_values_are_refused(live_server):
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    app, port = live_server
    base = f"ws://127.0.0.1:{port}/api/ws"

    async def count(query, seconds):
        async with connect(base + query) as ws:
            await asyncio.wait_for(ws.recv(), timeout=5)
            t0, n = time.time(), {r: 0 for r in ROBOTS}
            while time.time() - t0 < seconds:
                msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=5))
                if msg["type"] == "pose":
                    n[msg["robot"]] += 1
            return n, time.time() - t0

    async def refused(query):
        try:
            async with connect(base + query):
                return None
        except InvalidStatus as exc:
            return exc.response.status_code, json.loads(exc.response.body)["detail"]

    async def main():
        return await asyncio.gather(count("?rate=5", 2.0), count("?rate=40", 2.0))

    with Publisher(app.state.runtime.bus):
        (slow_n, slow_s), (fast_n, fast_s) = asyncio.run(main())
    for robot in ROBOTS:
        assert 0.6 * 5 * slow_s <= slow_n[robot] <= 5 * slow_s + 2, slow_n
        assert fast_n[robot] >= 2 * (5 * slow_s + 2), fast_n       # a higher cap is honoured
    for query, words in (("?rate=1000", "between 0.5 and 62.5"), ("?rate=0", "between"), ("?rate=nan", "between"),
                         ("?rate=fast", "must be a number"), ("?sync=maybe", "sync must be 1 or 0")):
        status, detail = asyncio.run(refused(query))
        assert status == 422 and words in detail, (query, detail)


def _raw_handshake(port: int) -> socket.socket:
    import base64
    import os

    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(f"GET /api/ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("closed")
        data += chunk
    return data


def _read_frame(sock: socket.socket) -> tuple[int, bytes]:
    """(opcode, payload) of one unmasked server frame (RFC 6455 5.2)."""
    b0, b1 = _recv_exactly(sock, 2)
    length = b1 & 0x7F
    if length == 126:
        length = int.from_bytes(_recv_exactly(sock, 2), "big")
    elif length == 127:
        length = int.from_bytes(_recv_exactly(sock, 8), "big")
    return b0 & 0x0F, _recv_exactly(sock, length)


def _send_pong(sock: socket.socket, payload: bytes) -> None:
    import os

    mask = os.urandom(4)
    sock.sendall(bytes([0x8A, 0x80 | len(payload)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))


def test_a_client_that_answers_only_a_later_ping_still_gets_poses(live_server_with):
    """RFC 6455 5.5.3 lets a client answer only the most recent of several pings. This raw client answers
    uvicorn's keepalive pings (every 0.25 s here) and never the flow-control ones: the keepalive's pong,
    coming after the flow ping, confirms it, so batches keep coming at the keepalive's pace instead of
    stopping after the first."""
    app, port = live_server_with(uvicorn_options={"ws_ping_interval": 0.25, "ws_ping_timeout": 5.0})
    sock = _raw_handshake(port)
    poses, flow_pings, answered = 0, 0, 0
    with Publisher(app.state.runtime.bus):
        end = time.time() + 2.5
        while time.time() < end:
            opcode, payload = _read_frame(sock)
            if opcode == 0x1:
                poses += json.loads(payload)["type"] == "pose"
            elif opcode == 0x9 and len(payload) == 4:        # uvicorn's keepalive: 4 random bytes
                _send_pong(sock, payload)
                answered += 1
            elif opcode == 0x9:
                flow_pings += 1                              # ignored, as the RFC allows
    sock.close()
    assert answered >= 5 and flow_pings >= 5, (answered, flow_pings)
    assert poses >= 2 * 5, poses       # one batch per answered keepalive, not one batch in all
