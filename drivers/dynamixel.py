"""Head pan/tilt through two ROBOTIS Dynamixel X-series servos, Protocol 2.0 (sans-I/O codec + driver).

Packet (ROBOTIS e-Manual, "Protocol 2.0"):
    FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM... | CRC_L CRC_H
LEN counts INST + PARAM + CRC (after byte stuffing). CRC-16/BUYPASS (poly 0x8005) over every
byte from the header to the last parameter. Byte stuffing: wherever FF FF FD occurs from INST
on, an extra FD follows, so a header can never appear inside a packet. A status packet has
INST 0x55 followed by an ERROR byte. Instructions used: PING 0x01, READ 0x02 (addr u16, len
u16), WRITE 0x03 (addr u16, data).

Control table (X-series, e.g. XL430-W250): Hardware Error Status 70 (1 byte), Torque Enable
64 (1 byte), Goal Position 116 (4 bytes), Present Position 132 (4 bytes, signed). Bit 7 of a
status packet's ERROR byte is the hardware Alert: the servo shut its torque off (overload,
overheating, ...) and stays so until rebooted; its position replies are still valid. Position: 4096 counts per revolution,
2048 at the horn's centre, increasing counter-clockwise seen facing the horn.

Angle conversion (documented mounting): the pan servo (ID 1) stands horn up, so its CCW is
the head's CCW about base_link z: pan = (pos − 2048)·2π/4096. The tilt servo (ID 2) is
mounted so that increasing position pitches the camera down, DESIGN.md's positive tilt:
tilt = (pos − 2048)·2π/4096. `pan_sign`/`tilt_sign` and `*_offset` adapt other mountings.
"""
from __future__ import annotations

import math
import struct
import threading
from dataclasses import dataclass
from typing import Callable

import serial

from drivers.checksums import crc16_buypass
from drivers.events import HeadAngles
from drivers.request import Exchange, MismatchedReply
from drivers.transport import PolledSerialDevice, ProtocolError, require_int

HEADER = b"\xff\xff\xfd\x00"
INST_PING, INST_READ, INST_WRITE, INST_STATUS = 0x01, 0x02, 0x03, 0x55
ADDR_TORQUE_ENABLE = 64
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_POSITION = 132
ADDR_HARDWARE_ERROR_STATUS = 70
ALERT_BIT = 0x80
HARDWARE_ERROR_BITS = {0: "input voltage", 2: "overheating", 3: "motor encoder", 4: "electrical shock",
                       5: "overload"}
COUNTS_PER_REV = 4096
CENTER = 2048
ERROR_BITS = {1: "result fail", 2: "instruction error", 3: "CRC error", 4: "data range error",
              5: "data length error", 6: "data limit error", 7: "access error"}


def stuff(data: bytes) -> bytes:
    if b"\xff\xff\xfd" not in data:
        return bytes(data)  # the common case: nothing to stuff
    out = bytearray()
    for byte in data:
        out.append(byte)
        if out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(data: bytes) -> bytes:
    if b"\xff\xff\xfd\xfd" not in data:
        return bytes(data)
    out = bytearray()
    i = 0
    while i < len(data):
        out.append(data[i])
        if out[-3:] == b"\xff\xff\xfd" and i + 1 < len(data) and data[i + 1] == 0xFD:
            i += 1  # drop the stuffing byte
        i += 1
    return bytes(out)


def encode_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    packet = HEADER + bytes([servo_id]) + struct.pack("<H", length) + body
    return packet + struct.pack("<H", crc16_buypass(packet))


def encode_read(servo_id: int, address: int, length: int) -> bytes:
    return encode_packet(servo_id, INST_READ, struct.pack("<HH", address, length))


def encode_write(servo_id: int, address: int, data: bytes) -> bytes:
    return encode_packet(servo_id, INST_WRITE, struct.pack("<H", address) + bytes(data))


def encode_status(servo_id: int, error: int = 0, params: bytes = b"") -> bytes:
    return encode_packet(servo_id, INST_STATUS, bytes([error]) + bytes(params))


@dataclass(frozen=True)
class Packet:
    servo_id: int
    instruction: int
    params: bytes  # for a status packet: the bytes after ERROR
    error: int = 0


