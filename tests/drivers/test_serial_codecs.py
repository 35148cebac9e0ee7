"""RoboClaw, BNO055 and Dynamixel codecs against exact byte tables and property tests."""
from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings, strategies as st

from basicmicro.utils import initialize_crc_table
from drivers import bno055 as bn
from drivers import dynamixel as dx
from drivers import roboclaw as rc
from drivers.checksums import crc16_xmodem


def _feed_three_ways(make_codec, wire, trailing=b"\x5a\x00\xff"):
    whole = make_codec().feed(wire)
    codec = make_codec()
    bytewise = []
    for b in wire:
        bytewise += codec.feed(bytes([b]))
    codec = make_codec()
    garbage = codec.feed(wire + trailing)
    return whole, bytewise, garbage, codec


# -- RoboClaw --------------------------------------------------------------------------------
def test_crc_matches_basicmicro_table():
    table = initialize_crc_table(0x1021)
    crc = 0
    data = bytes([0x80, 16, 0x00, 0x01, 0xE2, 0x40, 0x02])
    for b in data:
        crc = ((crc << 8) ^ table[(crc >> 8) ^ b]) & 0xFFFF
    assert crc16_xmodem(data) == crc
    assert crc16_xmodem(b"123456789") == 0x31C3  # the CRC-16/XMODEM check value


ROBOCLAW_REPLIES = [
    # Read encoder M1 = 123456, status backward; CRC over 80 10 + data.
    (rc.CMD_READ_ENC_M1, struct.pack(">IB", 123456, 0x02), (123456, 0x02)),
    (rc.CMD_READ_ENC_M2, struct.pack(">IB", 0xFFFFFFFF, 0x01), (0xFFFFFFFF, 0x01)),
    (rc.CMD_READ_ENCODERS, struct.pack(">II", 7, 0x80000000), (7, 0x80000000)),
    (rc.CMD_READ_VERSION, b"USB Roboclaw 2x15a v4.2.8\n\x00", ("USB Roboclaw 2x15a v4.2.8",)),
]


@pytest.mark.parametrize("command,data,values", ROBOCLAW_REPLIES)
def test_roboclaw_replies(command, data, values):
    wire = rc.encode_reply(0x80, command, data)
    assert wire[-2:] == struct.pack(">H", crc16_xmodem(bytes([0x80, command]) + data))

    def make():
        codec = rc.RoboClawCodec(0x80)
        assert codec.request_read(command) == bytes([0x80, command])
        return codec

    whole, bytewise, garbage, codec = _feed_three_ways(make, wire)
    assert whole == bytewise == garbage == [rc.Reply(command, values)]
    assert codec.stray == 3  # trailing bytes after the reply are counted, not parsed


def test_roboclaw_crc_mismatch_and_write_ack():
    wire = bytearray(rc.encode_reply(0x80, 16, struct.pack(">IB", 5, 0)))
    wire[-1] ^= 0xFF
    codec = rc.RoboClawCodec(0x80)
    codec.request_read(16)
    (event,) = codec.feed(bytes(wire))
    assert isinstance(event, rc.CrcMismatch)
    # Reset encoders: 80 14 + CRC, acknowledged by FF.
    assert rc.encode_write(0x80, 20) == bytes([0x80, 20]) + struct.pack(">H", crc16_xmodem(b"\x80\x14"))
    codec.request_write(20)
    assert codec.feed(b"\xff") == [rc.WriteAck(20)]


def test_roboclaw_reply_for_another_address_fails_crc():
    wire = rc.encode_reply(0x81, 16, struct.pack(">IB", 5, 0))
    codec = rc.RoboClawCodec(0x80)
    codec.request_read(16)
    assert isinstance(codec.feed(wire)[0], rc.CrcMismatch)


@settings(max_examples=150, deadline=None)
@given(start=st.integers(0, 2**32 - 1), steps=st.lists(st.integers(-900, 900), min_size=1, max_size=60))
def test_unwrapper_sums_steps_across_wraparound(start, steps):
    unwrap = rc.EncoderUnwrapper(max_ticks_per_s=50_000)
    raw, t = start, 0.0
    total0, _ = unwrap.update(raw, t)
    for step in steps:
        raw = (raw + step) & 0xFFFFFFFF
        t += 0.02
        total, note = unwrap.update(raw, t, rc.STATUS_BACKWARD if step < 0 else 0)
        assert note in (None, "wrap")
    assert total - total0 == sum(steps)


def test_unwrapper_detects_a_controller_reset_by_the_direction_bit():
    unwrap = rc.EncoderUnwrapper(max_ticks_per_s=50_000)
    unwrap.update(800, 0.0)
    unwrap.update(900, 0.02)
    # After a reboot the counter restarted and counted 40 ticks forward (status: forward).
    total, note = unwrap.update(40, 0.3, 0)
    assert note == "reset" and total == 940 and unwrap.resets == 1
    total, note = unwrap.update(90, 0.32, 0)
    assert total == 990 and note is None


def test_unwrapper_reset_far_from_zero_and_glitches():
    unwrap = rc.EncoderUnwrapper(max_ticks_per_s=10_000)
    unwrap.update(5_000_000, 0.0)
    total, note = unwrap.update(12, 0.05)  # too far to have driven: a reset
    assert note == "reset" and total == 5_000_012
    total, note = unwrap.update(3_000_000_000, 0.07)  # impossible jump, not near zero: glitch
    assert total is None and note == "glitch" and unwrap.glitches == 1
    total, _ = unwrap.update(20, 0.09)
    assert total == 5_000_020  # the glitch left no trace


