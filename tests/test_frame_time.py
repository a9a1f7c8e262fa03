"""hil_sim.frame_time: CAN frame lengths (exact stuffing against the worst case) and the wire's timing."""

from __future__ import annotations

import random

import can
import pytest

from drivers.canopen402.busload import cyclic_load, sync_to_last_tpdo_s
from hil_sim.frame_time import WireClock, exact_frame_bits, frame_bits, frame_s
from hil_sim.wire import TimedBus


def test_all_zero_frame_is_stuffed_every_five_bits():
    # id 0, DLC 0: 34 zero bits (SOF..CRC; the CRC of zeros is zero); a stuffed 1 after the first
    # five zeros, then after every five more: 6 stuff bits, short of the worst case's 8
    assert exact_frame_bits(0, b"") == 34 + 6 + 10 + 3 == frame_bits(0) - 2


def test_exact_stuffing_lies_between_none_and_the_worst_case():
    rng = random.Random(7)
    for _ in range(300):
        n = rng.randrange(9)
        data = bytes(rng.randrange(256) for _ in range(n))
        ext = rng.random() < 0.3
        cid = rng.randrange(1 << (29 if ext else 11))
        bits = exact_frame_bits(cid, data, extended=ext)
        assert frame_bits(n, extended=ext, worst_case=False) <= bits <= frame_bits(n, extended=ext)


def test_alternating_bits_need_no_stuffing():
    # 0x555 id, 0x55 bytes: SOF 0 then 0101..., no run of five before the CRC; the count is at least
    # the unstuffed length and far below the worst case
    bits = exact_frame_bits(0x2AA, bytes([0x55] * 8))
    assert bits - frame_bits(8, worst_case=False) <= 3


def test_bad_frames_are_refused():
    with pytest.raises(ValueError):
        exact_frame_bits(0x800, b"")
    with pytest.raises(ValueError):
        exact_frame_bits(1, bytes(9))
    with pytest.raises(ValueError):
        frame_s(100, 0)


def test_wire_serialises_frames_offered_together():
    w = WireClock(1_000_000)
    sync = w.transmit(0.0, frame_bits(0))
    assert sync == pytest.approx(55e-6)
    t1 = w.transmit(sync, frame_bits(8))  # the drives answer at the end of the SYNC, one after the other
    t2 = w.transmit(sync, frame_bits(8))
    assert (t1, t2) == (pytest.approx(55e-6 + 135e-6), pytest.approx(55e-6 + 270e-6))
    assert w.transmit(1.0, frame_bits(4)) == pytest.approx(1.0 + 95e-6)  # an idle bus starts at once


def test_cycle_time_matches_the_bus_load_budget():
    # the same bits per cycle as check-config's load figure: SYNC + per drive one TPDO and one RPDO
    load = cyclic_load("can0", 2, rate_hz=1000.0, bitrate=1_000_000, drive_heartbeat_s=0, controller_heartbeat_s=0)
    w = WireClock(1_000_000)
    end = w.transmit(0.0, frame_bits(0))
    for _ in range(2):
        end = w.transmit(end, frame_bits(8))
    for _ in range(2):
        end = w.transmit(end, frame_bits(4))
    assert end * 1000.0 == pytest.approx(load.fraction)
    # and check-config's SYNC -> last TPDO figure is the wire's end of the second TPDO
    w = WireClock(1_000_000)
    last = w.transmit(w.transmit(w.transmit(0.0, frame_bits(0)), frame_bits(8)), frame_bits(8))
    assert sync_to_last_tpdo_s(2, 1_000_000) == pytest.approx(last) == pytest.approx(325e-6)


class _FakeBus:
    def __init__(self) -> None:
        self.inbox: list[can.Message] = []
        self.sent: list[tuple[float, int]] = []
        self.now = 0.0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.inbox.pop(0) if self.inbox else None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((self.now, msg.arbitration_id))


def test_timed_bus_releases_the_answers_at_their_end_on_the_wire() -> None:
    fake = _FakeBus()
    bus = TimedBus(fake, 1_000_000, clock=lambda: fake.now)  # type: ignore[arg-type]
    fake.inbox.append(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False, timestamp=0.0))
    assert bus.recv(0.0).arbitration_id == 0x80  # handed on at once
    for node in (1, 2):  # the drives answer while the SYNC is "on the wire" (read at t = 0)
        bus.send(can.Message(arbitration_id=0x180 + node, data=bytes(8), is_extended_id=False))
    assert bus.recv(0.0) is None and bus.cursor is None
    fake.now = 189e-6
    assert bus.release() == 0 and fake.sent == []  # SYNC 55 + TPDO 135 bits at 1 Mbit/s: not yet
    fake.now = 190e-6 + 1e-9
    assert bus.release() == 1 and fake.sent == [(fake.now, 0x181)]
    assert bus.next_release() == pytest.approx(325e-6)
    fake.now = 1e-3
    assert bus.release() == 1 and fake.sent[-1][1] == 0x182
    # a frame sent by itself (a heartbeat: no frame being answered) starts when sent
    bus.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
    assert bus.next_release() == pytest.approx(1e-3 + frame_bits(1) * 1e-6)