@dataclass(frozen=True)
class CrcError:
    raw: bytes


class DynamixelCodec:
    """Bytes in, packets out (both directions: the emulator parses instructions with it)."""

    MAX_LENGTH = 1024

    def __init__(self) -> None:
        self._buf = bytearray()
        self.discarded = 0
        self.crc_errors = 0

    def clear(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list:
        self._buf += data
        events: list = []
        buf = self._buf
        while True:
            i = buf.find(HEADER)
            if i < 0:
                keep = max((k for k in (3, 2, 1) if buf.endswith(HEADER[:k])), default=0)
                self.discarded += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            self.discarded += i
            del buf[:i]
            if len(buf) < 7:
                break
            length = struct.unpack_from("<H", buf, 5)[0]
            if length < 3 or length > self.MAX_LENGTH:
                del buf[:4]
                continue
            total = 7 + length
            if len(buf) < total:
                break
            packet = bytes(buf[:total])
            if struct.unpack("<H", packet[-2:])[0] != crc16_buypass(packet[:-2]):
                self.crc_errors += 1
                events.append(CrcError(packet))
                del buf[:4]  # resync after this header
                continue
            del buf[:total]
            body = unstuff(packet[7:-2])
            instruction = body[0]
            if instruction == INST_STATUS:
                if len(body) < 2:
                    events.append(CrcError(packet))
                    continue
                events.append(Packet(packet[4], instruction, body[2:], body[1]))
            else:
                events.append(Packet(packet[4], instruction, body[1:]))
        return events


def position_to_angle(position: int, sign: float = 1.0, offset: float = 0.0) -> float:
    return sign * (position - CENTER) * 2 * math.pi / COUNTS_PER_REV + offset


def angle_to_position(angle: float, sign: float = 1.0, offset: float = 0.0) -> int:
    pos = round(CENTER + sign * (angle - offset) * COUNTS_PER_REV / (2 * math.pi))
    return max(0, min(COUNTS_PER_REV - 1, pos))


class DynamixelHead(PolledSerialDevice):
    """Reads Present Position of the pan (ID 1) and tilt (ID 2) servos; `command(pan, tilt)`
    writes their Goal Positions from the poll thread (one bus, one talker)."""

    device = "dynamixel"
    baudrate = 57600

    def __init__(self, url: str, emit: Callable[[object], None], *, pan_id: int = 1, tilt_id: int = 2,
                 pan_sign: float = 1.0, tilt_sign: float = 1.0, pan_offset: float = 0.0,
                 tilt_offset: float = 0.0, rate_hz: float = 30.0, reply_timeout: float = 0.1,
                 baudrate: int | None = None, **kw):
        super().__init__(url, emit, name=kw.pop("name", "head"), rate_hz=rate_hz, **kw)
        owner = f"{self.name} ({self.device})"
        if baudrate is not None:
            self.baudrate = require_int(owner, "baudrate", baudrate, 9600, 4_500_000)
        pan_id = require_int(owner, "pan_id", pan_id, 0, 252)  # 253.. are reserved, 254 broadcast
        tilt_id = require_int(owner, "tilt_id", tilt_id, 0, 252)
        if pan_id == tilt_id:
            raise ValueError(f"{owner}: pan_id and tilt_id are both {pan_id}; each servo needs its own ID")
        for key, sign in (("pan_sign", pan_sign), ("tilt_sign", tilt_sign)):
            if sign not in (1, -1) or isinstance(sign, bool):
                raise ValueError(f"{owner}: {key} must be 1 or -1 (the servo's mounting), got {sign!r}")
        for key, offset in (("pan_offset", pan_offset), ("tilt_offset", tilt_offset)):
            if isinstance(offset, bool) or not isinstance(offset, (int, float)) or not math.isfinite(offset):
                raise ValueError(f"{owner}: {key} must be a finite angle in radians, got {offset!r}")
        self.ids = (pan_id, tilt_id)
        self.signs = (pan_sign, tilt_sign)
        self.offsets = (pan_offset, tilt_offset)
        self.reply_timeout = reply_timeout
        self.codec = DynamixelCodec()
        self.link: Exchange | None = None  # bound to the port by initialize()
        self._goal: tuple[float, float] | None = None  # to be written by the poll thread
        self._commanded: tuple[float, float] | None = None  # the last command, kept for reconnects
        self._goal_lock = threading.Lock()
        self._alerts: set[int] = set()  # servos whose last status carried the Alert bit

    def _status_from(self, servo_id: int):
        """The `match` of a request to `servo_id`: its status packet, nothing else."""
        def match(event):
            if isinstance(event, CrcError):
                raise ProtocolError(f"CRC error in status of servo {servo_id}", "crc_errors")
            if event.instruction != INST_STATUS:
                return None  # our own instruction, echoed by a half-duplex adapter
            if event.servo_id != servo_id:
                # Another servo's position read as this one's would move the head estimate.
                raise MismatchedReply(f"status from servo {event.servo_id} to a request to servo {servo_id}")
            if event.error & 0x7F:
                raise ProtocolError(f"servo {servo_id}: {ERROR_BITS.get(event.error & 0x7F, hex(event.error))}")
            if event.error & ALERT_BIT:
                self._alerts.add(servo_id)
            return event
        return match

    def transact(self, request: bytes, servo_id: int) -> Packet:
        return self.link.request(request, self._status_from(servo_id), missing=f"servo {servo_id} did not answer")

    def initialize(self, port: serial.SerialBase) -> None:
        self.link = Exchange(port, self.codec, timeout=self.reply_timeout, count=self.count)
        for servo_id in self.ids:
            self.transact(encode_packet(servo_id, INST_PING), servo_id)
            self.transact(encode_write(servo_id, ADDR_TORQUE_ENABLE, b"\x01"), servo_id)
        # A power-cycled servo holds where it is: send the last command again.
        with self._goal_lock:
            if self._goal is None:
                self._goal = self._commanded

    def silent_hint(self) -> str:
        return (f"are the servos set to IDs {self.ids[0]} (pan) and {self.ids[1]} (tilt) at {self.baudrate} baud, "
                f"and powered (Dynamixel Wizard shows both)?")

    def command(self, pan: float, tilt: float) -> None:
        if not (math.isfinite(pan) and math.isfinite(tilt)):
            raise ValueError("head angles must be finite")
        with self._goal_lock:
            self._goal = self._commanded = (pan, tilt)

    def poll(self, port: serial.SerialBase) -> None:
        with self._goal_lock:
            goal, self._goal = self._goal, None
        if goal is not None:
            for servo_id, angle, sign, offset in zip(self.ids, goal, self.signs, self.offsets):
                pos = angle_to_position(angle, sign, offset)
                self.transact(encode_write(servo_id, ADDR_GOAL_POSITION, struct.pack("<i", pos)), servo_id)
        angles = []
        for servo_id, sign, offset in zip(self.ids, self.signs, self.offsets):
            status = self.transact(encode_read(servo_id, ADDR_PRESENT_POSITION, 4), servo_id)
            if len(status.params) != 4:
                raise ProtocolError(f"servo {servo_id}: Present Position of {len(status.params)} bytes")
            angles.append(position_to_angle(struct.unpack("<i", status.params)[0], sign, offset))
        t = self.seen()
        self.emit(HeadAngles(t, angles[0], angles[1]))
        if self._alerts:
            self._report_alerts()

    def _report_alerts(self) -> None:
        """A servo in Alert no longer follows commands: say which and why, (rate-limited)."""
        alerts, self._alerts = sorted(self._alerts), set()
        for servo_id in alerts:
            self.count("hardware_alerts")
            status = self.transact(encode_read(servo_id, ADDR_HARDWARE_ERROR_STATUS, 1), servo_id)
            bits = status.params[0] if status.params else 0
            causes = [name for bit, name in HARDWARE_ERROR_BITS.items() if bits >> bit & 1] or [hex(bits)]
            self.fault(f"servo {servo_id} hardware alert ({', '.join(causes)}): torque is off and the head "
                       f"will not follow commands until the servo is rebooted or power-cycled")
