"""The daemon's can.log recorder (rtcontrol.service.canlog) on real SocketCAN vcan: it hears what another socket sends.

Runs where vcan0..2 exist (the VM of tests/vcan/vm.py); one test, a few hundred frames: the VM is slow.
Load-proof: the time order across buses holds by construction (a merge by kernel timestamp behind
each bus's watermark), and the test makes it work for it by holding one bus's reader up for 0.5 s
mid-way, as a busy machine does; nothing depends on how fast the machine is.
"""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import can

from drivers.canopen402.config import BusConfig
from rtcontrol.service import canlog


class StallOnce:
    """Forwards to a bus; its first recv() after `trigger` sleeps `stall_s` (the reader thread not scheduled)."""

    def __init__(self, bus: can.BusABC, stall_s: float) -> None:
        self._bus = bus
        self._stall_s = stall_s
        self.trigger = threading.Event()
        self.stalled = threading.Event()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.trigger.is_set() and not self.stalled.is_set():
            self.stalled.set()
            time.sleep(self._stall_s)
        return self._bus.recv(timeout)

    def __getattr__(self, name: str) -> object:  # socket, shutdown: the real bus's
        return getattr(self._bus, name)


def test_the_recorder_on_vcan_records_what_another_socket_sends(tmp_path: Path) -> None:
    configs = [BusConfig("can0", "socketcan", "vcan0", 1_000_000), BusConfig("can1", "socketcan", "vcan1", 1_000_000)]
    path = tmp_path / "can.log"
    rec = canlog.CanRecorder.open(path, configs)  # each bus on a socket of its own, as the service does
    stall = StallOnce(rec.buses[0][1], 0.5)
    rec.buses[0] = ("can0", stall)  # type: ignore[assignment]
    rec.start()
    sent = []
    with can.Bus(interface="socketcan", channel="vcan0") as tx0, can.Bus(interface="socketcan", channel="vcan1") as tx1:
        t0 = time.time()
        for i in range(200):
            if i == 60:
                stall.trigger.set()
            if i % 20 == 0:
                time.sleep(0.02)  # spread over a few polls, so the stall falls between frames of both buses
            bus, name = (tx0, "can0") if i % 2 == 0 else (tx1, "can1")
            msg = can.Message(arbitration_id=0x200 + (i % 7), data=bytes([i & 0xFF, 0x5A]), is_extended_id=False)
            bus.send(msg)
            sent.append((name, msg.arbitration_id, bytes(msg.data)))
        t1 = time.time()
        entry = rec.stop()
    assert entry == {"file": "can.log", "frames": 200, "dropped": 0, "buses": ["can0", "can1"]}
    got = list(can.LogReader(str(path)))
    for name in ("can0", "can1"):  # per bus in the order sent, under the config's names (not vcan0/vcan1)
        assert [(m.channel, m.arbitration_id, bytes(m.data)) for m in got if m.channel == name] == \
            [s for s in sent if s[0] == name]
    assert stall.stalled.is_set()
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)  # across the buses, the stalled one included
    assert t0 - 1.0 <= stamps[0] and stamps[-1] <= t1 + 1.0  # the kernel's receive time, wall clock

    # the kernel's drop counter (SO_MEMINFO) reaches `dropped`: a receive buffer far too small overflows
    rec = canlog.CanRecorder.open(tmp_path / "small.log", configs[:1])  # not started: nothing reads
    sock = rec.buses[0][1].socket
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 0)  # the kernel's minimum: a few frames
    with can.Bus(interface="socketcan", channel="vcan0") as tx0:
        for i in range(100):
            tx0.send(can.Message(arbitration_id=0x300, data=bytes([i]), is_extended_id=False))
    assert rec.dropped > 0
    assert rec.stop()["dropped"] == rec.dropped
