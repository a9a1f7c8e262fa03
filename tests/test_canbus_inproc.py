"""drivers.canbus_inproc: the lean same-process python-can bus, alone and under the CAN HIL scenarios."""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import can
import pytest
from can.bus import BusState

from drivers.canbus_inproc import InprocBus, channels, register
from drivers.canopen402 import codecs as cc
from drivers.canopen402.bus import open_bus
from drivers.canopen402.config import BusConfig
from drivers.canopen402.driver import DriveEventKind as FaultKind
from drivers.canopen402.driver import LegDrives
from drivers.canopen402.statemachine import State402
from hil_sim.drive_emulator import DriveEmulator, FirstOrderLegs
from hil_sim.rigs import rig_on

CONFIG = Path(__file__).resolve().parents[1] / "config"
_ids = itertools.count()


@pytest.fixture
def chan():
    """A fresh channel name; every bus a test opens on it is closed afterwards."""
    name = f"t-inproc-{next(_ids)}"
    yield name
    assert name not in channels(), "a test left a bus open"


def msg(cob=0x181, data=b"\x01\x02\x03\x04", **kw):
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False, **kw)


# --- send / recv semantics ------------------------------------------------------------------------
def test_a_frame_reaches_the_peer_as_a_copy_with_rx_fields(chan):
    with InprocBus(chan, clock=lambda: 12.5) as tx, InprocBus(chan) as rx:
        sent = msg(0x7FF, b"\xaa\xbb", timestamp=3.0, is_fd=False)
        tx.send(sent)
        got = rx.recv(0.0)
        assert got is not sent and got.data is not sent.data
        assert (got.arbitration_id, bytes(got.data), got.dlc, got.is_extended_id) == (0x7FF, b"\xaa\xbb", 2, False)
        assert got.is_rx and got.channel == chan and got.timestamp == 12.5
        assert isinstance(got.data, bytearray)
        assert got.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)
        assert rx.recv(0.0) is None and tx.recv(0.0) is None  # no echo by default


def test_preserve_timestamps_keeps_the_senders(chan):
    with InprocBus(chan, preserve_timestamps=True) as tx, InprocBus(chan) as rx:
        tx.send(msg(timestamp=42.25))
        assert rx.recv(0).timestamp == 42.25


def test_remote_error_and_extended_flags_survive(chan):
    with InprocBus(chan) as tx, InprocBus(chan) as rx:
        tx.send(can.Message(arbitration_id=0x182, is_remote_frame=True, dlc=8, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x1234567, is_extended_id=True, data=bytes(8)))
        tx.send(can.Message(is_error_frame=True, arbitration_id=0x4, is_extended_id=False))
        rtr, ext, err = rx.recv(0), rx.recv(0), rx.recv(0)
        assert rtr.is_remote_frame and rtr.dlc == 8 and len(rtr.data) == 0
        assert ext.is_extended_id and ext.arbitration_id == 0x1234567
        assert err.is_error_frame and not err.is_remote_frame


def test_no_aliasing_between_sender_and_receivers(chan):
    with InprocBus(chan) as tx, InprocBus(chan) as a, InprocBus(chan) as b:
        m = msg(data=bytearray(b"\x00\x00\x00\x00"))
        tx.send(m)
        m.data[0] = 0xFF  # the driver re-packs its preallocated RPDO in place after every send
        m.arbitration_id = 0x999
        got_a, got_b = a.recv(0), b.recv(0)
        assert bytes(got_a.data) == bytes(got_b.data) == b"\x00\x00\x00\x00"
        assert got_a.arbitration_id == got_b.arbitration_id == 0x181
        got_a.data[1] = 0x55  # a receiver mutating its frame touches nobody else's
        assert got_b.data[1] == 0 and m.data[1] == 0
        assert got_a is not got_b and got_a.data is not got_b.data


def test_order_is_kept_per_sender(chan):
    with InprocBus(chan) as tx, InprocBus(chan) as rx:
        for k in range(500):
            tx.send(msg(0x100 + k % 0x100, k.to_bytes(2, "little")))
        assert rx.pending() == 500
        got = [int.from_bytes(rx.recv(0).data, "little") for _ in range(500)]
        assert got == list(range(500)) and rx.recv(0) is None


