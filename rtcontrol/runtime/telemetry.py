"""Telemetry out of the real-time process: fixed-size records in a preallocated shared-memory ring.

The cycle packs one record (float64 fields, precompiled struct) into the ring and bumps a write
counter: no text, no disk, no lock. A drainer *process* (`drain_to_csv`) polls the ring every
`flush_s` (default 0.05 s), appends the new rows to the CSV file and flushes it, so a crash of the
real-time process loses at most about one drain interval of data. If the drainer falls a whole ring
behind, the lost records are counted (the header's `lost` field) rather than blocking the cycle.

The write counter is one aligned 64-bit word, stored and loaded whole (a `Q` view of the header):
`struct.pack_into` zeroes its target and then writes it byte by byte, so a drainer that read the
counter mid-store saw 0 (or a part of the new value) and wrote the ring's records again from there
(duplicated rows in a slow VM, where such a window is long). The drainer also never moves back.

Ring layout (little-endian): header of 8 uint64 — [write_count, capacity, record_doubles,
stop_flag, lost, reserved...], then capacity x record_doubles float64.
"""

from __future__ import annotations

import contextlib
import os
import struct
import time
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

# Per-cycle fields, in order. Pose values in m/rad; forces N; voltages V; times in us or s.
# The cycle writes t_s = cycle * dt (it cannot know when an experiment will start); a run folder's
# telemetry.csv has it on the run's time base, t = 0 at the first RUNNING cycle, put there outside the
# real-time process (the service, or run --sim once the drainer is done; docs/run-folder.md).
FIELDS: tuple[str, ...] = (
    "cycle", "t_s", "state", "phase", "wakeup_latency_us", "compute_us", "deadline_missed", "missed_total",
    "ref_x", "ref_y", "ref_z", "ref_roll", "ref_pitch", "ref_yaw",
    "cmd_z",
    "meas_x", "meas_y", "meas_z", "meas_roll", "meas_pitch", "meas_yaw",
    "force_ref_N", "force_N", "force_rate_N_per_s", "z_out_m", "u_fz", "force_integral_m",
    "leg_ref_1", "leg_ref_2", "leg_ref_3", "leg_ref_4", "leg_ref_5", "leg_ref_6",
    "leg_1", "leg_2", "leg_3", "leg_4", "leg_5", "leg_6",
    "leg_rate_1", "leg_rate_2", "leg_rate_3", "leg_rate_4", "leg_rate_5", "leg_rate_6",
    "volt_1", "volt_2", "volt_3", "volt_4", "volt_5", "volt_6",
    "fault", "drive_missing", "ft_age_periods",
)  # fmt: skip
INDEX = {name: i for i, name in enumerate(FIELDS)}
_HEADER = struct.Struct("<8Q")  # also read through a native 64-bit view (little-endian: x86-64, aarch64)


def mapped(shm: shared_memory.SharedMemory) -> memoryview:
    """The segment's buffer (None only after close(), which the owners here never read past)."""
    buf = shm.buf
    if buf is None:
        raise ValueError(f"shared memory {shm.name} is closed")
    return buf


class TelemetryRing:
    """Single-producer single-consumer ring in POSIX shared memory."""

    def __init__(self, capacity: int = 8192, name: str | None = None, create: bool = True,
                 untrack: bool = True) -> None:
        self.nfields = len(FIELDS)
        self.record = struct.Struct(f"<{self.nfields}d")
        if create:
            size = _HEADER.size + capacity * self.record.size
            self.shm = shared_memory.SharedMemory(name=name, create=True, size=size)
            _HEADER.pack_into(mapped(self.shm), 0, 0, capacity, self.nfields, 0, 0, 0, 0, 0)
        else:
            self.shm = shared_memory.SharedMemory(name=name, create=False)
            # Python < 3.13 registers attached segments with the resource tracker, which would
            # unlink the producer's ring when this consumer exits; only the creator owns it.
            # (A forked child shares the creator's tracker: there, unregistering would drop the creator's entry.)
            if untrack:
                with contextlib.suppress(Exception):
                    resource_tracker.unregister(self.shm._name, "shared_memory")  # type: ignore[attr-defined]
            _, capacity, nf, *_ = _HEADER.unpack_from(mapped(self.shm), 0)
            if nf != self.nfields:
                raise ValueError(f"telemetry ring has {nf} fields, this build expects {self.nfields}")
        self.capacity = capacity
        self.owner = create
        self.count = 0  # producer's write counter (mirrors the header)
        self.values = [0.0] * self.nfields  # the cycle fills this, then push() packs it
        self._buf: memoryview = mapped(self.shm)  # SharedMemory.buf is a property: looked up once, not twice a cycle
        self._words = self._buf[: _HEADER.size].cast("Q")  # the header's words, each stored/loaded whole

    @property
    def name(self) -> str:
        return self.shm.name

    def push(self) -> None:
        """Pack self.values as the next record, then publish it by bumping the counter."""
        n = self.count
        offset = _HEADER.size + (n % self.capacity) * self.record.size
        buf = self._buf
        self.record.pack_into(buf, offset, *self.values)
        self.count = n + 1
        self._words[0] = self.count  # one 8-byte store: a reader sees the old count or the new one

    def header(self) -> tuple[int, ...]:
        return _HEADER.unpack_from(self._buf, 0)

    def request_stop(self) -> None:
        struct.pack_into("<Q", self._buf, 24, 1)

    def read_since(self, seen: int) -> tuple[list[tuple[float, ...]], int, int]:
        """Consumer: records written after `seen`; returns (rows, new seen, records lost)."""
        written = self._words[0]
        if written <= seen:  # nothing new (never backwards: a count below `seen` cannot be right)
            return [], seen, 0
        lost = 0
        if written - seen > self.capacity:
            lost = written - seen - self.capacity
            seen = written - self.capacity
        rows = []
        size = self.record.size
        for n in range(seen, written):
            rows.append(self.record.unpack_from(self._buf, _HEADER.size + (n % self.capacity) * size))
        if lost:
            struct.pack_into("<Q", self._buf, 32, self.header()[4] + lost)
        return rows, written, lost

    def detach(self) -> None:
        """Unmap the ring (the views on it first); the creator's close() also removes it."""
        self._words.release()
        self._buf = None  # type: ignore[assignment]
        self.shm.close()

    def close(self) -> None:
        self.detach()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()


def format_row(row: tuple[float, ...]) -> str:
    return ",".join(f"{v:.10g}" for v in row)


def drain_to_csv(
    ring_name: str, csv_path: str, flush_s: float = 0.05, parent_pid: int | None = None, forked: bool = True
) -> None:
    """Drainer process body: append ring records to csv_path until stopped or the parent dies."""
    ring = TelemetryRing(name=ring_name, create=False, untrack=not forked)
    seen = 0
    parent = parent_pid or os.getppid()
    path = Path(csv_path)
    with path.open("a", buffering=1 << 16) as out:
        if out.tell() == 0:
            out.write(",".join(FIELDS) + "\n")
        while True:
            # read the flags before the records: whatever was pushed before a stop or a death is drained
            stop = ring.header()[3] == 1 or os.getppid() != parent  # a dead parent (SIGKILL) pushes nothing more
            rows, seen, _ = ring.read_since(seen)
            if rows:
                out.write("\n".join(format_row(r) for r in rows) + "\n")
                out.flush()
            if stop:
                break
            time.sleep(flush_s)
    ring.detach()
