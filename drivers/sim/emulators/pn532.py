"""A PN532 over HSU with NTAG213 tags, served over a pty: the bytes a real reader sends.

`tag_in_field()` is the world: it returns the memory of the tag inside the antenna's field
(180 bytes, NTAG213 layout, see `ntag213_memory`) or None. WRITE commands change the tag:
written pages are kept per UID and overlay what the world provides, as ink stays on paper.
Like the chip, it ignores frames until woken by the HSU wake-up byte 0x55, and with the
power-on MaxRetries (0xFF) an InListPassiveTarget with no tag in the field never answers.
"""
from __future__ import annotations

from typing import Callable

from drivers import pn532 as p
from drivers.sim.emulators.base import PtyEmulator

NTAG213_PAGES = 45
NTAG213_USER_PAGES = range(4, 40)
FIRMWARE = bytes([0x32, 0x01, 0x06, 0x07])  # IC PN532, v1.6, supports ISO14443A/B + 18092


def ntag213_memory(uid: bytes, user: bytes = b"") -> bytes:
    """180 bytes of NTAG213 memory: UID + BCCs (pages 0..2), capability container (page 3),
    `user` from page 4 on, zeros elsewhere."""
    if len(uid) != 7:
        raise ValueError("an NTAG213 UID is 7 bytes")
    if len(user) > len(NTAG213_USER_PAGES) * 4:
        raise ValueError("user data larger than NTAG213 user memory")
    bcc0 = 0x88 ^ uid[0] ^ uid[1] ^ uid[2]
    bcc1 = uid[3] ^ uid[4] ^ uid[5] ^ uid[6]
    mem = bytearray(NTAG213_PAGES * 4)
    mem[0:4] = bytes([uid[0], uid[1], uid[2], bcc0])
    mem[4:8] = uid[3:7]
    mem[8:12] = bytes([bcc1, 0x48, 0x00, 0x00])
    mem[12:16] = bytes([0xE1, 0x10, 0x12, 0x00])  # NDEF CC: v1.0, 144 bytes, read/write
    mem[16:16 + len(user)] = user
    return bytes(mem)


def uid_of(memory: bytes) -> bytes:
    return bytes(memory[0:3]) + bytes(memory[4:8])


