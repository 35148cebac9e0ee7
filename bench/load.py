"""Load on loopback, bounded in time: 50 WebSocket clients (one of them deliberately slow) and
200 pose queries per second for `--seconds` (default 60), against Tableside and, in the same run
with the same load, a named peer: a minimal FastAPI app (same uvicorn) whose REST endpoint returns
a constant pose and whose WebSocket broadcasts the same poses without Tableside's bus.

Figures (printed, nothing asserted):
- REST: p50/p99/max latency of GET /api/robots/{id}/pose at an open-loop 200 req/s over 32 keep-alive
  connections (latency counts from the scheduled send time, so a stalled server cannot hide behind a
  slowed client), achieved rate, errors (a non-200 or another robot's pose);
- WebSocket: pose age at receipt (p50/p99, receive time - publish stamp) for the 49 normal clients,
  poses per second per robot they got and the shortfall against what the server offers (Tableside: its
  per-client rate cap, 20 Hz unless `--ws-rate`; the peer: every pose, 62.5 Hz), sequence gaps; and
  for the slow client (it reads one message every `--slow-interval` s) what it got and how old;
- server CPU over the phase, the load average when it began (the machine may be shared), server RSS
  at the start and the end of the phase and its maximum (memory growth);
- the ratio of each figure against the peer.

Two robots publish at 62.5 Hz each, the pipelines' schedule, from a thread inside the server process
(the publisher stands in for the pipelines so the load is the same in both phases; `--sim` runs
Tableside with the simulated restaurant instead, and then reports what the real fleet publishes).
The servers run in their own processes, so the load generator does not share their interpreter lock.

    .venv/bin/python bench/load.py [--seconds 60] [--clients 50] [--rate 200] [--slow-interval 0.5]
                                   [--ws-rate HZ] [--sim]
"""
from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fastapi import FastAPI, WebSocket, WebSocketDisconnect  # noqa: E402  (the peer's annotations resolve here)

PUBLISH_HZ = 62.5
ROBOTS = ("r1", "r2")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pose(robot: str, seq: int, t: float) -> dict:
    return {"robot": robot, "stamp": t, "frame": "map", "x": 5.0 + 0.5 * (seq % 100) / 100, "y": 4.0, "yaw": 0.1,
            "cov": [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-3], "mode": "TRACKING", "sources": ["gyro", "odometry"],
            "seq": seq}


def _publisher(publish, stop: threading.Event) -> None:
    """Both robots on the pipelines' fixed 16 ms schedule; `seq` lets clients count what they missed."""
    period, seq = 1.0 / PUBLISH_HZ, 0
    next_t = time.monotonic()
    while not stop.is_set():
        now = time.time()
        for robot in ROBOTS:
            publish(_pose(robot, seq, now))
        seq += 1
        next_t += period
        stop.wait(max(0.0, next_t - time.monotonic()))


def serve_tableside(port: int, db_dir: str, sim: bool, ready) -> None:
    import uvicorn

    from backend.api.ws_ping import uvicorn_config
    from backend.app import create_app
    from backend.settings import Settings

    settings = Settings(db_path=Path(db_dir) / "load.db", sim=sim, viz_enabled=False, seed_demo=True,
                        sim_robots=len(ROBOTS))
    app = create_app(settings)
    runtime = app.state.runtime
    stop = threading.Event()

    if not sim:
        def start_publisher():
            while runtime.db is None:      # the lifespan has not run yet
                time.sleep(0.01)
            _publisher(runtime.bus.publish_pose, stop)
        threading.Thread(target=start_publisher, daemon=True).start()
    # As `tableside serve` runs it: the WebSocket protocol that offers /api/ws its pings (flow control).
    config = uvicorn_config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    threading.Thread(target=lambda: (time.sleep(0.5), ready.set()), daemon=True).start()
    server.run()
    stop.set()


