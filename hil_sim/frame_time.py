"""How long a classic CAN frame occupies the wire, and when each frame of a cycle would finish on it.

Pure computation, no I/O, no clock: `hil-sim serve` (hil_sim.wire) feeds it the times it sees frames
and releases each frame when this model says it would have finished on a serial bus at the
configured bitrate, so a wall-clock HIL run pays SYNC + TPDOs + RPDOs as the real bus would.

Frame length (protocols.md §2.5), interframe space included: 11-bit ID 47 + 8 n bits, 29-bit ID
67 + 8 n. Stuffing: the worst case adds floor((s - 1) / 4) bits over the s bits it applies to
(Tindell/Davis; drivers.canopen402.busload, which check-config uses, counts the same), or
`exact_frame_bits` stuffs the real bit stream (SOF .. CRC) of a given id and payload.
"""

from __future__ import annotations

from drivers.canopen402.busload import frame_bits

__all__ = ["WireClock", "exact_frame_bits", "frame_bits", "frame_s"]

_CRC15_POLY = 0x4599


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= _CRC15_POLY
    return crc


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - k)) & 1 for k in range(width)]


def exact_frame_bits(can_id: int, data: bytes | bytearray, *, extended: bool = False) -> int:
    """Bits of this exact data frame on the wire: the stuffed SOF..CRC plus the 10 unstuffed bits
    that follow (CRC delimiter, ACK slot and delimiter, 7-bit EOF) and the 3-bit interframe space."""
    n = len(data)
    if not 0 <= n <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {n}")
    if extended:
        if not 0 <= can_id < 1 << 29:
            raise ValueError(f"29-bit id out of range: {can_id:#x}")
        # SOF, base id, SRR=1, IDE=1, id extension, RTR=0, r1, r0
        head = [0, *_bits(can_id >> 18, 11), 1, 1, *_bits(can_id & 0x3FFFF, 18), 0, 0, 0]
    else:
        if not 0 <= can_id < 1 << 11:
            raise ValueError(f"11-bit id out of range: {can_id:#x}")
        head = [0, *_bits(can_id, 11), 0, 0, 0]  # SOF, id, RTR, IDE, r0
    stream = head + _bits(n, 4)
    for byte in data:
        stream += _bits(byte, 8)
    stream += _bits(_crc15(stream), 15)
    stuff = 0
    run, last = 0, -1
    for b in stream:  # after five equal bits a complementary one is inserted, and counts in the next run
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            stuff += 1
            last, run = 1 - b, 1
    return len(stream) + stuff + 10 + 3


def frame_s(bits: int, bitrate: float) -> float:
    """Seconds `bits` bits take at `bitrate` bit/s."""
    if bitrate <= 0:
        raise ValueError(f"bitrate must be > 0, got {bitrate}")
    return bits / bitrate


class WireClock:
    """One serial bus: frames are sent one after the other, each from when it was offered or when
    the bus fell idle, whichever is later. Times in seconds on any one clock the caller chooses."""

    def __init__(self, bitrate: float) -> None:
        if bitrate <= 0:
            raise ValueError(f"bitrate must be > 0, got {bitrate}")
        self.bitrate = float(bitrate)
        self.idle_at = float("-inf")  # when the frame on the wire ends

    def transmit(self, offered_s: float, bits: int) -> float:
        """A frame of `bits` bits offered at `offered_s`: returns when it has finished on the wire."""
        start = offered_s if offered_s > self.idle_at else self.idle_at
        self.idle_at = start + bits / self.bitrate
        return self.idle_at