def test_every_other_bus_on_the_channel_receives_and_other_channels_do_not(chan):
    with InprocBus(chan) as tx, InprocBus(chan) as r1, InprocBus(chan) as r2, InprocBus(chan + "-x") as other:
        tx.send(msg())
        assert r1.recv(0) is not None and r2.recv(0) is not None
        assert other.recv(0) is None and tx.recv(0) is None
        r1.send(msg(0x2))
        assert tx.recv(0).arbitration_id == 0x2 and r2.recv(0).arbitration_id == 0x2 and r1.recv(0) is None


def test_receive_own_messages_echoes_as_tx(chan):
    with InprocBus(chan, receive_own_messages=True) as tx, InprocBus(chan) as rx:
        tx.send(msg())
        own, peer = tx.recv(0), rx.recv(0)
        assert own is not None and not own.is_rx and peer.is_rx and own is not peer
        rx.send(msg(0x3))
        assert rx.recv(0) is None  # rx did not ask for its own frames
        assert tx.recv(0).arbitration_id == 0x3


def test_filters_go_through_busabc(chan):
    flt = [{"can_id": 0x180, "can_mask": 0x780, "extended": False}]
    with InprocBus(chan) as tx, InprocBus(chan, can_filters=flt) as rx:
        for cob in (0x080, 0x181, 0x701, 0x186):
            tx.send(msg(cob))
        assert [rx.recv(0).arbitration_id, rx.recv(0).arbitration_id] == [0x181, 0x186]
        assert rx.recv(0) is None


# --- timeouts and threads -------------------------------------------------------------------------
def test_recv_timeout_returns_none_after_waiting(chan):
    with InprocBus(chan) as rx:
        t0 = time.monotonic()
        assert rx.recv(0.05) is None
        assert time.monotonic() - t0 >= 0.045  # it waited (a lower bound, not a speed claim)


def test_blocking_recv_wakes_when_another_thread_sends(chan):
    with InprocBus(chan) as tx, InprocBus(chan) as rx:
        got: list = []
        t = threading.Thread(target=lambda: got.append(rx.recv(30.0)))
        t.start()
        while not rx._waiters:  # the receiver is blocked in the condition
            time.sleep(0.001)
        tx.send(msg(0x42))
        t.join(30.0)
        assert not t.is_alive() and got[0].arbitration_id == 0x42


def test_free_running_producer_thread_loses_and_reorders_nothing(chan):
    n = 20_000
    with InprocBus(chan) as tx, InprocBus(chan) as rx:

        def produce() -> None:
            for k in range(n):
                tx.send(msg(0x181, k.to_bytes(4, "little")))

        t = threading.Thread(target=produce)
        t.start()
        got = []
        while len(got) < n:
            m = rx.recv(10.0)
            assert m is not None, f"stalled after {len(got)} frames"
            got.append(int.from_bytes(m.data, "little"))
        t.join(10.0)
        assert got == list(range(n))


def test_blocking_recv_with_filters_waits_past_rejected_frames(chan):
    flt = [{"can_id": 0x181, "can_mask": 0x7FF}]
    with InprocBus(chan) as tx, InprocBus(chan, can_filters=flt) as rx:
        got: list = []
        t = threading.Thread(target=lambda: got.append(rx.recv(30.0)))
        t.start()
        while not rx._waiters:
            time.sleep(0.001)
        tx.send(msg(0x182))  # rejected: the receiver keeps waiting
        tx.send(msg(0x181))
        t.join(30.0)
        assert not t.is_alive() and got[0].arbitration_id == 0x181 and rx.recv(0) is None


def test_shutdown_wakes_a_blocked_receiver_with_an_error(chan):
    rx = InprocBus(chan)
    errors: list = []

    def wait() -> None:
        try:
            rx.recv(None)
        except can.CanOperationError as exc:
            errors.append(exc)

    t = threading.Thread(target=wait)
    t.start()
    while not rx._waiters:
        time.sleep(0.001)
    rx.shutdown()
    t.join(10.0)
    assert not t.is_alive() and len(errors) == 1


