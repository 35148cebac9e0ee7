"""WebSocket /api/ws: poses (latest per robot, coalesced for a slow client), map and device events."""
from __future__ import annotations

import asyncio
import logging
import socket

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from backend.api.deps import websocket_allowed

log = logging.getLogger(__name__)
router = APIRouter(tags=["stream"])
# What may be in flight to one client, below the bus's coalescing: the kernel's send buffer (Linux doubles
# the figure) and asyncio's write buffer. Without this the kernel autotunes to megabytes and a slow client's
# poses arrive many seconds old; with it, a send waits while the client is slow and `sub` keeps the newest.
WS_SNDBUF_BYTES = 8192
WS_WRITE_HIGH_WATER = 4096


def _transport_of(send, depth: int = 0):
    """The asyncio transport behind an ASGI `send`: uvicorn's protocol method, possibly wrapped by
    middleware closures (followed through their closure cells, a few levels deep)."""
    proto = getattr(send, "__self__", None)
    if proto is not None and hasattr(proto, "transport"):
        return proto.transport
    if depth < 6:
        for cell in getattr(send, "__closure__", None) or ():
            try:
                inner = cell.cell_contents
            except ValueError:
                continue
            if callable(inner):
                found = _transport_of(inner, depth + 1)
                if found is not None:
                    return found
    return None


def _bound_in_flight(ws: WebSocket) -> bool:
    """Shrink this connection's send buffers (uvicorn's protocol object holds the asyncio transport)."""
    transport = _transport_of(ws._send)   # noqa: SLF001
    if transport is None:
        return False
    try:
        transport.set_write_buffer_limits(high=WS_WRITE_HIGH_WATER)
        sock = transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, WS_SNDBUF_BYTES)
    except (OSError, AttributeError, NotImplementedError) as exc:
        log.debug("could not bound the websocket's send buffer: %r", exc)
        return False
    return True


@router.websocket("/ws")
async def stream(ws: WebSocket) -> None:
    if not websocket_allowed(ws):
        await ws.close(code=1008, reason="log in first")
        return
    await ws.accept()
    if not _bound_in_flight(ws):
        log.warning("websocket send buffers not bounded (server without an asyncio transport): a slow client "
                    "may see old poses")
    bus = ws.app.state.runtime.bus
    sub = bus.subscribe()
    # Anything the client sends is ignored; reading it is how a disconnect is noticed promptly.
    reader = asyncio.ensure_future(_drain_incoming(ws))
    try:
        while True:
            batch = asyncio.ensure_future(sub.next_batch(text=True))
            done, _ = await asyncio.wait({batch, reader}, return_when=asyncio.FIRST_COMPLETED)
            if reader in done:
                batch.cancel()
                break
            for text in batch.result():
                # Sending awaits the client: while it is slow, newer poses replace older ones in `sub`.
                await ws.send_text(text)
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass   # the client went away mid-send
    except Exception as exc:  # e.g. the server's websocket library's own "connection closed"
        log.debug("websocket closed: %r", exc)
    finally:
        reader.cancel()
        sub.close()


async def _drain_incoming(ws: WebSocket) -> None:
    try:
        while True:
            await ws.receive_text()
    except (WebSocketDisconnect, RuntimeError):
        return