def serve_peer(port: int, ready) -> None:
    """The named peer: minimal FastAPI, a constant pose over REST, a plain asyncio broadcast over WebSocket."""
    import uvicorn

    app = FastAPI()
    constant = {robot: _pose(robot, 0, 0.0) for robot in ROBOTS}
    latest: dict[str, str] = {}
    clients: set[asyncio.Queue] = set()
    loop_box: dict = {}

    @app.get("/api/robots/{robot_id}/pose")
    def pose(robot_id: str) -> dict:
        return constant[robot_id]

    @app.websocket("/api/ws")
    async def ws(websocket: WebSocket) -> None:
        await websocket.accept()
        q: asyncio.Queue = asyncio.Queue(maxsize=256)   # newest kept: the peer drops when a client is slow
        clients.add(q)
        try:
            while True:
                await websocket.send_text(await q.get())
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            clients.discard(q)

    def offer(pose: dict) -> None:
        text = json.dumps({"type": "pose", **pose})
        latest[pose["robot"]] = text

        def put():
            for q in list(clients):
                if q.full():
                    q.get_nowait()
                q.put_nowait(text)
        loop = loop_box.get("loop")
        if loop is not None:
            loop.call_soon_threadsafe(put)

    @app.on_event("startup")
    async def startup() -> None:
        loop_box["loop"] = asyncio.get_running_loop()
        stop = threading.Event()
        threading.Thread(target=_publisher, args=(offer, stop), daemon=True).start()

    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    threading.Thread(target=lambda: (time.sleep(0.5), ready.set()), daemon=True).start()
    server.run()


def cpu_s(pid: int) -> float:
    """User + system CPU seconds the process has used."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))]


async def _ws_client(url: str, stop: asyncio.Event, slow: float, out: dict) -> None:
    import websockets

    ages, last_seq = [], {}
    out.update(ages=ages, gaps=0, received=0)   # filled as messages arrive, so a cancelled client still counts
    try:
        async with websockets.connect(url, max_queue=1, open_timeout=30) as ws:
            out["connected"] = True
            while not stop.is_set():
                try:
                    text = await asyncio.wait_for(ws.recv(), timeout=1.0)
                except asyncio.TimeoutError:
                    continue
                now = time.time()
                msg = json.loads(text)
                if msg.get("type") != "pose":
                    continue
                pose = msg
                out["received"] += 1
                ages.append(now - pose["stamp"])
                seq, robot = pose.get("seq"), pose["robot"]
                if seq is not None:
                    if robot in last_seq and seq > last_seq[robot] + 1:
                        out["gaps"] += seq - last_seq[robot] - 1
                    last_seq[robot] = seq
                if slow:
                    await asyncio.sleep(slow)
    except asyncio.CancelledError:
        raise
    except Exception as exc:  # noqa: BLE001 — a failed client is a figure, not a crash of the bench
        out["error"] = repr(exc)


class _KeepAliveConnection:
    """One HTTP/1.1 keep-alive connection speaking just enough of the protocol for GET + Content-Length.

    The load generator's own cost must stay far below the servers': httpx's AsyncClient spent ~6 ms of CPU
    per request here (42 % of a core for 68 req/s while the server used 6 %), so the figure it produced
    was the generator's. This costs a few tens of microseconds per request."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def get(self, path: str, timeout: float) -> tuple[int, bytes]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.wait_for(asyncio.open_connection(self.host, self.port), timeout)
        try:
            self.writer.write(f"GET {path} HTTP/1.1\r\nHost: {self.host}\r\n\r\n".encode())
            head = await asyncio.wait_for(self.reader.readuntil(b"\r\n\r\n"), timeout)
            lines = head.decode("latin-1").split("\r\n")
            status = int(lines[0].split()[1])
            length, close = 0, False
            for line in lines[1:]:
                name, _, value = line.partition(":")
                name = name.strip().lower()
                if name == "content-length":
                    length = int(value)
                elif name == "connection" and value.strip().lower() == "close":
                    close = True
            body = await asyncio.wait_for(self.reader.readexactly(length), timeout) if length else b""
        except BaseException:
            self.close()
            raise
        if close:
            self.close()
        return status, body

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