# --- bounded queues, state, shutdown --------------------------------------------------------------
def test_full_receiver_queue_raises_like_a_full_transmit_queue(chan):
    with InprocBus(chan) as tx, InprocBus(chan, rx_queue_size=2) as slow, InprocBus(chan) as fast:
        tx.send(msg(data=b"\x01"))
        tx.send(msg(data=b"\x02"))
        with pytest.raises(can.CanOperationError, match="Transmit buffer full"):
            tx.send(msg(data=b"\x03"))
        assert [bytes(fast.recv(0).data) for _ in range(3)] == [b"\x01", b"\x02", b"\x03"]  # others still get it
        assert [bytes(slow.recv(0).data) for _ in range(2)] == [b"\x01", b"\x02"] and slow.recv(0) is None
        tx.send(msg(data=b"\x04"))  # room again
        assert bytes(slow.recv(0).data) == b"\x04"


def test_negative_queue_size_is_refused(chan):
    with pytest.raises(ValueError, match="rx_queue_size"):
        InprocBus(chan, rx_queue_size=-1)


def test_passive_or_bus_off_state_refuses_to_send(chan):
    with InprocBus(chan) as tx, InprocBus(chan) as rx:
        assert tx.state is BusState.ACTIVE
        for st in (BusState.PASSIVE, BusState.ERROR):
            tx.state = st
            with pytest.raises(can.CanOperationError, match=st.name):
                tx.send(msg())
        rx.send(msg(0x5))
        assert tx.recv(0).arbitration_id == 0x5  # receiving still works
        tx.state = BusState.ACTIVE
        tx.send(msg())
        assert rx.recv(0) is not None


def test_shutdown_leaves_the_channel_and_closes_the_bus(chan):
    a, b = InprocBus(chan), InprocBus(chan)
    assert channels()[chan] == 2
    a.send(msg())
    b.shutdown()
    b.shutdown()  # idempotent
    assert channels()[chan] == 1
    a.send(msg())  # nobody left to receive: not an error
    with pytest.raises(can.CanOperationError):
        b.send(msg())
    with pytest.raises(can.CanOperationError):
        b.recv(0)
    a.shutdown()
    assert chan not in channels()
    c = InprocBus(chan)  # a new bus on the same name starts an empty channel
    assert c.recv(0) is None
    c.shutdown()


def test_detect_available_configs_lists_open_channels(chan):
    with InprocBus(chan):
        assert {"interface": "inproc", "channel": chan} in InprocBus._detect_available_configs()


# --- opening it ------------------------------------------------------------------------------------
def test_python_can_bus_factory_after_register(chan):
    register()
    register()
    with can.Bus(interface="inproc", channel=chan, ignore_config=True, bitrate=500_000) as a, InprocBus(chan) as b:
        assert isinstance(a, InprocBus)
        a.send(msg())
        assert b.recv(0) is not None


def test_open_bus_accepts_inproc_and_passes_options(chan):
    cfg = BusConfig("can0", "inproc", chan, 1_000_000, {"rx_queue_size": 3})
    with open_bus(cfg, receive_own_messages=True) as bus:
        assert isinstance(bus, InprocBus) and bus.rx_queue_size == 3 and bus.receive_own_messages


# --- the CAN HIL scenarios on both interfaces ------------------------------------------------------
@pytest.fixture(params=["inproc", "virtual"])
def rig(request, cfg, platform):
    r = rig_on(request.param, cfg, platform)
    r.bring_up()
    yield r
    r.close()


def run(rig, n, volts=None):
    fb = None
    for _ in range(n):
        fb = rig.step(volts)
    return fb


def kinds(events):
    return [(e.leg, e.kind) for e in events]


def test_hil_bring_up_and_thousand_cycles_without_a_missing_frame(rig, platform):
    assert all(b.interface == rig.cfg.buses[0].interface for b in rig.cfg.buses)
    for d in rig.emulator.drives:
        assert d.nmt_state == cc.NMT_STATE_OPERATIONAL and d.state is State402.OPERATION_ENABLED
    volts = [0.5, -0.5, 0.2, -0.2, 0.1, 0.0]
    start = list(rig.plant.leg_lengths())
    fb = run(rig, 1000, volts)
    h = rig.drives.health()
    assert h.tpdo_received == (1000,) * 6 and h.tpdo_missing == (0,) * 6 and h.tpdo_late == (0,) * 6
    assert h.malformed == (0,) * 6 and h.unknown_frames == (0,) * 3 and h.tx_errors == (0,) * 3
    assert rig.drives.drain_events() == []
    mpc = platform.actuator.metres_per_count
    for i in range(6):
        assert fb.length_m[i] == pytest.approx(rig.plant.leg_lengths()[i], abs=mpc)
    assert fb.length_m[0] - start[0] > 1e-3 and fb.length_m[1] - start[1] < -1e-3
    assert [d.command_mV for d in rig.emulator.drives] == [500, -500, 200, -200, 100, 0]


