"""WebSocket /api/ws: poses (the latest per robot), map and device events, paced for each client.

Messages: a pose message is DESIGN.md's pose itself with `"type": "pose"` added
(`{"type", "robot", "stamp", "frame", "x", "y", "yaw", "cov", "mode", "sources"}`), so a client
written to DESIGN.md reads `msg["x"]`; the same socket carries `{"type": "map", "version"}` and
`{"type": "device", "robot", "device", "status", "message"}` unless it asks `?events=0` (poses
only). Two things keep a slow client's poses recent whatever buffers lie between
the server and its reader (the kernel's on both sides, the client library's queue, a proxy):

- flow control: after each batch the server asks the client to confirm it has read that far and sends
  nothing more until it has. The confirmation is a protocol ping/pong when the server offers the ping
  extension (backend/api/ws_ping.py; browsers and libraries answer pings by themselves), or, with
  `?sync=1` on any server, an app-level `{"type": "sync", "seq": n}` the client sends back unchanged.
  Meanwhile the bus keeps only the newest pose per robot for it, so what it reads next is current:
  at most one batch of old poses ever sits in buffers the server cannot see;
- a rate cap: at most `rate` batches per second (so per robot), `Settings.ws_rate_hz` by default
  (20 Hz; a dashboard does not need the pipelines' 62.5 Hz), `?rate=` between WS_MIN_RATE_HZ and
  `Settings.ws_max_rate_hz`.
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse

from backend.api.deps import websocket_allowed

log = logging.getLogger(__name__)
router = APIRouter(tags=["stream"])
WS_MIN_RATE_HZ = 0.5
# The ASGI extension by which a server lets the app ping (backend/api/ws_ping.py offers it on uvicorn).
PING_EXTENSION = "tableside.websocket.ping"
_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"0", "false", "no", "off", ""}
_warned_no_ping = False


class StreamRegistry:
    """The open /api/ws connections, how each is paced and how long each has waited for its client to
    confirm (for /api/health: a client stuck on a poor link shows here, and only there)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()        # /api/health reads it from a worker thread
        self._open: dict[int, dict] = {}
        self._ids = iter(range(1, 2 ** 62))

    def open(self, flow: str, rate_hz: float) -> int:
        with self._lock:
            key = next(self._ids)
            self._open[key] = {"flow": flow, "rate_hz": rate_hz, "batches": 0, "waiting_since": None}
        return key

    def sent(self, key: int) -> None:
        with self._lock:
            self._open[key]["batches"] += 1

    def waiting(self, key: int) -> None:
        """The rate cap would send now; the client has not confirmed the last batch yet."""
        with self._lock:
            self._open[key]["waiting_since"] = time.monotonic()

    def confirmed(self, key: int) -> None:
        with self._lock:
            self._open[key]["waiting_since"] = None

    def close(self, key: int) -> None:
        with self._lock:
            self._open.pop(key, None)

    def snapshot(self, slow_after_s: float = 1.0) -> dict:
        now = time.monotonic()
        with self._lock:
            entries = list(self._open.values())
        waits = [now - e["waiting_since"] for e in entries if e["waiting_since"] is not None]
        by_flow: dict[str, int] = {}
        for e in entries:
            by_flow[e["flow"]] = by_flow.get(e["flow"], 0) + 1
        return {"clients": len(entries), "by_flow": by_flow,
                "waiting_over_1s": sum(1 for w in waits if w > slow_after_s),
                "longest_wait_s": round(max(waits), 3) if waits else 0.0}


def registry_of(app) -> StreamRegistry:
    """The app's registry (create_app makes it; an app assembled without it gets one on first use)."""
    registry = getattr(app.state, "ws_streams", None)
    if registry is None:
        registry = app.state.ws_streams = StreamRegistry()
    return registry


class StreamRequestError(ValueError):
    """A query parameter of /api/ws the stream cannot honour (the client's mistake)."""


def stream_options(query: dict, default_rate_hz: float, max_rate_hz: float) -> tuple[float, bool]:
    """(rate in Hz, app-level sync) from the connection's query string."""
    raw = query.get("rate")
    rate = default_rate_hz
    if raw is not None:
        try:
            rate = float(raw)
        except ValueError:
            raise StreamRequestError(f"rate must be a number of batches per second, e.g. rate=10; got {raw!r}") from None
        if not (math.isfinite(rate) and WS_MIN_RATE_HZ <= rate <= max_rate_hz):
            raise StreamRequestError(f"rate must be between {WS_MIN_RATE_HZ:g} and {max_rate_hz:g} Hz; got {raw}")
    sync = str(query.get("sync", "")).strip().lower()
    if sync not in _TRUE | _FALSE:
        raise StreamRequestError(f"sync must be 1 or 0; got {query.get('sync')!r}")
    return rate, sync in _TRUE


def stream_events(query: dict) -> bool:
    """Whether the client wants map and device messages besides poses (`?events=0`: poses only)."""
    raw = str(query.get("events", "1")).strip().lower()
    if raw not in _TRUE | _FALSE:
        raise StreamRequestError(f"events must be 1 or 0; got {query.get('events')!r}")
    return raw in _TRUE


