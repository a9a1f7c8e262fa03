"""The cyclic raw frame path (drivers.canopen402.rawframes) over inproc, localcan and any python-can bus.

The real SocketCAN endpoint runs in the VM harness (tests/vcan/test_raw_frames_vcan.py).
"""

from __future__ import annotations

import errno
import itertools
import socket
import struct
import threading
import time
from pathlib import Path

import can
import pytest
from can.bus import BusState

from drivers.canbus_inproc import InprocBus, channels
from drivers.canbus_local import LocalCanBus
from drivers.canopen402 import codecs as cc
from drivers.canopen402 import rawframes as rf
from hil_sim.rigs import LockstepRig

CONFIG = Path(__file__).resolve().parents[1] / "config"
_ids = itertools.count()


@pytest.fixture
def chan():
    name = f"t-raw-{next(_ids)}-{time.monotonic_ns() % 1_000_000}"
    yield name
    assert name not in channels(), "a test left an inproc bus open"


def msg(cob=0x181, data=b"\x01\x02\x03\x04", **kw):
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False, **kw)


def read_frame(ep: rf.RawEndpoint, buf: bytearray) -> int:
    return ep.rx.recv_into(buf, rf.FRAME_SIZE, rf.MSG_DONTWAIT)


# --- the frame layout ---------------------------------------------------------------------------------------
def test_frame_is_socketcans_struct_can_frame_and_round_trips_through_messages():
    f = rf.frame(0x205, b"\x0f\x00\x10\x27")
    assert len(f) == 16 and struct.unpack("=IB3x8s", f) == (0x205, 4, b"\x0f\x00\x10\x27\0\0\0\0")
    m = rf.to_message(f)
    assert (m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id) == (0x205, b"\x0f\x00\x10\x27", 4, False)
    buf = bytearray(16)
    rf.pack_message(buf, can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))
    cid, n = rf.HEAD.unpack_from(buf)
    assert cid == 0x1ABCDE | rf.CAN_EFF_FLAG and n == 1
    rf.pack_message(buf, can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=8, is_extended_id=False))
    assert rf.HEAD.unpack_from(buf) == (0x123 | rf.CAN_RTR_FLAG, 8)
    with pytest.raises(ValueError):
        rf.frame(0x1, bytes(9))


# --- inproc in socket mode -------------------------------------------------------------------------------------
def test_inproc_endpoint_moves_the_channel_onto_sockets_keeping_queued_frames_in_order(chan):
    with InprocBus(chan) as ctl, InprocBus(chan, clock=lambda: 7.5) as sim:
        sim.send(msg(0x181, b"\x01"))
        sim.send(msg(0x182, b"\x02"))
        ep = ctl.raw_endpoint()
        assert ctl.pending() == 1 and sim.pending() == 0  # socket mode: "a frame waits"
        sim.send(msg(0x183, b"\x03"))
        buf = bytearray(16)
        got = []
        while True:
            try:
                assert read_frame(ep, buf) == 16  # the sender's timestamp behind the frame is cut off
            except BlockingIOError:
                break
            got.append(rf.FRAME.unpack_from(buf))
        assert [(c, n, d[:n]) for c, n, d in got] == [(0x181, 1, b"\x01"), (0x182, 1, b"\x02"), (0x183, 1, b"\x03")]
        # the other way: a raw frame reaches a Message reader with the raw sender's clock
        with InprocBus(chan) as late:  # joins a socket channel: on a socket from the start
            ep.send(rf.frame(0x080))
            for rx in (sim, late):
                m = rx.recv(0.0)
                assert (m.arbitration_id, m.dlc, bytes(m.data), m.is_rx) == (0x80, 0, b"", True)
                assert m.channel == chan
            assert sim.recv(0.0) is None and ctl.recv(0.0) is None  # no echo of one's own frames


