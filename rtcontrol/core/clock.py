"""The one clock interface of the project, in integer nanoseconds, and its two implementations.

`MonotonicClock` is CLOCK_MONOTONIC with absolute-deadline sleeping (libc clock_nanosleep, TIMER_ABSTIME:
periods never accumulate drift). `SteppedClock` is simulated time for lockstep runs and tests: it moves
only when advanced, and sleeping to a deadline sets the time to it. The loop, the drivers and the
emulators take a Clock, so one code path runs in wall clock and in lockstep.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import time
from typing import Protocol

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1


class Clock(Protocol):
    def ns(self) -> int:
        """Now, in ns (monotonic; only differences mean anything)."""
        ...

    def seconds(self) -> float:
        """Now, in s (the same time as ns())."""
        ...

    def advance(self, dt_ns: int) -> None:
        """Lockstep: time moves by dt_ns. The monotonic clock moves by itself (a no-op)."""
        ...

    def sleep_until(self, deadline_ns: int) -> None:
        """Until ns() >= deadline_ns (the stepped clock jumps there)."""
        ...


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
_clock_nanosleep = _libc.clock_nanosleep
_clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.POINTER(_Timespec)]
_clock_nanosleep.restype = ctypes.c_int
_ts = _Timespec()  # preallocated: sleep_until allocates nothing
_ts_ref = ctypes.byref(_ts)


def now_ns() -> int:
    """CLOCK_MONOTONIC in ns (the same clock clock_nanosleep sleeps on)."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def sleep_until(deadline_ns: int) -> None:
    """Sleep until CLOCK_MONOTONIC reaches deadline_ns (absolute; EINTR resumes the same deadline)."""
    _ts.tv_sec, _ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
    while _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, _ts_ref, None) == errno.EINTR:
        pass


class MonotonicClock:
    """The real clock (wall-clock runs, the daemon)."""

    def ns(self) -> int:
        return time.clock_gettime_ns(time.CLOCK_MONOTONIC)

    def seconds(self) -> float:
        return time.clock_gettime_ns(time.CLOCK_MONOTONIC) * 1e-9

    def advance(self, dt_ns: int) -> None:  # time passes by itself
        pass

    def sleep_until(self, deadline_ns: int) -> None:
        sleep_until(deadline_ns)


class SteppedClock:
    """Simulated time: lockstep runs advance it one period per cycle; tests advance it by hand."""

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self.t_ns = start_ns

    def ns(self) -> int:
        return self.t_ns

    def seconds(self) -> float:
        return self.t_ns * 1e-9

    def advance(self, dt_ns: int) -> None:
        self.t_ns += dt_ns

    def sleep_until(self, deadline_ns: int) -> None:
        if self.t_ns < deadline_ns:
            self.t_ns = deadline_ns
