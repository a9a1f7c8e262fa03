"""Between the real-time process and the service process: a status block and a command channel.

Status block: one fixed-size record in POSIX shared memory, written by the real-time process after
every cycle and read by the service process whenever it likes. A sequence counter makes it a
seqlock (odd while a write is in progress; a reader retries until it sees the same even value
before and after copying), so neither side ever takes a lock. The per-cycle part is packed with
one precompiled struct; the fault history (the last `EVENTS` supervisor events) only when it grew.
The counter is one aligned 64-bit word stored and loaded whole (a `Q` view): `struct.pack_into`
zeroes its target and then writes it byte by byte, so a reader could see 0 (even) on both sides of
a copy made while the writer, preempted mid-store, was writing the record: a torn snapshot
accepted (the telemetry ring's counter had the same hazard, rtcontrol.runtime.telemetry).

Command channel: a one-way multiprocessing Connection (service -> real-time). The real-time
process checks it with `poll(0)` once per cycle; each command carries a sequence number that the
status block echoes (`cmd_ack`) once the cycle that applied it has run, so the service can answer
a request with its actual effect.

Event channel: a non-blocking pipe (real-time -> service) for the loop's state-change messages;
the real-time side drops a message rather than block when the pipe is full.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import struct
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory

from rtcontrol.runtime.telemetry import mapped

# Per-cycle fields: (name, struct code). Times in us, values in SI units.
CYCLE_FIELDS: tuple[tuple[str, str], ...] = (
    ("heartbeat", "Q"),  # +1 every cycle: the watchdog pings only while it advances
    ("pid", "q"),
    ("ready", "q"),  # 1 once the drives and sensors are up (F/T bias done)
    ("exiting", "q"),  # 1: shutting down (SIGTERM); 2: the loop crashed; 3: the loop has ended
    ("state", "q"),  # rtcontrol.control.supervisor.State
    ("cycle", "q"),
    ("rate_hz", "d"),
    ("cmd_ack", "q"),  # sequence number of the last command the loop has applied
    ("run_token", "q"),  # sequence number of the `start` that began the current/last run (0: none)
    ("run_t0_cycle", "q"),
    ("run_end_cycle", "q"),  # cycle the current run left RUNNING/STOPPING (-1 while running)
    ("run_time_s", "d"),
    ("finished_runs", "q"),
    ("active_kind", "q"),  # rtcontrol.control.supervisor.FaultKind of the latched fault (0: none)
    ("active_cycle", "q"),
    ("active_value", "d"),
    ("active_limit", "d"),
    ("active_index", "q"),
    ("events_total", "q"),
    ("wakeup_latency_us", "d"),
    ("wakeup_max_us", "d"),
    ("compute_us", "d"),
    ("compute_max_us", "d"),
    ("missed_total", "q"),
    ("overruns_in_a_row", "q"),
    ("drive_missing", "q"),  # drives whose TPDO was missing this cycle
    ("ft_age_periods", "q"),
    ("estop_reason", "q"),  # drivers.estop.EStopReason bits
    ("estop_pressed", "q"),
    ("force_N", "d"),
    ("meas_x", "d"), ("meas_y", "d"), ("meas_z", "d"),
    ("meas_roll", "d"), ("meas_pitch", "d"), ("meas_yaw", "d"),
    ("ring_count", "q"),  # telemetry records pushed so far
)  # fmt: skip
CYCLE_NAMES = tuple(n for n, _ in CYCLE_FIELDS)
# For the live view (rtcontrol.service.live), written every `live_every(rate)` cycles only (at >= LIVE_HZ):
# the pose reference, force reference, leg lengths and F/T wrench (plate frame, gravity-compensated,
# filtered: N, N m) of cycle `live_cycle`. A part of its own so that a 1 kHz loop does not pay for it
# every cycle: with it the status publish costs what it did without it (docs/service.md, "What it costs").
LIVE_FIELDS: tuple[tuple[str, str], ...] = (
    ("live_cycle", "q"),
    ("ref_x", "d"), ("ref_y", "d"), ("ref_z", "d"),
    ("ref_roll", "d"), ("ref_pitch", "d"), ("ref_yaw", "d"),
    ("force_ref_N", "d"),
    ("leg_1", "d"), ("leg_2", "d"), ("leg_3", "d"), ("leg_4", "d"), ("leg_5", "d"), ("leg_6", "d"),
    ("wrench_fx", "d"), ("wrench_fy", "d"), ("wrench_fz", "d"),
    ("wrench_tx", "d"), ("wrench_ty", "d"), ("wrench_tz", "d"),
)  # fmt: skip
LIVE_NAMES = tuple(n for n, _ in LIVE_FIELDS)
LIVE_HZ = 250.0  # 2.5 x the live view's 100 Hz


def live_every(rate_hz: float) -> int:
    """The live part is written every this many cycles (1 up to LIVE_HZ)."""
    return max(1, int(rate_hz // LIVE_HZ))


POSE_FIELDS = ("meas_x", "meas_y", "meas_z", "meas_roll", "meas_pitch", "meas_yaw")
REFERENCE_FIELDS = ("ref_x", "ref_y", "ref_z", "ref_roll", "ref_pitch", "ref_yaw")
LEG_FIELDS = tuple(f"leg_{i}" for i in range(1, 7))
WRENCH_FIELDS = ("wrench_fx", "wrench_fy", "wrench_fz", "wrench_tx", "wrench_ty", "wrench_tz")
CYCLE_INDEX = {n: i for i, n in enumerate(CYCLE_NAMES)}
EVENTS = 8
NAME_BYTES = 64

_CYCLE = struct.Struct("<" + "".join(c for _, c in CYCLE_FIELDS))
_EVENT = struct.Struct("<qqddq")  # kind, cycle, value, limit, index
_NAME = struct.Struct(f"<{NAME_BYTES}s")
_OFF_CYCLE = 8
_OFF_NAME = _OFF_CYCLE + _CYCLE.size
_OFF_EVENTS = _OFF_NAME + _NAME.size
_LIVE = struct.Struct("<" + "".join(c for _, c in LIVE_FIELDS))
_OFF_LIVE = _OFF_EVENTS + EVENTS * _EVENT.size
SIZE = _OFF_LIVE + _LIVE.size


@dataclass(frozen=True)
class Snapshot:
    """One consistent copy of the status block."""

    values: dict[str, float | int]
    experiment: str
    events: tuple[tuple[int, int, float, float, int], ...]  # oldest first, at most EVENTS
    live: dict[str, float | int] = dataclasses.field(default_factory=dict)  # LIVE_FIELDS

    def __getitem__(self, name: str) -> float | int:
        v = self.values.get(name)
        return self.live[name] if v is None else v


class StatusBlock:
    """The fixed-size status record (writer: the real-time process; reader: the service)."""

    def __init__(self, name: str | None = None, create: bool = True) -> None:
        if create:
            self.shm = shared_memory.SharedMemory(name=name, create=True, size=SIZE)
            mapped(self.shm)[:SIZE] = bytes(SIZE)
        else:
            self.shm = shared_memory.SharedMemory(name=name, create=False)
            with contextlib.suppress(Exception):  # only the creator unlinks it (see telemetry.py)
                resource_tracker.unregister(self.shm._name, "shared_memory")  # type: ignore[attr-defined]
        self.owner = create
        self.buf: memoryview = mapped(self.shm)
        self._seq_word = self.buf[:8].cast("Q")  # word 0: the seqlock counter, stored/loaded whole
        self.values: list[float | int] = [0] * len(CYCLE_FIELDS)  # the writer fills these, then publish()
        self.live_values: list[float | int] = [0] * len(LIVE_FIELDS)  # and these, then publish(live=True)
        self._seq = 0
        self._events_written = 0

    @property
    def name(self) -> str:
        return self.shm.name

    # --- writer (the real-time process; allocation-free apart from the packed ints) --------------
    def publish(self, live: bool = False) -> None:
        seq = self._seq + 1
        word = self._seq_word
        word[0] = seq  # odd: write in progress
        _CYCLE.pack_into(self.buf, _OFF_CYCLE, *self.values)
        if live:
            _LIVE.pack_into(self.buf, _OFF_LIVE, *self.live_values)
        self._seq = seq + 1
        word[0] = seq + 1

    def publish_events(self, events: list, name: bytes | None = None) -> None:
        """Write the newest EVENTS supervisor FaultEvents (call only when the list grew) and the name."""
        seq = self._seq + 1
        self._seq_word[0] = seq
        if name is not None:
            _NAME.pack_into(self.buf, _OFF_NAME, name[:NAME_BYTES])
        tail = events[-EVENTS:]
        for i, e in enumerate(tail):
            _EVENT.pack_into(self.buf, _OFF_EVENTS + i * _EVENT.size, int(e.kind), e.cycle, e.value, e.limit, e.index)
        for i in range(len(tail), EVENTS):
            _EVENT.pack_into(self.buf, _OFF_EVENTS + i * _EVENT.size, 0, 0, 0.0, 0.0, -1)
        self._events_written = len(events)
        self._seq = seq + 1
        self._seq_word[0] = seq + 1

    # --- reader -------------------------------------------------------------------------------
    def read(self, tries: int = 1000) -> Snapshot:
        buf, word = self.buf, self._seq_word
        for _ in range(tries):
            s1 = word[0]
            if s1 & 1:
                continue
            vals = _CYCLE.unpack_from(buf, _OFF_CYCLE)
            raw_name = _NAME.unpack_from(buf, _OFF_NAME)[0]
            evs = [_EVENT.unpack_from(buf, _OFF_EVENTS + i * _EVENT.size) for i in range(EVENTS)]
            live = _LIVE.unpack_from(buf, _OFF_LIVE)
            if word[0] == s1:
                values = dict(zip(CYCLE_NAMES, vals, strict=True))
                n = min(int(values["events_total"]), EVENTS)
                return Snapshot(values, raw_name.rstrip(b"\0").decode("utf-8", "replace"), tuple(evs[:n]),
                                dict(zip(LIVE_NAMES, live, strict=True)))
        raise TimeoutError("status block: the writer never left a consistent copy")

    def close(self) -> None:
        self._seq_word.release()  # views first: the mapping cannot close under them
        self.buf = None  # type: ignore[assignment]
        self.shm.close()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()


class EventPipe:
    """Real-time -> service text messages over a non-blocking pipe (dropped when full, never blocking)."""

    def __init__(self) -> None:
        self.r, self.w = os.pipe()
        os.set_blocking(self.w, False)
        os.set_blocking(self.r, False)
        self.dropped = 0
        self._partial = b""

    def send(self, text: str) -> None:
        try:
            os.write(self.w, text.encode("utf-8", "replace")[:1000] + b"\n")
        except (BlockingIOError, BrokenPipeError):
            self.dropped += 1

    def receive(self) -> list[str]:
        try:
            data = os.read(self.r, 65536)
        except BlockingIOError:
            return []
        if not data:
            return []
        data = self._partial + data
        *lines, self._partial = data.split(b"\n")
        return [line.decode("utf-8", "replace") for line in lines]