class PN532Emulator(PtyEmulator):
    name = "pn532"
    # `ack_noise`: line noise ending in a false start code (00 FF) just before the next `count`
    # ACKs, which the common `garbage` fault (data replies only) never produces.
    extra_faults = ("ack_noise",)

    def __init__(self, tag_in_field: Callable[[], bytes | None] = lambda: None, **kw):
        super().__init__(**kw)
        self.tag_in_field = tag_in_field
        self.written: dict[bytes, dict[int, bytes]] = {}
        self.commands: list[int] = []  # command codes received, for tests and the bench
        self.nacks_received = 0
        self.on_plug()

    def on_plug(self) -> None:
        self.codec = p.PN532Codec()
        self.awake = False
        self.passive_retries = 0xFF  # power-on default: retry forever
        self.selected: bytes | None = None
        self.pending_list = False
        self.last_reply: bytes | None = None

    def tag_memory(self, uid: bytes) -> bytes | None:
        """The written overlay of a tag, as a memory image over zeros (for tests/tools)."""
        pages = self.written.get(bytes(uid))
        if pages is None:
            return None
        mem = bytearray(NTAG213_PAGES * 4)
        for page, data in pages.items():
            mem[page * 4:page * 4 + 4] = data
        return bytes(mem)

    def _current(self) -> tuple[bytes, bytearray] | None:
        memory = self.tag_in_field()
        if memory is None:
            return None
        mem = bytearray(memory)
        uid = uid_of(mem)
        for page, data in self.written.get(uid, {}).items():
            mem[page * 4:page * 4 + 4] = data
        return uid, mem

    def _shape(self, reply: bytes) -> bytes:
        if reply == p.ACK_FRAME:
            if self.take_fault("ack_noise"):
                noise = bytes(self.rng.randrange(1, 256) for _ in range(self.rng.randint(1, 8)))
                return noise + b"\x00\xff" + reply
            return reply  # the other faults hit the replies that carry data
        return super()._shape(reply)

    def corrupt_checksum(self, reply: bytes) -> bytes:
        return reply[:-2] + bytes([reply[-2] ^ 0x5A, reply[-1]])  # DCS, postamble kept

    def foreign_reply(self, reply: bytes) -> bytes:
        """A stale reply: the firmware version, or "no target" if firmware was asked for."""
        if reply == p.ERROR_FRAME:
            return reply
        if reply[6] == p.CMD_GET_FIRMWARE_VERSION + 1:
            return p.build_frame(p.CMD_IN_LIST_PASSIVE_TARGET + 1, b"\x00", tfi=p.PN532_TO_HOST)
        return p.build_frame(p.CMD_GET_FIRMWARE_VERSION + 1, FIRMWARE, tfi=p.PN532_TO_HOST)

    def _reply(self, command: int, data: bytes = b"") -> bytes:
        frame = p.build_frame(command + 1, data, tfi=p.PN532_TO_HOST)
        self.last_reply = frame
        return frame

    def handle(self, data: bytes) -> list[bytes]:
        if not self.awake:
            i = data.find(0x55)
            if i < 0:
                return []
            self.awake = True
            data = data[i:]
        out: list[bytes] = []
        for event in self.codec.feed(data):
            if isinstance(event, p.Nack):
                self.nacks_received += 1
                if self.last_reply:
                    out.append(self.last_reply)
            elif isinstance(event, p.Frame) and event.tfi == p.HOST_TO_PN532:
                self.pending_list = False  # a new command aborts a waiting one
                self.commands.append(event.command)
                out.append(p.ACK_FRAME)
                reply = self._execute(event.command, event.data)
                if reply is not None:
                    out.append(reply)
            # ACK from the host, checksum errors: the chip stays quiet
        return out

    def tick(self) -> bytes:
        if self.pending_list and self._current() is not None:
            self.pending_list = False
            return self._list()
        return b""

    def _list(self) -> bytes:
        current = self._current()
        if current is None:
            self.selected = None
            return self._reply(p.CMD_IN_LIST_PASSIVE_TARGET, b"\x00")
        uid, _ = current
        self.selected = uid
        # Tg=1, SENS_RES 0x0044, SEL_RES 0x00 (NTAG21x), NFCID1 length 7, UID.
        return self._reply(p.CMD_IN_LIST_PASSIVE_TARGET, bytes([1, 1, 0x00, 0x44, 0x00, 7]) + uid)

    def _execute(self, command: int, params: bytes) -> bytes | None:
        if command == p.CMD_GET_FIRMWARE_VERSION:
            return self._reply(command, FIRMWARE)
        if command == p.CMD_SAM_CONFIGURATION:
            if len(params) < 1:
                return p.ERROR_FRAME
            return self._reply(command)
        if command == p.CMD_RF_CONFIGURATION:
            if params[:1] == bytes([p.RF_CFG_MAX_RETRIES]) and len(params) >= 4:
                self.passive_retries = params[3]
            return self._reply(command)
        if command == p.CMD_IN_LIST_PASSIVE_TARGET:
            if len(params) < 2 or params[1] != p.BRTY_106_TYPE_A:
                return self._reply(command, b"\x00")  # no type-A target at another baud rate
            if self._current() is None and self.passive_retries == 0xFF:
                self.pending_list = True  # the real chip waits for a tag for ever
                return None
            return self._list()
        if command == p.CMD_IN_DATA_EXCHANGE:
            return self._exchange(params)
        return p.ERROR_FRAME

    def _exchange(self, params: bytes) -> bytes:
        current = self._current()
        if len(params) < 2 or current is None or self.selected is None or current[0] != self.selected:
            return self._reply(p.CMD_IN_DATA_EXCHANGE, b"\x01")  # target did not answer
        uid, mem = current
        op = params[1]
        if op == p.MIFARE_READ and len(params) >= 3:
            page = params[2]
            if page >= NTAG213_PAGES:
                return self._reply(p.CMD_IN_DATA_EXCHANGE, b"\x01")
            # NTAG READ rolls over to page 0 past the last page.
            data = bytes(mem[((page + i) % NTAG213_PAGES) * 4 + j] for i in range(4) for j in range(4))
            return self._reply(p.CMD_IN_DATA_EXCHANGE, b"\x00" + data)
        if op == p.MIFARE_WRITE and len(params) >= 7:
            page = params[2]
            if page not in NTAG213_USER_PAGES:
                return self._reply(p.CMD_IN_DATA_EXCHANGE, b"\x01")  # the tag NAKs
            self.written.setdefault(uid, {})[page] = bytes(params[3:7])
            return self._reply(p.CMD_IN_DATA_EXCHANGE, b"\x00")
        return self._reply(p.CMD_IN_DATA_EXCHANGE, b"\x27")