def test_inproc_socket_mode_keeps_message_semantics(chan):
    with InprocBus(chan, clock=lambda: 12.5) as a, InprocBus(chan, receive_own_messages=True) as b, \
            InprocBus(chan, can_filters=[{"can_id": 0x700, "can_mask": 0x780}]) as filtered:
        b.raw_endpoint()
        sent = msg(0x7FF, b"\xaa\xbb")
        a.send(sent)
        got = b.recv(0.0)
        assert got is not sent and isinstance(got.data, bytearray) and got.timestamp == 12.5
        assert got.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)
        a.send(can.Message(arbitration_id=0x1ABCDE, is_remote_frame=True, dlc=3, is_extended_id=True))
        m = b.recv(0.0)
        assert m.is_extended_id and m.is_remote_frame and m.dlc == 3 and m.arbitration_id == 0x1ABCDE
        b.send(msg(0x701, b"\x05"))
        own = b.recv(0.0)
        assert own.arbitration_id == 0x701 and not own.is_rx  # receive_own_messages echoes as tx
        assert [x.arbitration_id for x in iter(lambda: filtered.recv(0.0), None)] == [0x701]  # 0x7FF, 0x1ABCDE rejected


def test_inproc_socket_mode_blocking_recv_wakes_and_shutdown_ends_it(chan):
    with InprocBus(chan) as tx, InprocBus(chan) as rx:
        tx.raw_endpoint()
        got: list[object] = []
        t = threading.Thread(target=lambda: got.append(rx.recv(5.0)))
        t.start()
        time.sleep(0.05)
        tx.send(msg(0x181))
        t.join(5.0)
        assert got and got[0].arbitration_id == 0x181
        assert rx.recv(0.02) is None  # a timed-out recv
        errors: list[BaseException] = []

        def blocked() -> None:
            try:
                rx.recv(None)
            except can.CanOperationError as exc:
                errors.append(exc)

        t = threading.Thread(target=blocked)
        t.start()
        time.sleep(0.05)
        rx.shutdown()
        t.join(2.0)
        assert not t.is_alive() and errors


def test_inproc_raw_send_errors_are_oserrors_and_a_bounded_receiver_keeps_its_bound(chan):
    with InprocBus(chan) as ctl, InprocBus(chan, rx_queue_size=2) as slow, InprocBus(chan) as sim:
        ep = ctl.raw_endpoint()
        f = rf.frame(0x080)
        ep.send(f)
        ep.send(f)
        with pytest.raises(OSError) as exc:
            ep.send(f)  # slow is full: the others still get the frame
        assert exc.value.errno == errno.ENOBUFS
        assert slow.pending() == 2 and [sim.recv(0.0) is not None for _ in range(3)] == [True] * 3
        ctl.state = BusState.ERROR
        with pytest.raises(OSError) as exc:
            ep.send(f)
        assert exc.value.errno == errno.ENETDOWN
        ctl.state = BusState.ACTIVE
        ctl.shutdown()
        with pytest.raises(OSError):
            ep.send(f)


# --- localcan ------------------------------------------------------------------------------------------------------
def test_localcan_endpoint_is_the_bus_socket_with_membership_handed_back(chan):
    with LocalCanBus(chan) as ctl, LocalCanBus(chan) as sim:
        ep = rf.raw_endpoint(ctl)
        buf = bytearray(16)
        # sim's HELLO reached ctl's socket when it joined: a datagram that is not a frame, the bus's own business
        n = read_frame(ep, buf)
        assert n != 16 and ep.datagram(buf, n) and ctl.peers == [sim.slot]
        assert not ep.datagram(bytearray(b"junk\0" + bytes(11)), 5)
        sim.send(msg(0x181, b"\x11\x22\x33\x44\x55\x66\x77\x88"))
        assert read_frame(ep, buf) == 16
        assert rf.FRAME.unpack_from(buf) == (0x181, 8, b"\x11\x22\x33\x44\x55\x66\x77\x88")
        with pytest.raises(BlockingIOError):
            read_frame(ep, buf)
        ep.send(rf.frame(0x201, b"\x0f\x00"))
        m = sim.recv(1.0)
        assert (m.arbitration_id, bytes(m.data), m.is_rx) == (0x201, b"\x0f\x00", True)


