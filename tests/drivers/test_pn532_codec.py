"""PN532 frames: exact byte tables fed whole, byte by byte and with garbage around them."""
from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st

from drivers import pn532 as p

# (wire bytes, expected events) — frames as the User Manual and every PN532 library spell them.
FRAMES = [
    (bytes.fromhex("0000ff00ff00"), [p.Ack()]),
    (bytes.fromhex("0000ffff0000"), [p.Nack()]),
    (bytes.fromhex("0000ff01ff7f8100"), [p.ErrorFrame()]),
    # GetFirmwareVersion reply: IC 0x32, v1.6, support 0x07.
    (bytes.fromhex("0000ff06fad50332010607e800"), [p.Frame(0xD5, 0x03, bytes([0x32, 1, 6, 7]))]),
    # GetFirmwareVersion request, the classic first frame a host sends.
    (bytes.fromhex("0000ff02fed4022a00"), [p.Frame(0xD4, 0x02, b"")]),
    # InListPassiveTarget, 1 target, 106 kbps type A.
    (bytes.fromhex("0000ff04fcd44a0100e100"), [p.Frame(0xD4, 0x4A, bytes([1, 0]))]),
    # ACK immediately followed by a reply: both must come out (one read often holds both).
    (bytes.fromhex("0000ff00ff00") + bytes.fromhex("0000ff02fed51516"), [p.Ack(), p.Frame(0xD5, 0x15, b"")]),
]


def _extended_frame() -> tuple[bytes, list]:
    data = bytes(range(256)) + bytes(44)  # 300 bytes of data: needs the extended length
    wire = p.build_frame(0x41, data, tfi=p.PN532_TO_HOST)
    return wire, [p.Frame(0xD5, 0x41, data, extended=True)]


@pytest.mark.parametrize("wire,expected", FRAMES + [_extended_frame()])
def test_frames_whole_bytewise_and_with_garbage(wire, expected):
    assert p.PN532Codec().feed(wire) == expected
    codec = p.PN532Codec()
    got = []
    for b in wire:
        got += codec.feed(bytes([b]))
    assert got == expected
    codec = p.PN532Codec()
    assert codec.feed(b"\x13\x37\xab" + wire + b"\xde\xad\xbe\xef") == expected
    assert codec.discarded == 7


def test_extended_frame_header_is_ffff():
    wire, _ = _extended_frame()
    assert wire[:5] == b"\x00\x00\xff\xff\xff"
    n = (wire[5] << 8) | wire[6]
    assert n == 302 and (wire[5] + wire[6] + wire[7]) & 0xFF == 0


def test_builders_give_the_documented_bytes():
    assert p.get_firmware_version() == bytes.fromhex("0000ff02fed4022a00")
    assert p.in_list_passive_target() == bytes.fromhex("0000ff04fcd44a0100e100")
    assert p.sam_configuration(0x01, 0x14, 0x01) == bytes.fromhex("0000ff05fbd414011401020" + "0")
    # MaxRetries: ATR 0xFF, PSL 0x01, passive activation 0x01 (not 0xFF = forever).
    assert p.rf_configuration_max_retries() == bytes.fromhex("0000ff06fad43205ff0101f400")
    assert p.read_pages(4) == bytes.fromhex("0000ff05fbd440013004b700")
    assert p.write_page(5, b"abcd")[5:-2] == bytes([0xD4, 0x40, 1, 0xA2, 5]) + b"abcd"
    with pytest.raises(ValueError):
        p.write_page(5, b"abc")


def test_bad_length_checksum_is_reported_and_the_next_frame_still_parses():
    bad = bytes.fromhex("0000ff06fbd50332010607e800")  # LCS off by one
    good = bytes.fromhex("0000ff02fed51516")
    events = p.PN532Codec().feed(bad + good)
    assert isinstance(events[0], p.ChecksumError) and events[0].field == "LCS"
    assert events[-1] == p.Frame(0xD5, 0x15, b"")


def test_bad_data_checksum_is_reported_and_the_next_frame_still_parses():
    bad = bytes.fromhex("0000ff06fad50332010607e900")  # DCS off by one
    good = bytes.fromhex("0000ff00ff00")
    codec = p.PN532Codec()
    events = codec.feed(bad + good)
    assert isinstance(events[0], p.ChecksumError) and events[0].field == "DCS"
    assert events[-1] == p.Ack() and codec.checksum_errors == 1


def test_truncated_frame_then_a_whole_one_recovers():
    whole = bytes.fromhex("0000ff06fad50332010607e800")
    codec = p.PN532Codec()
    events = codec.feed(whole[:8]) + codec.feed(whole)
    # The truncated frame swallows bytes until its DCS fails, then the real frame is found.
    assert events[-1] == p.Frame(0xD5, 0x03, bytes([0x32, 1, 6, 7]))


def test_target_parsing():
    t = p.parse_in_list_passive_target(bytes.fromhex("01010044000704a1b2c3d4e5f6"))
    assert t.uid_hex == "04A1B2C3D4E5F6" and t.sens_res == 0x0044 and t.sel_res == 0
    assert p.parse_in_list_passive_target(b"\x00") is None
    with pytest.raises(ValueError):
        p.parse_in_list_passive_target(bytes.fromhex("0101004400"))  # cut before the UID
    with pytest.raises(ValueError):
        p.parse_in_list_passive_target(bytes.fromhex("010100440005aabbccddee"))  # 5-byte NFCID1


@settings(max_examples=60, deadline=None)
@given(command=st.integers(0, 255), data=st.binary(max_size=400),
       tfi=st.sampled_from([p.HOST_TO_PN532, p.PN532_TO_HOST]),
       junk=st.binary(max_size=20).filter(lambda b: 0 not in b), split=st.integers(0, 500))
def test_any_frame_round_trips_through_any_split(command, data, tfi, junk, split):
    wire = junk + p.build_frame(command, data, tfi=tfi) + junk
    codec = p.PN532Codec()
    split = min(split, len(wire))
    events = codec.feed(wire[:split]) + codec.feed(wire[split:])
    # Junk after the postamble 0x00 may begin with FF and so look like a start code: that is
    # reported as a checksum error, and never hides or alters the real frame.
    frames = [e for e in events if not isinstance(e, p.ChecksumError)]
    assert frames == [p.Frame(tfi, command, data, extended=len(data) + 2 > 255)]
