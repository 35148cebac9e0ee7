"""Property-based fuzzing of every device codec (sans-I/O, so no port is needed).

What a codec must do with bytes off a noisy wire: never raise, return only its documented
event types, keep its buffer bounded, give the same events however the stream is chunked
(h11's rule: the parser's state is the bytes, not the read sizes), and find a good frame
again after garbage. Round trips use the real builders, so a codec and its encoder cannot
drift apart.
"""
from __future__ import annotations

import struct

import pytest

from hypothesis import example, given, settings
from hypothesis import strategies as st

from drivers import bno055, dynamixel, pn532, roboclaw, tag_format
from drivers.transport import ProtocolError

# Bounded so the whole reliability folder stays well under a minute even with CI's 1000-example profile.
CODEC = settings(max_examples=min(settings.default.max_examples, 300), deadline=None)

# A stream split into chunks at arbitrary points.
chunked = st.lists(st.binary(max_size=64), max_size=40)


def feed_all(codec, chunks) -> list:
    events = []
    for chunk in chunks:
        events.extend(codec.feed(chunk))
    return events


def no_zero(data: bytes) -> bytes:
    return bytes(b for b in data if b not in (0x00,))


# -- PN532 -------------------------------------------------------------------------------------
PN532_EVENTS = (pn532.Ack, pn532.Nack, pn532.ErrorFrame, pn532.Frame, pn532.ChecksumError)


@CODEC
@given(chunked)
@example([bytes.fromhex("0000ffffff0fff") + b"\x01" * 60])      # a runaway extended length
@example([b"\x00\xff", b"\x05", b"\xfb", b"\xd5\x4b\x00\x00\x00", b"\xe0\x00"])
def test_pn532_codec_survives_any_bytes(chunks):
    codec = pn532.PN532Codec()
    for chunk in chunks:
        events = codec.feed(chunk)
        assert all(isinstance(e, PN532_EVENTS) for e in events)
        assert len(codec._buf) <= codec.MAX_BUFFER + 64


@CODEC
@given(st.binary(max_size=2000), st.lists(st.integers(0, 2000), max_size=12))
def test_pn532_chunking_does_not_change_events(stream, cuts):
    whole = pn532.PN532Codec().feed(stream)
    points = sorted(set(c for c in cuts if c <= len(stream)))
    pieces = [stream[a:b] for a, b in zip([0] + points, points + [len(stream)])]
    assert feed_all(pn532.PN532Codec(), pieces) == whole


@CODEC
@given(st.integers(0, 255), st.binary(max_size=400), st.sampled_from([pn532.HOST_TO_PN532, pn532.PN532_TO_HOST]))
def test_pn532_frame_round_trip_normal_and_extended(command, params, tfi):
    frame = pn532.build_frame(command, params, tfi)
    events = pn532.PN532Codec().feed(frame)
    assert events == [pn532.Frame(tfi, command, params, extended=len(params) + 2 > 255)]


@CODEC
@given(st.binary(max_size=80), st.binary(max_size=40), st.lists(st.integers(0, 200), max_size=6))
def test_pn532_finds_a_frame_after_garbage(garbage, params, cuts):
    # Garbage without a 0x00 byte cannot hold a start code, so nothing may swallow the frame.
    stream = no_zero(garbage) + pn532.build_frame(0x4B, params, pn532.PN532_TO_HOST)
    points = sorted(set(c for c in cuts if c <= len(stream)))
    pieces = [stream[a:b] for a, b in zip([0] + points, points + [len(stream)])]
    codec = pn532.PN532Codec()
    events = feed_all(codec, pieces)
    assert events == [pn532.Frame(pn532.PN532_TO_HOST, 0x4B, params)]
    assert codec.discarded == len(no_zero(garbage).replace(b"\x55", b""))


@CODEC
@given(st.binary(min_size=1, max_size=40), st.data())
def test_pn532_corrupted_frame_is_a_checksum_error_not_a_frame(params, data):
    frame = bytearray(pn532.build_frame(0x41, params, pn532.PN532_TO_HOST))
    # Corrupt one byte of the body or its DCS (LEN/LCS corruption changes the framing instead).
    i = data.draw(st.integers(5, len(frame) - 2))
    frame[i] ^= data.draw(st.integers(1, 255))
    events = pn532.PN532Codec().feed(bytes(frame))
    assert not any(isinstance(e, pn532.Frame) and e.data == params for e in events)
    assert any(isinstance(e, pn532.ChecksumError) for e in events)


