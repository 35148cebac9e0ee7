"""A RoboClaw motor controller's packet serial, over a pty.

`encoders()` is the world: the wheels' raw quadrature counts as unsigned 32-bit values
(left = M1, right = M2). The emulator reports them relative to its own zero, which moves when
the host sends Reset Encoders (20) or when a `reset` fault power-cycles the controller (it
then also stays silent for `boot_s`, as a rebooting controller does). Partial packets are
dropped after a 10 ms gap, like the controller's packet timeout.
"""
from __future__ import annotations

import struct
import time
from typing import Callable

from drivers import roboclaw as rc
from drivers.checksums import crc16_xmodem
from drivers.sim.emulators.base import PtyEmulator

VERSION_TEXT = b"USB Roboclaw 2x15a v4.2.8\n\x00"
# Write commands this emulator accepts: data bytes before the CRC.
WRITE_DATA = {rc.CMD_RESET_ENCODERS: 0, 22: 4, 23: 4, 35: 4, 36: 4, 37: 8, 0: 1, 4: 1}


class RoboClawEmulator(PtyEmulator):
    name = "roboclaw"
    extra_faults = ("reset",)

    def __init__(self, encoders: Callable[[], tuple[int, int]] = lambda: (0, 0), *,
                 address: int = rc.DEFAULT_ADDRESS, boot_s: float = 0.1, **kw):
        super().__init__(**kw)
        self.encoders = encoders
        self.address = address
        self.boot_s = boot_s
        self.zero = [0, 0]
        self._last = [0, 0]
        self._buf = bytearray()
        self._last_byte = 0.0
        self.commands: list[int] = []

    def counts(self) -> tuple[int, int]:
        raw = self.encoders()
        return tuple((int(raw[i]) - self.zero[i]) & 0xFFFFFFFF for i in range(2))  # type: ignore

    def apply_fault(self, fault: str, count: int) -> None:
        if fault == "reset":
            raw = self.encoders()
            self.zero = [int(raw[0]), int(raw[1])]
            self._last = [0, 0]  # a fresh controller: status bits start from zero too
            self._buf.clear()
            self._silent_until = time.monotonic() + self.boot_s

    def _status(self, motor: int, value: int) -> int:
        prev = self._last[motor]
        self._last[motor] = value
        delta = rc.to_signed32(value - prev)
        status = rc.STATUS_BACKWARD if delta < 0 else 0
        if delta > 0 and value < prev:
            status |= rc.STATUS_OVERFLOW
        if delta < 0 and value > prev:
            status |= rc.STATUS_UNDERFLOW
        return status

    def foreign_reply(self, reply: bytes) -> bytes:
        """The reply as a controller at the next address would send it (its CRC covers the
        address, which is all a host can tell replies apart by)."""
        if len(reply) < 3 or not self.commands:
            return reply
        return rc.encode_reply((self.address + 1) & 0xFF, self.commands[-1], reply[:-2])

    def tick(self) -> bytes:
        if self._buf and time.monotonic() - self._last_byte > 0.010:
            self._buf.clear()  # packet timeout: the controller forgets a partial packet
        return b""

    def handle(self, data: bytes) -> list[bytes]:
        self._last_byte = time.monotonic()
        self._buf += data
        out = []
        while len(self._buf) >= 2:
            address, command = self._buf[0], self._buf[1]
            if address != self.address:
                del self._buf[0]  # not for us (or noise): skip a byte and look again
                continue
            if command in (rc.CMD_READ_ENC_M1, rc.CMD_READ_ENC_M2, rc.CMD_READ_ENCODERS, rc.CMD_READ_VERSION):
                del self._buf[:2]
                self.commands.append(command)
                out.append(self._read(command))
                continue
            if command in WRITE_DATA:
                n = 2 + WRITE_DATA[command] + 2
                if len(self._buf) < n:
                    break
                packet = bytes(self._buf[:n])
                del self._buf[:n]
                if struct.unpack(">H", packet[-2:])[0] != crc16_xmodem(packet[:-2]):
                    continue  # the controller ignores a packet with a bad CRC
                self.commands.append(command)
                self._apply_write(command, packet[2:-2])
                out.append(bytes([rc.ACK]))
                continue
            del self._buf[:2]  # unknown command: no reply
        return out

    def _read(self, command: int) -> bytes:
        m1, m2 = self.counts()
        if command == rc.CMD_READ_ENC_M1:
            data = struct.pack(">IB", m1, self._status(0, m1))
        elif command == rc.CMD_READ_ENC_M2:
            data = struct.pack(">IB", m2, self._status(1, m2))
        elif command == rc.CMD_READ_ENCODERS:
            data = struct.pack(">II", m1, m2)
        else:
            data = VERSION_TEXT
        return rc.encode_reply(self.address, command, data)

    def _apply_write(self, command: int, data: bytes) -> None:
        raw = self.encoders()
        if command == rc.CMD_RESET_ENCODERS:
            self.zero = [int(raw[0]), int(raw[1])]
            self._last = [0, 0]
        elif command in (22, 23):  # set encoder M1 / M2
            motor = command - 22
            (value,) = struct.unpack(">I", data)
            self.zero[motor] = (int(raw[motor]) - value) & 0xFFFFFFFF
