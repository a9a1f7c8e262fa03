"""The search move of `force_law.kind: scheduled`: find the surface when the reference pose does not reach it.

The controller is not told where the object is. A reference pose short of the surface (or only just past
it: position control on a soft object there presses less than the contact threshold) asks for a force it
would never feel. While a contact force is asked (f_r above the contact threshold) and none is felt, the
commanded z keeps advancing along the approach direction (+z, into where the object must be) at the
approach speed (control_law.ApproachSpeed: the impact stays inside the overshoot bound on the stiffest
object of the envelope), beyond the reference, up to `z_limit` (the workspace's z edge less a margin) and
while every leg stays `margin` inside the soft stroke.

While the reference itself advances it leads (a slow ramp onto the object stays slow); the search takes
over once it stops short. Armed when force control begins; once contact has been felt, disarmed when
the reference withdraws (-z: the reference takes the platform out of contact, paper Fig 17) and armed
again when it advances. Before
the first contact a reference moving away from the object does not stop the search: the force asked is
the task, and the reference's z only says where to begin (the controller does not know the surface).
At the limit with no contact for `dwell` periods it is `exhausted`: the loop trips FaultKind.NO_CONTACT
(docs/control-law.md, "The search move"), never a silent hold.

Pure computation: no I/O, a few comparisons per period.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

_STILL = 1e-9  # m: a reference that moved less than this in a period is at rest


class SearchMove:
    """Arming, the search target and the no-contact verdict; `exhausted` once the limit held `dwell` periods."""

    def __init__(self, z_limit: float, leg_min: float, leg_max: float, dwell_periods: int) -> None:
        if not leg_min < leg_max or dwell_periods < 1 or math.isnan(z_limit):
            raise ValueError("leg_min < leg_max, dwell_periods >= 1, z_limit a number")
        self.z_limit = z_limit  # absolute z (m) the search does not pass
        self.leg_min, self.leg_max = leg_min, leg_max  # m: the stroke the search keeps every leg inside
        self.dwell_periods = dwell_periods
        self.enabled = True  # the loop switches it off where the operator drives the pose (haptic)
        self.reset()

    def reset(self) -> None:
        self.armed = False
        self.exhausted = False
        self._forcing = False
        self._touched = False  # contact felt since force control began
        self._last_ref = math.nan
        self._at_limit = 0

    def update(self, z_ref: float, force_asked: bool) -> bool:
        """This period's reference z (m) and whether a contact force is asked: True = search this period
        (the caller searches only while no contact is felt)."""
        if not force_asked:
            self._forcing = False
            self._touched = False
            self.armed = False
            self._at_limit = 0
            return False
        if not self._forcing:  # force control begins
            self._forcing = True
            self.armed = self.enabled
        elif z_ref < self._last_ref - _STILL and self._touched:
            self.armed = False
        advancing = z_ref > self._last_ref + _STILL
        if advancing:
            self.armed = self.enabled
        self._last_ref = z_ref
        if not self.armed or advancing:
            # a reference still advancing leads the approach at its own pace (a slow ramp stays slow)
            self._at_limit = 0
            return False
        return True

    def legs_ok(self, lengths: Sequence[float]) -> bool:
        """Whether a searching command keeps every leg inside the search's stroke."""
        lo, hi = self.leg_min, self.leg_max
        return all(lo <= v <= hi for v in lengths)

    def count(self, at_limit: bool) -> None:
        """One searching period without contact: at the limit or not. `exhausted` after `dwell` in a row."""
        self._at_limit = self._at_limit + 1 if at_limit else 0
        if self._at_limit >= self.dwell_periods:
            self.exhausted = True

    def contact(self) -> None:
        """Contact felt: the search is over (armed stays: contact lost without withdrawing searches again)."""
        self._at_limit = 0
        self._touched = True
