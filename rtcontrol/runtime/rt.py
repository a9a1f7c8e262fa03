"""Real-time host setup for the control process (absolute-deadline sleeping is rtcontrol.core.clock's).

Each knob is applied when permitted and reported when not (a clear warning, never a crash):
SCHED_FIFO priority, mlockall, CPU affinity, gc.freeze + gc.disable, and holding
/dev/cpu_dma_latency at 0 (as cyclictest does).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import struct
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE = 1, 2
_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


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
