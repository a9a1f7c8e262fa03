"""RDT wire format: byte-exact codecs, sequence classification, parser robustness on arbitrary bytes."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.netft import rdt
from rtcontrol.core.errors import ProtocolError

u32 = st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)


def test_request_is_byte_exact_big_endian_with_full_32_bit_count():
    assert rdt.pack_request(rdt.CMD_START_REALTIME, 0) == bytes.fromhex("1234 0002 00000000")
    # The Willow Garage packer writes the low 16 bits twice; ours must carry all four bytes.
    assert rdt.pack_request(rdt.CMD_BIAS, 0x01020304) == bytes.fromhex("1234 0042 01020304")
    assert rdt.pack_request(rdt.CMD_STOP) == bytes.fromhex("1234 0000 00000000")


@pytest.mark.parametrize("cmd,count", [(-1, 0), (0x10000, 0), (2, -1), (2, 2**32)])
def test_request_rejects_out_of_range_fields(cmd, count):
    with pytest.raises(ValueError):
        rdt.pack_request(cmd, count)


def test_record_layout_matches_the_manual():
    data = struct.pack(">IIIiiiiii", 7, 99, 0x80000000, 1, -2, 3, -4, 5, -6)
    rec = rdt.parse_record(data)
    assert rec == rdt.Record(7, 99, 0x80000000, (1, -2, 3, -4, 5, -6))
    assert rdt.pack_record(7, 99, 0x80000000, [1, -2, 3, -4, 5, -6]) == data


@given(st.binary(max_size=200))
def test_record_parser_on_arbitrary_bytes_raises_only_protocol_error(data):
    if len(data) != rdt.RECORD_SIZE:
        with pytest.raises(ProtocolError):
            rdt.parse_record(data)
    else:
        rec = rdt.parse_record(data)
        assert rdt.pack_record(rec.rdt_sequence, rec.ft_sequence, rec.status, rec.counts) == data


@given(u32, u32, u32, st.tuples(i32, i32, i32, i32, i32, i32))
def test_record_round_trip(seq, ft, status, counts):
    rec = rdt.parse_record(rdt.pack_record(seq, ft, status, counts))
    assert rec == (seq, ft, status, counts)


@given(st.binary(max_size=64))
def test_request_parser_on_arbitrary_bytes(data):
    ok = len(data) == 8 and data[:2] == b"\x12\x34"
    if ok:
        req = rdt.parse_request(data)
        assert rdt.pack_request(req.command, req.sample_count) == data
    else:
        with pytest.raises(ProtocolError):
            rdt.parse_request(data)


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_saturate_int32_stays_in_range(v):
    c = rdt.saturate_int32(v)
    assert rdt.INT32_MIN <= c <= rdt.INT32_MAX
    if v == v and abs(v) < 2**30:
        assert abs(c - v) <= 0.5


@given(u32, st.integers(1, 2**31 - 1))
def test_sequence_newer_modulo_2_32(last, step):
    kind, skipped = rdt.classify_sequence((last + step) % 2**32, last)
    assert kind == (rdt.SEQ_NEXT if step == 1 else rdt.SEQ_GAP)
    assert skipped == step - 1


@given(u32, st.integers(1, rdt.REORDER_WINDOW))
def test_sequence_older_within_window_is_out_of_order(last, back):
    new = (last - back) % 2**32
    expected = rdt.SEQ_RESTART if new == 1 else rdt.SEQ_OLD  # 1 is how every new stream begins
    assert rdt.classify_sequence(new, last) == (expected, 0)


def test_sequence_wrap_and_special_cases():
    assert rdt.classify_sequence(0, 2**32 - 1) == (rdt.SEQ_NEXT, 0)
    assert rdt.classify_sequence(3, 2**32 - 2) == (rdt.SEQ_GAP, 4)
    assert rdt.classify_sequence(5, 5) == (rdt.SEQ_DUPLICATE, 0)
    assert rdt.classify_sequence(1, 5_000_000) == (rdt.SEQ_RESTART, 0)
    assert rdt.classify_sequence(1, 7) == (rdt.SEQ_RESTART, 0)  # a new stream after a short one
    assert rdt.classify_sequence(2, 7) == (rdt.SEQ_OLD, 0)
