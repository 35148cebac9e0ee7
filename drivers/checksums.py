"""Checksums of the wire protocols, table-driven (the same tables every vendor SDK uses)."""
from __future__ import annotations


def _table(poly: int) -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ poly) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_XMODEM = _table(0x1021)
_BUYPASS = _table(0x8005)


def crc16_xmodem(data: bytes, crc: int = 0) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0, no reflection): RoboClaw packet serial, tag records."""
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _XMODEM[((crc >> 8) ^ b) & 0xFF]
    return crc


def crc16_buypass(data: bytes, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0, no reflection): Dynamixel Protocol 2.0."""
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _BUYPASS[((crc >> 8) ^ b) & 0xFF]
    return crc
