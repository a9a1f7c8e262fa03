"""The simulator's side of a CAN bus: the cyclic frames raw (FrameBus), and the bus as a serial wire (TimedBus).

`hil-sim serve` (wall clock) puts a bus of this module in front of each drive bus. Both keep the
python-can surface the drive emulator and canopen's SDO server use (recv, send, fileno), and add
the cyclic path the controller's driver has (drivers.canopen402.rawframes): `recv_frame()` reads one
16-byte `struct can_frame` into the preallocated `frame` with one recvmsg_into, `send_frame(buf)`
sends a packed frame with one send, no can.Message either way.

FrameBus hands every frame on at once (`--no-wire-time`). TimedBus models the wire at the configured
bitrate (hil_sim.frame_time): every frame the controller sends occupies the wire from its send; a frame
a drive sends in answer to one (a TPDO to a SYNC, an SDO response) is offered at the modelled end of
that frame, queues behind whatever is on the wire, and is released to the controller only when it
would have finished on the real bus. So SYNC -> last TPDO on the controller is the bus's own time
(SYNC + the TPDOs one after the other) plus what the hosts add, not the simulator's speed: a run
shows whether SYNC + TPDOs + compute + RPDOs fit the period on the real bus.

When a frame was sent: the kernel's stamp of the send (SO_TIMESTAMPNS; SocketCAN on vcan stamps as
the sender queues the frame, drivers.canbus_local asks the same of its Unix sockets), so neither the
simulator's own wake-up nor the time it spent on the other buses' frames first counts as bus time.
A bus without such a stamp (or a stamp not believable: older than STAMP_TRUST_S, or in the future)
gives the time the frame is read. Frames from the controller are handed on at once (a drive latches
an RPDO at the next SYNC, and the wire is first-come first-served, so an RPDO always ends before the
SYNC sent after it). A held frame is never released before its modelled end.
"""

from __future__ import annotations

import contextlib
import socket
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from drivers.canbus_local import send_stamp
from drivers.canopen402.rawframes import (
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    FRAME_SIZE,
    HEAD,
    MSG_DONTWAIT,
    pack_message,
    raw_endpoint,
)
from hil_sim.frame_time import WireClock, exact_frame_bits, frame_bits

COB_SYNC = 0x080  # drivers.canopen402.codecs.COB_SYNC (the one frame whose read delay --stats reports)

STAMP_TRUST_S = 0.005  # a send stamp older than this (or in the future) is not the send: the read time is used
_WORST = {ext: [frame_bits(n, extended=ext) for n in range(9)] for ext in (False, True)}
_ANC_SIZE = socket.CMSG_SPACE(16)  # one struct timespec
_SEND_ERRORS = (OSError, can.CanError)  # a real drive drops a frame it cannot queue; the controller counts it


class FrameBus:
    """A python-can bus with the cyclic frame path beside it; every frame is handed on at once."""

    def __init__(self, bus: can.BusABC, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.clock = clock
        self.endpoint = raw_endpoint(bus)  # the bus's own socket (localcan, socketcan), else Messages
        self.frame = bytearray(FRAME_SIZE)  # recv_frame's frame
        self.stamp: float | None = None  # the last frame's send stamp, time.time's clock (None: none given)
        self.junk = 0  # datagrams that were no frame and not the bus's own business
        rx = self.endpoint.rx
        self._iov = [self.frame]
        # a socket (localcan, socketcan): recvmsg_into with the kernel's stamp; else the bus's Messages
        # (udp_multicast, test doubles), whose timestamp is the bus's own
        self._recvmsg = rx.recvmsg_into if isinstance(rx, socket.socket) else None
        self._send = self.endpoint.send

    # --- the cyclic path ----------------------------------------------------------------------
    def recv_frame(self) -> bool:
        """Read one waiting frame into `frame` (its send stamp into `stamp`); False when none waits."""
        buf = self.frame
        while True:
            try:
                if self._recvmsg is not None:
                    n, anc, _, _ = self._recvmsg(self._iov, _ANC_SIZE, MSG_DONTWAIT)
                    stamp = send_stamp(anc) if anc else None
                else:
                    n, stamp = self._recv_message(buf)
            except BlockingIOError:
                self._idle()
                return False
            if n == FRAME_SIZE:
                break
            if not self.endpoint.datagram(buf, n):  # localcan's membership datagrams are its bus's
                self.junk += 1
        self.stamp = stamp
        self._received(buf, stamp)
        return True

    def _recv_message(self, buf: bytearray) -> tuple[int, float | None]:
        msg = self.bus.recv(0.0)
        if msg is None:
            raise BlockingIOError
        if msg.is_fd or len(msg.data) > 8:
            return 0, None  # not a classic frame: junk
        pack_message(buf, msg)
        return FRAME_SIZE, msg.timestamp

    def send_frame(self, frame: bytearray) -> None:
        """Send a packed frame (the drives' TPDOs)."""
        with contextlib.suppress(*_SEND_ERRORS):
            self._send(frame)

    def _idle(self) -> None:
        """Nothing waits to be read."""

    def _received(self, buf: bytearray, stamp: float | None) -> None:
        """A frame from the controller has been read."""

    # --- python-can's surface, as the drive emulator and canopen use it -------------------------
    def fileno(self) -> int:
        return self.bus.fileno()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.bus.recv(timeout)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)

    def shutdown(self) -> None:
        self.bus.shutdown()

    def __getattr__(self, name: str) -> Any:  # noqa: ANN401 - anything else is the real bus's
        return getattr(self.bus, name)


