"""The stiffness-scheduled force law (controller.yaml `force_law.kind: scheduled`), beside the paper's eq 20.

In contact the position correction `offset` (m, added to the reference z frozen at contact, as eq
20's threshold integrator adds its term) integrates the force error divided by the estimated
contact stiffness:

    d offset / dt = clip(bandwidth * (f_r - f - lead * df/dt) / K_e_hat, -withdraw_speed, v_allowed)

With f = K_e (z - z_s) and the plate following its command, df/dt = K_e d offset/dt, so the force
obeys df/dt = bandwidth (K_e / K_e_hat) (f_r - f): a first-order loop whose bandwidth is the same
for every force reference and, once K_e_hat ~ K_e (StiffnessEstimate, RLS on force against
penetration), for every object. The paper's law moves at a rate ~ u_fz(e, df/dt) x z_out(f), which is
proportional to the force itself and to the object's stiffness (the loop gain grows ~ f_r x K_e):
that is why one gain set fails at the envelope's corners (issue 18, docs/control-law.md).

`lead` (s) predicts the force over the plate's reaction: at an impact df/dt ~ K_e v, so the law
withdraws as soon as the force is heading past its reference, not once it is past it (the plate
keeps moving for ~10 ms after its command stops). v_allowed is the braking bound: stopping from a
speed v raises the force by ~ K_e v T (T the reaction time), so within the overshoot budget b above
the reference v <= (f_r + b - f) / (K_e_hat T), clipped to [min_speed, approach speed].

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
from collections.abc import Callable

from rtcontrol.control.settled_gain import SettledGain
from rtcontrol.control.stiffness_estimate import StiffnessEstimate

SpeedBound = Callable[[float, float, float | None], float]  # (f_r N, force N, K_e_hat N/m or None) -> m/s


class ScheduledForceLaw:
    """Force-error integrator scheduled by the stiffness estimate; `offset` is the correction (m)."""

    def __init__(self, bandwidth: float, estimate: StiffnessEstimate, contact_threshold: float,
                 offset_limit: float, release_speed: float, withdraw_speed: float, lead: float = 0.0,
                 lead_stiffness: float = 1.0, lead_deadband: float = 0.0, settled: SettledGain | None = None) -> None:
        if bandwidth <= 0 or contact_threshold < 0 or offset_limit <= 0 or release_speed <= 0 or withdraw_speed <= 0:
            raise ValueError("bandwidth, offset_limit, release_speed, withdraw_speed > 0; contact_threshold >= 0")
        if lead < 0 or lead_stiffness <= 0 or lead_deadband < 0:
            raise ValueError("lead >= 0, lead_stiffness > 0, lead_deadband >= 0")
        self.lead_deadband = lead_deadband
        self.settled = settled  # None: the full bandwidth throughout (settled_gain.py)
        self.lead_stiffness = lead_stiffness
        self.bandwidth = bandwidth
        self.lead = lead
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
        if self.settled is not None:
            self.settled.reset()

    def step(self, x_ref: float, force_reference: float, force: float, force_rate: float, z_measured: float,
             dt: float, speed: SpeedBound, *, x_start: float = math.nan, hold: bool = False) -> float:
        """One period: the commanded z (m). `speed(f_r, force, K_e_hat)`: how fast it may press into the
        object (m/s). `x_start`: where the command was last period (the first contact period re-bases
        the offset on it, so taking over from the approach is bumpless)."""
        # hysteresis: contact begins above the threshold and ends at half of it, so the sensor noise
        # around the threshold does not reset the estimate and re-base the offset every few periods
        if force > self.contact_threshold or (self.in_contact and force > 0.5 * self.contact_threshold):
            if not self.in_contact:
                self.in_contact = True
                if math.isfinite(x_start):  # continue from the command, not from a reference far ahead of it
                    self.offset = max(-self.offset_limit, min(self.offset_limit, x_start - x_ref))
            k_hat = self.estimate.update(z_measured, force)
            if hold and self.settled is not None:
                self.settled.reset()
            if not hold:
                # the plate's overtravel after its command stops matters on a stiff object (its force
                # rises K_e x overtravel), hardly on a soft one: the lead grows with the estimate up to
                # lead_stiffness, where it reaches `lead`
                lead = self.lead * min(1.0, k_hat / self.lead_stiffness)
                # the lead acts on the force rate beyond a deadband: impacts (K_e x approach speed, >= 50 N/s)
                # pass, the sensor noise's rate (~13 N/s rms at 3x noise) and small ringing do not, so at rest
                # the lead's proportional gain around the leg resonance is off (robustness, docs)
                db = self.lead_deadband
                r = force_rate - db if force_rate > db else (force_rate + db if force_rate < -db else 0.0)
                bw = self.bandwidth
                if self.settled is not None:  # held at its reference: slower, so the noise moves it less
                    bw *= self.settled.update(force_reference, force, dt)
                rate = bw * (force_reference - force - lead * r) / k_hat
                # until the estimate has data the braking bound assumes the stiffest object (speed's None)
                v_max = speed(force_reference, force, k_hat if self.estimate.updates >= 2 else None)
                if rate > v_max:
                    rate = v_max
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
                if self.settled is not None:
                    self.settled.reset()
            self.clamped = False
            step = self.release_speed * dt
            o = self.offset
            self.offset = 0.0 if -step <= o <= step else (o - step if o > 0 else o + step)
        return x_ref + self.offset
