"""ATI Net F/T Raw Data Transfer (RDT) wire format: the 8-byte request and the 36-byte record.

Byte-exact per the Net F/T manual §10 (protocols.md §1.2-1.3); everything is big-endian.
Request:  uint16 header 0x1234, uint16 command, uint32 sample_count (0 = infinite).
Record:   uint32 rdt_sequence, uint32 ft_sequence, uint32 status, int32 Fx Fy Fz Tx Ty Tz (counts).
The codecs are precompiled struct.Struct objects so the per-cycle path only calls unpack_from.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from rtcontrol.core.errors import ProtocolError

RDT_PORT = 49152
COMMAND_HEADER = 0x1234

CMD_STOP = 0x0000
CMD_START_REALTIME = 0x0002
CMD_START_BUFFERED = 0x0003
CMD_START_MULTIUNIT = 0x0004
CMD_RESET_LATCH = 0x0041
CMD_BIAS = 0x0042

REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
HEAD = struct.Struct(">III")  # a record's rdt_sequence, ft_sequence, status (what each datagram is judged by)
COUNTS = struct.Struct(">6i")  # its six counts, at offset HEAD.size
REQUEST_SIZE = REQUEST.size  # 8
RECORD_SIZE = RECORD.size  # 36

UINT32_MOD = 1 << 32
INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1


class Request(NamedTuple):
    command: int
    sample_count: int


class Record(NamedTuple):
    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]


def pack_request(command: int, sample_count: int = 0) -> bytes:
    """The 8-byte command datagram (unlike the widely copied Willow Garage packer, all 32 count bits)."""
    if not 0 <= command <= 0xFFFF:
        raise ValueError(f"RDT command must fit in 16 bits (got {command!r})")
    if not 0 <= sample_count < UINT32_MOD:
        raise ValueError(f"RDT sample_count must fit in 32 bits (got {sample_count!r})")
    return REQUEST.pack(COMMAND_HEADER, command, sample_count)


def parse_request(data: bytes | bytearray | memoryview) -> Request:
    """Decode a command datagram; anything but 8 bytes starting 0x1234 is a ProtocolError."""
    if len(data) != REQUEST_SIZE:
        raise ProtocolError(f"RDT request must be {REQUEST_SIZE} bytes (got {len(data)})")
    header, command, count = REQUEST.unpack(data)
    if header != COMMAND_HEADER:
        raise ProtocolError(f"RDT request header must be 0x1234 (got 0x{header:04x})")
    return Request(command, count)


def saturate_int32(value: float) -> int:
    """round() to counts, clamped to the int32 range the record can carry."""
    if value != value:  # NaN: the sensor would never send it; zero is the least surprising
        return 0
    if value >= INT32_MAX:
        return INT32_MAX
    if value <= INT32_MIN:
        return INT32_MIN
    return round(value)


def pack_record(rdt_sequence: int, ft_sequence: int, status: int, counts: tuple[int, ...] | list[int]) -> bytes:
    """The 36-byte record (sequence numbers wrap modulo 2^32; counts must already be int32)."""
    return RECORD.pack(rdt_sequence % UINT32_MOD, ft_sequence % UINT32_MOD, status % UINT32_MOD, *counts)


def parse_record(data: bytes | bytearray | memoryview) -> Record:
    """Decode one record; any length but 36 is a ProtocolError (never a struct.error)."""
    if len(data) != RECORD_SIZE:
        raise ProtocolError(f"RDT record must be {RECORD_SIZE} bytes (got {len(data)})")
    rdt, ft, status, *counts = RECORD.unpack(data)
    return Record(rdt, ft, status, tuple(counts))  # type: ignore[arg-type]


# Sequence classification of a new rdt_sequence against the last accepted one.
SEQ_NEXT = 0  # exactly last + 1
SEQ_GAP = 1  # newer, with skipped numbers (lost datagrams)
SEQ_DUPLICATE = 2  # same number again
SEQ_OLD = 3  # older by at most the reorder window: arrived out of order
SEQ_RESTART = 4  # 1 or far behind: the sensor started a new stream (rdt_sequence restarts at 1)

REORDER_WINDOW = 1024  # UDP on a LAN reorders by a few datagrams; far further back is a new stream


def classify_sequence(new: int, last: int) -> tuple[int, int]:
    """(kind, skipped) for rdt_sequence `new` after `last`, modulo 2^32 (wrap after 2^32-1 is NEXT)."""
    delta = (new - last) % UINT32_MOD
    if delta == 1:
        return SEQ_NEXT, 0
    if delta == 0:
        return SEQ_DUPLICATE, 0
    if delta < UINT32_MOD // 2:
        return SEQ_GAP, delta - 1
    if new == 1 or UINT32_MOD - delta > REORDER_WINDOW:  # a stream's first record, or far behind
        return SEQ_RESTART, 0
    return SEQ_OLD, 0
