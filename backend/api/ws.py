"""WebSocket /api/ws: poses (latest per robot, coalesced for a slow client), map and device events."""
from __future__ import annotations

import asyncio
import logging

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from backend.api.deps import websocket_allowed

log = logging.getLogger(__name__)
router = APIRouter(tags=["stream"])


@router.websocket("/ws")
async def stream(ws: WebSocket) -> None:
    if not websocket_allowed(ws):
        await ws.close(code=1008, reason="log in first")
        return
    await ws.accept()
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
