"""`inproc`: a lean python-can bus between objects in one process (a cheaper `virtual`).

    bus = InprocBus("rig0-can0")                    # or can.Bus(interface="inproc", channel=...)
    peer = InprocBus("rig0-can0")
    bus.send(can.Message(arbitration_id=0x80, is_extended_id=False))
    peer.recv(0.0)                                  # the frame: a copy, never the sender's object

Buses opened on the same channel (any hashable) see each other's frames, like python-can's
`virtual`, but a send costs one light copy per receiver and a deque append instead of a deepcopy,
a queue.Queue with its locks, and a notify per receiver:

- Copies: every receiver gets its own can.Message (built with Message.__new__ and slot stores, not
  the keyword __init__) whose `data` is a new bytearray. Sender and receivers never alias, so a
  driver may keep re-packing one preallocated message in place and a receiver may mutate what it
  got; receivers on one channel do not alias each other either.
- Threads: each receive queue is a collections.deque. CPython makes deque.append / popleft atomic
  under the GIL, so sending threads and the receiving thread of a bus (one is the intended use;
  more are safe) need no lock on the data path (frames from one sender stay in order; frames from
  concurrent senders interleave). An empty recv(0) checks the deque instead of catching IndexError.
  A blocking recv (timeout > 0 or None, e.g. canopen's notifier thread) waits on a
  threading.Condition; a sender takes that lock only when someone is waiting (`_waiters`).
  The channel's receiver list is an immutable tuple swapped under a module lock on open/shutdown,
  so send iterates it without locking.
- Bounded queue (`rx_queue_size` > 0): a frame for a full receiver is not queued; send() delivers
  to the others and then raises can.CanOperationError("Transmit buffer full"), the error a real
  interface gives for a full transmit queue. send() never blocks; its timeout is ignored.
- Timestamps: `clock()` at send (default time.time, python-can's epoch convention, which canopen
  expects; pass time.monotonic or a test clock), or the sender's own with preserve_timestamps.
- `state`: settable. PASSIVE (listen-only) or ERROR (bus-off) make send() raise
  can.CanOperationError, to exercise a caller's transmit-error path; receiving still works.
- recv() takes queued frames without BusABC.recv's per-frame bookkeeping (wall-clock read, level-9
  logging), applying can_filters itself, so recv(0) skips all rejected frames queued (BusABC.recv(0)
  returns None after the first); only a recv that must wait goes through BusABC.recv.

Socket mode (`raw_endpoint()`, the controller's cyclic path, drivers.canopen402.rawframes): the
first raw endpoint opened on a channel moves every bus of that channel, and every bus that joins
it later, from its deque onto a Unix datagram socketpair (frames already queued move first, in
order). A frame is then one datagram per receiver: SocketCAN's 16-byte struct can_frame followed by
the sender's timestamp (8 bytes, float64; a raw reader's recv_into(buf, 16) truncates it away), so
the controller's frame path makes the system calls a PC's does on SocketCAN (one recv_into per
frame in, one send per frame and receiver out) and the bench measures them; Messages are decoded
on the receiving side (the simulator's). With one receiver on the channel (the rig: controller and
simulator) a raw endpoint's `send` is that receiver's socket's own bound `send`: the frame goes out
as 16 bytes with no Python in between, as SocketCAN's does, and the receiver stamps it when it
reads it; with several (a drill's observer) it is a Python loop that stamps each frame at send.
In socket mode a receiver's queue is bounded by the socket's buffer (hundreds of frames): a send
that finds it full delivers to the others and raises as a full `rx_queue_size` does; `pending()`
says only whether a frame waits (0 or 1); recv(0) asks poll(0) before reading (an empty recv's
EAGAIN costs several polls); the blocking recv waits in select() on the socket. The channel stays
in socket mode until its last bus leaves.

`register()` adds "inproc" to python-can's backend table (no entry point needed for
`can.Bus(interface="inproc", ..., ignore_config=True)`; without ignore_config python-can checks its
import-time VALID_INTERFACES, which only the `can.interface` entry point extends).
"""

from __future__ import annotations

import contextlib
import errno
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Hashable
from typing import Any

import can
from can.bus import BusState

INTERFACE = "inproc"


class _Channel:
    __slots__ = ("name", "receivers", "sockets")

    def __init__(self, name: Hashable) -> None:
        self.name = name
        self.receivers: tuple[InprocBus, ...] = ()
        self.sockets = False  # socket mode (a raw endpoint was opened on this channel)


_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: can_id (+ EFF/RTR/ERR flags), len, pad, data
_STAMPED = struct.Struct("=IB3x8sd")  # socket mode: the frame, then the sender's timestamp
_TS = struct.Struct("=d")
_EFF, _RTR, _ERR = 0x80000000, 0x40000000, 0x20000000
_WAIT_SLICE_S = 0.05  # a blocking recv in socket mode re-checks for shutdown this often


