"""The wall-clock time of a control cycle's deadline, estimated in the service process from the telemetry it
drains: where a run's t = 0 falls on the wall clock (can.log's kernel stamps, run.mcap's log times).

The loop runs on absolute deadlines (rtcontrol.runtime.loop.run_wallclock): cycle c's deadline is
origin + (c + missed_c) * dt, missed_c the periods skipped before it (telemetry's missed_total), and its
record is pushed wakeup_latency + compute after that deadline. A record drained at wall time T was pushed
before T, so T - (c + missed_c) * dt - (latency + compute) is the origin plus the drain's delay, never less;
the smallest over the last few seconds of drains is the origin to within the shortest delay (tens of us
on an idle host, against a drain interval of ~20 ms for "now less the cycles since").

Pure arithmetic on what it is given: the caller passes the wall time of each drain.
"""

from __future__ import annotations

import math
from collections import deque


class CycleClock:
    """Wall-clock origin of the loop's deadlines, from (wall time, latest record) samples."""

    def __init__(self, dt: float, window: int = 256) -> None:
        self.dt = dt
        self._origins: deque[float] = deque(maxlen=window)  # ~5 s of 20 ms drains: the clocks' slew is nil

    def sample(self, wall_s: float, cycle: int, missed_total: float, latency_us: float, compute_us: float) -> None:
        """A record of `cycle` (its missed_total, wakeup latency and compute time) had been pushed by `wall_s`."""
        after = sum(v for v in (latency_us, compute_us) if math.isfinite(v) and v > 0) * 1e-6
        missed = missed_total if math.isfinite(missed_total) else 0.0
        self._origins.append(wall_s - (cycle + missed) * self.dt - after)

    def deadline(self, cycle: int, missed_total: float = 0.0) -> float | None:
        """The wall-clock time of `cycle`'s deadline, None before any sample."""
        if not self._origins:
            return None
        return min(self._origins) + (cycle + missed_total) * self.dt
