"""drivers.canbus_local: CAN frames between processes on one host (the vcan stand-in without AF_CAN)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import can
import pytest

from drivers.canbus_local import SLOTS, LocalCanBus
from drivers.canopen402.bus import open_bus
from drivers.canopen402.config import BusConfig


def chan(name: str) -> str:
    return f"test-{name}-{os.getpid()}"


def wait_recv(bus: can.BusABC, timeout: float = 5.0) -> can.Message | None:
    return bus.recv(timeout)


def test_frames_keep_every_field_and_go_to_every_other_member() -> None:
    c = chan("fields")
    a, b, d = LocalCanBus(c), LocalCanBus(c), LocalCanBus(c)
    try:
        for bus in (a, b):
            assert bus.recv(0) is None  # takes the later members' HELLOs
        assert (a.peers, b.peers, d.peers) == ([1, 2], [0, 2], [0, 1])
        frames = [
            can.Message(arbitration_id=0x181, data=bytes([1, 2, 3, 4, 5, 6, 7, 8]), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE, data=b"\x09", is_extended_id=True),
            can.Message(arbitration_id=0x80, data=b"", is_extended_id=False),
            can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
        ]
        for m in frames:
            a.send(m)
        for rx in (b, d):
            for m in frames:
                got = rx.recv(1.0)
                assert got is not None and got.is_rx
                assert (got.arbitration_id, got.is_extended_id, got.is_remote_frame, got.dlc) == (
                    m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc)
                assert bytes(got.data) == (b"" if m.is_remote_frame else bytes(m.data))
            assert rx.recv(0) is None
        assert a.recv(0) is None  # not our own frames back, unless asked
    finally:
        for bus in (a, b, d):
            bus.shutdown()


def test_own_messages_filters_and_a_timed_out_recv() -> None:
    c = chan("own")
    a = LocalCanBus(c, receive_own_messages=True)
    b = LocalCanBus(c, can_filters=[{"can_id": 0x180, "can_mask": 0x780}])
    try:
        a.recv(0)
        a.send(can.Message(arbitration_id=0x201, data=b"\x01", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x182, data=b"\x02", is_extended_id=False))
        own = [a.recv(0), a.recv(0)]
        assert [m.arbitration_id for m in own] == [0x201, 0x182] and not any(m.is_rx for m in own)
        got = b.recv(0)  # the 0x201 frame is filtered away, recv(0) skips it
        assert got is not None and got.arbitration_id == 0x182
        t0 = time.monotonic()
        assert b.recv(0.05) is None
        assert time.monotonic() - t0 >= 0.045
    finally:
        a.shutdown()
        b.shutdown()


def test_a_closed_member_leaves_and_a_new_one_takes_its_slot() -> None:
    c = chan("leave")
    a, b = LocalCanBus(c), LocalCanBus(c)
    a.recv(0)
    b.shutdown()
    assert a.recv(0) is None and a.peers == []  # its BYE
    b2 = LocalCanBus(c)
    try:
        assert b2.slot == 1
        a.recv(0)
        a.send(can.Message(arbitration_id=0x123, data=b"x", is_extended_id=False))
        assert b2.recv(1.0).arbitration_id == 0x123
    finally:
        a.shutdown()
        b2.shutdown()


def test_all_slots_taken_is_an_initialisation_error() -> None:
    c = chan("full")
    buses = [LocalCanBus(c) for _ in range(SLOTS)]
    try:
        with pytest.raises(can.CanInitializationError, match="slots"):
            LocalCanBus(c)
    finally:
        for bus in buses:
            bus.shutdown()


ECHO = textwrap.dedent("""
    import sys
    from drivers.canbus_local import LocalCanBus
    bus = LocalCanBus(sys.argv[1])
    print("ready", flush=True)
    while True:
        m = bus.recv(None)
        m.arbitration_id += 1
        bus.send(m)
""")


def test_across_processes_and_a_killed_peer_is_dropped_without_an_error() -> None:
    c = chan("proc")
    child = subprocess.Popen([sys.executable, "-c", ECHO, c], stdout=subprocess.PIPE, text=True,
                             cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        assert child.stdout.readline().strip() == "ready"
        bus = open_bus(BusConfig(name="can0", interface="localcan", channel=c, bitrate=1_000_000))
        try:
            for i in range(200):  # request/response: the child learns of us from our HELLO, queued first
                bus.send(can.Message(arbitration_id=0x600, data=bytes([i % 256]), is_extended_id=False))
                got = wait_recv(bus)
                assert got is not None and got.arbitration_id == 0x601 and got.data[0] == i % 256
            assert bus.peers == [0]
            os.kill(child.pid, signal.SIGKILL)
            child.wait(10)
            bus.send(can.Message(arbitration_id=0x600, is_extended_id=False))  # refused: the peer is dropped
            assert bus.peers == []
            bus.send(can.Message(arbitration_id=0x600, is_extended_id=False))  # a bus with nobody on it
        finally:
            bus.shutdown()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def test_a_peer_that_does_not_read_overruns_and_the_sender_carries_on() -> None:
    c = chan("overrun")
    a, b = LocalCanBus(c), LocalCanBus(c)
    try:
        a.recv(0)
        for i in range(200):  # far more than a Unix datagram queue holds
            a.send(can.Message(arbitration_id=0x200 + (i % 16), data=bytes([i]), is_extended_id=False))
        got = []
        while (m := b.recv(0)) is not None:
            got.append(m.data[0])
        assert got == list(range(len(got))) and 0 < len(got) < 200  # the first ones, in order; the rest lost
        assert a.overruns == 200 - len(got)
    finally:
        a.shutdown()
        b.shutdown()