class _PongFlow:
    """Confirmation by protocol ping: the pong comes once the client has parsed everything before it."""
    mode = "ping"

    def __init__(self, ping):
        self._ping = ping

    async def confirm(self) -> None:
        await self._ping()

    def received(self, text: str) -> None:
        pass


class _SyncFlow:
    """Confirmation by the client sending back `{"type": "sync", "seq": n}` (works on any ASGI server)."""
    mode = "sync"

    def __init__(self, ws: WebSocket):
        self._ws = ws
        self._seq = 0
        self._waiter: asyncio.Future | None = None

    async def confirm(self) -> None:
        self._seq += 1
        self._waiter = asyncio.get_running_loop().create_future()
        await self._ws.send_text(json.dumps({"type": "sync", "seq": self._seq}, separators=(",", ":")))
        await self._waiter

    def received(self, text: str) -> None:
        try:
            msg = json.loads(text)
        except ValueError:
            return
        if (isinstance(msg, dict) and msg.get("type") == "sync" and msg.get("seq") == self._seq
                and self._waiter is not None and not self._waiter.done()):
            self._waiter.set_result(None)


class _RateOnly:
    """No confirmation available (or flow control switched off): the rate cap alone paces the client."""
    mode = "rate"

    async def confirm(self) -> None:
        pass

    def received(self, text: str) -> None:
        pass


def _flow_for(ws: WebSocket, sync: bool, enabled: bool):
    global _warned_no_ping
    if not enabled:
        return _RateOnly()
    if sync:
        return _SyncFlow(ws)
    ext = (ws.scope.get("extensions") or {}).get(PING_EXTENSION) or {}
    if callable(ext.get("ping")):
        return _PongFlow(ext["ping"])
    if not _warned_no_ping:
        _warned_no_ping = True
        log.warning("this server offers no WebSocket ping (%s; `tableside serve` does): a slow client is paced "
                    "by the rate cap alone unless it asks for ?sync=1", PING_EXTENSION)
    return _RateOnly()


async def _refuse(ws: WebSocket, message: str) -> None:
    """A JSON 422 before the handshake where the server can send one, else a policy-violation close."""
    if "websocket.http.response" in (ws.scope.get("extensions") or {}):
        await ws.send_denial_response(JSONResponse({"detail": message}, status_code=422))
    else:
        await ws.close(code=1008, reason=message[:120])


@router.websocket("/ws")
async def stream(ws: WebSocket) -> None:
    if not websocket_allowed(ws):
        await ws.close(code=1008, reason="log in first")
        return
    settings = ws.app.state.settings
    try:
        rate, sync = stream_options(dict(ws.query_params), settings.ws_rate_hz, settings.ws_max_rate_hz)
        events = stream_events(dict(ws.query_params))
    except StreamRequestError as exc:
        await _refuse(ws, str(exc))
        return
    await ws.accept()
    flow = _flow_for(ws, sync, settings.ws_flow_control)
    registry = registry_of(ws.app)
    key = registry.open(flow.mode, rate)
    sub = ws.app.state.runtime.bus.subscribe(events=events)
    # Reading is how a disconnect (and a sync echo) is noticed while the sender waits.
    tasks = {asyncio.ensure_future(_read_incoming(ws, flow)),
             asyncio.ensure_future(_send_paced(ws, sub, rate, flow, registry, key))}
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            exc = None if task.cancelled() else task.exception()
            if exc is not None and not isinstance(exc, (WebSocketDisconnect, ConnectionError, RuntimeError, OSError)):
                log.debug("websocket closed: %r", exc)   # e.g. the server library's own "connection closed"
    finally:
        # No await here: the server may cancel this handler right after the disconnect it reported.
        for task in tasks:
            task.cancel()
        sub.close()
        registry.close(key)


async def _send_paced(ws: WebSocket, sub, rate_hz: float, flow, registry: StreamRegistry, key: int) -> None:
    loop = asyncio.get_running_loop()
    period = 1.0 / rate_hz
    due = loop.time()
    while True:
        batch = await sub.next_batch(text=True)     # events first, then the newest pose of each robot
        for text in batch:
            await ws.send_text(text)
        # Batches start at least a period apart (a late one does not earn a burst after it).
        due = max(due + period, loop.time())
        registry.sent(key)
        confirmed = asyncio.ensure_future(flow.confirm())
        try:
            await asyncio.sleep(max(0.0, due - loop.time()))
            if not confirmed.done():
                registry.waiting(key)
            await confirmed              # the pong's round trip overlaps the rate cap's wait
        finally:
            if confirmed.done() and not confirmed.cancelled():
                confirmed.exception()    # retrieved: a lost connection is the reader's to report
            confirmed.cancel()
        registry.confirmed(key)


async def _read_incoming(ws: WebSocket, flow) -> None:
    while True:
        message = await ws.receive()
        if message["type"] == "websocket.disconnect":
            return
        if message.get("text"):
            flow.received(message["text"])
