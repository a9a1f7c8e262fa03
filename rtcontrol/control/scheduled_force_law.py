"""The stiffness-scheduled force law (controller.yaml `force_law.kind: scheduled`), beside the paper's eq 20.

In contact the position correction `offset` (m, added to the reference z frozen at contact, as eq
20's threshold integrator adds its term) integrates the force error divided by the estimated
contact stiffness:

    d offset / dt = clip(bandwidth * (f_r - f) / K_e_hat, -withdraw_speed, approach_speed)

With f = K_e (z - z_s) and the plate following its command, df/dt = K_e d offset/dt, so the force
obeys df/dt = bandwidth (K_e / K_e_hat) (f_r - f): a first-order loop whose bandwidth is the same
for every force reference and, once K_e_hat ~ K_e (StiffnessEstimate, RLS on force against
penetration), for every object. The paper's law moves at a rate ~ u_fz(e, df/dt) x z_out(f), which is
proportional to the force itself and to the object's stiffness (the loop gain grows ~ f_r x K_e):
that is why one gain set fails at the envelope's corners (issue 18, docs/control-law.md).

The slew clip is the law's own approach speed (far from the reference it presses at exactly that
speed, never faster, so the legs follow it and the impact stays bounded) and a withdraw speed.
The offset is clamped to +-offset_limit (m), which the control law derives from the workspace.

Contact lost (force at or below the contact threshold) -> no integration; the offset ramps to zero
at release_speed (as the paper law's integrator reset ramps), so the platform returns to position
control without a step. `hold=True` freezes it (the reference withdrawing from the object).

Pure computation; step() allocates nothing.
"""

from __future__ import annotations

import math

from rtcontrol.control.stiffness_estimate import StiffnessEstimate


class ScheduledForceLaw:
    """Force-error integrator scheduled by the stiffness estimate; `offset` is the correction (m)."""

    def __init__(self, bandwidth: float, estimate: StiffnessEstimate, contact_threshold: float,
                 offset_limit: float, release_speed: float, withdraw_speed: float) -> None:
        if bandwidth <= 0 or contact_threshold < 0 or offset_limit <= 0 or release_speed <= 0 or withdraw_speed <= 0:
            raise ValueError("bandwidth, offset_limit, release_speed, withdraw_speed > 0; contact_threshold >= 0")
        self.bandwidth = bandwidth
        self.estimate = estimate
        self.contact_threshold = contact_threshold
        self.offset_limit = offset_limit
        self.release_speed = release_speed
        self.withdraw_speed = withdraw_speed
        self.offset = 0.0
        self.in_contact = False
        self.clamped = False

    def reset(self) -> None:
        self.offset = 0.0
        self.in_contact = False
        self.clamped = False
        self.estimate.reset()

    def step(self, x_ref: float, force_reference: float, force: float, z_measured: float, dt: float,
             approach_speed: float, *, x_start: float = math.nan, hold: bool = False) -> float:
        """One period: the commanded z (m). `x_start`: where the command was last period (the first
        contact period re-bases the offset on it, so taking over from the approach is bumpless)."""
        if force > self.contact_threshold:
            if not self.in_contact:
                self.in_contact = True
                if math.isfinite(x_start):  # continue from the command, not from a reference far ahead of it
                    self.offset = max(-self.offset_limit, min(self.offset_limit, x_start - x_ref))
            k_hat = self.estimate.update(z_measured, force)
            if not hold:
                rate = self.bandwidth * (force_reference - force) / k_hat
                if rate > approach_speed:
                    rate = approach_speed
                elif rate < -self.withdraw_speed:
                    rate = -self.withdraw_speed
                acc = self.offset + rate * dt
                lim = self.offset_limit
                self.clamped = not -lim <= acc <= lim
                self.offset = lim if acc > lim else (-lim if acc < -lim else acc)
        else:
            if self.in_contact:
                self.in_contact = False
                self.estimate.reset()
            self.clamped = False
            step = self.release_speed * dt
            o = self.offset
            self.offset = 0.0 if -step <= o <= step else (o - step if o > 0 else o + step)
        return x_ref + self.offset