class TimedBus(FrameBus):
    """A FrameBus whose sends are held until the modelled end of their frame on the wire."""

    def __init__(self, bus: can.BusABC, bitrate: float, *, exact_stuffing: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(bus, clock=clock)
        self.wire = WireClock(bitrate)
        self.exact = exact_stuffing
        self.cursor: float | None = None  # modelled end of the frame being handled (its answers start there)
        self.pending: deque[tuple[float, bytes]] = deque()  # (modelled end, frame), in wire order
        self.late_s: list[float] = []  # release time - modelled end, per frame sent (what this process added)
        self.sync_read_s: list[float] = []  # a SYNC's read - its send stamp (this process's wake-up, the buses before)
        self.record_lateness = False

    def _bits(self, buf: bytes | bytearray) -> int:
        cid, n = HEAD.unpack_from(buf, 0)
        ext = bool(cid & CAN_EFF_FLAG)
        n = min(8, n)
        if self.exact and not cid & CAN_RTR_FLAG:
            return exact_frame_bits(cid & 0x1FFFFFFF, bytes(buf[8 : 8 + n]), extended=ext)
        return _WORST[ext][n]

    def _offered(self, stamp: float | None) -> float:
        """When the frame was sent, on `clock`: its send stamp (time.time's clock) moved onto it, else now."""
        now = self.clock()
        if stamp is None:
            return now
        t = stamp - (time.time() - now)
        return t if now - STAMP_TRUST_S <= t <= now else now

    # --- frames from the controller -------------------------------------------------------------
    def _idle(self) -> None:
        self.cursor = None  # what follows (heartbeats, timers) is sent at the time it is sent

    def _received(self, buf: bytearray, stamp: float | None) -> None:
        cid = HEAD.unpack_from(buf, 0)[0]
        if not cid & CAN_ERR_FLAG:
            offered = self._offered(stamp)
            self.cursor = self.wire.transmit(offered, self._bits(buf))
            if self.record_lateness and cid == COB_SYNC and stamp is not None:
                self.sync_read_s.append(self.clock() - offered)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is None:
            self._idle()
            return None
        if not msg.is_error_frame:
            buf = bytearray(FRAME_SIZE)
            pack_message(buf, msg)
            self.cursor = self.wire.transmit(self._offered(msg.timestamp), self._bits(buf))
        return msg

    # --- frames to the controller: held for their bit time ----------------------------------------
    def send_frame(self, frame: bytearray) -> None:
        offered = self.cursor if self.cursor is not None else self.clock()
        self.pending.append((self.wire.transmit(offered, self._bits(frame)), bytes(frame)))  # the caller reuses it

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        buf = bytearray(FRAME_SIZE)
        pack_message(buf, msg)
        self.send_frame(buf)

    def next_release(self) -> float | None:
        return self.pending[0][0] if self.pending else None

    def release(self, now: float | None = None) -> int:
        """Send every held frame whose modelled end has come; returns how many."""
        t = self.clock() if now is None else now
        pending, send = self.pending, self._send
        sent = 0
        while pending and pending[0][0] <= t:
            end, frame = pending.popleft()
            with contextlib.suppress(*_SEND_ERRORS):
                send(frame)
            if self.record_lateness:
                self.late_s.append(self.clock() - end)
            sent += 1
        return sent


def next_release(buses: list[TimedBus]) -> float | None:
    due = [t for b in buses if (t := b.next_release()) is not None]
    return min(due) if due else None
