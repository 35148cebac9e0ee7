"""Request and reply on an open serial port: the one read loop every polled driver shares.

The codecs are sans-I/O (h11 style: bytes in, events out, no port, no clock). An `Exchange`
is the small I/O half between a driver and its codec: write a request, read until the codec
yields the reply or a deadline passes. What counts as *the* reply is protocol knowledge, so
each driver passes a `match(event)` function that decides per parsed event:

- return it (or a value made from it): this is the reply, the exchange ends;
- return None: not an answer at all (our own request echoed by a half-duplex adapter, an ACK
  the protocol allows anywhere): dropped, reading goes on;
- raise `MismatchedReply`: a well-formed reply to another command or from another device
  address (a late reply, two servos sharing an ID). It is never used as the reply: it is
  counted (``mismatched_replies``) and reading goes on until the deadline, whose timeout
  then names what came instead;
- raise `RetryRequest`: the device asked to be asked again (BNO055 BUS_OVER_RUN): counted
  under the error's counter and the request written again, `retries` times at most;
- raise any other `ProtocolError` (bad checksum, an error status): the request fails; the
  polling loop (`drivers.transport.PolledSerialDevice`) counts it and recovers.

Before each request what an earlier one left behind (parsed events, a partial frame, unread
bytes) is forgotten, so a reply can only be matched against the request it answers.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Union

import serial

from drivers.transport import DeviceTimeout, ProtocolError

Match = Callable[[Any], Any]
# A request is its bytes, or a function returning them after the codec was reset: a codec
# that parses against the outstanding request (RoboClaw, BNO055) arms itself in it.
Request = Union[bytes, Callable[[], bytes]]


class MismatchedReply(ProtocolError):
    """A valid frame that answers another command or comes from another device address."""

    def __init__(self, message: str, counter: str = "mismatched_replies"):
        super().__init__(message, counter)


class RetryRequest(ProtocolError):
    """The device asked for the request to be sent again."""


def _no_count(key: str, n: int = 1) -> None:
    """Where nothing keeps counters (a one-shot CLI client)."""


class Exchange:
    """Request/reply over one open port with one codec; not thread-safe (one talker per bus)."""

    def __init__(self, port: serial.SerialBase, codec, *, timeout: float,
                 count: Callable[..., None] | None = None):
        self.port = port
        self.codec = codec
        self.timeout = timeout
        self.count = count or _no_count
        # Events parsed but not consumed yet: an ACK and its reply often arrive in one read.
        self.pending: list = []

    def send(self, request: Request) -> None:
        """Forget everything an earlier request left behind, then write this one."""
        self.codec.clear()
        self.pending.clear()
        self.port.reset_input_buffer()
        data = request() if callable(request) else request
        self.port.write(data)
        self.port.flush()

    def receive(self, match: Match, timeout: float | None = None, *, missing: str = "no reply",
                counter: str = "timeouts") -> Any:
        """Read until `match` accepts a parsed event; DeviceTimeout(`missing`, `counter`) if
        nothing is accepted within `timeout` seconds (the exchange's default if None)."""
        timeout = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        rejected: MismatchedReply | None = None
        n_rejected = 0
        while True:
            while self.pending:
                try:
                    reply = match(self.pending.pop(0))
                except MismatchedReply as exc:
                    self.count(exc.counter)
                    rejected, n_rejected = exc, n_rejected + 1
                    continue
                if reply is not None:
                    return reply
            if time.monotonic() >= deadline:
                self.codec.clear()  # a partial frame now belongs to nobody
                if rejected is not None:
                    missing = f"{missing}; rejected {n_rejected} reply(ies) not for this request: {rejected}"
                raise DeviceTimeout(missing, counter)
            chunk = self.port.read(max(1, self.port.in_waiting))
            if chunk:
                self.pending.extend(self.codec.feed(chunk))

    def request(self, request: Request, match: Match, *, timeout: float | None = None,
                retries: int = 0, missing: str = "no reply", counter: str = "timeouts") -> Any:
        """`send` then `receive`, sending again when `match` raises RetryRequest."""
        for _ in range(retries + 1):
            self.send(request)
            try:
                return self.receive(match, timeout, missing=missing, counter=counter)
            except RetryRequest as exc:
                self.count(exc.counter)
                last = exc
        raise ProtocolError(f"{last} {retries + 1} times in a row", f"{last.counter}_exhausted")
