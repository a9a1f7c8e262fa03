"""The fuzzy impedance/force law (paper eq 20) along the platform's z axis.

    x = x_r + K_f u_fz z_out + K_int * integral(K_f u_fz z_out) dt

x_r is the reference z (m), z_out the impedance filter output (m, eq 22 applied to the measured
force), u_fz the fuzzy gain in [-1, 1] and K_f the fuzzy output gain (dimensionless). A positive
u_fz (force below its reference) pushes further into the object.

The integrator carries the steady-state offset (at zero force error the fuzzy gain is zero, so the
proportional term vanishes). It runs only while the measured force is above the contact
threshold; below it (no contact, or contact lost) it is reset so the platform returns to pure
position control — the paper's "integrator with threshold/reset". Its contribution is clamped to
+-integral_limit (m of position modification).

Two decisions the paper leaves open:
* The reset is a ramp, not a jump: the integrator's contribution returns to zero at
  `release_speed` (m/s), so losing contact never steps the position command by millimetres.
  (release_speed = inf gives the textbook instantaneous reset.)
* `step(..., hold=True)` freezes the integrator for that period (the control law does this while
  the reference withdraws from the object, so the integrator does not chase a deliberate exit).

`step(..., x_max=...)` caps the output from above (the control law's approach-speed cap and the
force guard's stop-pressing: how far into the object this period may go). While the cap binds
the output is x_max and the integrator is not allowed past what the cap lets through (it never
grows beyond `(x_max - x_ref - p) / K_int`, and the cap never drags it below its previous
value): it cannot wind up behind the cap and release a surge once the cap lets go.
"""

from __future__ import annotations

import math

from rtcontrol.core.config import Section


class ForceLaw:
    """Eq 20 with the contact-threshold integrator. step() allocates nothing."""

    def __init__(
        self, k_f: float, k_int: float, contact_threshold: float, integral_limit: float,
        release_speed: float = float("inf"),
    ) -> None:
        if contact_threshold < 0 or integral_limit < 0 or release_speed <= 0:
            raise ValueError("contact_threshold and integral_limit must be >= 0, release_speed > 0")
        self.k_f, self.k_int = k_f, k_int
        self.release_speed = release_speed
        self.contact_threshold = contact_threshold
        self.integral_limit = integral_limit
        self.integral = 0.0  # integral of K_f u_fz z_out, m s
        self.integrating = False
        self.clamped = False
        self.modification = 0.0  # x - x_r, m

    @classmethod
    def from_section(cls, s: Section) -> ForceLaw:
        """`force_law: {k_f, k_int_per_s, contact_threshold_N, integral_limit_mm, release_speed_mm_per_s?}`."""
        s.reject_unknown({"k_f", "k_int_per_s", "contact_threshold_N", "integral_limit_mm", "release_speed_mm_per_s"})
        release = s.number("release_speed_mm_per_s", gt=0) / 1000.0 if "release_speed_mm_per_s" in s else float("inf")
        return cls(
            k_f=s.number("k_f", ge=0),
            k_int=s.number("k_int_per_s", ge=0),
            contact_threshold=s.number("contact_threshold_N", ge=0),
            integral_limit=s.number("integral_limit_mm", gt=0) / 1000.0,
            release_speed=release,
        )

    def reset(self) -> None:
        self.integral = 0.0
        self.integrating = False
        self.clamped = False
        self.modification = 0.0

    def step(self, x_ref: float, u_fz: float, z_out: float, force: float, dt: float, hold: bool = False,
             x_max: float = math.inf) -> float:
        """One period: returns the modified position x (m), at most x_max. `force`: measured contact force (N)."""
        previous = self.integral
        p = self.k_f * u_fz * z_out
        if force > self.contact_threshold:
            self.integrating = not hold
            acc = self.integral + (0.0 if hold else p * dt)
            lim = self.integral_limit / self.k_int if self.k_int > 0 else 0.0
            if acc > lim:
                acc, self.clamped = lim, True
            elif acc < -lim:
                acc, self.clamped = -lim, True
            else:
                self.clamped = False
            self.integral = acc
        else:
            self.integrating = False
            self.clamped = False
            if self.integral != 0.0:
                if self.k_int > 0 and self.release_speed != float("inf"):
                    step = self.release_speed * dt / self.k_int  # integral units: contribution / k_int
                    acc = self.integral
                    self.integral = 0.0 if -step <= acc <= step else (acc - step if acc > 0 else acc + step)
                else:
                    self.integral = 0.0
        m = p + self.k_int * self.integral
        x = x_ref + m
        if x > x_max:  # capped: the integrator keeps only what the cap lets through (anti-windup)
            if self.k_int > 0 and self.integral > previous:
                self.integral = max(previous, min(self.integral, (x_max - x_ref - p) / self.k_int))
            x = x_max
            m = x - x_ref
        self.modification = m
        return x
