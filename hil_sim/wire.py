"""The simulator side of a CAN bus as a serial wire: frames take their bit time (hil_sim.frame_time).

`hil-sim serve` (wall clock) puts a TimedBus in front of each drive bus. Every frame the controller
sends occupies the wire from when the simulator sees it; a frame a drive sends in answer to one
(a TPDO to a SYNC, an SDO response) is offered at the modelled end of that frame, queues behind
whatever is on the wire, and is released to the controller only when it would have finished on
the real bus at the configured bitrate. So SYNC -> last TPDO on the controller is the bus's own
time (SYNC + the TPDOs one after the other) plus what the host adds, not the simulator's speed:
a run shows whether SYNC + TPDOs + compute + RPDOs fit the period on the real bus.

A controller frame occupies the wire from its send when the bus stamps it (SocketCAN's kernel
receive stamp), else from when the simulator reads it. Frames from the controller are handed on at
once (a drive latches an RPDO at the next SYNC, and the wire is first-come first-served, so an RPDO
always ends before the SYNC sent after it).
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from hil_sim.frame_time import WireClock, exact_frame_bits, frame_bits

STAMP_TRUST_S = 0.005  # a receive stamp older than this (or in the future) is not the send: the read time is used
_WORST = {ext: [frame_bits(n, extended=ext) for n in range(9)] for ext in (False, True)}


class TimedBus:
    """A python-can bus whose sends are held until the modelled end of their frame on the wire."""

    def __init__(self, bus: can.BusABC, bitrate: float, *, exact_stuffing: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.wire = WireClock(bitrate)
        self.exact = exact_stuffing
        self.clock = clock
        self.cursor: float | None = None  # modelled end of the frame being handled (its answers start there)
        self.pending: deque[tuple[float, can.Message]] = deque()
        self.late_s: list[float] = []  # release time - modelled end, per frame sent (what this process added)
        self.record_lateness = False

    def _bits(self, msg: can.Message) -> int:
        if self.exact and not msg.is_remote_frame:
            return exact_frame_bits(msg.arbitration_id, msg.data, extended=msg.is_extended_id)
        return _WORST[msg.is_extended_id][min(8, msg.dlc)]

    # --- python-can's surface, as the drive emulator uses it -----------------------------------
    def fileno(self) -> int:
        return self.bus.fileno()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is None:
            self.cursor = None  # what follows (heartbeats, timers) is sent at the time it is sent
            return None
        if not msg.is_error_frame:
            self.cursor = self.wire.transmit(self._offered(msg), self._bits(msg))
        return msg

    def _offered(self, msg: can.Message) -> float:
        """When the frame was sent, on `clock`: SocketCAN stamps it in the kernel as it is queued (on vcan
        that is the send), so the simulator's own wake-up is not counted as bus time; a bus without
        such a stamp (localcan stamps at the read) gives the time it is read."""
        now = self.clock()
        stamp = msg.timestamp - (time.time() - now)  # the wall-clock stamp on the monotonic clock
        return stamp if now - STAMP_TRUST_S <= stamp <= now else now

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        offered = self.cursor if self.cursor is not None else self.clock()
        end = self.wire.transmit(offered, self._bits(msg))
        # the emulator reuses its TPDO Message objects: hold a copy of what was sent
        self.pending.append((end, can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                                              is_extended_id=msg.is_extended_id, dlc=msg.dlc)))

    def shutdown(self) -> None:
        self.bus.shutdown()

    def __getattr__(self, name: str) -> Any:  # noqa: ANN401 - anything else is the real bus's
        return getattr(self.bus, name)

    # --- the wire ---------------------------------------------------------------------------
    def next_release(self) -> float | None:
        return self.pending[0][0] if self.pending else None

    def release(self, now: float | None = None) -> int:
        """Send every held frame whose modelled end has come; returns how many."""
        t = self.clock() if now is None else now
        sent = 0
        while self.pending and self.pending[0][0] <= t:
            end, msg = self.pending.popleft()
            with contextlib.suppress(can.CanError):  # a real drive drops a frame it cannot queue
                self.bus.send(msg, timeout=0.0)
            if self.record_lateness:
                self.late_s.append(self.clock() - end)
            sent += 1
        return sent


def next_release(buses: list[TimedBus]) -> float | None:
    due = [t for b in buses if (t := b.next_release()) is not None]
    return min(due) if due else None