@CODEC
@given(st.binary(max_size=30))
def test_pn532_in_list_passive_target_reply_parser(data):
    try:
        target = pn532.parse_in_list_passive_target(data)
    except ValueError as exc:
        assert str(exc)
        return
    if target is not None:
        assert len(target.uid) in (4, 7, 10)


# -- RoboClaw ----------------------------------------------------------------------------------
ROBOCLAW_EVENTS = (roboclaw.Reply, roboclaw.WriteAck, roboclaw.CrcMismatch, ProtocolError)
READ_COMMANDS = [roboclaw.CMD_READ_ENC_M1, roboclaw.CMD_READ_ENC_M2, roboclaw.CMD_READ_ENCODERS,
                 roboclaw.CMD_READ_VERSION]


@CODEC
@given(st.sampled_from(READ_COMMANDS + ["write"]), chunked)
def test_roboclaw_codec_survives_any_bytes(command, chunks):
    codec = roboclaw.RoboClawCodec()
    if command == "write":
        codec.request_write(roboclaw.CMD_RESET_ENCODERS)
    else:
        codec.request_read(command)
    events = feed_all(codec, chunks)
    assert all(isinstance(e, ROBOCLAW_EVENTS) for e in events)
    assert len(events) <= 1  # one request, at most one answer; the rest is counted as stray
    assert len(codec._buf) <= 64 + 64


@CODEC
@given(st.sampled_from([roboclaw.CMD_READ_ENC_M1, roboclaw.CMD_READ_ENC_M2]), st.integers(0, 2**32 - 1),
       st.integers(0, 255), st.integers(0, 255), st.lists(st.integers(0, 7), max_size=4))
def test_roboclaw_encoder_reply_round_trip(command, count, status, address, cuts):
    codec = roboclaw.RoboClawCodec(address)
    codec.request_read(command)
    reply = roboclaw.encode_reply(address, command, struct.pack(">IB", count, status))
    points = sorted(set(cuts))
    pieces = [reply[a:b] for a, b in zip([0] + points, points + [len(reply)])]
    assert feed_all(codec, pieces) == [roboclaw.Reply(command, (count, status))]


@CODEC
@given(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.integers(0, 6), st.integers(1, 255))
def test_roboclaw_corrupted_reply_is_a_crc_mismatch(m1, m2, index, flip):
    codec = roboclaw.RoboClawCodec()
    codec.request_read(roboclaw.CMD_READ_ENCODERS)
    reply = bytearray(roboclaw.encode_reply(roboclaw.DEFAULT_ADDRESS, roboclaw.CMD_READ_ENCODERS,
                                            struct.pack(">II", m1, m2)))
    reply[index] ^= flip
    events = codec.feed(bytes(reply))
    assert len(events) == 1 and isinstance(events[0], roboclaw.CrcMismatch)


@CODEC
@given(st.binary(max_size=64))
def test_roboclaw_bytes_with_nothing_outstanding_are_stray(data):
    codec = roboclaw.RoboClawCodec()
    assert codec.feed(data) == []
    assert codec.stray == len(data)


@CODEC
@given(st.integers(0, 2**32 - 1), st.lists(st.integers(-4000, 4000), min_size=1, max_size=200))
def test_encoder_unwrapper_follows_motion_across_wrap_around(start, steps):
    # 50 Hz samples of a wheel moving at most 4000 ticks per sample (200 000 ticks/s bound).
    unwrap = roboclaw.EncoderUnwrapper(max_ticks_per_s=250_000.0)
    true = 0
    base, _ = unwrap.update(start, 0.0)
    for i, step in enumerate(steps, start=1):
        true += step
        status = roboclaw.STATUS_BACKWARD if step < 0 else 0
        total, note = unwrap.update((start + true) & 0xFFFFFFFF, i * 0.02, status)
        assert total is not None, note
        assert total - base == true
    assert unwrap.glitches == 0


