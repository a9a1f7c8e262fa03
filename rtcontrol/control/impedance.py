"""The impedance filter (paper eq 15-18, 22): Z(s) = 1 / (M s^2 + B s + K).

Its input is the measured contact force f (N) and its output z_out (m) is the displacement the
virtual mass-spring-damper would take under that force. The paper's filter is M = 1 kg,
xi = 0.9, wn = 500 rad/s, i.e. Z(s) = 1 / (s^2 + 900 s + 250000): a DC gain of 4 um/N, settled in
about 0.015 s.

Discretisation: exact zero-order hold at the control period (the force sample is held over the
period, which is what the loop does), computed once at construction. ZOH keeps the DC gain and the
poles exactly (z = exp(s T)); at 1 kHz against poles at |s| = 500 rad/s Tustin would differ by
only a fraction of a percent, but ZOH needs no pre-warp choice.
"""

from __future__ import annotations

import math

import numpy as np

from rtcontrol.control.discretize import zoh
from rtcontrol.core.config import Section


class ImpedanceFilter:
    """Second-order filter f -> z_out, one step per control period, allocation-free."""

    def __init__(self, mass: float, damping: float, stiffness: float, dt: float) -> None:
        if mass <= 0 or stiffness <= 0 or damping < 0 or dt <= 0:
            raise ValueError("impedance filter needs mass > 0, stiffness > 0, damping >= 0, dt > 0")
        self.mass, self.damping, self.stiffness, self.dt = mass, damping, stiffness, dt
        # States x = [z, z_dot]; M z'' + B z' + K z = f.
        a = np.array([[0.0, 1.0], [-stiffness / mass, -damping / mass]])
        b = np.array([[0.0], [1.0 / mass]])
        phi, gamma = zoh(a, b, dt)
        self._p00, self._p01, self._p10, self._p11 = (float(v) for v in phi.ravel())
        self._g0, self._g1 = float(gamma[0, 0]), float(gamma[1, 0])
        self.z = 0.0
        self.z_dot = 0.0

    @property
    def natural_frequency(self) -> float:
        return math.sqrt(self.stiffness / self.mass)  # eq 17

    @property
    def damping_ratio(self) -> float:
        return self.damping / (2.0 * self.mass * self.natural_frequency)  # eq 18

    @classmethod
    def from_section(cls, s: Section, dt: float) -> ImpedanceFilter:
        """`impedance: {mass_kg, damping_ratio, natural_frequency_rad_per_s}` (eq 17-18)."""
        s.reject_unknown({"mass_kg", "damping_ratio", "natural_frequency_rad_per_s"})
        mass = s.number("mass_kg", 1.0, gt=0)
        xi = s.number("damping_ratio", gt=0)
        wn = s.number("natural_frequency_rad_per_s", gt=0)
        return cls(mass, 2.0 * xi * mass * wn, mass * wn * wn, dt)

    def reset(self) -> None:
        self.z = 0.0
        self.z_dot = 0.0

    def step(self, force: float) -> float:
        """Advance one period with the force held; returns z_out (m) at the end of that period.

        Returning the end-of-period state (rather than the start, as a textbook difference
        equation would) saves one period of loop delay: the position command computed now acts
        over that same coming period.
        """
        z, zd = self.z, self.z_dot
        self.z = self._p00 * z + self._p01 * zd + self._g0 * force
        self.z_dot = self._p10 * z + self._p11 * zd + self._g1 * force
        return self.z


def stability_margin(damping_ratio: float, environment_stiffness: float, filter_stiffness: float) -> float:
    """Eq 19: xi - 0.5 (sqrt(1 + 2k) - 1) with k = K_e / K. Stable (per the paper) when >= 0."""
    k = environment_stiffness / filter_stiffness
    return damping_ratio - 0.5 * (math.sqrt(1.0 + 2.0 * k) - 1.0)
