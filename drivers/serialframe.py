"""Framing shared by the serial devices (e-stop board, haptic bridge): encoder and incremental parser.

Frame (all multi-byte fields little-endian; byte-exact spec in docs/serial-protocols.md):

    off  size  field
    0    1     SYNC     0xA5
    1    1     VERSION  0x01
    2    1     TYPE     message type (device specific)
    3    1     LEN      payload length N (fixed per TYPE)
    4    2     SEQ      sender's sequence number, +1 per frame, wraps 0xFFFF -> 0
    6    N     PAYLOAD
    6+N  2     CRC      CRC-16/CCITT-FALSE over bytes 1 .. 5+N (VERSION through PAYLOAD)

CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor; check("123456789") =
0x29B1. `binascii.crc_hqx(data, 0xFFFF)` is exactly that and runs in C.

The parser never blocks and never raises on wire data: it discards bytes up to the next SYNC,
rejects headers with a wrong version, an unknown type or a length that does not match the type
(the sync byte is then skipped and the search restarts one byte later, so a frame hiding behind a
false sync is still found), and yields a frame only when its CRC matches.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx
from collections.abc import Mapping

SYNC = 0xA5
VERSION = 0x01
HEADER_LEN = 6
CRC_LEN = 2
OVERHEAD = HEADER_LEN + CRC_LEN
MAX_PAYLOAD = 64
CRC_INIT = 0xFFFF

_SYNC_BYTE = bytes([SYNC])
_HEADER = struct.Struct("<BBBBH")
_CRC = struct.Struct("<H")


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of `data` (poly 0x1021, init 0xFFFF)."""
    return crc_hqx(data, CRC_INIT)


class FrameEncoder:
    """Builds frames of one message type into a preallocated buffer; owns the sender's sequence."""

    def __init__(self, msg_type: int, payload: struct.Struct, first_seq: int = 0) -> None:
        if payload.size > MAX_PAYLOAD:
            raise ValueError(f"payload of {payload.size} bytes exceeds {MAX_PAYLOAD}")
        self.msg_type = msg_type
        self.payload = payload
        self.seq = first_seq & 0xFFFF
        self._buf = bytearray(OVERHEAD + payload.size)
        self._mv = memoryview(self._buf)
        self._crc_end = HEADER_LEN + payload.size

    def encode(self, *fields: int | float) -> bytearray:
        """Pack one frame with the next sequence number; the returned buffer is reused by the next call."""
        buf = self._buf
        _HEADER.pack_into(buf, 0, SYNC, VERSION, self.msg_type, self.payload.size, self.seq)
        self.payload.pack_into(buf, HEADER_LEN, *fields)
        _CRC.pack_into(buf, self._crc_end, crc_hqx(self._mv[1 : self._crc_end], CRC_INIT))
        self.seq = (self.seq + 1) & 0xFFFF
        return buf


def encode_frame(msg_type: int, seq: int, payload: bytes) -> bytes:
    """One-off frame from raw payload bytes (tests, emulators, fault injection; not the hot path)."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = _HEADER.pack(SYNC, VERSION, msg_type, len(payload), seq & 0xFFFF) + bytes(payload)
    return body + _CRC.pack(crc16(body[1:]))


class FrameParser:
    """Incremental, non-blocking frame parser for one byte stream (one sender).

    Usage per control cycle::

        parser.feed(data)
        while (t := parser.next_frame()) >= 0:
            fields = codec.unpack_from(parser.buffer, parser.payload_offset)

    `buffer`/`payload_offset`/`seq` describe the frame just returned and stay valid until the next
    `feed()` or `next_frame()` call. Counters only grow; `bad_streak` is the number of CRC failures
    since the last good frame (the e-stop driver uses it to call a stream broken).
    """

    def __init__(self, expected_lengths: Mapping[int, int], max_buffer: int = 8192) -> None:
        for t, n in expected_lengths.items():
            if not 0 <= n <= MAX_PAYLOAD:
                raise ValueError(f"type 0x{t:02X}: payload length {n} out of 0..{MAX_PAYLOAD}")
        self._expected = dict(expected_lengths)
        self._max_buffer = max_buffer
        self.buffer = bytearray()
        self.payload_offset = HEADER_LEN
        self.seq = 0
        self._consumed = 0
        self._last_seq: int | None = None
        # counters
        self.bytes_in = 0
        self.frames = 0
        self.crc_errors = 0
        self.length_errors = 0
        self.header_errors = 0  # wrong version or unknown type after a sync byte
        self.garbage_bytes = 0  # bytes discarded outside good frames
        self.overflow_bytes = 0  # dropped because the buffer was full (reader far behind)
        self.seq_gaps = 0  # events: at least one frame missing
        self.lost_frames = 0  # sum of the missing frames
        self.seq_repeats = 0  # duplicate or older sequence numbers
        self.bad_streak = 0

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        """Append received bytes (any chunking)."""
        buf = self.buffer
        if self._consumed:
            del buf[: self._consumed]
            self._consumed = 0
        buf += data
        self.bytes_in += len(data)
        excess = len(buf) - self._max_buffer
        if excess > 0:
            # keep the newest bytes: stale device state is worthless
            del buf[:excess]
            self.overflow_bytes += excess

    def reset_sequence(self) -> None:
        """Forget the last sequence number (after a reconnect) so the next frame is not counted as a gap."""
        self._last_seq = None

    def next_frame(self) -> int:
        """Return the type of the next good frame in the buffer, or -1 when no complete one is left."""
        buf = self.buffer
        if self._consumed:
            del buf[: self._consumed]
            self._consumed = 0
        while True:
            n = len(buf)
            if n == 0:
                return -1
            if buf[0] != SYNC:
                i = buf.find(_SYNC_BYTE)
                if i < 0:
                    self.garbage_bytes += n
                    buf.clear()
                    return -1
                self.garbage_bytes += i
                del buf[:i]
                n -= i
            if n < 4:
                return -1
            typ = buf[2]
            length = buf[3]
            if buf[1] != VERSION or (expected := self._expected.get(typ)) is None:
                self.header_errors += 1
            elif length != expected:
                self.length_errors += 1
            else:
                end = HEADER_LEN + length
                if n < end + CRC_LEN:
                    return -1
                if crc_hqx(memoryview(buf)[1:end], CRC_INIT) != (buf[end] | (buf[end + 1] << 8)):
                    self.crc_errors += 1
                    self.bad_streak += 1
                else:
                    self._accept(buf[4] | (buf[5] << 8))
                    self._consumed = end + CRC_LEN
                    return typ
            # not a frame start: skip this sync byte and search again
            self.garbage_bytes += 1
            del buf[:1]

    def frame_bytes(self) -> bytes:
        """Copy of the raw frame last returned by next_frame() (tests and diagnostics)."""
        return bytes(self.buffer[: self._consumed])

    def _accept(self, seq: int) -> None:
        self.frames += 1
        self.bad_streak = 0
        self.seq = seq
        last = self._last_seq
        if last is not None:
            d = (seq - last - 1) & 0xFFFF
            if d:
                if d < 0x8000:
                    self.seq_gaps += 1
                    self.lost_frames += d
                else:
                    self.seq_repeats += 1
        self._last_seq = seq