# -- BNO055 ------------------------------------------------------------------------------------
@CODEC
@given(st.one_of(st.none(), st.integers(1, 128)), chunked)
def test_bno055_codec_survives_any_bytes(expected, chunks):
    codec = bno055.BNO055Codec()
    codec.expect(expected)
    for chunk in chunks:
        for e in codec.feed(chunk):
            assert isinstance(e, (bno055.ReadReply, bno055.StatusReply))
            if isinstance(e, bno055.ReadReply):
                assert len(e.data) >= 1
                assert expected is None or len(e.data) == expected
            else:
                assert e.code in bno055.STATUS_NAMES and e.name
        assert len(codec._buf) <= 2 + 255


@CODEC
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=10), st.one_of(st.none(), st.integers(1, 8)))
def test_bno055_chunking_does_not_change_events(stream, cuts, expected):
    a = bno055.BNO055Codec()
    a.expect(expected)
    whole = a.feed(stream)
    b = bno055.BNO055Codec()
    b.expect(expected)
    points = sorted(set(c for c in cuts if c <= len(stream)))
    assert feed_all(b, [stream[x:y] for x, y in zip([0] + points, points + [len(stream)])]) == whole


@CODEC
@given(st.binary(min_size=1, max_size=128))
def test_bno055_read_reply_round_trip_after_noise(payload):
    codec = bno055.BNO055Codec()
    codec.expect(len(payload))
    noise = bytes([0x12, 0x34])  # neither 0xBB nor 0xEE: skipped byte by byte
    assert codec.feed(noise + bytes([bno055.READ_REPLY, len(payload)]) + payload) == [bno055.ReadReply(payload)]
    assert codec.discarded == 2


@CODEC
@given(st.integers(-(2**15), 2**15 - 1))
def test_bno055_heading_conversion_is_wrapped_and_ccw(raw):
    import math

    yaw = bno055.heading_to_yaw(raw)
    assert -math.pi < yaw <= math.pi
    # Clockwise heading in 1/16 degree is counter-clockwise yaw with the sign flipped.
    expected = -math.radians(raw / 16.0)
    assert abs(math.remainder(yaw - expected, 2 * math.pi)) < 1e-9


# -- Dynamixel ---------------------------------------------------------------------------------
@CODEC
@given(chunked)
@example([dynamixel.HEADER + b"\x01\xff\x03" + b"\xff" * 30])   # declared length over MAX_LENGTH
def test_dynamixel_codec_survives_any_bytes(chunks):
    codec = dynamixel.DynamixelCodec()
    for chunk in chunks:
        for e in codec.feed(chunk):
            assert isinstance(e, (dynamixel.Packet, dynamixel.CrcError))
        assert len(codec._buf) <= 7 + codec.MAX_LENGTH + 64


@CODEC
@given(st.binary(max_size=3000), st.lists(st.integers(0, 3000), max_size=10))
def test_dynamixel_chunking_does_not_change_events(stream, cuts):
    whole = dynamixel.DynamixelCodec().feed(stream)
    points = sorted(set(c for c in cuts if c <= len(stream)))
    pieces = [stream[a:b] for a, b in zip([0] + points, points + [len(stream)])]
    assert feed_all(dynamixel.DynamixelCodec(), pieces) == whole


@CODEC
@given(st.binary(max_size=200))
@example(b"\xff\xff\xfd\xfd")
@example(b"\xff\xff\xfd\xff\xff\xfd")
def test_dynamixel_byte_stuffing_round_trip(data):
    stuffed = dynamixel.stuff(data)
    assert dynamixel.unstuff(stuffed) == data
    # Every FF FF FD is followed by the stuffing FD, so a header can never appear inside.
    for i in range(len(stuffed) - 2):
        if stuffed[i:i + 3] == b"\xff\xff\xfd":
            assert stuffed[i + 3:i + 4] == b"\xfd"


@CODEC
@given(st.integers(0, 252), st.sampled_from([dynamixel.INST_PING, dynamixel.INST_READ, dynamixel.INST_WRITE]),
       st.lists(st.sampled_from([0x00, 0xFF, 0xFD, 0x01]), max_size=60).map(bytes),
       st.binary(max_size=40).map(lambda b: bytes(x for x in b if x != 0xFF)))
def test_dynamixel_packet_round_trip_after_garbage(servo_id, instruction, params, garbage):
    # Parameters drawn from FF/FD-heavy bytes to exercise stuffing; garbage without 0xFF holds no header.
    packet = dynamixel.encode_packet(servo_id, instruction, params)
    codec = dynamixel.DynamixelCodec()
    assert codec.feed(garbage + packet) == [dynamixel.Packet(servo_id, instruction, params)]
    assert codec.discarded == len(garbage)


