"""The floor tag's coordinate record: one NDEF record in the first 16 bytes of user memory.

NTAG21x / MIFARE Ultralight user memory starts at page 4; one READ (0x30) returns pages 4..7,
16 bytes, so the whole record is read in one exchange. Byte layout (offsets in that block):

    0      0x03       NDEF Message TLV (NFC Forum Type 2 Tag)
    1      0x0D       TLV length: 13 bytes of NDEF message follow
    2      0xD5       record header: MB=1 ME=1 CF=0 SR=1 IL=0, TNF=0x05 (Unknown)
    3      0x00       type length (TNF Unknown has no type)
    4      0x0A       payload length: 10
    5      0x54 'T'   payload[0] magic: a Tableside coordinate record
    6      0x01       payload[1] format version
    7..8   u16 BE     payload[2:4] map id (see `map_id_for`)
    9..10  i16 BE     payload[4:6] x, millimetres in the map frame
    11..12 i16 BE     payload[6:8] y, millimetres in the map frame
    13..14 u16 BE     payload[8:10] check value: CRC-16/XMODEM of payload[0:8]
    15     0xFE       Terminator TLV

The NDEF message (bytes 2..14) is built and parsed with `ndeflib`, so any NFC phone app
shows it as a well-formed record. Coordinates span +-32.767 m, a restaurant's worth.
A record is *used* only if it decodes, its check value matches, its map id is the active
map's and its coordinates lie inside the map's bounds; otherwise `TagRecordError.reason`
says why (a `RejectReason`).
"""
from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

import ndef

from drivers.checksums import crc16_xmodem

USER_PAGE = 4  # first user-memory page of NTAG21x / Ultralight
RECORD_SIZE = 16  # bytes: pages 4..7, one READ
MAGIC = 0x54
VERSION = 1
_PAYLOAD = struct.Struct(">BBHhh")  # magic, version, map id, x mm, y mm


class RejectReason(str, enum.Enum):
    NOT_NDEF = "not_ndef"  # no NDEF TLV / not a well-formed message (blank or foreign tag)
    NOT_TABLESIDE = "not_tableside"  # NDEF, but not our record
    UNSUPPORTED_VERSION = "unsupported_version"
    BAD_CHECK = "bad_check"  # check value does not match: a corrupted or hand-edited tag
    WRONG_MAP = "wrong_map"  # written for another map
    OUT_OF_BOUNDS = "out_of_bounds"  # coordinates outside the active map


class TagRecordError(ValueError):
    def __init__(self, reason: RejectReason, detail: str):
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class TagRecord:
    map_id: int
    x: float  # metres, map frame
    y: float

    @property
    def x_mm(self) -> int:
        return round(self.x * 1000)

    @property
    def y_mm(self) -> int:
        return round(self.y * 1000)


def map_id_for(name: str) -> int:
    """A map's 16-bit id derived from its name: CRC-16/XMODEM of the UTF-8 name."""
    return crc16_xmodem(name.encode("utf-8"))


def _to_mm(value: float, axis: str) -> int:
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{axis} must be a finite number of metres, got {value!r}")
    # Compare before scaling: value * 1000 overflows to inf for |value| > 1.8e305.
    mm = round(value * 1000) if abs(value) < 1e6 else 1 << 20
    if not -32768 <= mm <= 32767:
        raise ValueError(f"{axis}={value} m does not fit the tag record (+-32.767 m)")
    return mm


def encode_record(map_id: int, x: float, y: float) -> bytes:
    """The 16 bytes to write to pages 4..7 for a tag at (x, y) metres in map `map_id`."""
    if not isinstance(map_id, int) or not 0 <= map_id <= 0xFFFF:
        raise ValueError(f"map id must be an integer 0..65535, got {map_id!r}")
    body = _PAYLOAD.pack(MAGIC, VERSION, map_id, _to_mm(x, "x"), _to_mm(y, "y"))
    payload = body + struct.pack(">H", crc16_xmodem(body))
    message = b"".join(ndef.message_encoder([ndef.Record("unknown", "", payload)]))
    block = bytes([0x03, len(message)]) + message + b"\xfe"
    assert len(block) == RECORD_SIZE, len(block)
    return block


