"""hil_sim.wire's raw frame path: the drive emulator answers alike on frames and on Messages; send stamps
start a frame on the modelled wire when it was sent; a held frame is never released before its end."""

from __future__ import annotations

import itertools
import os
import time
from pathlib import Path

import can
import pytest

from drivers.canbus_local import LocalCanBus
from drivers.canopen402 import codecs as cc
from drivers.canopen402 import rawframes as rf
from drivers.canopen402.driver import LegDrives
from hil_sim import wire as wire_mod
from hil_sim.drive_emulator import DriveEmulator, FirstOrderLegs
from hil_sim.wire import FrameBus, TimedBus
from rtcontrol.model.platform import Platform

CONFIG = Path(__file__).resolve().parent.parent / "config"
EDS = CONFIG / "leg_drive.eds"
_chans = itertools.count()


def chan(name: str) -> str:
    return f"test-wire-{name}-{os.getpid()}-{next(_chans)}"


def _emulator(platform: Platform, bus: can.BusABC, frames: bool, answer_first: bool) -> DriveEmulator:
    port = FrameBus(bus) if frames else bus
    emu = DriveEmulator([port], [(0, 0, 1), (1, 0, 2)], EDS, FirstOrderLegs.from_platform(platform),
                        metres_per_count=platform.actuator.metres_per_count,
                        length_min=platform.legs.length_min, period_s=0.001, clock=lambda: 0.0)
    emu.answer_first = answer_first
    if frames:
        emu.use_frames()
    for d in emu.drives:  # the PDOs as the controller's driver maps them at start-up (SDO writes, locally)
        nid = d.node_id
        LegDrives._map_pdo(d.node.sdo, 0x1400, 0x1600, cc.COB_RPDO1 + nid, cc.RPDO1_MAPPING, 0)
        LegDrives._map_pdo(d.node.sdo, 0x1800, 0x1A00, cc.COB_TPDO1 + nid, cc.TPDO1_MAPPING, 0x40000000)
        d.node.sdo[0x6060].raw = cc.MODE_VOLTAGE
    return emu


def _script() -> list[list[can.Message]]:
    """What a controller sends, step by step: start, enable, command, and the frames a drive must refuse."""

    def m(cid: int, data: bytes = b"", **kw: object) -> can.Message:
        return can.Message(arbitration_id=cid, data=data, is_extended_id=bool(kw.pop("ext", False)), **kw)

    sync = m(cc.COB_SYNC)

    def rpdo(cw: int, mv: int) -> list[can.Message]:
        return [m(cc.COB_RPDO1 + n, cc.RPDO1.pack(cw, mv)) for n in (1, 2)]

    steps = [[m(cc.COB_NMT, bytes([cc.NMT_START, 0]))], [sync], [*rpdo(6, 0), sync], [*rpdo(7, 0), sync],
             [*rpdo(15, 2000), sync]]
    steps += [[*rpdo(15, 3000 + 500 * k), sync] for k in range(6)]
    steps += [
        [m(cc.COB_RPDO1 + 1, b"\x0f\x00\x10"), sync],  # too short: counted, EMCY
        [m(cc.COB_TPDO1 + 1, bytes(8), ext=True), m(cc.COB_SYNC, is_remote_frame=True), m(0x123, b"\x01"), sync],
        [m(cc.COB_SDO_RX + 1, bytes([0x40, 0x41, 0x60, 0, 0, 0, 0, 0]))],  # SDO upload of the statusword
        [*rpdo(15, -1000), m(cc.COB_NMT, bytes([cc.NMT_STOP, 2])), sync, sync],
    ]
    return steps


def _run(platform: Platform, frames: bool, answer_first: bool) -> tuple[list, tuple]:
    c = chan("same")
    emu_bus, ctl = LocalCanBus(c), LocalCanBus(c)
    emu = _emulator(platform, emu_bus, frames, answer_first)
    seen = []
    try:
        ctl.recv(0)  # takes the emulator's HELLO
        for step in _script():
            for msg in step:
                ctl.send(msg)
            emu.poll()
            while (got := ctl.recv(0.05)) is not None:
                seen.append((got.arbitration_id, got.is_extended_id, got.is_remote_frame, bytes(got.data)))
        counters = (emu.unknown_frames, emu.steps,
                    tuple((d.counters.syncs, d.counters.tpdos_sent, d.counters.rpdos, d.counters.rpdo_malformed,
                           d.counters.sdo_requests, tuple(d.counters.emcy_sent), d.state) for d in emu.drives))
    finally:
        emu.close()
        ctl.shutdown()
    return seen, counters


