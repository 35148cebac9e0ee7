"""Basicmicro RoboClaw packet serial: a sans-I/O codec for encoder reads and the wheels driver.

Packet serial (RoboClaw user manual, "Packet Serial"): the host sends `address, command` and,
for writes, the data and a CRC-16/XMODEM over everything sent. A read's reply is the data
followed by a CRC-16/XMODEM computed over the request's address and command *and* the reply
data (so a reply cannot be mistaken for another command's). A write is acknowledged by 0xFF.
Multi-byte values are big-endian.

    16 / 17  Read encoder M1 / M2   → u32 count, u8 status, CRC16   (status bit0 underflow,
                                      bit1 direction backward, bit2 overflow)
    78       Read encoder counters  → u32 M1, u32 M2, CRC16
    20       Reset encoder counters (write, no data)
    21       Read firmware version  → text ending "\\n\\0", CRC16

The controller's counts are raw unsigned 32-bit registers. `EncoderUnwrapper` turns them into
the cumulative signed counts of the sensor log: modulo-2^32 differences (wrap-around is free),
with a speed bound that tells a controller reset (counts back near zero, e.g. after a
brown-out) from a glitch; both are counted.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable

import serial

from drivers.checksums import crc16_xmodem
from drivers.events import WheelTicks
from drivers.request import Exchange
from drivers.transport import PolledSerialDevice, ProtocolError, require_int

DEFAULT_ADDRESS = 0x80
CMD_READ_ENC_M1 = 16
CMD_READ_ENC_M2 = 17
CMD_RESET_ENCODERS = 20
CMD_READ_VERSION = 21
CMD_READ_ENCODERS = 78
ACK = 0xFF
MAX_REPLY_BYTES = 48     # the version reply: up to 46 bytes of text and its CRC (user manual, command 21)
REPLY_MARGIN_S = 0.1

STATUS_UNDERFLOW = 0x01
STATUS_BACKWARD = 0x02
STATUS_OVERFLOW = 0x04

# Reply layout (data bytes before the CRC) of each read command this driver speaks.
REPLY_FORMATS = {
    CMD_READ_ENC_M1: struct.Struct(">IB"),
    CMD_READ_ENC_M2: struct.Struct(">IB"),
    CMD_READ_ENCODERS: struct.Struct(">II"),
}


def encode_read(address: int, command: int) -> bytes:
    return bytes([address, command])


def encode_write(address: int, command: int, data: bytes = b"") -> bytes:
    body = bytes([address, command]) + bytes(data)
    return body + struct.pack(">H", crc16_xmodem(body))


def encode_reply(address: int, command: int, data: bytes) -> bytes:
    """What the controller answers to a read (used by the emulator and the tests)."""
    return bytes(data) + struct.pack(">H", crc16_xmodem(bytes([address, command]) + bytes(data)))


@dataclass(frozen=True)
class Reply:
    command: int
    values: tuple


@dataclass(frozen=True)
class WriteAck:
    command: int


@dataclass(frozen=True)
class CrcMismatch:
    command: int
    received: int
    expected: int


class RoboClawCodec:
    """Host side. Packet serial has no start byte, so replies are parsed against the request
    that is outstanding: `request_read(...)` returns the bytes to send and arms the parser;
    `feed(bytes)` returns events. Bytes that arrive with nothing outstanding, or after a
    complete reply, are discarded and counted (`stray`)."""

    def __init__(self, address: int = DEFAULT_ADDRESS):
        self.address = address
        self._buf = bytearray()
        self._pending: tuple[str, int] | None = None
        self.stray = 0

    def clear(self) -> None:
        self._buf.clear()
        self._pending = None

    def request_read(self, command: int) -> bytes:
        if command not in REPLY_FORMATS and command != CMD_READ_VERSION:
            raise ValueError(f"no reply format for command {command}")
        self.clear()
        self._pending = ("read", command)
        return encode_read(self.address, command)

    def request_write(self, command: int, data: bytes = b"") -> bytes:
        self.clear()
        self._pending = ("write", command)
        return encode_write(self.address, command, data)

    def feed(self, data: bytes) -> list:
        events: list = []
        if self._pending is None:
            self.stray += len(data)
            return events
        self._buf += data
        kind, command = self._pending
        if kind == "write":
            if self._buf:
                if self._buf[0] == ACK:
                    events.append(WriteAck(command))
                else:
                    events.append(ProtocolError(f"write {command} answered 0x{self._buf[0]:02X}"))
                self._finish(1)
            return events
        if command == CMD_READ_VERSION:
            end = self._buf.find(b"\n\x00")
            if end < 0 or len(self._buf) < end + 4:
                if len(self._buf) > 64:
                    events.append(ProtocolError("version text without terminator"))
                    self._finish(len(self._buf))
                return events
            n = end + 2
        else:
            n = REPLY_FORMATS[command].size
            if len(self._buf) < n + 2:
                return events
        payload = bytes(self._buf[:n])
        (received,) = struct.unpack(">H", self._buf[n:n + 2])
        expected = crc16_xmodem(bytes([self.address, command]) + payload)
        if received != expected:
            events.append(CrcMismatch(command, received, expected))
        elif command == CMD_READ_VERSION:
            events.append(Reply(command, (payload[:-2].decode("ascii", "replace"),)))
        else:
            events.append(Reply(command, REPLY_FORMATS[command].unpack(payload)))
        self._finish(n + 2)
        return events

    def _finish(self, used: int) -> None:
        self.stray += max(0, len(self._buf) - used)
        self._buf.clear()
        self._pending = None


def to_signed32(raw: int) -> int:
    raw &= 0xFFFFFFFF
    return raw - (1 << 32) if raw & 0x80000000 else raw


class EncoderUnwrapper:
    """Raw u32 counts → cumulative signed ticks (paper eq. 16–18 use tick differences).

    A modulo-2^32 difference is right across wrap-around. A controller reset (brown-out,
    watchdog) restarts the counter from zero; it shows as a jump back towards zero that
    contradicts the status byte's direction bit (the controller says it counted forward, the
    difference says backward). Then the ticks since the reset are added instead. Jumps larger
    than `max_ticks_per_s` allows are glitches: dropped, and accepted as a re-base only if
    they persist for `accept_after` samples.
    """

    def __init__(self, max_ticks_per_s: float = 50_000.0, slack: int = 64, accept_after: int = 3):
        self.max_ticks_per_s = max_ticks_per_s
        self.slack = slack
        self.accept_after = accept_after
        self.total: int | None = None
        self._raw = 0
        self._t = 0.0
        self._rejected = 0
        self.resets = 0
        self.wraps = 0
        self.glitches = 0

    def update(self, raw: int, t: float, status: int | None = None) -> tuple[int | None, str | None]:
        """Returns (cumulative ticks, or None if this sample is rejected; what happened)."""
        raw &= 0xFFFFFFFF
        if self.total is None:
            self.total, self._raw, self._t = to_signed32(raw), raw, t
            return self.total, None
        delta = to_signed32(raw - self._raw)
        allowed = self.max_ticks_per_s * max(t - self._t, 0.0) + self.slack
        since_zero = to_signed32(raw)
        note = None
        contradicts = (status is not None and abs(delta) > self.slack
                       and (delta < 0) != bool(status & STATUS_BACKWARD))
        if contradicts and abs(since_zero) <= allowed:
            # Counts went back towards zero while the controller says it counted the other way.
            self.resets += 1
            self.total += since_zero
            note = "reset"
        elif abs(delta) <= allowed:
            if abs(raw - self._raw) > 0x80000000:
                self.wraps += 1
                note = "wrap"
            self.total += delta
        elif abs(since_zero) <= allowed:
            self.resets += 1
            self.total += since_zero
            note = "reset"
        else:
            self._rejected += 1
            if self._rejected < self.accept_after:
                self.glitches += 1
                return None, "glitch"
            self.resets += 1  # the jump persists: the counter was re-based (set by a tool)
            note = "rebased"
        self._raw, self._t, self._rejected = raw, t, 0
        return self.total, note


class RoboClawWheels(PolledSerialDevice):
    """The wheel encoders through a RoboClaw: reads M1 and M2 (commands 16/17) each cycle and
    emits `WheelTicks` with cumulative signed counts, both growing when driving forward."""

    device = "roboclaw"
    baudrate = 38400

    def __init__(self, url: str, emit: Callable[[object], None], *, address: int = DEFAULT_ADDRESS,
                 left: str = "m1", invert_left: bool = False, invert_right: bool = False,
                 max_ticks_per_s: float = 50_000.0, reply_timeout: float | None = None,
                 rate_hz: float = 50.0, baudrate: int | None = None, **kw):
        super().__init__(url, emit, name=kw.pop("name", "wheels"), rate_hz=rate_hz, **kw)
        owner = f"{self.name} ({self.device})"
        if left not in ("m1", "m2"):
            raise ValueError(f"{owner}: left must be 'm1' or 'm2', got {left!r}")
        # Packet serial addresses are 0x80..0x87, set in Motion Studio.
        address = require_int(owner, "address", address, 0x80, 0x87)
        if baudrate is not None:
            self.baudrate = require_int(owner, "baudrate", baudrate, 2400, 460800)
        if not (isinstance(max_ticks_per_s, (int, float)) and math.isfinite(max_ticks_per_s) and max_ticks_per_s > 0):
            raise ValueError(f"{owner}: max_ticks_per_s must be a positive number, got {max_ticks_per_s!r}")
        for key, value in (("invert_left", invert_left), ("invert_right", invert_right)):
            # A string such as "false" from a template is truthy: it would invert the wheel.
            if not isinstance(value, bool):
                raise ValueError(f"{owner}: {key} must be true or false, got {value!r}")
        self.address = address
        self.left = left
        self.signs = (-1 if invert_left else 1, -1 if invert_right else 1)
        # The longest exchange (a version request and its reply of up to 48 bytes) on the wire at
        # 10 bits a byte, plus the controller's and the host's latency: 0.11 s at 38400 baud, but
        # 0.31 s at 2400, where a fixed 0.1 s cut every version reply short.
        self.reply_timeout = (reply_timeout if reply_timeout is not None
                              else REPLY_MARGIN_S + (2 + MAX_REPLY_BYTES) * 10 / self.baudrate)
        self.codec = RoboClawCodec(address)
        self.link: Exchange | None = None  # bound to the port by initialize()
        self.unwrap = {"m1": EncoderUnwrapper(max_ticks_per_s), "m2": EncoderUnwrapper(max_ticks_per_s)}
        self.version: str | None = None

    @staticmethod
    def _reply(event):
        """The `match` of a request: the codec parses only the outstanding command's reply
        (packet serial has no start byte), so any event is the answer or its failure."""
        if isinstance(event, CrcMismatch):
            # The CRC covers address and command too: a reply to another request fails it.
            raise ProtocolError(f"CRC mismatch on command {event.command}: got "
                                f"0x{event.received:04X}, expected 0x{event.expected:04X}", "crc_errors")
        if isinstance(event, ProtocolError):
            raise event
        return event

    def read(self, command: int) -> Reply:
        return self.link.request(lambda: self.codec.request_read(command), self._reply,
                                 missing="RoboClaw reply missing or short (dropped packet)", counter="dropped_packets")

    def initialize(self, port: serial.SerialBase) -> None:
        self.link = Exchange(port, self.codec, timeout=self.reply_timeout, count=self.count)
        self.version = self.read(CMD_READ_VERSION).values[0]

    def silent_hint(self) -> str:
        # A controller set to another address or baud rate ignores the host without a word.
        return (f"is the RoboClaw in packet serial mode at address {self.address} and {self.baudrate} baud "
                f"(Motion Studio)?")

    def poll(self, port: serial.SerialBase) -> None:
        counts = {}
        for motor, command in (("m1", CMD_READ_ENC_M1), ("m2", CMD_READ_ENC_M2)):
            reply = self.read(command)
            raw, status = reply.values
            if status & (STATUS_UNDERFLOW | STATUS_OVERFLOW):
                self.count("status_wraps")
            counts[motor] = (raw, status)
        t = self.seen()
        totals = {}
        for motor, (raw, status) in counts.items():
            total, note = self.unwrap[motor].update(raw, t, status)
            if note in ("reset", "rebased"):
                self.count("resets")
                self.fault(f"encoder {motor} counter {note} (raw {raw}); cumulative count kept", force=True)
            elif note == "glitch":
                self.count("glitches")
            elif note == "wrap":
                self.count("wraps")
            if total is None:
                return  # a glitching sample is not published
            totals[motor] = total
        right = "m2" if self.left == "m1" else "m1"
        self.emit(WheelTicks(t, self.signs[0] * totals[self.left], self.signs[1] * totals[right]))

    def health(self) -> dict:
        h = super().health()
        h["firmware"] = self.version
        # Bytes beyond a complete reply: noise on the line or replies overrunning each other.
        h["counters"]["stray_bytes"] = self.codec.stray
        return h
