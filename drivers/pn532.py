"""NXP PN532 over HSU (UART, 115200 8N1): a sans-I/O frame codec and a polling reader driver.

Frames (PN532 User Manual UM0701-02 §6.2):
    normal    00 00 FF LEN LCS TFI PD0..PDn DCS 00     LEN = 1 + n (TFI + data), LEN + LCS = 0
    extended  00 00 FF FF FF LENM LENL LCS TFI ... DCS 00   LENM + LENL + LCS = 0
    ACK       00 00 FF 00 FF 00
    NACK      00 00 FF FF 00 00
    error     00 00 FF 01 FF 7F 81 00   (application-level error: syntax error in a frame)
TFI is D4 host→PN532 and D5 PN532→host; the reply's command code is the request's + 1;
TFI + PD0..PDn + DCS = 0 (mod 256).

`PN532Codec.feed(bytes) -> list[event]` parses whatever arrived (whole frames, a byte at a
time, with garbage in between — it resynchronises on the next start code), h11 style: the
codec does no I/O. `PN532Reader` is the transport: wake-up preamble, SAMConfiguration,
RFConfiguration MaxRetries (by default the chip retries forever and a poll with no tag
never returns), then InListPassiveTarget + InDataExchange READ of page 4 at `rate_hz`,
emitting a `TagRead` (or `TagRejected`) per read.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import serial

from drivers import tag_format
from drivers.events import TagRead, TagRejected
from drivers.request import Exchange, MismatchedReply
from drivers.transport import PolledSerialDevice, ProtocolError

HOST_TO_PN532 = 0xD4
PN532_TO_HOST = 0xD5
START = b"\x00\xff"
ACK_FRAME = b"\x00\x00\xff\x00\xff\x00"
NACK_FRAME = b"\x00\x00\xff\xff\x00\x00"
ERROR_FRAME = b"\x00\x00\xff\x01\xff\x7f\x81\x00"
# HSU wake-up: 0x55 then enough zeros that the chip is awake before the first frame (§7.2.11).
WAKEUP = b"\x55\x55" + b"\x00" * 15

CMD_GET_FIRMWARE_VERSION = 0x02
CMD_SAM_CONFIGURATION = 0x14
CMD_RF_CONFIGURATION = 0x32
CMD_IN_DATA_EXCHANGE = 0x40
CMD_IN_LIST_PASSIVE_TARGET = 0x4A

RF_CFG_MAX_RETRIES = 0x05
BRTY_106_TYPE_A = 0x00
MIFARE_READ = 0x30  # NTAG21x / Ultralight READ: 4 pages = 16 bytes
MIFARE_WRITE = 0xA2  # NTAG21x / Ultralight WRITE: 1 page = 4 bytes

# InDataExchange status byte (low 6 bits), UM0701-02 §7.1.
STATUS_ERRORS = {
    0x01: "time out, the target has not answered",
    0x02: "CRC error detected by the CIU",
    0x03: "parity error",
    0x13: "data format error",
    0x14: "authentication error",
    0x27: "command not acceptable in the current context",
}


# -- events --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Ack:
    pass


@dataclass(frozen=True)
class Nack:
    pass


ACK = Ack()
NACK = Nack()


@dataclass(frozen=True)
class ErrorFrame:
    """The chip could not parse the last host frame (syntax error)."""


@dataclass(frozen=True)
class Frame:
    tfi: int
    command: int
    data: bytes
    extended: bool = False


@dataclass(frozen=True)
class ChecksumError:
    field: str  # "LCS" or "DCS"
    raw: bytes


# -- builders ------------------------------------------------------------------------------
def build_frame(command: int, params: bytes = b"", tfi: int = HOST_TO_PN532) -> bytes:
    """A normal frame (extended when TFI + data exceed 255 bytes)."""
    body = bytes([tfi, command]) + bytes(params)
    dcs = (-sum(body)) & 0xFF
    n = len(body)
    if n <= 0xFF:
        return b"\x00\x00\xff" + bytes([n, (-n) & 0xFF]) + body + bytes([dcs, 0x00])
    if n > 0xFFFF:
        raise ValueError("frame too long")
    hi, lo = n >> 8, n & 0xFF
    return b"\x00\x00\xff\xff\xff" + bytes([hi, lo, (-(hi + lo)) & 0xFF]) + body + bytes([dcs, 0x00])


def sam_configuration(mode: int = 0x01, timeout: int = 0x14, use_irq: int = 0x00) -> bytes:
    """SAMConfiguration: normal mode (no SAM); `timeout` in 50 ms units (virtual-card mode only)."""
    return build_frame(CMD_SAM_CONFIGURATION, bytes([mode, timeout, use_irq]))


def rf_configuration_max_retries(atr: int = 0xFF, psl: int = 0x01, passive_activation: int = 0x01) -> bytes:
    """RFConfiguration item 5 (MaxRetries). `passive_activation` = 0xFF retries forever: never."""
    return build_frame(CMD_RF_CONFIGURATION, bytes([RF_CFG_MAX_RETRIES, atr, psl, passive_activation]))


def in_list_passive_target(max_targets: int = 1, baud: int = BRTY_106_TYPE_A) -> bytes:
    return build_frame(CMD_IN_LIST_PASSIVE_TARGET, bytes([max_targets, baud]))


def read_pages(page: int, target: int = 1) -> bytes:
    """InDataExchange READ: 16 bytes from `page` (4 pages)."""
    return build_frame(CMD_IN_DATA_EXCHANGE, bytes([target, MIFARE_READ, page & 0xFF]))


def write_page(page: int, data: bytes, target: int = 1) -> bytes:
    """InDataExchange WRITE: 4 bytes to `page`."""
    if len(data) != 4:
        raise ValueError("an NTAG/Ultralight page is 4 bytes")
    return build_frame(CMD_IN_DATA_EXCHANGE, bytes([target, MIFARE_WRITE, page & 0xFF]) + bytes(data))


def get_firmware_version() -> bytes:
    return build_frame(CMD_GET_FIRMWARE_VERSION)


@dataclass(frozen=True)
class Target:
    """One ISO14443A target from InListPassiveTarget."""

    number: int
    sens_res: int
    sel_res: int
    uid: bytes

    @property
    def uid_hex(self) -> str:
        return self.uid.hex().upper()


def parse_in_list_passive_target(data: bytes) -> Target | None:
    """Reply data of InListPassiveTarget (after the command code) → Target or None (no tag)."""
    if not data:
        raise ValueError("empty InListPassiveTarget reply")
    if data[0] == 0:
        return None
    if len(data) < 6 or len(data) < 6 + data[5]:
        raise ValueError(f"short InListPassiveTarget reply {data.hex()}")
    uid_len = data[5]
    if uid_len not in (4, 7, 10):
        raise ValueError(f"NFCID1 length {uid_len} is not 4, 7 or 10")
    return Target(data[1], (data[2] << 8) | data[3], data[4], bytes(data[6:6 + uid_len]))


# -- codec ----------------------------------------------------------------------------------
class PN532Codec:
    """Bytes in, frames out; no I/O. Garbage and broken frames are skipped and counted."""

    MAX_BUFFER = 4096

    def __init__(self) -> None:
        self._buf = bytearray()
        self.discarded = 0  # bytes thrown away while looking for a start code
        self.checksum_errors = 0

    def clear(self) -> None:
        """Forget a partial frame (the transport does this before a new command)."""
        self._buf.clear()

    def feed(self, data: bytes) -> list:
        # Parse by offset and cut the buffer once at the end: deleting from the front of a
        # bytearray per frame makes a long burst quadratic.
        self._buf += data
        events: list = []
        buf = self._buf
        pos = 0
        n_buf = len(buf)
        while True:
            i = buf.find(START, pos)
            if i < 0:
                keep = 1 if n_buf > pos and buf[-1] == 0 else 0
                self._count_garbage(pos, n_buf - keep)
                pos = n_buf - keep
                break
            self._count_garbage(pos, i)
            pos = i
            if n_buf - pos < 4:
                break
            b0, b1 = buf[pos + 2], buf[pos + 3]
            if b0 == 0x00 and b1 == 0xFF:
                events.append(ACK)
                pos += 4
                continue
            if b0 == 0xFF and b1 == 0x00:
                events.append(NACK)
                pos += 4
                continue
            if b0 == 0xFF and b1 == 0xFF:  # extended frame
                if n_buf - pos < 7:
                    break
                hi, lo, lcs = buf[pos + 4], buf[pos + 5], buf[pos + 6]
                if (hi + lo + lcs) & 0xFF or (hi << 8 | lo) == 0:
                    pos = self._bad(events, "LCS", bytes(buf[pos:pos + 8]), pos)
                    continue
                header, length, extended = 7, hi << 8 | lo, True
            else:
                if (b0 + b1) & 0xFF or b0 == 0:
                    pos = self._bad(events, "LCS", bytes(buf[pos:pos + 8]), pos)
                    continue
                header, length, extended = 4, b0, False
            start = pos + header
            end = start + length  # index of DCS
            if n_buf <= end:
                break
            body = bytes(buf[start:end])
            if (sum(body) + buf[end]) & 0xFF:
                pos = self._bad(events, "DCS", bytes(buf[pos:end + 1]), pos)
                continue
            pos = end + 1
            if length == 1 and body[0] == 0x7F:
                events.append(ErrorFrame())
            elif length >= 2:
                events.append(Frame(body[0], body[1], body[2:], extended))
            else:
                events.append(Frame(body[0], -1, b"", extended))
        del buf[:pos]
        if len(buf) > self.MAX_BUFFER:  # a runaway length field: start over
            self._count_garbage(0, len(buf))
            buf.clear()
        return events

    def _count_garbage(self, start: int, stop: int) -> None:
        if stop > start:
            # Leading zeros are preamble, 0x55 the wake-up byte: not garbage.
            chunk = self._buf[start:stop]
            self.discarded += len(chunk) - chunk.count(0) - chunk.count(0x55)

    def _bad(self, events: list, field: str, raw: bytes, pos: int) -> int:
        self.checksum_errors += 1
        events.append(ChecksumError(field, raw))
        return pos + 2  # resync just past this start code; a real frame may begin inside


# -- transport -------------------------------------------------------------------------------
def _ack_of(command: int):
    """The `match` of a command's first answer: the ACK. A checksum error before it is line
    noise that looked like a start code (the codec resyncs past it): skipped and counted, and
    the ACK that follows is taken; none following is a timeout that names what was skipped."""
    def match(event):
        if isinstance(event, Ack):
            return event
        if isinstance(event, ChecksumError):
            raise MismatchedReply(f"{event.field} mismatch instead of ACK", "checksum_errors")
        if isinstance(event, Frame) and (event.tfi, event.command) == (PN532_TO_HOST, command + 1):
            raise ProtocolError(f"reply to command 0x{command:02X} without its ACK")
        if isinstance(event, Frame):
            return _not_ours(event, command)
        raise ProtocolError(f"expected ACK for command 0x{command:02X}, got {event}")
    return match


def _reply_of(command: int):
    """The `match` of a command's reply frame (TFI D5, code = command + 1). A checksum
    error is returned, not raised: the caller asks for the frame again with a NACK."""
    def match(event):
        if isinstance(event, Frame):
            if event.tfi == PN532_TO_HOST and event.command == command + 1:
                return event
            return _not_ours(event, command)
        if isinstance(event, ChecksumError):
            return event
        if isinstance(event, ErrorFrame):
            raise ProtocolError(f"PN532 error frame (syntax error) for command 0x{command:02X}")
        raise ProtocolError(f"unexpected reply to command 0x{command:02X}: {event}")
    return match


def _not_ours(frame: Frame, command: int) -> None:
    if frame.tfi == HOST_TO_PN532:
        return None  # our own frame, echoed by an adapter that loops TX back
    raise MismatchedReply(f"reply 0x{frame.command:02X} to command 0x{command:02X}")


class PN532Client:
    """Blocking command/response over an open serial port: send, wait for ACK, wait for reply.

    Used by the polling reader and by `tableside tag-write`.
    """

    def __init__(self, port: serial.SerialBase, ack_timeout: float = 0.1, reply_timeout: float = 0.15,
                 count: Callable[..., None] | None = None):
        self.port = port
        self.codec = PN532Codec()
        self.link = Exchange(port, self.codec, timeout=reply_timeout, count=count)
        self.ack_timeout = ack_timeout
        self.reply_timeout = reply_timeout
        self.nack_retries = 1
        self.nacks = 0

    def wake(self) -> None:
        self.port.write(WAKEUP)
        self.port.flush()

    def call(self, frame: bytes, command: int, reply_timeout: float | None = None) -> bytes:
        """Send one command frame; return the reply's data after the command code."""
        self.link.send(frame)
        self.link.receive(_ack_of(command), self.ack_timeout,
                          missing=f"no ACK for command 0x{command:02X} within {self.ack_timeout * 1000:.0f} ms")
        timeout = reply_timeout or self.reply_timeout
        for attempt in range(1 + self.nack_retries):
            reply = self.link.receive(_reply_of(command), timeout,
                                      missing=f"no reply to command 0x{command:02X} within {timeout * 1000:.0f} ms")
            if isinstance(reply, Frame):
                return reply.data
            if attempt < self.nack_retries:
                # A corrupted reply: NACK asks the chip to send the same reply again (UM0701-02
                # §6.2.1.3), cheaper and safer than re-running the command (a WRITE, say).
                self.nacks += 1
                self.link.send(NACK_FRAME)
        raise ProtocolError(f"{reply.field} mismatch in reply to 0x{command:02X}", "checksum_errors")

    def firmware_version(self) -> tuple[int, int, int, int]:
        data = self.call(get_firmware_version(), CMD_GET_FIRMWARE_VERSION)
        if len(data) != 4:
            raise ProtocolError(f"firmware version reply of {len(data)} bytes")
        return tuple(data)  # type: ignore[return-value]

    def setup(self, passive_retries: int = 0x01) -> None:
        """Wake the chip, leave SAM alone (normal mode), bound the passive-target retries."""
        self.wake()
        time.sleep(0.002)
        self.call(sam_configuration(), CMD_SAM_CONFIGURATION)
        self.call(rf_configuration_max_retries(passive_activation=passive_retries), CMD_RF_CONFIGURATION)

    def list_target(self) -> Target | None:
        data = self.call(in_list_passive_target(), CMD_IN_LIST_PASSIVE_TARGET)
        try:
            return parse_in_list_passive_target(data)
        except ValueError as exc:
            raise ProtocolError(str(exc)) from None

    def _exchange(self, frame: bytes) -> bytes:
        data = self.call(frame, CMD_IN_DATA_EXCHANGE)
        if not data:
            raise ProtocolError("empty InDataExchange reply")
        status = data[0] & 0x3F
        if status:
            raise ProtocolError(f"tag error 0x{status:02X}: {STATUS_ERRORS.get(status, 'unknown')}",
                                "tag_errors")
        return data[1:]

    def read(self, page: int) -> bytes:
        data = self._exchange(read_pages(page))
        if len(data) != 16:
            raise ProtocolError(f"READ returned {len(data)} bytes, expected 16")
        return data

    def write(self, page: int, data: bytes) -> None:
        self._exchange(write_page(page, data))

    def write_block(self, first_page: int, block: bytes, verify: bool = True) -> None:
        """Write `block` (a multiple of 4 bytes) page by page, then read it back."""
        if len(block) % 4:
            raise ValueError("block length must be a multiple of 4")
        for i in range(0, len(block), 4):
            self.write(first_page + i // 4, block[i:i + 4])
        if verify:
            back = b""
            for page in range(first_page, first_page + len(block) // 4, 4):
                back += self.read(page)
            if back[: len(block)] != block:
                raise ProtocolError("read-back after WRITE differs: the tag did not keep the data")


class PN532Reader(PolledSerialDevice):
    """One floor reader: polls for a tag at `rate_hz` and emits what the tag says.

    Each successful READ yields a `TagRead` (validated map coordinates) or a `TagRejected`
    with the reason; a reader sitting over a tag reports it on every poll, as the hardware does.
    """

    device = "pn532"

    def __init__(self, url: str, emit: Callable[[object], None], *, reader: str = "middle",
                 map_id: int | None = None, map_bounds: tuple[float, float, float, float] | None = None,
                 rate_hz: float = 25.0, ack_timeout: float = 0.1, reply_timeout: float = 0.15, **kw):
        super().__init__(url, emit, name=kw.pop("name", f"rfid_{reader}"), rate_hz=rate_hz, **kw)
        self.reader = reader
        self.map_id = map_id
        self.map_bounds = tuple(map_bounds) if map_bounds is not None else None
        self.ack_timeout = ack_timeout
        self.reply_timeout = reply_timeout
        self.client: PN532Client | None = None
        self.firmware: tuple[int, int, int, int] | None = None

    def initialize(self, port: serial.SerialBase) -> None:
        self.client = PN532Client(port, self.ack_timeout, self.reply_timeout, count=self.count)
        self.client.setup()
        self.firmware = self.client.firmware_version()

    def silent_hint(self) -> str:
        # Breakout boards select I2C, SPI or HSU with two switches; only HSU talks on a UART.
        return "is the PN532 set to HSU (UART) mode (SEL0 and SEL1 switches off) at 115200 baud?"

    def poll(self, port: serial.SerialBase) -> None:
        assert self.client is not None
        self.count("polls")
        target = self.client.list_target()
        self.seen()
        if target is None:
            return
        try:
            block = self.client.read(tag_format.USER_PAGE)
        except ProtocolError as exc:
            if exc.counter != "tag_errors":
                raise
            # The tag left the field mid-exchange (normal while driving over tags): the
            # reader is fine, so this neither counts towards a re-init nor raises a fault.
            self.count("tag_errors")
            self.seen()
            return
        t = self.seen()
        try:
            record = tag_format.read_record(block, self.map_id, self.map_bounds)
        except tag_format.TagRecordError as exc:
            self.count("rejected")
            self.emit(TagRejected(t, self.reader, target.uid_hex, exc.reason.value, exc.detail))
            return
        self.count("reads")
        self.emit(TagRead(t, self.reader, target.uid_hex, record.x, record.y))

    def health(self) -> dict:
        h = super().health()
        h["reader"] = self.reader
        if self.client is not None:
            h["counters"]["nacks"] = self.client.nacks
        h["firmware"] = list(self.firmware) if self.firmware else None
        return h