def decode_record(block: bytes) -> TagRecord:
    """Parse pages 4..7 (at least 16 bytes); raises TagRecordError (not validated for a map)."""
    block = bytes(block)
    if len(block) < 2 or block[0] != 0x03:
        raise TagRecordError(RejectReason.NOT_NDEF, "no NDEF message TLV at page 4")
    length = block[1]
    if length == 0xFF or 2 + length > len(block):
        raise TagRecordError(RejectReason.NOT_NDEF,
                             f"NDEF message of {length} bytes does not fit the first {len(block)}")
    try:
        records = list(ndef.message_decoder(block[2:2 + length]))
    except ndef.DecodeError as exc:
        raise TagRecordError(RejectReason.NOT_NDEF, f"malformed NDEF message: {exc}") from None
    if len(records) != 1 or records[0].type != "unknown" or len(records[0].data) != 10:
        raise TagRecordError(RejectReason.NOT_TABLESIDE,
                             f"expected one 10-byte Unknown record, got {records!r}")
    payload = bytes(records[0].data)
    magic, version, map_id, x_mm, y_mm = _PAYLOAD.unpack(payload[:8])
    if magic != MAGIC:
        raise TagRecordError(RejectReason.NOT_TABLESIDE, f"magic byte 0x{magic:02X}")
    if version != VERSION:
        raise TagRecordError(RejectReason.UNSUPPORTED_VERSION, f"record version {version}")
    (check,) = struct.unpack(">H", payload[8:10])
    expected = crc16_xmodem(payload[:8])
    if check != expected:
        raise TagRecordError(RejectReason.BAD_CHECK,
                             f"check value 0x{check:04X}, content gives 0x{expected:04X}")
    return TagRecord(map_id, x_mm / 1000.0, y_mm / 1000.0)


def validate_record(record: TagRecord, map_id: int | None,
                    bounds: tuple[float, float, float, float] | None) -> TagRecord:
    """Check a decoded record against the active map; `bounds` = (x_min, y_min, x_max, y_max) m."""
    if map_id is not None and record.map_id != map_id:
        raise TagRecordError(RejectReason.WRONG_MAP,
                             f"tag belongs to map {record.map_id}, the active map is {map_id}")
    if bounds is not None:
        x_min, y_min, x_max, y_max = bounds
        if not (x_min <= record.x <= x_max and y_min <= record.y <= y_max):
            raise TagRecordError(RejectReason.OUT_OF_BOUNDS,
                                 f"({record.x:.3f}, {record.y:.3f}) m is outside the map "
                                 f"[{x_min}, {x_max}] x [{y_min}, {y_max}]")
    return record


def read_record(block: bytes, map_id: int | None = None,
                bounds: tuple[float, float, float, float] | None = None) -> TagRecord:
    """Decode and validate in one step (what the RFID driver does with each READ)."""
    return validate_record(decode_record(block), map_id, bounds)


def map_bounds(map_file: dict, margin: float = 1.0) -> tuple[float, float, float, float]:
    """Bounds of a map file (tables, tags, pantry, walls if any) grown by `margin` metres."""
    xs: list[float] = []
    ys: list[float] = []
    for item in list(map_file.get("tables", [])) + list(map_file.get("tags", [])):
        xs.append(float(item["x"]))
        ys.append(float(item["y"]))
    pantry = map_file.get("pantry")
    if pantry:
        xs.append(float(pantry["x"]))
        ys.append(float(pantry["y"]))
    for wall in map_file.get("walls", []) or []:
        points = wall.get("points", []) if isinstance(wall, dict) else wall
        # A wall is a segment [x0, y0, x1, y1] (the store's form) or a list of [x, y] points.
        if points and all(isinstance(v, (int, float)) for v in points):
            points = [points[i:i + 2] for i in range(0, len(points) - 1, 2)]
        for p in points:
            xs.append(float(p[0]))
            ys.append(float(p[1]))
    if not xs:
        raise ValueError("map has no tables, tags, pantry or walls to bound it")
    return (min(xs) - margin, min(ys) - margin, max(xs) + margin, max(ys) + margin)
