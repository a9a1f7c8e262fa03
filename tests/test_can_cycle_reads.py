"""How the drives' cycle reads its buses (drivers.canopen402.driver: _drain/_read, collect's usual-cycle path).

A readable bus that still owes TPDOs of this SYNC is read on without polling again; a recv that finds it
empty after all ends that bus's turn; a poll after each round picks up what arrived meanwhile. Lockstep
rigs on inproc (socket mode), so every frame is a real datagram on a socketpair, as on SocketCAN.
"""

from __future__ import annotations

import struct
from pathlib import Path

import can
import pytest

from drivers.canbus_inproc import InprocBus
from drivers.canopen402 import codecs as cc
from drivers.canopen402.driver import DriveEventKind
from hil_sim.rigs import LockstepRig

CONFIG = Path(__file__).resolve().parents[1] / "config"


@pytest.fixture
def rig(cfg, platform):
    r = LockstepRig(cfg, platform)
    r.bring_up()
    for _ in range(3):
        assert r.step().all_fresh
    yield r
    r.close()


def legs_on(rig, bus: int) -> list[int]:
    return [leg for leg, d in enumerate(rig.cfg.drives) if rig.cfg.bus_index(d.bus) == bus]


def tpdo(rig, leg: int, counts: int, sw: int = 0x0237) -> can.Message:
    node = rig.cfg.drives[leg].node_id
    return can.Message(arbitration_id=cc.COB_TPDO1 + node, data=cc.TPDO1.pack(sw, counts, 0), is_extended_id=False)


def test_a_bus_that_owes_a_tpdo_it_does_not_have_ends_its_turn_and_the_rest_is_read(rig):
    """One of a bus's two drives silent: its partner's TPDO is read, the recv for the missing one finds the
    socket empty (EAGAIN) and the other buses are still read in full, cycle after cycle."""
    d = rig.drives
    pair = legs_on(rig, 0)
    assert len(pair) >= 2, "devices.yaml puts two drives on can0"
    silent = pair[0]
    rig.emulator.by_leg[silent].on_nmt(cc.NMT_STOP)
    for n in range(1, 4):
        fb = rig.step()
        assert not fb.fresh[silent] and fb.consecutive_missing[silent] == n
        assert all(fb.fresh[leg] for leg in range(6) if leg != silent)
        assert not fb.all_fresh and fb.sync_to_last_tpdo_ns == -1
    h = d.health()
    assert h.rx_errors == (0,) * len(rig.cfg.buses) and h.tpdo_late == (0,) * 6
    # back: the usual cycle again, and its missing count is cleared
    rig.emulator.by_leg[silent].on_nmt(cc.NMT_START)
    fb = rig.step()
    assert fb.all_fresh and fb.consecutive_missing == [0] * 6 and fb.sync_to_last_tpdo_ns >= 0


def take(rig, bus: int) -> list[can.Message]:
    """Every frame waiting on the driver's socket of `bus`, off it (as TPDO messages to send again)."""
    out, buf = [], bytearray(16)
    while True:
        try:
            rig.drives.endpoints[bus].rx.recv_into(buf, 16, 0x40)
        except BlockingIOError:
            return out
        cid, _dlc = struct.unpack_from("=IB", buf, 0)
        out.append(can.Message(arbitration_id=cid, data=bytes(buf[8:16]), is_extended_id=False))


def test_a_frame_between_two_tpdos_of_one_bus_is_dispatched_and_both_tpdos_count(rig):
    """Bus 0 carries TPDO, a drive heartbeat, TPDO, in that order."""
    d = rig.drives
    a, b = legs_on(rig, 0)[:2]
    rig.clock.advance(rig.period_ns)
    d.send_sync()
    rig.emulator.poll()
    assert len(take(rig, 0)) == 2  # the emulator's answers on bus 0, dropped: the rogue sends its own
    rig.clock.advance(1)  # the heartbeat's time differs from every earlier one
    with InprocBus(rig.cfg.buses[0].channel) as rogue:
        rogue.send(tpdo(rig, a, 1000))
        rogue.send(can.Message(arbitration_id=cc.COB_HEARTBEAT + rig.cfg.drives[b].node_id,
                               data=bytes([cc.NMT_STATE_OPERATIONAL]), is_extended_id=False))
        rogue.send(tpdo(rig, b, 2000))
        fb = d.collect(None)
    assert fb.all_fresh and fb.counts[a] == 1000 and fb.counts[b] == 2000
    assert d._hb_ns[b] == rig.clock.ns()  # noqa: SLF001  # the heartbeat was read in this cycle
    assert d.health().unknown_frames == (0,) * len(rig.cfg.buses)
    d.write(d._zeros)


