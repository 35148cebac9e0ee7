"""Bosch BNO055 over UART (115200 8N1): sans-I/O codec and the gyro heading driver.

UART protocol (BNO055 datasheet §4.7):
    write   host AA 00 REG LEN DATA...   → EE 01 (write success) or EE <error>
    read    host AA 01 REG LEN           → BB LEN DATA...        or EE <error>
Status codes: 01 write success, 02 read fail, 03 write fail, 04 invalid address, 05 write
disabled, 06 wrong start byte, 07 bus over-run, 08 max length, 09 min length, 0A receive
character timeout. The chip answers 07 BUS_OVER_RUN often when polled fast: retry.

The protocol has no checksum, so the codec checks what it can: a read reply's length must be
the length asked for, and the heading must be in range.

Heading: EUL_Heading (0x1A LSB, 0x1B MSB), signed 16-bit, 1/16 degree in the default unit
selection, 0..360° increasing *clockwise* seen from above. REP 103 yaw is counter-clockwise,
so yaw = wrap(-heading). In IMU fusion mode (no magnetometer, right indoors near motors) the
zero is wherever the robot pointed at power-on: an arbitrary zero, as the log format says.
A chip reset (brown-out) is detected by checking OPR_MODE every `mode_check_s`, and on every
reconnect once headings were published (a chip powered by its USB adapter resets with it); the
driver re-initializes and emits a DeviceFault whose message says the heading zero changed.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import serial

from drivers.events import GyroYaw
from drivers.request import Exchange, MismatchedReply, RetryRequest
from drivers.transport import PolledSerialDevice, ProtocolError

START = 0xAA
READ_REPLY = 0xBB
STATUS_REPLY = 0xEE
OP_WRITE, OP_READ = 0x00, 0x01

REG_CHIP_ID = 0x00
CHIP_ID = 0xA0
REG_EUL_HEADING = 0x1A
REG_UNIT_SEL = 0x3B
REG_OPR_MODE = 0x3D
MODE_CONFIG = 0x00
MODE_IMU = 0x08
MODE_NDOF = 0x0C

WRITE_SUCCESS = 0x01
BUS_OVER_RUN = 0x07
STATUS_NAMES = {
    0x01: "WRITE_SUCCESS", 0x02: "READ_FAIL", 0x03: "WRITE_FAIL", 0x04: "REGMAP_INVALID_ADDRESS",
    0x05: "REGMAP_WRITE_DISABLED", 0x06: "WRONG_START_BYTE", 0x07: "BUS_OVER_RUN_ERROR",
    0x08: "MAX_LENGTH_ERROR", 0x09: "MIN_LENGTH_ERROR", 0x0A: "RECEIVE_CHARACTER_TIMEOUT",
}
HEADING_LSB_PER_DEG = 16.0


def encode_read(register: int, length: int) -> bytes:
    if not 1 <= length <= 128:
        raise ValueError("read length 1..128")
    return bytes([START, OP_READ, register, length])


def encode_write(register: int, data: bytes) -> bytes:
    if not 1 <= len(data) <= 128:
        raise ValueError("write length 1..128")
    return bytes([START, OP_WRITE, register, len(data)]) + bytes(data)


@dataclass(frozen=True)
class ReadReply:
    data: bytes


@dataclass(frozen=True)
class StatusReply:
    code: int

    @property
    def name(self) -> str:
        return STATUS_NAMES.get(self.code, f"0x{self.code:02X}")


class BNO055Codec:
    """Host side: bytes in, ReadReply / StatusReply out. `expect(length)` arms the length
    check of the next read reply; bytes that cannot start a reply are skipped and counted."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.expected: int | None = None
        self.discarded = 0

    def clear(self) -> None:
        self._buf.clear()

    def expect(self, length: int | None) -> None:
        self.expected = length

    def request_read(self, register: int, length: int) -> bytes:
        """The bytes of a read, with the reply's length check armed."""
        data = encode_read(register, length)
        self.expect(length)
        return data

    def request_write(self, register: int, data: bytes) -> bytes:
        data = encode_write(register, data)
        self.expect(None)
        return data

    def feed(self, data: bytes) -> list:
        self._buf += data
        events: list = []
        buf = self._buf
        while buf:
            head = buf[0]
            if head == STATUS_REPLY:
                if len(buf) < 2:
                    break
                if buf[1] in STATUS_NAMES:
                    events.append(StatusReply(buf[1]))
                    del buf[:2]
                else:
                    self._skip(1)
                continue
            if head == READ_REPLY:
                if len(buf) < 2:
                    break
                n = buf[1]
                if n == 0 or (self.expected is not None and n != self.expected):
                    self._skip(1)  # not the reply we asked for: a stray 0xBB
                    continue
                if len(buf) < 2 + n:
                    break
                events.append(ReadReply(bytes(buf[2:2 + n])))
                del buf[:2 + n]
                continue
            self._skip(1)
        return events

    def _skip(self, n: int) -> None:
        self.discarded += n
        del self._buf[:n]


def heading_to_yaw(raw: int) -> float:
    """EUL_Heading raw (1/16 degree, clockwise) → yaw in radians, CCW positive, (-pi, pi]."""
    yaw = -math.radians(raw / HEADING_LSB_PER_DEG)
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    return math.pi if yaw == -math.pi else yaw


