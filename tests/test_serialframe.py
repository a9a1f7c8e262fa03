"""The shared serial framing: CRC definition, encoder, and the resynchronising parser."""

from __future__ import annotations

import struct
from binascii import crc_hqx

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import serialframe as sf

TYPES = {0x01: 8, 0x10: 28, 0x81: 4}
PAYLOAD8 = struct.Struct("<BBHI")


def frames_of(parser: sf.FrameParser) -> list[tuple[int, int, bytes]]:
    out = []
    while (t := parser.next_frame()) >= 0:
        n = TYPES[t]
        out.append((t, parser.seq, bytes(parser.buffer[parser.payload_offset : parser.payload_offset + n])))
    return out


def test_crc_is_ccitt_false() -> None:
    # the standard check value of CRC-16/CCITT-FALSE, computed bitwise here as an independent reference
    def bitwise(data: bytes) -> int:
        crc = 0xFFFF
        for b in data:
            crc ^= b << 8
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
        return crc

    assert sf.crc16(b"123456789") == 0x29B1 == bitwise(b"123456789")
    assert sf.crc16(b"\x01\x10\x1c\x07\x00") == bitwise(b"\x01\x10\x1c\x07\x00")


def test_encoder_layout_and_sequence() -> None:
    enc = sf.FrameEncoder(0x01, PAYLOAD8, first_seq=0xFFFF)
    a = bytes(enc.encode(3, 0, 0x1234, 99))
    b = bytes(enc.encode(1, 0, 0x1234, 100))
    assert a[0] == sf.SYNC and a[1] == sf.VERSION and a[2] == 0x01 and a[3] == 8
    assert struct.unpack_from("<H", a, 4)[0] == 0xFFFF and struct.unpack_from("<H", b, 4)[0] == 0
    assert struct.unpack_from("<H", a, len(a) - 2)[0] == crc_hqx(a[1:-2], 0xFFFF)
    assert a == sf.encode_frame(0x01, 0xFFFF, PAYLOAD8.pack(3, 0, 0x1234, 99))


def test_parser_resyncs_and_counts() -> None:
    p = sf.FrameParser(TYPES)
    good1 = sf.encode_frame(0x01, 5, bytes(range(8)))
    good2 = sf.encode_frame(0x01, 8, bytes(8))  # seq 6, 7 missing
    broken = bytearray(sf.encode_frame(0x01, 9, bytes(8)))
    broken[7] ^= 0x40
    wrong_len = bytes([sf.SYNC, sf.VERSION, 0x01, 9])
    p.feed(b"\x00\xff" + good1 + wrong_len + b"\xa5\x02" + good2 + bytes(broken))
    got = frames_of(p)
    assert [(t, s) for t, s, _ in got] == [(0x01, 5), (0x01, 8)]
    assert got[0][2] == bytes(range(8))
    assert p.crc_errors == 1 and p.length_errors == 1 and p.header_errors == 1
    assert p.seq_gaps == 1 and p.lost_frames == 2
    assert p.bad_streak == 1
    p.feed(sf.encode_frame(0x01, 10, bytes(8)))
    assert [s for _, s, _ in frames_of(p)] == [10] and p.bad_streak == 0


def test_parser_waits_for_partial_frames() -> None:
    p = sf.FrameParser(TYPES)
    f = sf.encode_frame(0x81, 1, b"\x01\x00\x02\x00")
    for i in range(len(f) - 1):
        p.feed(f[i : i + 1])
        assert p.next_frame() == -1
    p.feed(f[-1:])
    assert p.next_frame() == 0x81 and p.frame_bytes() == f


def test_buffer_overflow_keeps_newest() -> None:
    p = sf.FrameParser(TYPES, max_buffer=64)
    p.feed(bytes(200) + sf.encode_frame(0x01, 1, bytes(8)))
    assert p.overflow_bytes > 0
    assert [s for _, s, _ in frames_of(p)] == [1]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(1, 64), max_size=30))
def test_arbitrary_bytes_never_crash_or_yield_bad_crc(data: bytes, cuts: list[int]) -> None:
    p = sf.FrameParser(TYPES)
    pos = 0
    for c in [*cuts, len(data)]:
        p.feed(data[pos : pos + c])
        pos += c
        while (t := p.next_frame()) >= 0:
            raw = p.frame_bytes()
            assert raw[0] == sf.SYNC and raw[2] == t and raw[3] == TYPES[t]
            assert crc_hqx(raw[1:-2], 0xFFFF) == raw[-2] | raw[-1] << 8
            assert raw in data


@settings(max_examples=300, deadline=None)
@given(
    st.binary(max_size=200),
    st.sampled_from(sorted(TYPES)),
    st.integers(0, 0xFFFF),
    st.data(),
    st.integers(1, 50),
)
def test_valid_frame_in_garbage_is_found(prefix: bytes, typ: int, seq: int, data: st.DataObject, chunk: int) -> None:
    payload = data.draw(st.binary(min_size=TYPES[typ], max_size=TYPES[typ]))
    frame = sf.encode_frame(typ, seq, payload)
    # the trailer completes any false header the garbage may have started (documented latency bound)
    stream = prefix + frame + bytes(sf.OVERHEAD + sf.MAX_PAYLOAD)
    p = sf.FrameParser(TYPES)
    found = []
    for i in range(0, len(stream), chunk):
        p.feed(stream[i : i + chunk])
        found += frames_of(p)
    assert (typ, seq, payload) in found


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.sampled_from(sorted(TYPES)), st.binary(min_size=28, max_size=28)), max_size=20),
    st.integers(1, 40),
)
def test_chunking_does_not_change_result(msgs: list[tuple[int, bytes]], chunk: int) -> None:
    stream = b"".join(sf.encode_frame(t, i, pl[: TYPES[t]]) for i, (t, pl) in enumerate(msgs))
    whole = sf.FrameParser(TYPES)
    whole.feed(stream)
    pieces = sf.FrameParser(TYPES)
    got = []
    for i in range(0, len(stream), chunk):
        pieces.feed(stream[i : i + chunk])
        got += frames_of(pieces)
    assert got == frames_of(whole)
    assert len(got) == len(msgs) and whole.seq_gaps == 0 and whole.garbage_bytes == 0


def test_encoder_rejects_oversized_payload() -> None:
    with pytest.raises(ValueError):
        sf.FrameEncoder(1, struct.Struct("<65s"))


def test_worked_examples_in_the_protocol_doc_are_valid_frames() -> None:
    import re
    from pathlib import Path

    from drivers import estop, haptic

    text = (Path(__file__).resolve().parents[1] / "docs" / "serial-protocols.md").read_text()
    blocks = re.findall(r"```\n(A5 01 [0-9A-F \n]+?)\n```", text)
    assert len(blocks) >= 6
    types = {
        estop.MSG_STATUS: estop.STATUS.size,
        estop.MSG_CONTROL: estop.CONTROL.size,
        haptic.MSG_POSE: haptic.POSE.size,
        haptic.MSG_FORCE: haptic.FORCE.size,
    }
    for block in blocks:
        raw = bytes.fromhex(block.replace("\n", " "))
        p = sf.FrameParser(types)
        p.feed(raw)
        assert p.next_frame() == raw[2] and p.frame_bytes() == raw and p.garbage_bytes == 0
