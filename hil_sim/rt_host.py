"""Real-time settings of `hil-sim serve` in wall clock: it stands in for the drives' own hardware.

A drive answers a SYNC within microseconds whatever else the PC runs. The simulator process gets
close to that when the host permits it: SCHED_FIFO (`--fifo PRIORITY`; qualify starts it so, one
below the loop), its threads on given CPUs (`--cpus`), the collector frozen after start-up, and
/dev/cpu_dma_latency held at 0 (no deep C-state on an idle CPU: on this project's VMs a sleeping
simulator otherwise woke ~100 us after its SYNC was sent). Every step is best effort: what was
done and what was refused are both reported, nothing raises.
"""

from __future__ import annotations

import contextlib
import os
import struct


class SimulatorHost:
    """Holds what `apply` set (the cpu_dma_latency request lasts while its file is open)."""

    def __init__(self) -> None:
        self.applied: list[str] = []
        self.warnings: list[str] = []
        self._dma_fd: int | None = None

    def apply(self, *, fifo_priority: int = 0, cpus: set[int] | None = None, dma_latency: bool = True) -> None:
        if cpus:
            try:
                for tid in os.listdir(f"/proc/{os.getpid()}/task"):  # the threads started so far too
                    os.sched_setaffinity(int(tid), cpus)
                self.applied.append(f"on CPU {','.join(map(str, sorted(cpus)))}")
            except (OSError, ValueError) as exc:
                self.warnings.append(f"CPU affinity {sorted(cpus)} not set: {exc}")
        if fifo_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
                self.applied.append(f"SCHED_FIFO {fifo_priority}")
            except (OSError, AttributeError) as exc:
                self.warnings.append(f"SCHED_FIFO {fifo_priority} not set: {exc}")
        if dma_latency:
            try:
                fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
                os.write(fd, struct.pack("<i", 0))
                self._dma_fd = fd
                self.applied.append("cpu_dma_latency held at 0 us")
            except OSError as exc:
                self.warnings.append(f"/dev/cpu_dma_latency not held ({exc.strerror})")

    def release(self) -> None:
        if self._dma_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._dma_fd)
            self._dma_fd = None


def parse_cpus(text: str) -> set[int]:
    """`0`, `0,2`, `0-1`: a set of CPU numbers (ValueError for anything else)."""
    out: set[int] = set()
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        a = int(lo)
        b = int(hi) if hi else a
        if a < 0 or b < a:
            raise ValueError(f"bad CPU range {part!r}")
        out.update(range(a, b + 1))
    if not out:
        raise ValueError("no CPU given")
    return out
