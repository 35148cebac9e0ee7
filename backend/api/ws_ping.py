"""WebSocket protocol pings for the ASGI app: the one signal of how far a client has READ that every
client gives without code of its own (a browser, the `websockets` library and curl's ws all answer a
ping with a pong, in order, once they have parsed the frames before it).

ASGI has no ping message, so the server offers one as an extension in the connection's scope:

    scope["extensions"]["tableside.websocket.ping"] = {"ping": async () -> float}

`await ping()` sends a ping frame after everything sent so far and returns the round-trip time in
seconds once the pong arrives; it raises ConnectionError if the connection goes first.
`PingingWebSocketProtocol` is uvicorn's own sans-I/O WebSocket protocol offering it (what
`tableside serve` and `uvicorn_config` use; on the command line: `uvicorn ... --ws
backend.api.ws_ping:PingingWebSocketProtocol`). On a server without it, /api/ws falls back to the
app-level `sync` echo (`?sync=1`) or to the rate cap alone (backend/api/ws.py).
"""
from __future__ import annotations

import asyncio
import itertools
from typing import Any

from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from websockets.exceptions import InvalidState

from backend.api.ws import PING_EXTENSION   # noqa: F401  (the extension's name; the app needs no uvicorn)
# Our pings' payloads: a prefix uvicorn's 4-byte random keepalive payloads never have, then a counter.
_PAYLOAD_PREFIX = b"tsfc"


class PingingWebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's WebSocket protocol plus the ping extension (its keepalive pings still run alongside)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._app_pings: dict[bytes, tuple[float, asyncio.Future]] = {}   # payload -> (sent at, waiter)
        self._app_ping_ids = itertools.count()

    def handle_connect(self, event) -> None:
        super().handle_connect(event)
        scope = getattr(self, "scope", None)       # only set when the handshake goes ahead
        if scope is not None:
            scope["extensions"][PING_EXTENSION] = {"ping": self.app_ping}

    async def app_ping(self) -> float:
        if self.close_sent or self.disconnected or self.transport.is_closing():
            raise ConnectionError("the websocket is closed")
        payload = _PAYLOAD_PREFIX + next(self._app_ping_ids).to_bytes(8, "big")
        waiter = self.loop.create_future()
        sent = self.loop.time()
        try:
            self.conn.send_ping(payload)
        except InvalidState:
            raise ConnectionError("the websocket is closing") from None
        self._app_pings[payload] = (sent, waiter)
        self.transport.write(b"".join(self.conn.data_to_send()))
        try:
            await waiter
        finally:
            self._app_pings.pop(payload, None)
        return self.loop.time() - sent

    def handle_pong(self, event) -> None:
        payload = bytes(event.data)
        if payload in self._app_pings:
            answered_up_to = self._app_pings[payload][0]
        else:
            # RFC 6455 5.5.3 lets a peer answer only the latest of several pings: a pong to uvicorn's
            # keepalive ping also proves every ping sent before that one has been read.
            answered_up_to = self.ping_sent_at if payload == self.pending_ping_payload else None
            super().handle_pong(event)
        if answered_up_to is None:
            return
        for key, (sent, waiter) in list(self._app_pings.items()):
            if sent <= answered_up_to:
                del self._app_pings[key]
                if not waiter.done():
                    waiter.set_result(None)

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        pings, self._app_pings = self._app_pings, {}
        for _, waiter in pings.values():
            if not waiter.done():
                waiter.set_exception(ConnectionError("the websocket connection was lost"))


def uvicorn_config(app: Any, **kwargs: Any):
    """A uvicorn.Config serving `app` with the ping extension on its WebSockets."""
    import uvicorn

    return uvicorn.Config(app, ws=PingingWebSocketProtocol, **kwargs)