@CODEC
@given(st.integers(0, 252), st.integers(0, 127), st.binary(max_size=12), st.data())
def test_dynamixel_status_corruption_is_never_a_different_packet(servo_id, error, params, data):
    packet = bytearray(dynamixel.encode_status(servo_id, error, params))
    i = data.draw(st.integers(4, len(packet) - 1))
    packet[i] ^= data.draw(st.integers(1, 255))
    events = dynamixel.DynamixelCodec().feed(bytes(packet))
    good = dynamixel.Packet(servo_id, dynamixel.INST_STATUS, params, error)
    # CRC-16 catches every single-byte error: either a CrcError, or nothing yet (a longer
    # declared length still waiting for bytes), never a wrong packet.
    assert all(isinstance(e, dynamixel.CrcError) for e in events), events
    assert good not in events


# -- the floor tag record ------------------------------------------------------------------------
@CODEC
@given(st.binary(max_size=40))
@example(b"\x03\x0d\xd5\x00\x0a" + b"\x00" * 11)
@example(b"\x03\xff")
@example(b"\x03\x0d\x91\x01\x0aT" + b"\x00" * 10)     # a well-known-type record instead of ours
def test_tag_record_decoder_raises_only_its_error(block):
    try:
        record = tag_format.decode_record(block)
    except tag_format.TagRecordError as exc:
        assert isinstance(exc.reason, tag_format.RejectReason) and exc.detail
        return
    assert -32.768 <= record.x <= 32.767 and -32.768 <= record.y <= 32.767


@CODEC
@given(st.integers(0, 0xFFFF), st.integers(-32768, 32767), st.integers(-32768, 32767))
def test_tag_record_round_trip(map_id, x_mm, y_mm):
    block = tag_format.encode_record(map_id, x_mm / 1000.0, y_mm / 1000.0)
    assert len(block) == tag_format.RECORD_SIZE
    record = tag_format.decode_record(block)
    assert (record.map_id, record.x_mm, record.y_mm) == (map_id, x_mm, y_mm)


@CODEC
@given(st.integers(0, 0xFFFF), st.integers(-32768, 32767), st.integers(-32768, 32767),
       st.integers(0, 15), st.integers(0, 7))
def test_a_flipped_bit_never_moves_a_tag(map_id, x_mm, y_mm, byte, bit):
    block = bytearray(tag_format.encode_record(map_id, x_mm / 1000.0, y_mm / 1000.0))
    block[byte] ^= 1 << bit
    try:
        record = tag_format.decode_record(bytes(block))
    except tag_format.TagRecordError:
        return
    # Only the terminator TLV (byte 15) lies outside the checked message.
    assert byte == 15
    assert (record.map_id, record.x_mm, record.y_mm) == (map_id, x_mm, y_mm)


# |x| <= 1e300 here; beyond that `x * 1000` overflows, the case the test below pins down.
coordinate = st.one_of(st.floats(min_value=-1e300, max_value=1e300), st.sampled_from([float("nan"), float("inf")]),
                       st.integers(-10**6, 10**6))


@CODEC
@given(coordinate, coordinate, st.integers(-5, 70000))
def test_tag_record_encoder_refuses_impossible_coordinates(x, y, map_id):
    try:
        block = tag_format.encode_record(map_id, x, y)
    except ValueError as exc:
        assert str(exc)
        return
    record = tag_format.decode_record(block)
    assert abs(record.x - x) <= 0.0005 + 1e-9 and abs(record.y - y) <= 0.0005 + 1e-9


def test_tag_record_encoder_refuses_a_huge_finite_coordinate_with_value_error():
    with pytest.raises(ValueError, match="does not fit"):
        tag_format.encode_record(1, 1e306, 0.0)


@CODEC
@given(st.floats(-40, 40), st.floats(-40, 40))
def test_tag_validation_against_bounds(x, y):
    bounds = (0.0, 0.0, 12.0, 9.0)
    record = tag_format.TagRecord(tag_format.map_id_for("test room"), x, y)
    inside = 0.0 <= x <= 12.0 and 0.0 <= y <= 9.0
    try:
        tag_format.validate_record(record, record.map_id, bounds)
        assert inside
    except tag_format.TagRecordError as exc:
        assert not inside and exc.reason is tag_format.RejectReason.OUT_OF_BOUNDS