async def _rest_load(base: str, rate: float, stop: asyncio.Event, out: dict, connections: int = 32) -> None:
    """Open loop: a request is due every 1/rate s whatever the server does; a free keep-alive connection
    takes it (they queue when all are busy), and its latency counts from when it was due."""
    from urllib.parse import urlsplit

    url = urlsplit(base)
    latencies, errors = [], 0
    period = 1.0 / rate
    due: asyncio.Queue = asyncio.Queue()

    async def worker() -> None:
        nonlocal errors
        conn = _KeepAliveConnection(url.hostname, url.port)
        try:
            while True:
                scheduled, robot = await due.get()
                try:
                    status, body = await conn.get(f"/api/robots/{robot}/pose", timeout=10)
                    if status != 200 or json.loads(body).get("robot") != robot:
                        errors += 1
                except Exception:  # noqa: BLE001 — a failed request is a figure, not a crash of the bench
                    errors += 1
                latencies.append(time.monotonic() - scheduled)
                due.task_done()
        finally:
            conn.close()

    workers = [asyncio.ensure_future(worker()) for _ in range(connections)]
    start = time.monotonic()
    i = 0
    while not stop.is_set():
        scheduled = start + i * period
        delay = scheduled - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        due.put_nowait((scheduled, ROBOTS[i % len(ROBOTS)]))
        i += 1
    try:
        await asyncio.wait_for(due.join(), timeout=10)
    except asyncio.TimeoutError:
        pass
    for w in workers:
        w.cancel()
    out.update(latencies=latencies, errors=errors, sent=i)


def _ws_process(ws_url: str, clients: int, slow_interval: float, seconds: float, start_at: float, q) -> None:
    """All WebSocket clients in one process (its own interpreter): stream from connect until the end."""
    async def run():
        stop = asyncio.Event()
        results = [dict() for _ in range(clients)]
        tasks = [asyncio.ensure_future(_ws_client(ws_url, stop, slow_interval if k == 0 else 0.0, results[k]))
                 for k in range(clients)]
        await asyncio.sleep(max(0.0, start_at + seconds - time.time()))
        stop.set()
        late = time.time() - (start_at + seconds)
        done, _ = await asyncio.wait(tasks, timeout=5)
        print(f"  websocket clients stopped {late:.1f} s late; {len(done)}/{clients} closed within 5 s",
              file=sys.stderr)
        # Hand the figures over and leave: closing 50 connections with a backlog can take minutes and is
        # not what is measured.
        q.put(("ws", [dict(r) for r in results]))
        q.close()
        q.join_thread()
        os._exit(0)
    asyncio.run(run())


def _rest_process(base: str, rate: float, seconds: float, start_at: float, q) -> None:
    async def run():
        await asyncio.sleep(max(0.0, start_at - time.time()))
        stop = asyncio.Event()
        out: dict = {}
        asyncio.get_running_loop().call_later(seconds, stop.set)
        await _rest_load(base, rate, stop, out)
        return out
    q.put(("rest", asyncio.run(run())))


