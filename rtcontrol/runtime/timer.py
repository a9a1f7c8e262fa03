"""The one periodic timer: absolute deadlines on a Clock, a late cycle skips whole periods (never a burst).

    timer = PeriodicTimer(period_ns, clock)
    while ...:
        latency_ns = timer.wait()        # sleep to the deadline; how late the wake-up was
        ...one cycle...
        missed = timer.finish()          # 0 on time; else the whole periods skipped (the command is held)

A 40 ms host stall at 1 kHz therefore becomes one late cycle and 40 counted misses, not 40 cycles back
to back. On a SteppedClock (lockstep, drills) sleeping sets the time, so the same policy runs simulated.
"""

from __future__ import annotations

from rtcontrol.core.clock import Clock


class PeriodicTimer:
    def __init__(self, period_ns: int, clock: Clock, start_ns: int | None = None) -> None:
        self.period_ns = period_ns
        self.clock = clock
        self.deadline_ns = (clock.ns() if start_ns is None else start_ns) + period_ns

    def wait(self) -> int:
        """Sleep until this cycle's deadline; the wake-up latency in ns."""
        self.clock.sleep_until(self.deadline_ns)
        return self.clock.ns() - self.deadline_ns

    def finish(self) -> int:
        """After the cycle: move to the next deadline; the number of whole periods missed (0: on time)."""
        end = self.clock.ns()
        self.deadline_ns += self.period_ns
        if end <= self.deadline_ns:
            return 0
        missed = (end - self.deadline_ns) // self.period_ns + 1
        self.deadline_ns += missed * self.period_ns
        return missed