def test_hil_fault_emcy_reset_and_enable(rig):
    run(rig, 3)
    rig.emulator.inject_fault(3, cc.EMCY_OVERCURRENT)
    fb = run(rig, 2)
    assert fb.state[3] is State402.FAULT and fb.any_fault
    ev = rig.drives.drain_events()
    assert (3, FaultKind.EMCY) in kinds(ev) and (3, FaultKind.DRIVE_FAULT) in kinds(ev)
    rig.drives.fault_reset(legs=[3])
    assert run(rig, 4).state[3] is State402.SWITCH_ON_DISABLED
    rig.drives.enable(legs=[3])
    assert run(rig, 10).all_enabled and rig.drives.drain_events() == []


def test_hil_controller_heartbeat_loss_faults_the_drives(rig):
    run(rig, 30)
    for _ in range(150):  # the controller stalls 150 ms: no SYNC, no heartbeat
        rig.clock.advance(1_000_000)
        rig.emulator.poll()
    fb = run(rig, 2)
    assert all(s is State402.FAULT for s in fb.state)
    assert sum(1 for e in rig.drives.drain_events() if e.kind is FaultKind.EMCY and e.code == 0x8130) == 6


def test_hil_malformed_frames_from_a_rogue_bus_on_the_same_interface(rig):
    run(rig, 2)
    b0 = rig.cfg.buses[0]
    rogue_cfg = BusConfig("rogue", b0.interface, b0.channel, b0.bitrate)
    with open_bus(rogue_cfg) as rogue:
        for _ in range(3):
            rogue.send(can.Message(arbitration_id=0x181, data=b"\x37\x02\0\0", is_extended_id=False))
            rogue.send(can.Message(arbitration_id=0x3FF, data=b"garbage!", is_extended_id=False))
            fb = rig.step([0.1] * 6)
            assert fb.all_fresh and fb.all_enabled
    h = rig.drives.health()
    assert h.malformed[0] == 3 and h.unknown_frames[0] >= 3 and h.tpdo_missing == (0,) * 6


def test_hil_bounded_queue_nobody_reads_is_a_tx_error_event(rig):
    """A bounded receiver that is never read makes bus.send raise: the driver's tx-error path."""
    b2 = rig.cfg.buses[2]
    with open_bus(BusConfig("slow", b2.interface, b2.channel, b2.bitrate, {"rx_queue_size": 2})):
        fb = run(rig, 4)
    assert fb.tx_errors > 0 and fb.all_fresh  # the SYNC still reached the drives
    ev = rig.drives.drain_events()
    assert kinds(ev) == [(-1, FaultKind.TX_ERROR)] and ev[0].code == 2
    fb = run(rig, 3)
    assert fb.all_fresh and rig.drives.health().tx_errors[:2] == (0, 0)


@pytest.mark.parametrize("interface", ["inproc", "virtual"])
def test_hil_free_running_emulator_thread_with_a_collect_deadline(cfg, platform, interface):
    """Wall clock, emulator in its own thread: SDO start-up uses canopen's notifier (blocking recv)."""
    fcfg = cfg.with_interface(interface, f"free-{interface}-{next(_ids)}-")
    emu = DriveEmulator.from_config(fcfg, FirstOrderLegs.from_platform(platform), platform, 0.001)
    drives = LegDrives.from_config(fcfg, platform, 0.001)
    try:
        emu.start_thread()
        drives.start()
        fresh = 0
        for _ in range(50):
            drives.send_sync()
            fb = drives.collect(time.perf_counter_ns() + 500_000_000)  # generous: loaded machine
            fresh += fb.all_fresh
            drives.write([0.0] * 6)
        assert fresh == 50
    finally:
        emu.close()
        drives.close()
