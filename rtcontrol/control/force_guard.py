"""The contact-force guard: predict the force a stop would end at, and keep it under the limit.

A bare `force > max_force` check is too late while the platform moves into a stiff object: the
force keeps rising for as long as the reaction takes. Whatever is decided at cycle k,

    reaction_s = latency_periods * dt + drive_stop_s

    latency_periods  the decision reaches the drives one period later (the RPDO computed after
                     SYNC k is applied at SYNC k+1) and the F/T sample it is based on is already
                     about a period old: 2 by default
    drive_stop_s     the plate's own stop once commanded: 8 ms by default. Measured on the
                     simulator: after a force trip the loop backs off with the servos active
                     (runtime/loop.py) and the force still rose by force_rate x 3-7.5 ms (+0.6 N
                     at 196 N/s, +5 N at 850 N/s, +2.5 N at 337 N/s with the plate at 70 mm/s);
                     a quick stop's 0 V braking took 0.77 mm from 92 mm/s (~8 ms), which is why
                     a force trip backs off instead of quick-stopping in contact

so the force a stop ends at is about `force + max(force_rate, 0) * reaction_s` (the object is
compressed at the current speed for the reaction time: K_e v T = (df/dt) T). Two users:

* the law (`ControlLaw`) slows down and stops pressing before the soft limit `max_force - margin_N`:
  `press_fraction` scales its allowed advance into the object by the headroom left over the rise
  predicted for twice the reaction time (0 at the soft limit; it bounds the command's lead over
  the measured z by the same fraction), so that normally the trip below never fires;
* the supervisor trips CONTACT_FORCE when the prediction reaches `max_force` (the hard limit, a
  backstop for what the law could not prevent: an object moving onto the tool, a lagging plant).

Pure: no I/O, a few float operations per call.
"""

from __future__ import annotations

import math

from rtcontrol.core.config import Section


class ForceGuard:
    """Predicted contact force over the stop's reaction time, against a limit (N)."""

    def __init__(self, dt: float, latency_periods: float = 2.0, drive_stop_s: float = 0.008,
                 margin_N: float = 1.0) -> None:
        if dt <= 0 or latency_periods < 0 or drive_stop_s < 0 or margin_N < 0:
            raise ValueError("dt > 0; latency_periods, drive_stop_s and margin_N >= 0")
        self.reaction_s = latency_periods * dt + drive_stop_s
        self.margin_N = margin_N
        self.max_force = math.inf  # N: set per run to the supervisor's limit (experiment or controller)

    @classmethod
    def from_section(cls, s: Section, dt: float) -> ForceGuard:
        """`force_guard: {latency_periods?, drive_stop_ms?, margin_N?}` (a part of `force_law:`)."""
        s.reject_unknown({"latency_periods", "drive_stop_ms", "margin_N"})
        return cls(
            dt,
            latency_periods=s.number("latency_periods", 2.0, ge=0, le=100),
            drive_stop_s=s.number("drive_stop_ms", 8.0, ge=0, le=1000) / 1000.0,
            margin_N=s.number("margin_N", 1.0, ge=0),
        )

    def predict(self, force: float, force_rate: float) -> float:
        """The force a stop decided now would end at (N): only a rising force adds."""
        return force + force_rate * self.reaction_s if force_rate > 0.0 else force

    def press_fraction(self, force: float, force_rate: float) -> float:
        """How much of its approach speed the law may still use into the object, in [0, 1]: the
        headroom to the soft limit over the rise predicted for twice the reaction time (the law
        acts earlier than the trip, on a longer horizon), 0 at or above the soft limit."""
        headroom = self.max_force - self.margin_N - force
        if headroom <= 0.0:
            return 0.0
        rise = force_rate * (2.0 * self.reaction_s)
        return 1.0 if rise <= headroom else headroom / rise

    def exceeded(self, force: float, force_rate: float) -> bool:
        """True when even stopping now would reach the hard limit: the supervisor trips."""
        return self.predict(force, force_rate) >= self.max_force
