"""Online estimate of the contact stiffness K_e (N/m) from the measured force against the measured z.

In contact f = K_e (z - z_s) with the surface z_s unknown, so the estimator works on increments:
between two anchor samples df = K_e dz. A scalar recursive least squares with forgetting fits K_e
to those pairs:

    g = P dz / (lambda + dz P dz);   K += g (df - K dz);   P = (P - g dz P) / lambda

Why increments between anchors rather than every period: at 1 kHz a period's dz is a few
nanometres at the slow end of the settle and the force noise (~0.02 N before the F/T filter) would
swamp it. A pair is taken once the plate has moved `min_step` from the anchor AND the force changed
by `min_force_step` (the slope is then well above the noise), or once it moved `long_step` (a soft
object, whose force hardly changes over a short step). The estimate is clamped to [k_min, k_max]
and P to p_max, so an unexciting stretch (the plate at rest in steady state: no new pairs) neither
moves the estimate nor winds the covariance up.

Pure computation: no I/O, a few float operations per period.
"""

from __future__ import annotations

from rtcontrol.core.config import Section


class StiffnessEstimate:
    """Scalar RLS on (dz, df) pairs between anchors; `value` is the current K_e estimate (N/m)."""

    def __init__(self, initial: float, k_min: float, k_max: float, forgetting: float = 0.9,
                 min_step: float = 5e-6, min_force_step: float = 0.02, long_step: float = 1e-4,
                 p_initial: float = 1e12, sign_check_after: int = 2) -> None:
        if not 0 < k_min <= initial <= k_max:
            raise ValueError("stiffness bounds need 0 < k_min <= initial <= k_max")
        if not 0 < forgetting <= 1 or min_step <= 0 or long_step < min_step or min_force_step < 0 or p_initial <= 0:
            raise ValueError("forgetting in (0, 1], 0 < min_step <= long_step, min_force_step >= 0, p_initial > 0")
        self.initial, self.k_min, self.k_max = initial, k_min, k_max
        self.forgetting = forgetting
        self.min_step, self.min_force_step, self.long_step = min_step, min_force_step, long_step
        self.p_max = p_initial
        self.sign_check_after = sign_check_after  # pairs before a short opposite-sign pair is rejected
        self.value = initial
        self.p = p_initial
        self.updates = 0
        self._z0 = 0.0
        self._f0 = 0.0
        self._anchored = False

    @classmethod
    def from_section(cls, s: Section) -> StiffnessEstimate:
        """`stiffness_estimate: {initial_N_per_m, min_N_per_m, max_N_per_m, forgetting?, min_step_um?,
        min_force_step_N?, long_step_um?}` (a part of `force_law:`)."""
        s.reject_unknown({"initial_N_per_m", "min_N_per_m", "max_N_per_m", "forgetting", "min_step_um",
                          "min_force_step_N", "long_step_um"})
        k_min = s.number("min_N_per_m", gt=0)
        k_max = s.number("max_N_per_m", gt=0)
        if k_max < k_min:
            raise s.error("max_N_per_m", f"must be >= min_N_per_m ({k_min:g})", k_max)
        initial = s.number("initial_N_per_m", ge=k_min, le=k_max)
        min_step = s.number("min_step_um", 5.0, gt=0) * 1e-6
        long_step = s.number("long_step_um", 100.0, gt=0) * 1e-6
        if long_step < min_step:
            raise s.error("long_step_um", "must be >= min_step_um", long_step * 1e6)
        return cls(initial, k_min, k_max, forgetting=s.number("forgetting", 0.9, gt=0, le=1),
                   min_step=min_step, min_force_step=s.number("min_force_step_N", 0.02, ge=0), long_step=long_step)

    def reset(self) -> None:
        """Back to the prior (contact lost: the next object may be another)."""
        self.value = self.initial
        self.p = self.p_max
        self.updates = 0
        self._anchored = False

    def update(self, z: float, force: float) -> float:
        """One period's measured z (m, positive into the object) and force (N); returns the estimate."""
        if not self._anchored:
            self._z0, self._f0, self._anchored = z, force, True
            return self.value
        dz = z - self._z0
        df = force - self._f0
        adz = abs(dz)
        if adz < self.min_step or (adz < self.long_step and abs(df) < self.min_force_step):
            return self.value
        if df * dz <= 0.0 and adz < self.long_step and self.updates >= self.sign_check_after:
            # a passive object's force rises with penetration: once the estimate has data, a short
            # pair of the other sign is the sensor's noise (x3 noise: ~0.03 N after the F/T filter
            # against 0.025 N per 5 um on 5000 N/m), and fitted it drags the estimate down and the
            # loop gain up (issue 18's robustness grid: estimates wandering to 1/5 of the object's
            # stiffness, bursts of oscillation). The anchor stays; a longer step will decide. The
            # first pairs are taken whatever their sign: from the 20 000 N/m prior a soft object's
            # first short pairs are mostly noise, and pulling the estimate down is what it needs.
            return self.value
        self._z0, self._f0 = z, force
        lam = self.forgetting
        g = self.p * dz / (lam + dz * self.p * dz)
        k = self.value + g * (df - self.value * dz)
        self.value = self.k_min if k < self.k_min else (self.k_max if k > self.k_max else k)
        p = (self.p - g * dz * self.p) / lam
        self.p = self.p_max if p > self.p_max else p
        self.updates += 1
        return self.value
