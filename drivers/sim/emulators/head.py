"""The head's two Dynamixel X-series servos (pan ID 1, tilt ID 2) on one Protocol 2.0 bus, over a pty.

Goal Position writes move each servo towards its goal at `speed` rad/s; Present Position
reports where it is. `angles()` gives the true (pan, tilt) in radians for the simulator to
render from. An `angles_override` callable, if given, is the world instead (a head that is
moved by something else).
"""
from __future__ import annotations

import math
import struct
import time
from typing import Callable

from drivers import dynamixel as dx
from drivers.sim.emulators.base import PtyEmulator

MODEL_XL430 = 1060


class HeadEmulator(PtyEmulator):
    name = "head"
    extra_faults = ("overload",)

    def __init__(self, *, pan_id: int = 1, tilt_id: int = 2, speed: float = 3.0,
                 initial: tuple[float, float] = (0.0, 0.0),
                 angles_override: Callable[[], tuple[float, float]] | None = None,
                 on_goal: Callable[[float, float], None] | None = None, **kw):
        super().__init__(**kw)
        self._goal_listener = on_goal  # told each (pan, tilt) goal the host writes (a simulated head)
        self.ids = (pan_id, tilt_id)
        self.speed = speed
        self.override = angles_override
        self._angle = [float(initial[0]), float(initial[1])]
        self._goal = list(self._angle)
        self._t = time.monotonic()
        self.torque = [0, 0]
        self.hardware_error = [0, 0]  # Hardware Error Status (70); cleared by a power cycle
        self.codec = dx.DynamixelCodec()

    def on_plug(self) -> None:
        self.codec = dx.DynamixelCodec()
        self.hardware_error = [0, 0]

    def apply_fault(self, fault: str, count: int) -> None:
        if fault == "overload":  # the tilt servo stalls: torque off, Alert in every status
            self._advance()
            self.hardware_error[1] = 0x20
            self.torque[1] = 0

    def _advance(self) -> None:
        now = time.monotonic()
        step = self.speed * (now - self._t)
        self._t = now
        for i in range(2):
            if not self.torque[i]:
                continue
            d = self._goal[i] - self._angle[i]
            self._angle[i] += max(-step, min(step, d))

    def angles(self) -> tuple[float, float]:
        if self.override is not None:
            return tuple(self.override())  # type: ignore[return-value]
        with self._lock:
            self._advance()
            return self._angle[0], self._angle[1]

    def goals(self) -> tuple[float, float]:
        """The (pan, tilt) goal positions last written by the host, radians."""
        return self._goal[0], self._goal[1]

    def corrupt_checksum(self, reply: bytes) -> bytes:
        return reply[:-2] + bytes([reply[-2] ^ 0xA5, reply[-1]])

    def foreign_reply(self, reply: bytes) -> bytes:
        """The same status as if the other servo had sent it (two servos set to one ID)."""
        (status,) = dx.DynamixelCodec().feed(reply)
        other = self.ids[1] if status.servo_id == self.ids[0] else self.ids[0]
        return dx.encode_status(other, status.error, status.params)

    def handle(self, data: bytes) -> list[bytes]:
        out = []
        for event in self.codec.feed(data):
            if not isinstance(event, dx.Packet) or event.servo_id not in self.ids:
                continue  # a corrupted instruction gets no status, as on a real bus
            index = self.ids.index(event.servo_id)
            out.append(self._execute(index, event))
        return out

    def _execute(self, index: int, packet: dx.Packet) -> bytes:
        reply = self._answer(index, packet)
        if self.hardware_error[index]:  # set the Alert bit of the status's ERROR byte
            status = dx.DynamixelCodec().feed(reply)[0]
            reply = dx.encode_status(status.servo_id, status.error | dx.ALERT_BIT, status.params)
        return reply

    def _answer(self, index: int, packet: dx.Packet) -> bytes:
        sid = self.ids[index]
        if packet.instruction == dx.INST_PING:
            return dx.encode_status(sid, 0, struct.pack("<HB", MODEL_XL430, 46))
        if packet.instruction == dx.INST_READ and len(packet.params) == 4:
            address, length = struct.unpack("<HH", packet.params)
            if address == dx.ADDR_PRESENT_POSITION and length == 4:
                angle = self.angles()[index]
                pos = round(dx.CENTER + angle * dx.COUNTS_PER_REV / (2 * math.pi))
                return dx.encode_status(sid, 0, struct.pack("<i", pos))
            if address == dx.ADDR_TORQUE_ENABLE and length == 1:
                return dx.encode_status(sid, 0, bytes([self.torque[index]]))
            if address == dx.ADDR_HARDWARE_ERROR_STATUS and length == 1:
                return dx.encode_status(sid, 0, bytes([self.hardware_error[index]]))
            return dx.encode_status(sid, 7)  # access error: not emulated
        if packet.instruction == dx.INST_WRITE and len(packet.params) >= 3:
            address = struct.unpack("<H", packet.params[:2])[0]
            data = packet.params[2:]
            if address == dx.ADDR_TORQUE_ENABLE and len(data) == 1:
                if self.hardware_error[index]:
                    return dx.encode_status(sid, 0)  # accepted, but a shut-down servo stays off
                self._advance()
                self.torque[index] = data[0] & 1
                return dx.encode_status(sid, 0)
            if address == dx.ADDR_GOAL_POSITION and len(data) == 4:
                (pos,) = struct.unpack("<i", data)
                if not 0 <= pos < dx.COUNTS_PER_REV:
                    return dx.encode_status(sid, 4)  # data range error
                self._advance()
                self._goal[index] = (pos - dx.CENTER) * 2 * math.pi / dx.COUNTS_PER_REV
                if self._goal_listener is not None:
                    self._goal_listener(self._goal[0], self._goal[1])
                return dx.encode_status(sid, 0)
            return dx.encode_status(sid, 7)
        return dx.encode_status(sid, 2)  # instruction error