# -- BNO055 --------------------------------------------------------------------------------
def test_bno055_requests():
    assert bn.encode_read(0x1A, 2) == bytes.fromhex("aa011a02")
    assert bn.encode_write(0x3D, b"\x08") == bytes.fromhex("aa003d0108")
    with pytest.raises(ValueError):
        bn.encode_read(0x1A, 0)


@pytest.mark.parametrize("wire,expected,length", [
    (bytes.fromhex("bb02a005"), [bn.ReadReply(b"\xa0\x05")], 2),
    (bytes.fromhex("ee07"), [bn.StatusReply(bn.BUS_OVER_RUN)], 2),
    (bytes.fromhex("ee01"), [bn.StatusReply(bn.WRITE_SUCCESS)], None),
    (bytes.fromhex("bb01a0"), [bn.ReadReply(b"\xa0")], 1),
])
def test_bno055_replies(wire, expected, length):
    def make():
        codec = bn.BNO055Codec()
        codec.expect(length)
        return codec

    whole, bytewise, garbage, _ = _feed_three_ways(make, wire, trailing=b"\x13\x37")
    assert whole == bytewise == expected
    assert garbage[: len(expected)] == expected


def test_bno055_resyncs_past_garbage_and_a_wrong_length():
    codec = bn.BNO055Codec()
    codec.expect(2)
    # Garbage, a stray BB with the wrong length, then the real reply.
    events = codec.feed(bytes.fromhex("1234bb05") + bytes.fromhex("bb021000"))
    assert events == [bn.ReadReply(b"\x10\x00")] and codec.discarded == 4


@pytest.mark.parametrize("degrees_cw,yaw", [(0, 0.0), (90, -math.pi / 2), (180, math.pi),
                                            (270, math.pi / 2), (359.9375, math.radians(0.0625))])
def test_heading_clockwise_degrees_to_ccw_radians(degrees_cw, yaw):
    assert bn.heading_to_yaw(round(degrees_cw * 16)) == pytest.approx(yaw, abs=1e-12)


# -- Dynamixel Protocol 2.0 --------------------------------------------------------------------
# Packets as printed in the ROBOTIS e-Manual (Protocol 2.0 examples).
DYNAMIXEL = [
    (bytes.fromhex("fffffd0001030001194e"), dx.Packet(1, dx.INST_PING, b"")),
    (bytes.fromhex("fffffd0001070002840004001d15"), dx.Packet(1, dx.INST_READ, bytes.fromhex("84000400"))),
    (bytes.fromhex("fffffd000107005500060426655d"), dx.Packet(1, dx.INST_STATUS, bytes.fromhex("060426"), 0)),
    (bytes.fromhex("fffffd0001090003740000020000ca89"), dx.Packet(1, dx.INST_WRITE, bytes.fromhex("740000020000"))),
]


@pytest.mark.parametrize("wire,packet", DYNAMIXEL)
def test_dynamixel_manual_packets(wire, packet):
    whole, bytewise, garbage, _ = _feed_three_ways(dx.DynamixelCodec, wire)
    assert whole == bytewise == garbage == [packet]


def test_dynamixel_builders_match_the_manual():
    assert dx.encode_packet(1, dx.INST_PING) == DYNAMIXEL[0][0]
    assert dx.encode_read(1, 132, 4) == DYNAMIXEL[1][0]
    assert dx.encode_status(1, 0, bytes.fromhex("060426")) == DYNAMIXEL[2][0]
    assert dx.encode_write(1, 116, struct.pack("<i", 512)) == DYNAMIXEL[3][0]


def test_dynamixel_byte_stuffing():
    params = bytes.fromhex("ffff fd 01 ffff fd fd".replace(" ", ""))
    wire = dx.encode_packet(3, dx.INST_WRITE, params)
    assert wire[4:].count(b"\xff\xff\xfd\xfd") == 2  # no header can appear inside the packet
    assert wire[4:].find(dx.HEADER) < 0
    assert dx.DynamixelCodec().feed(wire) == [dx.Packet(3, dx.INST_WRITE, params)]


def test_dynamixel_crc_error_then_recovery():
    bad = bytearray(DYNAMIXEL[2][0])
    bad[-1] ^= 1
    events = dx.DynamixelCodec().feed(bytes(bad) + DYNAMIXEL[0][0])
    assert isinstance(events[0], dx.CrcError) and events[1] == DYNAMIXEL[0][1]


@settings(max_examples=100, deadline=None)
@given(servo=st.integers(0, 252), params=st.binary(max_size=40), split=st.integers(0, 80))
def test_dynamixel_round_trip(servo, params, split):
    wire = dx.encode_packet(servo, dx.INST_WRITE, params)
    codec = dx.DynamixelCodec()
    split = min(split, len(wire))
    assert codec.feed(wire[:split]) + codec.feed(wire[split:]) == [dx.Packet(servo, dx.INST_WRITE, params)]


@pytest.mark.parametrize("angle", [-1.5, -0.3, 0.0, 0.7, 2.0])
def test_servo_angle_conversion(angle):
    pos = dx.angle_to_position(angle)
    assert dx.position_to_angle(pos) == pytest.approx(angle, abs=math.pi / 4096)
    assert dx.angle_to_position(math.pi / 2) == 3072 and dx.angle_to_position(-4.0) == 0