@pytest.mark.parametrize("answer_first", [False, True])
def test_the_frame_path_answers_as_the_message_path(platform: Platform, answer_first: bool) -> None:
    raw = _run(platform, True, answer_first)
    msgs = _run(platform, False, answer_first)
    assert raw == msgs
    frames, (unknown, _, drives) = raw
    tpdos = [f for f in frames if f[0] in (cc.COB_TPDO1 + 1, cc.COB_TPDO1 + 2) and not f[1]]
    assert len(tpdos) >= 20  # the drives did answer the SYNCs, on the frame path
    assert any(cc.TPDO1.unpack(f[3])[1] != cc.TPDO1.unpack(tpdos[0][3])[1] for f in tpdos)  # the legs moved
    assert unknown == 3  # extended, remote, unknown id
    assert drives[0][3] == 1  # the short RPDO
    assert any(f[0] == cc.COB_SDO_TX + 1 for f in frames)  # the SDO upload was answered


def test_use_frames_needs_frame_buses(platform: Platform) -> None:
    bus = LocalCanBus(chan("plain"))
    emu = DriveEmulator([bus], [(0, 0, 1)], EDS, FirstOrderLegs.from_platform(platform),
                        metres_per_count=platform.actuator.metres_per_count,
                        length_min=platform.legs.length_min, period_s=0.001)
    try:
        with pytest.raises(TypeError, match="recv_frame"):
            emu.use_frames()
    finally:
        emu.close()


def test_localcan_frames_carry_the_stamp_of_their_send() -> None:
    c = chan("stamp")
    a, b = LocalCanBus(c), LocalCanBus(c)
    try:
        a.recv(0)
        assert a.send_stamps and b.send_stamps
        t_send = time.time()
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        time.sleep(0.06)
        got = b.recv(1.0)
        t_read = time.time()
        assert got is not None
        assert abs(got.timestamp - t_send) < 0.03  # the send, not the read 60 ms later
        assert t_read - got.timestamp >= 0.055
        # and on the raw path: FrameBus.recv_frame reads the same stamp (recvmsg_into)
        port = FrameBus(b)
        t_send = time.time()
        a.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
        time.sleep(0.06)
        assert port.recv_frame() and rf.HEAD.unpack_from(port.frame, 0) == (0x181, 8)
        assert port.stamp is not None and abs(port.stamp - t_send) < 0.03
        assert not port.recv_frame()  # nothing else waits
    finally:
        a.shutdown()
        b.shutdown()


def test_timed_bus_starts_a_frame_at_its_send_and_never_releases_before_its_end(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(wire_mod, "STAMP_TRUST_S", 1.0)  # a loaded host may read it later than the 5 ms trusted
    c = chan("timed")
    ctl, sim = LocalCanBus(c), LocalCanBus(c)
    wire = TimedBus(sim, 1_000_000)
    try:
        ctl.recv(0)
        sent_at = time.monotonic()
        ctl.send(can.Message(arbitration_id=cc.COB_SYNC, data=b"", is_extended_id=False))
        time.sleep(0.003)  # the simulator reads it at least 3 ms late
        read_at = time.monotonic()
        assert wire.recv_frame()
        assert wire.cursor is not None
        # the SYNC ends 55 us after its send, not after the read
        assert wire.cursor - sent_at == pytest.approx(55e-6, abs=1e-3) and wire.cursor < read_at - 1e-3
        tpdo = rf.frame(cc.COB_TPDO1 + 1, bytes(8))
        wire.send_frame(tpdo)
        tpdo[8] = 0xFF  # the emulator reuses its frame: what was sent is held, not the buffer
        end = wire.next_release()
        assert end == pytest.approx(wire.cursor + 135e-6)
        assert wire.release(end - 1e-9) == 0  # not before its modelled end
        assert wire.release(end) == 1
        got = ctl.recv(1.0)
        assert got is not None and got.arbitration_id == cc.COB_TPDO1 + 1 and bytes(got.data) == bytes(8)
        assert not wire.recv_frame() and wire.cursor is None
    finally:
        wire.shutdown()
        ctl.shutdown()


def test_an_unbelievable_stamp_falls_back_to_the_read_time() -> None:
    wire = TimedBus.__new__(TimedBus)
    wire.clock = lambda: 100.0
    # a stamp 1 s old (a clock step, a frame queued before a stall): the read time is used
    assert wire._offered(time.time() - 1.0) == 100.0
    assert wire._offered(None) == 100.0
    assert wire._offered(time.time()) == pytest.approx(100.0, abs=1e-3)


def test_a_bus_without_a_socket_reads_frames_through_its_messages_with_their_stamps() -> None:
    c = chan("virtual")
    ctl, sim = can.Bus(interface="virtual", channel=c), can.Bus(interface="virtual", channel=c)
    port = FrameBus(sim)
    try:
        ctl.send(can.Message(arbitration_id=0x201, data=b"\x0f\x00\x10\x27", is_extended_id=False, timestamp=12.5))
        assert port.recv_frame()
        assert rf.FRAME.unpack_from(port.frame, 0) == (0x201, 4, b"\x0f\x00\x10\x27" + bytes(4))
        assert port.stamp is not None and port.stamp > 0
        assert not port.recv_frame()
        port.send_frame(rf.frame(0x181, bytes(range(8))))
        got = ctl.recv(1.0)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x181, bytes(range(8)))
    finally:
        ctl.shutdown()
        sim.shutdown()
