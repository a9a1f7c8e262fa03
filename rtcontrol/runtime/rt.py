"""Real-time host setup and absolute-deadline sleeping for the control process.

Each knob is applied when permitted and reported when not (a clear warning, never a crash):
SCHED_FIFO priority, mlockall, CPU affinity, gc.freeze + gc.disable, and holding
/dev/cpu_dma_latency at 0 (as cyclictest does). `sleep_until(deadline_ns)` calls libc
`clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` so periods never accumulate drift.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import gc
import os
import struct
import time
from dataclasses import dataclass, field

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
MCL_CURRENT, MCL_FUTURE = 1, 2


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


@dataclass
class RtReport:
    applied: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


@dataclass
class RtSettings:
    priority: int = 80  # SCHED_FIFO priority; 0 = leave the scheduler alone
    cpu: int | None = None  # pin to this CPU; None = leave the affinity alone
    lock_memory: bool = True
    freeze_gc: bool = True
    dma_latency: bool = True


class RtHost:
    """Applies RtSettings; keep the object alive while the loop runs (it holds cpu_dma_latency)."""

    def __init__(self, settings: RtSettings) -> None:
        self.settings = settings
        self.report = RtReport()
        self._dma_fd: int | None = None
        self._affinity: set[int] | None = None
        self._locked = False

    def apply(self) -> RtReport:
        s, r = self.settings, self.report
        if s.priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(s.priority))
                r.applied.append(f"SCHED_FIFO priority {s.priority}")
            except (PermissionError, OSError) as exc:
                r.warnings.append(f"SCHED_FIFO {s.priority} not permitted ({exc.strerror}): running SCHED_OTHER; "
                                  "grant CAP_SYS_NICE / LimitRTPRIO for real-time scheduling")
        if s.cpu is not None:
            try:
                self._affinity = os.sched_getaffinity(0)
                os.sched_setaffinity(0, {s.cpu})
                r.applied.append(f"pinned to CPU {s.cpu}")
            except OSError as exc:
                r.warnings.append(f"CPU affinity {s.cpu} failed ({exc.strerror})")
        if s.lock_memory:
            if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
                self._locked = True
                r.applied.append("mlockall")
            else:
                err = ctypes.get_errno()
                r.warnings.append(f"mlockall failed ({os.strerror(err)}): page faults may stall the loop; "
                                  "raise LimitMEMLOCK")
        if s.freeze_gc:
            gc.collect()
            gc.freeze()
            gc.disable()
            r.applied.append("gc frozen and disabled")
        if s.dma_latency:
            try:
                fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
                os.write(fd, struct.pack("<i", 0))
                self._dma_fd = fd
                r.applied.append("cpu_dma_latency held at 0 us")
            except OSError as exc:
                r.warnings.append(f"/dev/cpu_dma_latency not available ({exc.strerror}): C-state exits add latency")
        return r

    def release(self) -> None:
        """Undo apply() for a process that goes on after the loop (qualify, `run --wallclock`, tests)."""
        if self._affinity is not None:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, self._affinity)
            self._affinity = None
        if self._locked:
            _libc.munlockall()
            self._locked = False
        if self._dma_fd is not None:
            os.close(self._dma_fd)
            self._dma_fd = None
        if self.settings.freeze_gc:
            gc.enable()
            gc.unfreeze()
        if self.settings.priority > 0:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
