"""The official client libraries drive the emulators: proof that they speak the real protocols."""
from __future__ import annotations

import serial
from adafruit_pn532.uart import PN532_UART
from basicmicro import Basicmicro

from drivers import tag_format
from drivers.sim.emulators.pn532 import PN532Emulator, ntag213_memory
from drivers.sim.emulators.roboclaw import RoboClawEmulator

UID = bytes.fromhex("04112233445566")


def test_adafruit_pn532_reads_and_writes_an_emulated_tag():
    memory = ntag213_memory(UID, tag_format.encode_record(42, 1.25, 2.5))
    with PN532Emulator(lambda: memory) as emu:
        port = serial.Serial(emu.port, 115200, timeout=0.1)
        try:
            pn532 = PN532_UART(port)  # wakes the chip and reads the firmware version itself
            assert pn532.firmware_version == (0x32, 1, 6, 7)
            pn532.SAM_configuration()
            assert bytes(pn532.read_passive_target(timeout=0.5)) == UID
            pages = b"".join(bytes(pn532.ntag2xx_read_block(page)) for page in range(4, 8))
            assert tag_format.decode_record(pages) == tag_format.TagRecord(42, 1.25, 2.5)
            # Adafruit writes a new record page by page; our decoder reads it back.
            block = tag_format.encode_record(42, -3.0, 7.5)
            for i in range(4):
                assert pn532.ntag2xx_write_block(4 + i, block[4 * i:4 * i + 4])
            pages = b"".join(bytes(pn532.ntag2xx_read_block(page)) for page in range(4, 8))
            assert tag_format.decode_record(pages) == tag_format.TagRecord(42, -3.0, 7.5)
            assert not pn532.ntag2xx_write_block(2, b"\x00\x00\x00\x00")  # lock page: refused
        finally:
            port.close()


def test_adafruit_pn532_sees_no_tag_when_the_field_is_empty():
    with PN532Emulator(lambda: None) as emu:
        port = serial.Serial(emu.port, 115200, timeout=0.1)
        try:
            pn532 = PN532_UART(port)
            assert pn532.read_passive_target(timeout=0.2) is None
        finally:
            port.close()


def test_basicmicro_reads_emulated_roboclaw_encoders():
    counts = [123456, 2**32 - 5]
    with RoboClawEmulator(lambda: tuple(counts)) as emu:
        claw = Basicmicro(emu.port, 38400, timeout=0.05, retries=3)
        assert claw.Open()
        try:
            ok, m1, status = claw.ReadEncM1(0x80)
            assert ok and m1 == 123456
            ok, m2, _ = claw.ReadEncM2(0x80)
            assert ok and m2 == 2**32 - 5
            assert claw.GetEncoders(0x80) == (True, 123456, 2**32 - 5)
            ok, version = claw.ReadVersion(0x80)
            assert ok and version.startswith("USB Roboclaw")
            assert claw.ResetEncoders(0x80)
            counts[0] += 10
            assert claw.GetEncoders(0x80) == (True, 10, 0)
        finally:
            claw.close()
