"""A cap on request bodies: a larger one is answered 413 before it is read into memory.

Every Tableside body is small (a 999-table map is about 200 kB, a calibration file at most 200 kB),
but the reads are open by default and uvicorn sets no limit: without one, a client could make the
service hold gigabytes while FastAPI parses them. Pure ASGI, so it sees the bytes as they arrive
(a chunked body declares no Content-Length)."""
from __future__ import annotations

import json

MAX_BODY_BYTES = 8 * 2 ** 20


class BodySizeLimit:
    def __init__(self, app, max_bytes: int = MAX_BODY_BYTES):
        self.app, self.max_bytes = app, int(max_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = next((v for k, v in scope.get("headers", ()) if k == b"content-length"), None)
        if declared is not None:
            try:
                if int(declared) > self.max_bytes:
                    return await self._refuse(send)
            except ValueError:
                pass   # a malformed header is the HTTP server's business
            return await self.app(scope, receive, send)
        # No Content-Length (chunked): read up to the limit here, then hand the app what was read.
        # (An exception raised from inside the app's receive would be turned into a 400 by FastAPI.)
        buffered, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                buffered.append(message)
                break
            size += len(message.get("body", b""))
            if size > self.max_bytes:
                return await self._refuse(send)
            buffered.append(message)
            if not message.get("more_body"):
                break

        async def replay():
            return buffered.pop(0) if buffered else await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send) -> None:
        body = json.dumps({"detail": f"the request body is larger than {self.max_bytes / 2 ** 20:.1f} MiB; "
                                     f"no Tableside request needs that much"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})