# --- any other bus ---------------------------------------------------------------------------------------------------
def test_message_endpoint_over_virtual(chan):
    with can.Bus(interface="virtual", channel=chan) as a, can.Bus(interface="virtual", channel=chan) as b:
        ep = rf.raw_endpoint(a)
        assert isinstance(ep, rf.MessageEndpoint)
        buf = bytearray(16)
        with pytest.raises(BlockingIOError):
            read_frame(ep, buf)
        b.send(msg(0x701, b"\x05"))
        assert read_frame(ep, buf) == 16 and rf.FRAME.unpack_from(buf) == (0x701, 1, b"\x05" + bytes(7))
        ep.send(rf.frame(0x080))
        assert b.recv(1.0).arbitration_id == 0x080


def test_socketcan_endpoint_needs_a_can_raw_socket():
    class FakeBus:
        socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

        def recv(self, timeout=None):  # noqa: ANN001, ANN202
            return None

    try:
        assert isinstance(rf.raw_endpoint(FakeBus()), rf.MessageEndpoint)  # type: ignore[arg-type]
    finally:
        FakeBus.socket.close()


# --- the driver's cycle on the raw path -------------------------------------------------------------------------------
@pytest.mark.parametrize("interface", ["inproc", "localcan"])
def test_driver_cycle_on_raw_frames(cfg, platform, interface):
    rig = LockstepRig(cfg, platform, interface=interface)
    try:
        if interface == "inproc":
            assert all(b._rx_r is not None for b in rig.emulator.buses)  # the channel is on sockets
        rig.bring_up()
        volts = [1.0, -2.0, 0.5, 0.0, 3.0, -0.25]
        for _ in range(50):
            fb = rig.step(volts)
            assert fb.all_fresh and fb.sync_to_last_tpdo_ns >= 0
        h = rig.drives.health()
        assert h.tpdo_received == (50,) * 6 and h.tpdo_late == (0,) * 6 and h.malformed == (0,) * 6
        assert h.unknown_frames == (0,) * len(cfg.buses) and h.rx_errors == (0,) * len(cfg.buses)
        for d, v in zip(rig.emulator.drives, volts, strict=True):  # the RPDOs packed in place arrived
            assert d.command_mV == round(v * 1000)
        assert rig.drives.fb.counts == [d.counts for d in rig.emulator.drives]
        # hostile frames: a TPDO with the wrong DLC, an extended id, an unknown id
        node = cfg.drives[0].node_id
        bus0 = rig.emulator.buses[rig.cfg.bus_index(cfg.drives[0].bus)]
        bus0.send(can.Message(arbitration_id=cc.COB_TPDO1 + node, data=b"\x01\x02", is_extended_id=False))
        bus0.send(can.Message(arbitration_id=cc.COB_TPDO1 + node, data=bytes(8), is_extended_id=True))
        bus0.send(can.Message(arbitration_id=0x5FF, data=b"", is_extended_id=False))
        rig.step(volts)
        h = rig.drives.health()
        assert h.malformed[0] == 1 and sum(h.unknown_frames) == 2
    finally:
        rig.close()


def test_inproc_endpoint_with_one_receiver_sends_on_its_socket_directly(chan):
    with InprocBus(chan) as ctl, InprocBus(chan, clock=lambda: 99.0) as sim:
        ep = ctl.raw_endpoint()
        assert ep.send == sim._rx_w.send  # no Python between the driver and the system call
        ep.send(rf.frame(0x080))
        m = sim.recv(0.0)
        assert m.arbitration_id == 0x080 and m.timestamp == 99.0  # stamped by the receiver, as it read it
        with InprocBus(chan) as observer:  # a second receiver: the stamping loop, both get the frame
            assert ep.send == ctl._send_raw
            ep.send(rf.frame(0x081))
            assert sim.recv(0.0).arbitration_id == observer.recv(0.0).arbitration_id == 0x081
        assert ep.send == sim._rx_w.send
        ctl.state = BusState.PASSIVE
        with pytest.raises(OSError):
            ep.send(rf.frame(0x082))
        ctl.state = BusState.ACTIVE
        assert ep.send == sim._rx_w.send
