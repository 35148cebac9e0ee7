"""A BNO055 over UART, served over a pty.

`heading_cw_deg()` is the world: the sensor's heading in degrees, clockwise, any value (the
emulator wraps it to 0..360 and quantizes to 1/16°). Euler registers read zero until the host
selects a fusion mode, like the chip. `overrun_rate` answers that fraction of requests with
EE 07 (BUS_OVER_RUN) as a real part does under load; the `over_run` fault forces it.
The protocol has no checksum: the `bad_checksum` fault corrupts the reply's length byte,
which is the only thing a host can check. The `reset` fault is a brown-out: the chip comes
back in CONFIG mode (Euler registers read zero) and its heading zero moves. `unplug`/`replug`
cut the serial link only; the chip keeps fusing (inject `reset` meanwhile for a power loss).
"""
from __future__ import annotations

from typing import Callable

from drivers import bno055 as b
from drivers.sim.emulators.base import PtyEmulator


class BNO055Emulator(PtyEmulator):
    name = "bno055"
    extra_faults = ("over_run", "reset")

    def __init__(self, heading_cw_deg: Callable[[], float] = lambda: 0.0, *, overrun_rate: float = 0.0, **kw):
        super().__init__(**kw)
        self.heading_cw_deg = heading_cw_deg
        self.overrun_rate = overrun_rate
        self.heading_offset = 0.0  # heading at the last chip reset: fusion restarts from zero
        self.power_on()

    def apply_fault(self, fault: str, count: int) -> None:
        if fault == "reset":  # brown-out: power-on registers (CONFIG mode), heading re-zeroed
            self.heading_offset = float(self.heading_cw_deg())
            self.power_on()
        else:
            super().apply_fault(fault, count)

    def on_plug(self) -> None:
        """`unplug`/`replug` is the serial link only: the chip keeps its power, mode and zero.
        A chip that loses power with its adapter is `unplug`, `reset`, `replug`."""
        self._buf = bytearray()

    def power_on(self) -> None:
        self.registers = bytearray(0x80)
        self.registers[b.REG_CHIP_ID] = b.CHIP_ID
        self.registers[0x01] = 0xFB  # ACC_ID
        self.registers[0x02] = 0x32  # MAG_ID
        self.registers[0x03] = 0x0F  # GYR_ID
        self.registers[b.REG_OPR_MODE] = b.MODE_CONFIG
        self._buf = bytearray()

    def corrupt_checksum(self, reply: bytes) -> bytes:
        if reply[0] == b.READ_REPLY and len(reply) > 2:
            return bytes([reply[0], reply[1] + 1]) + reply[2:]
        return reply[:-1] + bytes([0x55])

    def foreign_reply(self, reply: bytes) -> bytes:
        """A late answer to another request: a write's status for a read, data for a write."""
        if reply[0] == b.READ_REPLY:
            return bytes([b.STATUS_REPLY, b.WRITE_SUCCESS])
        return bytes([b.READ_REPLY, 1, 0x00])

    def _refresh(self) -> None:
        if self.registers[b.REG_OPR_MODE] >= b.MODE_IMU:
            raw = int(round(((self.heading_cw_deg() - self.heading_offset) % 360.0) * 16)) % 5760
            self.registers[0x1A:0x1C] = raw.to_bytes(2, "little")
        else:
            self.registers[0x1A:0x20] = bytes(6)

    def handle(self, data: bytes) -> list[bytes]:
        self._buf += data
        out = []
        while self._buf:
            if self._buf[0] != b.START:
                del self._buf[0]
                out.append(bytes([b.STATUS_REPLY, 0x06]))  # WRONG_START_BYTE
                continue
            if len(self._buf) < 4:
                break
            op, reg, n = self._buf[1], self._buf[2], self._buf[3]
            if self.take_fault("over_run") or (self.overrun_rate and self.rng.random() < self.overrun_rate):
                del self._buf[:4 + (n if op == b.OP_WRITE else 0)]
                out.append(bytes([b.STATUS_REPLY, b.BUS_OVER_RUN]))
                continue
            if op == b.OP_READ:
                del self._buf[:4]
                if n == 0:
                    out.append(bytes([b.STATUS_REPLY, 0x09]))
                elif reg + n > len(self.registers):
                    out.append(bytes([b.STATUS_REPLY, 0x04]))
                else:
                    self._refresh()
                    out.append(bytes([b.READ_REPLY, n]) + bytes(self.registers[reg:reg + n]))
            elif op == b.OP_WRITE:
                if len(self._buf) < 4 + n:
                    break
                payload = bytes(self._buf[4:4 + n])
                del self._buf[:4 + n]
                if reg + n > len(self.registers) or reg == b.REG_CHIP_ID:
                    out.append(bytes([b.STATUS_REPLY, 0x03]))
                else:
                    self.registers[reg:reg + n] = payload
                    out.append(bytes([b.STATUS_REPLY, b.WRITE_SUCCESS]))
            else:
                del self._buf[:2]
                out.append(bytes([b.STATUS_REPLY, 0x06]))
        return out
