"""A host-stall witness for `rtcontrol qualify`: did the machine itself stop our CPUs, and when?

One process per CPU, pinned there at SCHED_FIFO 99 (above the loop's 80 and the simulator's 79, so
nothing of ours delays it), sleeping to absolute deadlines every `period_us` on CLOCK_MONOTONIC and
writing down every wake-up later than `over_us`, with the deadline it missed. A thread of the
highest priority that wakes milliseconds late was stopped by the kernel or the hypervisor, not by
Python or by our cycle: a fault of the loop that follows such a stall on the loop's or the
simulator's CPU within a few periods is the host's, and qualify says so beside the fault.

A stall of length L that starts between two deadlines is seen as a lateness of at least L - period
(the first deadline inside it wakes at its end), so the recorded lateness is a lower bound.

Cost: a wake-up of a few microseconds every period on each CPU (about 1 % of a CPU at 500 us). It runs
during the cyclictest beside the simulator as well as during the loop, so the ratio of the two still
compares like with like.

    python -m rtcontrol.lab.stall_witness --cpu 0 --seconds 60 --out stalls-cpu0.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

PRIORITY = 99
PERIOD_US = 500
OVER_US = 500
MAX_RECORDED = 10_000  # a host that stalls all the time: the first ones say enough


@dataclass(frozen=True)
class Stall:
    cpu: int
    deadline_ns: int  # CLOCK_MONOTONIC: the deadline the witness woke late for
    late_us: float  # a lower bound of the stall's length (see the module docstring)


def watch(seconds: float, period_us: int = PERIOD_US, over_us: int = OVER_US,
          clock_ns: Callable[[], int] = time.monotonic_ns, sleep: Callable[[float], None] = time.sleep,
          stop: Callable[[], bool] = lambda: False) -> tuple[list[tuple[int, float]], int]:
    """Wake every period until `seconds` have passed or stop() says so; ([(deadline_ns, late_us) over
    over_us], wake-ups).

    time.sleep is clock_nanosleep on CLOCK_MONOTONIC (Python >= 3.11): the deadline is absolute in
    effect, as cyclictest's. After a stall longer than a period the next deadline is from now (the
    missed ones are one stall, not many).
    """
    period, over = period_us * 1000, over_us * 1000
    now = clock_ns()
    end = now + int(seconds * 1e9)
    deadline = now
    stalls: list[tuple[int, float]] = []
    wakes = 0
    while now < end and not stop():
        deadline += period
        left = deadline - clock_ns()
        if left > 0:
            sleep(left * 1e-9)
        now = clock_ns()
        wakes += 1
        late = now - deadline
        if late > over:
            if len(stalls) < MAX_RECORDED:
                stalls.append((deadline, late / 1000.0))
            if late > period:
                deadline = now
    return stalls, wakes


def _be_the_witness(cpu: int, priority: int) -> list[str]:
    """Pin to `cpu` at SCHED_FIFO `priority` (what could not be done, for the report)."""
    warnings = []
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        warnings.append(f"CPU {cpu}: affinity not set ({exc.strerror})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        warnings.append(f"CPU {cpu}: SCHED_FIFO {priority} not permitted ({exc.strerror}): its stalls include ours")
    return warnings


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtcontrol.lab.stall_witness", description=__doc__.split("\n")[0])
    p.add_argument("--cpu", type=int, required=True)
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--period-us", type=int, default=PERIOD_US)
    p.add_argument("--over-us", type=int, default=OVER_US)
    p.add_argument("--priority", type=int, default=PRIORITY)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    warnings = _be_the_witness(a.cpu, a.priority)
    stopped: list[int] = []
    signal.signal(signal.SIGTERM, lambda signum, frame: stopped.append(signum))  # ends at the next wake-up
    stalls, wakes = watch(a.seconds, a.period_us, a.over_us, stop=lambda: bool(stopped))
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"cpu": a.cpu, "wakes": wakes, "period_us": a.period_us, "over_us": a.over_us,
                               "warnings": warnings, "stalls": stalls}))
    tmp.replace(a.out)  # whole or absent
    return 0


class Witnesses:
    """One witness process per CPU for the length of a `with` block (qualify's loop and cyclictest);
    `seconds` is an upper bound (they are stopped when the block ends)."""

    def __init__(self, cpus: Sequence[int], seconds: float, work: Path,
                 period_us: int = PERIOD_US, over_us: int = OVER_US) -> None:
        self.cpus, self.seconds, self.work = list(cpus), seconds, work
        self.period_us, self.over_us = period_us, over_us
        self._procs: list[tuple[int, subprocess.Popen[bytes], Path]] = []

    def __enter__(self) -> Witnesses:
        for cpu in self.cpus:
            out = self.work / f"stall-witness-cpu{cpu}.json"
            proc = subprocess.Popen(  # noqa: S603 - our own module, fixed arguments
                [sys.executable, "-m", "rtcontrol.lab.stall_witness", "--cpu", str(cpu), "--seconds",
                 f"{self.seconds:.3f}", "--period-us", str(self.period_us), "--over-us", str(self.over_us),
                 "--out", str(out)], stdin=subprocess.DEVNULL)
            self._procs.append((cpu, proc, out))
        return self

    def __exit__(self, *exc: object) -> None:
        for _, proc, _ in self._procs:
            with contextlib.suppress(OSError):
                proc.send_signal(signal.SIGTERM)  # it writes its report and exits at its next wake-up
        for _, proc, _ in self._procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)
            if proc.poll() is None:
                proc.kill()
                proc.wait()

    def report(self) -> dict:
        """What the witnesses saw: per CPU the wake-ups, the stalls (deadline_ns, late_us) and warnings."""
        per_cpu: dict[str, dict] = {}
        for cpu, _, out in self._procs:
            try:
                per_cpu[str(cpu)] = json.loads(out.read_text())
            except (OSError, ValueError):
                per_cpu[str(cpu)] = {"cpu": cpu, "wakes": 0, "stalls": [], "warnings": ["no report (it died)"]}
        return {"period_us": self.period_us, "over_us": self.over_us, "priority": PRIORITY, "per_cpu": per_cpu}


def stalls_of(report: dict) -> Iterator[Stall]:
    for cpu, r in report.get("per_cpu", {}).items():
        for deadline_ns, late_us in r.get("stalls", []):
            yield Stall(int(cpu), int(deadline_ns), float(late_us))


def near(report: dict, t_ns: int, before_ns: int, after_ns: int) -> list[Stall]:
    """The stalls that overlap [t - before, t + after] (a stall covers at least [deadline, deadline +
    lateness]: on one CPU it may still be going on when the other CPU's loop faults), the longest first."""
    found = [s for s in stalls_of(report)
             if s.deadline_ns <= t_ns + after_ns and s.deadline_ns + s.late_us * 1000 >= t_ns - before_ns]
    return sorted(found, key=lambda s: -s.late_us)


if __name__ == "__main__":
    raise SystemExit(main())
