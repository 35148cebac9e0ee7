"""The tag record: exact layout, ndeflib interoperability, and every reason a tag is rejected."""
from __future__ import annotations

import math

import ndef
import pytest
from hypothesis import given, settings, strategies as st

from drivers import tag_format as tf
from drivers.checksums import crc16_xmodem


def test_layout_is_the_documented_one():
    block = tf.encode_record(0x1234, 1.5, -0.25)
    assert len(block) == 16
    assert block[0] == 0x03 and block[1] == 13 and block[15] == 0xFE
    assert block[2:5] == bytes([0xD5, 0x00, 0x0A])  # MB ME SR, TNF Unknown; no type; 10 bytes
    assert block[5:7] == b"T\x01"
    assert block[7:9] == b"\x12\x34"
    assert int.from_bytes(block[9:11], "big", signed=True) == 1500
    assert int.from_bytes(block[11:13], "big", signed=True) == -250
    assert int.from_bytes(block[13:15], "big") == crc16_xmodem(block[5:13])


def test_ndeflib_reads_what_we_write():
    block = tf.encode_record(7, 2.0, 3.0)
    (record,) = list(ndef.message_decoder(block[2:2 + block[1]]))
    assert record.type == "unknown" and len(record.data) == 10


@settings(max_examples=100, deadline=None)
@given(map_id=st.integers(0, 0xFFFF), x=st.floats(-32.767, 32.767), y=st.floats(-32.767, 32.767))
def test_round_trip_to_the_millimetre(map_id, x, y):
    rec = tf.decode_record(tf.encode_record(map_id, x, y))
    assert rec.map_id == map_id
    assert abs(rec.x - x) <= 0.0005 + 1e-12 and abs(rec.y - y) <= 0.0005 + 1e-12


@pytest.mark.parametrize("value", [math.nan, math.inf, 32.8, -40.0, 1e306, -1.7e308])
def test_unencodable_coordinates_are_refused(value):
    with pytest.raises(ValueError):
        tf.encode_record(1, value, 0.0)
    with pytest.raises(ValueError):
        tf.encode_record(1, 0.0, value)


@pytest.mark.parametrize("map_id", [-1, 65536, 1.5, "3"])
def test_bad_map_id_is_refused(map_id):
    with pytest.raises(ValueError):
        tf.encode_record(map_id, 0.0, 0.0)


def _reason(block, map_id=None, bounds=None):
    with pytest.raises(tf.TagRecordError) as info:
        tf.read_record(block, map_id, bounds)
    return info.value.reason


def test_blank_tag_is_not_ndef():
    assert _reason(bytes(16)) is tf.RejectReason.NOT_NDEF
    assert _reason(b"\x03\x20" + bytes(14)) is tf.RejectReason.NOT_NDEF  # length past the block


def test_a_foreign_ndef_record_is_not_ours():
    uri = b"".join(ndef.message_encoder([ndef.UriRecord("http://a.b")]))
    block = (bytes([0x03, len(uri)]) + uri + b"\xfe").ljust(16, b"\x00")
    assert _reason(block) is tf.RejectReason.NOT_TABLESIDE


def test_flipped_bit_fails_the_check_value():
    block = bytearray(tf.encode_record(7, 2.0, 3.0))
    block[10] ^= 0x01  # x changes by a millimetre: only the CRC can tell
    assert _reason(bytes(block)) is tf.RejectReason.BAD_CHECK


def test_future_version_is_reported():
    block = bytearray(tf.encode_record(7, 2.0, 3.0))
    block[6] = 2
    assert _reason(bytes(block)) is tf.RejectReason.UNSUPPORTED_VERSION


def test_another_maps_tag_is_not_used():
    assert _reason(tf.encode_record(8, 2.0, 3.0), map_id=7) is tf.RejectReason.WRONG_MAP


@pytest.mark.parametrize("x,y", [(-0.1, 1.0), (12.01, 1.0), (1.0, -5.0), (1.0, 9.5)])
def test_coordinates_outside_the_map_are_not_used(x, y):
    assert _reason(tf.encode_record(7, x, y), map_id=7, bounds=(0, 0, 12, 9)) is tf.RejectReason.OUT_OF_BOUNDS


def test_valid_tag_passes_all_checks():
    rec = tf.read_record(tf.encode_record(7, 11.999, 0.0), map_id=7, bounds=(0, 0, 12, 9))
    assert (rec.x, rec.y, rec.map_id) == (11.999, 0.0, 7)


def test_map_bounds_and_id():
    m = {"tables": [{"x": 1, "y": 2}, {"x": 8, "y": 5}], "tags": [{"uid": "a", "x": 3, "y": 0.5}],
         "pantry": {"x": 9, "y": 7}}
    assert tf.map_bounds(m, margin=0.5) == (0.5, 0.0, 9.5, 7.5)
    assert tf.map_id_for("demo") == crc16_xmodem(b"demo")
    with pytest.raises(ValueError):
        tf.map_bounds({})