def _phase(base: str, pid: int, seconds: float, clients: int, rate: float, slow_interval: float,
           offered_hz: float, ws_query: str = "") -> dict:
    """One server under the load; `offered_hz` is the pose rate per robot it offers each client."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    warmup = 3.0                          # every client connected and streaming before the REST load begins
    start_at = time.time() + warmup
    ws_url = base.replace("http://", "ws://") + "/api/ws" + ws_query
    procs = [ctx.Process(target=_ws_process, args=(ws_url, clients, slow_interval, seconds, start_at, q)),
             ctx.Process(target=_rest_process, args=(base, rate, seconds, start_at, q))]
    for p in procs:
        p.start()
    time.sleep(max(0.0, start_at - time.time()))
    rss = [rss_kb(pid)]
    cpu0, load0 = cpu_s(pid), os.getloadavg()[0]
    began = time.monotonic()
    while time.monotonic() - began < seconds:
        time.sleep(min(1.0, seconds))
        rss.append(rss_kb(pid))
    cpu = (cpu_s(pid) - cpu0) / (time.monotonic() - began)
    got = {}
    import queue as _queue
    for _ in procs:
        try:
            kind, data = q.get(timeout=seconds + 120)
        except _queue.Empty:      # a generator process that never reported: say so instead of hanging
            break
        got[kind] = data
    missing = {"ws", "rest"} - set(got)
    if missing:
        print(f"  no figures from the {', '.join(sorted(missing))} load process (it did not report in time)",
              file=sys.stderr)
    got.setdefault("ws", [dict() for _ in range(clients)])
    got.setdefault("rest", {"latencies": [], "errors": 0, "sent": 0})
    rss.append(rss_kb(pid))
    for p in procs:
        p.join(5)
        if p.is_alive():
            p.terminate()
    results, rest = got["ws"], got["rest"]
    normal = results[1:]
    ages = [a for r in normal for a in r.get("ages", [])]
    streamed_s = seconds + warmup            # the clients stream from connecting until the end
    received = statistics.mean(r.get("received", 0) for r in normal) if normal else 0.0
    return {
        "rest_p50": pct(rest["latencies"], 0.50), "rest_p99": pct(rest["latencies"], 0.99),
        "rest_max": max(rest["latencies"] or [float("nan")]), "rest_sent": rest["sent"], "rest_errors": rest["errors"],
        "rest_rate": len(rest["latencies"]) / seconds,
        "ws_clients": sum(1 for r in results if r.get("connected")),
        "ws_errors": [r["error"] for r in results if "error" in r],
        "ws_age_p50": pct(ages, 0.50), "ws_age_p99": pct(ages, 0.99),
        "ws_received_per_client": received,
        "ws_rate_per_robot": received / len(ROBOTS) / streamed_s,
        # What the server offers (its rate cap, or every pose) and did not deliver, in per cent.
        "ws_shortfall_pct": max(0.0, 100.0 * (1.0 - received / (offered_hz * len(ROBOTS) * streamed_s))),
        "ws_skipped_per_client": statistics.mean(r.get("gaps", 0) for r in normal) if normal else 0.0,
        "server_cpu_pct": 100.0 * cpu, "load_avg": load0,
        "slow_received": results[0].get("received", 0), "slow_age_p50": pct(results[0].get("ages", []), 0.5),
        "slow_age_max": max(results[0].get("ages", []) or [float("nan")]),
        "rss_start_mb": rss[0] / 1024, "rss_end_mb": rss[-1] / 1024, "rss_max_mb": max(rss) / 1024,
    }


def _run_server(target, args) -> tuple[mp.Process, str]:
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    port = _free_port()
    proc = ctx.Process(target=target, args=(port, *args, ready), daemon=True)
    proc.start()
    base = f"http://127.0.0.1:{port}"
    import httpx

    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        try:
            if httpx.get(base + "/api/robots/r1/pose", timeout=2).status_code in (200, 404, 503):
                break
        except httpx.HTTPError:
            time.sleep(0.2)
    else:
        proc.kill()
        raise SystemExit(f"{target.__name__} did not come up")
    if target is serve_tableside:        # wait for the first poses (the fleet may take a while with --sim)
        while time.monotonic() < deadline:
            if httpx.get(base + "/api/robots/r1/pose", timeout=2).status_code == 200:
                break
            time.sleep(0.2)
    return proc, base


def _stop(proc: mp.Process) -> None:
    proc.terminate()
    proc.join(10)
    if proc.is_alive():
        proc.kill()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each phase (default 60)")
    ap.add_argument("--clients", type=int, default=50, help="WebSocket clients, one of them slow (default 50)")
    ap.add_argument("--rate", type=float, default=200.0, help="pose queries per second (default 200)")
    ap.add_argument("--slow-interval", type=float, default=0.5, help="the slow client reads one message per this")
    ap.add_argument("--ws-rate", type=float, default=None,
                    help="the Tableside clients ask for this rate (?rate=); default: the server's cap")
    ap.add_argument("--sim", action="store_true", help="Tableside with the simulated restaurant as the publisher")
    args = ap.parse_args(argv)

    from backend.settings import Settings

    default_cap = Settings().ws_rate_hz
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, target, extra in (("tableside", serve_tableside, (tmp, args.sim)), ("peer", serve_peer, ())):
            proc, base = _run_server(target, extra)
            try:
                offered = min(PUBLISH_HZ, args.ws_rate or default_cap) if name == "tableside" else PUBLISH_HZ
                query = f"?rate={args.ws_rate:g}" if (args.ws_rate and name == "tableside") else ""
                rows[name] = _phase(base, proc.pid, args.seconds, args.clients, args.rate, args.slow_interval,
                                    offered, query)
            finally:
                _stop(proc)

    t, p = rows["tableside"], rows["peer"]
    print(f"load: {args.clients} WebSocket clients (1 slow, reads every {args.slow_interval}s), "
          f"{args.rate:.0f} pose queries/s, {args.seconds:.0f} s per phase, {len(ROBOTS)} robots at {PUBLISH_HZ} Hz"
          f"{' (simulated fleet)' if args.sim else ''}")
    print("peer: minimal FastAPI (constant pose over REST, plain asyncio broadcast over WebSocket), same uvicorn")
    fmt = "{:<34}{:>14}{:>14}{:>10}"
    print(fmt.format("figure", "tableside", "peer", "ratio"))

    def row(label, key, scale=1.0, unit=""):
        a, b = t[key] * scale, p[key] * scale
        ratio = a / b if b else float("nan")
        print(fmt.format(label, f"{a:.2f}{unit}", f"{b:.2f}{unit}", f"{ratio:.2f}"))

    row("REST p50 latency", "rest_p50", 1000, " ms")
    row("REST p99 latency", "rest_p99", 1000, " ms")
    row("REST max latency", "rest_max", 1000, " ms")
    row("REST achieved rate", "rest_rate", 1, "/s")
    row("REST errors", "rest_errors")
    row("WS clients connected", "ws_clients")
    row("WS pose age p50 (normal)", "ws_age_p50", 1000, " ms")
    row("WS pose age p99 (normal)", "ws_age_p99", 1000, " ms")
    row("WS poses received / client", "ws_received_per_client")
    row("WS poses / s per robot (normal)", "ws_rate_per_robot", 1, " Hz")
    row("WS shortfall vs offered rate", "ws_shortfall_pct", 1, " %")
    row("WS poses skipped / client (seq)", "ws_skipped_per_client")
    row("slow client: poses received", "slow_received")
    row("slow client: pose age p50", "slow_age_p50", 1000, " ms")
    row("slow client: pose age max", "slow_age_max", 1000, " ms")
    row("server CPU (one core = 100)", "server_cpu_pct", 1, " %")
    row("load average at the start", "load_avg")
    row("server RSS start", "rss_start_mb", 1, " MB")
    row("server RSS end", "rss_end_mb", 1, " MB")
    row("server RSS max", "rss_max_mb", 1, " MB")
    growth_t = t["rss_end_mb"] - t["rss_start_mb"]
    growth_p = p["rss_end_mb"] - p["rss_start_mb"]
    print(f"memory growth over the phase: tableside {growth_t:+.1f} MB, peer {growth_p:+.1f} MB")
    for name, r in rows.items():
        if r["ws_errors"]:
            print(f"{name}: {len(r['ws_errors'])} WebSocket clients failed, e.g. {r['ws_errors'][0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