_channels: dict[Hashable, _Channel] = {}
_channels_lock = threading.Lock()
_new_message = can.Message.__new__
_Message = can.Message


class InprocBus(can.BusABC):
    """A python-can bus whose frames go to every other InprocBus on the same channel in this process."""

    def __init__(
        self,
        channel: Hashable = "inproc-0",
        *,
        receive_own_messages: bool = False,
        rx_queue_size: int = 0,
        preserve_timestamps: bool = False,
        clock: Callable[[], float] = time.time,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,  # noqa: ANN401 - python-can passes config keys (bitrate, ...) every bus ignores
    ) -> None:
        if rx_queue_size < 0:
            raise ValueError(f"rx_queue_size must be >= 0, not {rx_queue_size}")
        self.channel_id = channel
        self.channel_info = f"inproc channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        self.rx_queue_size = rx_queue_size
        self.preserve_timestamps = preserve_timestamps
        self._clock = clock
        self._queue: deque[can.Message] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._waiters = 0
        self._state = BusState.ACTIVE
        self._open = True
        self._rx_r: socket.socket | None = None  # socket mode: this bus's receive end
        self._rx_w: socket.socket | None = None  # and the end senders write to
        self._txbuf = bytearray(_STAMPED.size + 1)  # + the echo marker (receive_own_messages)
        self._tx_stamped = memoryview(self._txbuf)[: _STAMPED.size]
        self._rxbuf = bytearray(_STAMPED.size + 1)
        self._endpoints: list[InprocRawEndpoint] = []
        self._rx_poll: Callable[[int], list[tuple[int, int]]] = _nothing
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        with _channels_lock:
            chan = _channels.get(channel)
            if chan is None:
                chan = _channels[channel] = _Channel(channel)
            if chan.sockets:
                self._to_sockets()
            chan.receivers = (*chan.receivers, self)
            self._chan = chan
            _rebind(chan)

    # --- socket mode ----------------------------------------------------------------------------
    def _to_sockets(self) -> None:
        """This bus's receive queue onto a socketpair, the frames queued so far first (under _channels_lock)."""
        if self._rx_r is not None or self.rx_queue_size:
            return  # a bounded queue (a test's slow receiver) keeps its deque and its exact bound
        r, w = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        r.setblocking(False)
        w.setblocking(False)
        with contextlib.suppress(OSError):
            w.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)  # capped by net.core.wmem_max
        while self._queue:
            m = self._queue.popleft()
            w.send(_pack_stamped(m, m.timestamp) + (b"" if m.is_rx else b"\x01"))
        poller = select.poll()
        poller.register(r, select.POLLIN)
        self._rx_poll = poller.poll
        self._rx_r, self._rx_w = r, w

    def raw_endpoint(self) -> InprocRawEndpoint:
        """The cyclic frame path (see the module docstring): puts this bus's channel in socket mode."""
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        with _channels_lock:
            self._chan.sockets = True
            for rx in self._chan.receivers:
                rx._to_sockets()
            ep = InprocRawEndpoint(self)
            self._endpoints.append(ep)
            _rebind(self._chan)
        return ep

    def _send_raw(self, frame: bytearray) -> None:
        """A packed 16-byte frame to every receiver's socket (socket mode; the raw endpoint's send)."""
        if not self._open:
            raise OSError(errno.EBADF, "inproc bus is closed")
        if self._state is not BusState.ACTIVE:
            raise OSError(errno.ENETDOWN, f"inproc bus state {self._state.name}")
        tx = self._txbuf
        tx[:16] = frame
        _TS.pack_into(tx, 16, self._clock())
        tx[_STAMPED.size] = 1
        full = False
        for rx in self._chan.receivers:
            own = rx is self
            if own and not self.receive_own_messages:
                continue
            w = rx._rx_w
            if w is None:  # a bounded deque receiver (or one that left the channel in between)
                if rx._open and not rx._offer(tx, own):
                    full = True
                continue
            try:
                w.send(tx if own else self._tx_stamped)  # the echo carries its marker byte
            except BlockingIOError:
                full = True
            except OSError:
                pass  # the receiver left the channel meanwhile (its socket closed)
        if full:
            raise OSError(errno.ENOBUFS, "Transmit buffer full: a receiver's inproc queue is full")

    def _offer(self, stamped: bytearray, own: bool) -> bool:
        """A raw frame into this deque-mode bus's queue; False if its bound is reached."""
        q = self._queue
        if self.rx_queue_size and len(q) >= self.rx_queue_size:
            return False
        m = self._decode(stamped, _STAMPED.size)
        m.is_rx = not own
        q.append(m)
        if self._waiters:
            with self._cond:
                self._cond.notify()
        return True

    def _take_socket(self, r: socket.socket) -> can.Message | None:
        """One frame from this bus's socket as a Message, or None if none waits."""
        buf = self._rxbuf
        if not self._rx_poll(0):  # an empty recv raises EAGAIN: ~3-5x a poll (a simulator thread polls often)
            return None
        try:
            n = r.recv_into(buf)
        except BlockingIOError:
            return None
        except OSError as exc:
            raise can.CanOperationError(f"inproc {self.channel_id!r}: {exc}") from exc
        return self._decode(buf, n)

    def _decode(self, buf: bytearray, n: int) -> can.Message:
        cid, dlc, payload = _FRAME.unpack_from(buf, 0)
        ts = _TS.unpack_from(buf, 16)[0] if n >= _STAMPED.size else self._clock()
        m = _new_message(_Message)
        m.timestamp = ts
        m.arbitration_id = cid & 0x1FFFFFFF
        m.is_extended_id = bool(cid & _EFF)
        m.is_remote_frame = bool(cid & _RTR)
        m.is_error_frame = bool(cid & _ERR)
        m.channel = self._chan.name  # type: ignore[assignment]  # any hashable, as send() does
        m.dlc = dlc
        m.data = bytearray(payload[: 0 if m.is_remote_frame else min(dlc, 8)])
        m.is_fd = False
        m.is_rx = n <= _STAMPED.size  # a longer datagram is an echo of this bus's own frame
        m.bitrate_switch = False
        m.error_state_indicator = False
        return m

    def _recv_socket(self, r: socket.socket, timeout: float | None) -> can.Message | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            m = self._take_socket(r)
            if m is not None and (self._filters is None or self._matches_filters(m)):
                return m
            if m is not None:
                continue
            left = _WAIT_SLICE_S if deadline is None else min(_WAIT_SLICE_S, deadline - time.monotonic())
            if left <= 0:
                return None
            if not self._open:
                raise can.CanOperationError("Cannot operate on a closed bus")
            try:
                select.select([r], [], [], left)
            except (OSError, ValueError) as exc:  # closed under us
                raise can.CanOperationError("Cannot operate on a closed bus") from exc

    # --- transmit -------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        if self._state is not BusState.ACTIVE:
            raise can.CanOperationError(f"Cannot send in bus state {self._state.name}")
        ts = msg.timestamp if self.preserve_timestamps else self._clock()
        name = self._chan.name
        full = False
        packed = b""
        for rx in self._chan.receivers:
            own = rx is self
            if own and not self.receive_own_messages:
                continue
            w = rx._rx_w
            if w is not None:  # socket mode
                if not packed:
                    packed = _pack_stamped(msg, ts)  # bytes of its own: sends from several threads stay apart
                try:
                    w.send(packed + b"\x01" if own else packed)  # an echo carries its marker byte
                except BlockingIOError:
                    full = True
                except OSError:
                    pass  # the receiver left the channel meanwhile (its socket closed)
                continue
            q = rx._queue
            if rx.rx_queue_size and len(q) >= rx.rx_queue_size:
                full = True
                continue
            c = _new_message(_Message)
            c.timestamp = ts
            c.arbitration_id = msg.arbitration_id
            c.is_extended_id = msg.is_extended_id
            c.is_remote_frame = msg.is_remote_frame
            c.is_error_frame = msg.is_error_frame
            c.channel = name
            c.dlc = msg.dlc
            c.data = bytearray(msg.data)
            c.is_fd = msg.is_fd
            c.is_rx = not own
            c.bitrate_switch = msg.bitrate_switch
            c.error_state_indicator = msg.error_state_indicator
            q.append(c)
            if rx._waiters:
                with rx._cond:
                    rx._cond.notify()
        if full:
            raise can.CanOperationError("Transmit buffer full: a receiver's inproc queue is full")

    def flush_tx_buffer(self) -> None:
        """Nothing to flush: send() hands frames to the receivers at once."""

    # --- receive --------------------------------------------------------------------------------
    def recv(self, timeout: float | None = None) -> can.Message | None:
        r = self._rx_r
        if r is not None and self._open:
            return self._recv_socket(r, timeout)
        if self._open:
            q = self._queue
            # `if q` first: an empty recv(0), twice per bus and cycle, must not raise IndexError (~1 us).
            # The try only covers another consumer thread emptying the queue in between.
            if self._filters is None:
                if q:
                    try:
                        return q.popleft()
                    except IndexError:
                        pass
            else:
                # Skip every queued frame the filters reject (BusABC.recv(0) gives up after the first).
                while q:
                    try:
                        m = q.popleft()
                    except IndexError:
                        break
                    if self._matches_filters(m):
                        return m
            if timeout == 0:
                return None
        return super().recv(timeout)  # waits (BusABC filters what _recv_internal returns), or raises if closed

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        q = self._queue
        if q:
            try:
                return q.popleft(), False
            except IndexError:
                pass
        if timeout is not None and timeout <= 0:
            return None, False
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            self._waiters += 1
            try:
                while True:
                    # The waiter count is raised under the lock before the queue is checked: a sender
                    # either queued before the check (we see the frame) or sees _waiters and notifies.
                    if not self._open:
                        raise can.CanOperationError("Cannot operate on a closed bus")
                    if q:
                        try:
                            return q.popleft(), False
                        except IndexError:
                            pass
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return None, False
                    self._cond.wait(left)
            finally:
                self._waiters -= 1

    def pending(self) -> int:
        """Frames waiting in this bus's receive queue (socket mode: 1 if any waits, else 0)."""
        r = self._rx_r
        if r is not None:
            return 1 if select.select([r], [], [], 0)[0] else 0
        return len(self._queue)

    # --- state and lifetime ---------------------------------------------------------------------
    @property
    def state(self) -> BusState:
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        self._state = BusState(new_state)
        with _channels_lock:
            _rebind(self._chan)

    def shutdown(self) -> None:
        """Leave the channel (its last bus removes it) and wake any thread blocked in recv."""
        if self._open:
            self._open = False
            with _channels_lock:
                chan = self._chan
                chan.receivers = tuple(b for b in chan.receivers if b is not self)
                if not chan.receivers and _channels.get(chan.name) is chan:
                    del _channels[chan.name]
                _rebind(chan)
                for ep in self._endpoints:
                    ep.send = self._send_raw  # which raises: the bus is closed
            with self._cond:
                self._cond.notify_all()
            self._queue.clear()
            for sock in (self._rx_r, self._rx_w):
                if sock is not None:
                    sock.close()
            self._rx_w = None
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        with _channels_lock:
            names = list(_channels)
        return [{"interface": INTERFACE, "channel": name} for name in names]