def test_a_frame_that_arrives_while_the_buses_are_read_is_read_in_the_next_round(rig):
    """Bus 1's TPDOs are queued only after the first poll, from inside the first recv on bus 0: the poll
    after that round finds them, and collect ends with every TPDO fresh."""
    d = rig.drives
    late_bus = 1
    rig.clock.advance(rig.period_ns)
    d.send_sync()
    rig.emulator.poll()
    held = take(rig, late_bus)
    assert len(held) == len(legs_on(rig, late_bus))
    d._c_ctx = None  # noqa: SLF001  # the hook below is the Python path's (the compiled one: test_driver_compiled.py)
    real = d._rx[0]  # noqa: SLF001
    calls = []
    with InprocBus(rig.cfg.buses[late_bus].channel) as rogue:

        def recv_then_deliver(buf, n, flags):  # noqa: ANN001, ANN202
            if not calls:
                for m in held:
                    rogue.send(m)
            calls.append(1)
            return real(buf, n, flags)

        d._rx[0] = recv_then_deliver  # noqa: SLF001
        try:
            fb = d.collect(None)
        finally:
            d._rx[0] = real  # noqa: SLF001
    assert fb.all_fresh and calls
    d.write(d._zeros)
    rig.emulator.poll()
    assert rig.step().all_fresh


def test_a_short_datagram_on_a_bus_socket_is_junk_and_the_cycle_goes_on(rig):
    d = rig.drives
    bus = d.buses[0]
    before = d.health().unknown_frames[0]
    bus._rx_w.send(b"\x01\x02\x03")  # noqa: SLF001  # 3 bytes, not a struct can_frame
    fb = rig.step()
    assert fb.all_fresh
    assert d.health().unknown_frames[0] == before + 1 and d.health().malformed == (0,) * 6


def test_a_tpdo_after_the_deadline_is_late_at_the_next_sync_and_this_syncs_tpdos_are_fresh(rig):
    d = rig.drives
    rig.clock.advance(rig.period_ns)
    d.send_sync()
    fb = d.collect(None)  # before the emulator answered: nothing in
    assert not any(fb.fresh)
    d.write(d._zeros)
    rig.emulator.poll()  # the answers come after the deadline
    fb = rig.step()  # send_sync's drain reads them as late; this SYNC's answers are fresh
    assert fb.all_fresh and fb.consecutive_missing == [0] * 6
    h = d.health()
    assert h.tpdo_late == (1,) * 6 and h.tpdo_duplicate == (0,) * 6


def test_heartbeat_loss_is_seen_on_a_cycle_whose_tpdos_all_came(rig):
    """collect's usual-cycle path (every TPDO in) must still find a drive whose heartbeat stopped."""
    d = rig.drives
    for _ in range(30):  # every drive heard from (a drive never heard from has no heartbeat to lose)
        rig.step()
    assert all(d._hb_ns)  # noqa: SLF001
    rig.emulator.by_leg[2].heartbeat_silenced = True
    timeout_cycles = round(rig.cfg.drive_heartbeat_timeout_s / rig.period_s)
    lost = []
    for _ in range(timeout_cycles + 3 * round(rig.cfg.drive_heartbeat_s / rig.period_s)):
        fb = rig.step()
        assert fb.all_fresh
        lost += [e for e in d.drain_events() if e.kind is DriveEventKind.HEARTBEAT_LOST]
    assert [e.leg for e in lost] == [2] and fb.heartbeat_lost[2]
