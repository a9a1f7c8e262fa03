"""Free-running stepping of a plant in wall-clock time (real-time HIL), no I/O besides the clock.

The plant always advances in whole control periods, so a free-running simulation is the same
physics as lockstep. ``poll()`` advances as many periods as wall-clock time has passed since the
start; when the host stalls for longer than ``max_catch_up`` periods the backlog is dropped
(counted in ``dropped_periods``) instead of being replayed in a burst, and simulated time then lags
wall-clock time by the dropped amount.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol


class Advanceable(Protocol):
    def advance(self, dt: float) -> None: ...


class RealtimeStepper:
    """Keeps ``plant`` in step with a monotonic clock (``clock()`` returns nanoseconds)."""

    def __init__(
        self,
        plant: Advanceable,
        period_s: float = 0.001,
        *,
        clock: Callable[[], int] = time.monotonic_ns,
        max_catch_up: int = 20,
    ) -> None:
        if period_s <= 0:
            raise ValueError("period_s must be > 0")
        self.plant = plant
        self.period_s = period_s
        self.period_ns = round(period_s * 1e9)
        self.clock = clock
        self.max_catch_up = max_catch_up
        self.periods = 0  # periods simulated
        self.dropped_periods = 0  # periods skipped after stalls
        self._start_ns = clock()

    @property
    def sim_time(self) -> float:
        """Simulated seconds since the start."""
        return self.periods * self.period_s

    def poll(self, on_period: Callable[[], None] | None = None) -> int:
        """Advance the plant to the current wall-clock time; returns the periods simulated now.

        ``on_period`` is called after every period (e.g. the emulators sampling the plant).
        """
        due = (self.clock() - self._start_ns) // self.period_ns - self.periods - self.dropped_periods
        if due <= 0:
            return 0
        if due > self.max_catch_up:
            self.dropped_periods += due - self.max_catch_up
            due = self.max_catch_up
        for _ in range(due):
            self.plant.advance(self.period_s)
            self.periods += 1
            if on_period is not None:
                on_period()
        return due

    def next_deadline_ns(self) -> int:
        """Clock value (ns) at which the next period falls due (for the caller's sleep)."""
        return self._start_ns + (self.periods + self.dropped_periods + 1) * self.period_ns