class InprocRawEndpoint:
    """recv_into / send of 16-byte frames on an InprocBus in socket mode (drivers.canopen402.rawframes)."""

    def __init__(self, bus: InprocBus) -> None:
        assert bus._rx_r is not None
        self.bus = bus
        self.rx = bus._rx_r  # the datagrams themselves: one recv_into per frame
        # one send per receiver: _send_raw, or the one receiver's socket's send (_rebind keeps it right)
        self.send: Callable[[bytearray], object] = bus._send_raw

    def datagram(self, buf: bytearray, n: int) -> bool:
        return False  # only frames travel on an inproc socket (n == 16 after truncation)


def _nothing(timeout: int = 0) -> list[tuple[int, int]]:
    return []


def _rebind(chan: _Channel) -> None:
    """Point the channel's raw endpoints at the fastest correct send (under _channels_lock).

    Exactly one receiver, on a socket, and the sender open and ACTIVE: that socket's bound send (the
    frame as 16 bytes, stamped by the receiver when read). Anything else: the sender's _send_raw.
    """
    for bus in chan.receivers:
        for ep in bus._endpoints:
            others = [rx for rx in chan.receivers if rx is not bus or bus.receive_own_messages]
            w = others[0]._rx_w if len(others) == 1 else None
            fast = w is not None and bus._open and bus._state is BusState.ACTIVE
            ep.send = w.send if fast else bus._send_raw  # type: ignore[union-attr]


def _pack_stamped(msg: can.Message, ts: float) -> bytes:
    cid = msg.arbitration_id
    if msg.is_extended_id:
        cid |= _EFF
    if msg.is_remote_frame:
        cid |= _RTR
    if msg.is_error_frame:
        cid |= _ERR
    data = bytes(msg.data or b"")
    if len(data) > 8:
        raise can.CanOperationError("inproc in socket mode carries classic CAN frames (at most 8 data bytes)")
    return _STAMPED.pack(cid, msg.dlc if msg.is_remote_frame else len(data), data, ts)


def channels() -> dict[Hashable, int]:
    """Open channels and how many buses each has (for tests and diagnostics)."""
    with _channels_lock:
        return {name: len(chan.receivers) for name, chan in _channels.items()}


def register() -> None:
    """Add "inproc" to python-can's backend table (idempotent); see the module docstring."""
    import can.interfaces

    can.interfaces.BACKENDS.setdefault(INTERFACE, (__name__, InprocBus.__name__))
