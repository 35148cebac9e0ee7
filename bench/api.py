"""GET /api/robots/{id}/pose under load: p50/p99 latency and requests/s with 20 WebSocket clients
connected and two robots publishing at 50 Hz, against a minimal FastAPI endpoint returning a
constant pose in the same run (same uvicorn, same loopback, same client).

Servers and the WebSocket clients run in their own processes so the measuring client does not
share their interpreter lock. Prints figures and ratios; asserts nothing.

    .venv/bin/python bench/api.py [--requests 1500] [--seconds 4] [--concurrency 16]
"""
from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

POSE = {"robot": "r1", "stamp": 0.0, "frame": "map", "x": 1.0, "y": 2.0, "yaw": 0.3,
        "cov": [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.004], "mode": "tracking", "sources": ["odometry"]}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_tableside(port: int, db_dir: str, ready) -> None:
    import uvicorn

    from backend.app import create_app
    from backend.settings import Settings

    app = create_app(Settings(db_path=Path(db_dir) / "bench.db", sim=False, viz_enabled=False, seed_demo=False))
    runtime = app.state.runtime

    def publisher():   # two robots at 50 Hz, about what the pipelines publish (a 62.5 Hz schedule)
        while runtime.db is None:
            time.sleep(0.01)
        t0 = time.time()
        while True:
            t = time.time() - t0
            for name in ("r1", "r2"):
                runtime.bus.publish_pose({**POSE, "robot": name, "stamp": t, "x": 1.0 + 0.1 * t})
            time.sleep(0.02)

    threading.Thread(target=publisher, daemon=True).start()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    ready.set()
    server.run()


def serve_peer(port: int, ready) -> None:
    import uvicorn
    from fastapi import FastAPI

    app = FastAPI()

    @app.get("/pose")
    def pose() -> dict:
        return POSE

    ready.set()
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning")


def websocket_clients(port: int, n: int, counts) -> None:
    import websockets

    async def one(i: int) -> None:
        async with websockets.connect(f"ws://127.0.0.1:{port}/api/ws") as ws:
            async for _ in ws:
                counts[i] += 1

    async def main() -> None:
        await asyncio.gather(*(one(i) for i in range(n)), return_exceptions=True)

    asyncio.run(main())


def _wait_http(url: str, timeout: float = 30.0) -> None:
    import httpx

    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if httpx.get(url, timeout=1.0).status_code < 500:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise SystemExit(f"server at {url} did not come up")


def measure(url: str, requests: int, seconds: float, concurrency: int) -> dict:
    import httpx

    with httpx.Client(timeout=5.0) as c:
        for _ in range(100):
            c.get(url).raise_for_status()
        lat = []
        for _ in range(requests):
            t = time.perf_counter()
            r = c.get(url)
            lat.append(time.perf_counter() - t)
            r.raise_for_status()
    lat.sort()

    async def load() -> int:
        done = 0
        stop = time.perf_counter() + seconds
        async with httpx.AsyncClient(timeout=5.0, limits=httpx.Limits(max_connections=concurrency)) as ac:
            async def worker():
                nonlocal done
                while time.perf_counter() < stop:
                    (await ac.get(url)).raise_for_status()
                    done += 1
            await asyncio.gather(*(worker() for _ in range(concurrency)))
        return done

    n = asyncio.run(load())
    return {"p50_ms": 1000 * statistics.median(lat), "p99_ms": 1000 * lat[int(0.99 * (len(lat) - 1))],
            "rps": n / seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=1500)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--concurrency", type=int, default=16)
    ap.add_argument("--ws-clients", type=int, default=20)
    args = ap.parse_args()

    ctx = mp.get_context("spawn")
    ours_port, peer_port = _free_port(), _free_port()
    procs = []
    with tempfile.TemporaryDirectory() as tmp:
        try:
            r1, r2 = ctx.Event(), ctx.Event()
            procs.append(ctx.Process(target=serve_tableside, args=(ours_port, tmp, r1), daemon=True))
            procs.append(ctx.Process(target=serve_peer, args=(peer_port, r2), daemon=True))
            for p in procs:
                p.start()
            _wait_http(f"http://127.0.0.1:{ours_port}/api/robots/r1/pose")
            _wait_http(f"http://127.0.0.1:{peer_port}/pose")
            quiet = measure(f"http://127.0.0.1:{ours_port}/api/robots/r1/pose", args.requests, args.seconds,
                            args.concurrency)
            counts = ctx.Array("l", args.ws_clients)
            ws = ctx.Process(target=websocket_clients, args=(ours_port, args.ws_clients, counts), daemon=True)
            ws.start()
            procs.append(ws)
            time.sleep(1.5)
            before = sum(counts)
            ours = measure(f"http://127.0.0.1:{ours_port}/api/robots/r1/pose", args.requests, args.seconds,
                           args.concurrency)
            ws_msgs = sum(counts) - before
            live = sum(1 for c in counts if c > 0)
            peer = measure(f"http://127.0.0.1:{peer_port}/pose", args.requests, args.seconds, args.concurrency)
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                p.join(timeout=5)
    print(f"GET /api/robots/r1/pose  (tableside, {live}/{args.ws_clients} WebSocket clients live, "
          f"{ws_msgs} pose messages pushed to them during the run)")
    print(f"  p50 {ours['p50_ms']:.2f} ms   p99 {ours['p99_ms']:.2f} ms   {ours['rps']:.0f} req/s "
          f"({args.concurrency} concurrent)")
    print("GET /api/robots/r1/pose  (tableside, same server before the WebSocket clients connected)")
    print(f"  p50 {quiet['p50_ms']:.2f} ms   p99 {quiet['p99_ms']:.2f} ms   {quiet['rps']:.0f} req/s")
    print("GET /pose  (peer: minimal FastAPI endpoint returning a constant, no WebSocket load)")
    print(f"  p50 {peer['p50_ms']:.2f} ms   p99 {peer['p99_ms']:.2f} ms   {peer['rps']:.0f} req/s")
    print(f"ratio tableside/peer: p50 x{ours['p50_ms'] / peer['p50_ms']:.2f}, p99 x{ours['p99_ms'] / peer['p99_ms']:.2f}, "
          f"throughput x{ours['rps'] / peer['rps']:.2f}")
    print(f"ratio tableside without WebSocket clients/peer: p50 x{quiet['p50_ms'] / peer['p50_ms']:.2f}, "
          f"throughput x{quiet['rps'] / peer['rps']:.2f}")
    print(json.dumps({"tableside": ours, "tableside_no_ws": quiet, "peer": peer, "ws_clients_live": live, "ws_messages": ws_msgs}))


if __name__ == "__main__":
    main()
