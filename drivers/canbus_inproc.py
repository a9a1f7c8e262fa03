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

`register()` adds "inproc" to python-can's backend table (no entry point needed for
`can.Bus(interface="inproc", ..., ignore_config=True)`; without ignore_config python-can checks its
import-time VALID_INTERFACES, which only the `can.interface` entry point extends).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Hashable
from typing import Any

import can
from can.bus import BusState

INTERFACE = "inproc"


class _Channel:
    __slots__ = ("name", "receivers")

    def __init__(self, name: Hashable) -> None:
        self.name = name
        self.receivers: tuple[InprocBus, ...] = ()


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
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        with _channels_lock:
            chan = _channels.get(channel)
            if chan is None:
                chan = _channels[channel] = _Channel(channel)
            chan.receivers = (*chan.receivers, self)
        self._chan = chan

    # --- transmit -------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        if self._state is not BusState.ACTIVE:
            raise can.CanOperationError(f"Cannot send in bus state {self._state.name}")
        ts = msg.timestamp if self.preserve_timestamps else self._clock()
        name = self._chan.name
        full = False
        for rx in self._chan.receivers:
            own = rx is self
            if own and not self.receive_own_messages:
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
        """Frames waiting in this bus's receive queue."""
        return len(self._queue)

    # --- state and lifetime ---------------------------------------------------------------------
    @property
    def state(self) -> BusState:
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        self._state = BusState(new_state)

    def shutdown(self) -> None:
        """Leave the channel (its last bus removes it) and wake any thread blocked in recv."""
        if self._open:
            self._open = False
            with _channels_lock:
                chan = self._chan
                chan.receivers = tuple(b for b in chan.receivers if b is not self)
                if not chan.receivers and _channels.get(chan.name) is chan:
                    del _channels[chan.name]
            with self._cond:
                self._cond.notify_all()
            self._queue.clear()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        with _channels_lock:
            names = list(_channels)
        return [{"interface": INTERFACE, "channel": name} for name in names]


def channels() -> dict[Hashable, int]:
    """Open channels and how many buses each has (for tests and diagnostics)."""
    with _channels_lock:
        return {name: len(chan.receivers) for name, chan in _channels.items()}


def register() -> None:
    """Add "inproc" to python-can's backend table (idempotent); see the module docstring."""
    import can.interfaces

    can.interfaces.BACKENDS.setdefault(INTERFACE, (__name__, InprocBus.__name__))