class BNO055Gyro(PolledSerialDevice):
    """Heading from a BNO055 in IMU fusion mode, polled at `rate_hz`, as `GyroYaw` events."""

    device = "bno055"

    def __init__(self, url: str, emit: Callable[[object], None], *, mode: int = MODE_IMU,
                 rate_hz: float = 50.0, reply_timeout: float = 0.1, retries: int = 3,
                 mode_check_s: float = 0.5, **kw):
        super().__init__(url, emit, name=kw.pop("name", "gyro"), rate_hz=rate_hz, **kw)
        self.mode = mode
        self.mode_check_s = mode_check_s
        self._next_mode_check = 0.0
        self.reply_timeout = reply_timeout
        self.retries = retries
        self.codec = BNO055Codec()
        self.link: Exchange | None = None  # bound to the port by initialize()
        self._published = False  # a heading went out since the last (announced) zero

    @staticmethod
    def _reply_to(op: int):
        """The `match` of a read (`op` OP_READ) or a write: BUS_OVER_RUN asks for a retry; a
        write's status answering a read, or read data answering a write, is a late reply."""
        def match(event):
            if isinstance(event, StatusReply):
                if event.code == BUS_OVER_RUN:
                    raise RetryRequest("BUS_OVER_RUN", "over_runs")
                if event.code == WRITE_SUCCESS:
                    if op == OP_READ:
                        raise MismatchedReply("WRITE_SUCCESS status to a read")
                    return event
            elif op == OP_WRITE:
                raise MismatchedReply(f"{len(event.data)} bytes of read data to a write")
            return event
        return match

    def read(self, register: int, length: int) -> bytes:
        reply = self.link.request(lambda: self.codec.request_read(register, length), self._reply_to(OP_READ),
                                  retries=self.retries, missing="BNO055 reply missing or short")
        if isinstance(reply, StatusReply):
            raise ProtocolError(f"read 0x{register:02X} failed: {reply.name}")
        return reply.data

    def write(self, register: int, data: bytes) -> None:
        reply = self.link.request(lambda: self.codec.request_write(register, data), self._reply_to(OP_WRITE),
                                  retries=self.retries, missing="BNO055 reply missing or short")
        if reply.code != WRITE_SUCCESS:
            raise ProtocolError(f"write 0x{register:02X} failed: {reply}")

    def initialize(self, port: serial.SerialBase) -> None:
        """Check the chip and put it in the fusion mode. After headings were published (a
        reconnect, a re-initialization after errors) a chip still in that mode kept fusing, and
        is left alone: passing through CONFIG mode would restart fusion and move the zero. One
        found in another mode lost power meanwhile (an unplugged USB adapter powers it): its
        heading zero moved, and the fault says so before any new heading is published."""
        self.link = Exchange(port, self.codec, timeout=self.reply_timeout, count=self.count)
        chip = self.read(REG_CHIP_ID, 1)[0]
        if chip != CHIP_ID:
            raise ProtocolError(f"CHIP_ID 0x{chip:02X}, not a BNO055 (0xA0)")
        if self._published:
            mode = self.read(REG_OPR_MODE, 1)[0] & 0x0F
            if mode == self.mode:
                self._next_mode_check = time.monotonic() + self.mode_check_s
                return
            self._announce_reset(f"BNO055 found in mode 0x{mode:02X} on reconnect (lost power?): "
                                 "re-initialized; heading zero changed")
        self._configure()

    def _announce_reset(self, message: str) -> None:
        self.count("resets")
        self.fault(message, force=True)
        self._published = False  # once until the next heading: the estimator drops the old zero

    def _configure(self) -> None:
        self.write(REG_OPR_MODE, bytes([MODE_CONFIG]))
        time.sleep(0.019)  # datasheet: 19 ms to enter CONFIG mode
        self.write(REG_UNIT_SEL, bytes([0x00]))  # degrees, Windows orientation
        self.write(REG_OPR_MODE, bytes([self.mode]))
        time.sleep(0.007)  # 7 ms from CONFIG to a fusion mode

    def silent_hint(self) -> str:
        # The chip starts in I2C mode unless PS1 is high: then its UART never answers.
        return "is the BNO055 in UART mode (PS1 high, PS0 low) at 115200 baud?"

    def _chip_was_reset(self, port: serial.SerialBase) -> bool:
        """A brown-out leaves the chip in CONFIG mode, where the heading reads 0 for ever:
        check the mode, and if it changed re-initialize and say the heading zero moved."""
        self._next_mode_check = time.monotonic() + self.mode_check_s
        mode = self.read(REG_OPR_MODE, 1)[0] & 0x0F
        if mode == self.mode:
            return False
        self._announce_reset(f"BNO055 reset (found mode 0x{mode:02X}): re-initialized; heading zero changed")
        self._configure()
        return True

    def poll(self, port: serial.SerialBase) -> None:
        now = time.monotonic()
        if now >= self._next_mode_check and self._chip_was_reset(port):
            return
        data = self.read(REG_EUL_HEADING, 2)
        raw = int.from_bytes(data, "little", signed=True)
        if raw == 0 and self._chip_was_reset(port):
            return  # CONFIG mode reads 0: never publish that as a heading
        if not 0 <= raw < 360 * 16:
            raise ProtocolError(f"heading {raw / 16:.2f} deg out of range: corrupted reply")
        t = self.seen()
        self.emit(GyroYaw(t, heading_to_yaw(raw)))
        self._published = True
