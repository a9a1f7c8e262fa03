"""Decentralised leg servo (paper eq 21), one PID-like regulator per leg.

    u = K_u [K_p e - K_d ldot] + K_i * integral(K_p e - K_d ldot) dt

Units are those the paper's gains assume: leg error e in mm, leg rate ldot in mm/s, output u in
volts at the amplifier (K_p = 17.993 V/mm, K_d = 0.0256 V s/mm, K_u = 1.0128, K_i = 0.0255 1/s).
The output saturates at +-u_max (the supply voltage). Anti-windup is conditional integration: the
integrator does not move while the output is saturated and the integrand would drive it further
into saturation, so leaving saturation is immediate.

Two more conditions (issue 18, docs/control-law.md "Free space"), both off by default:
* the integrator rests while the leg's reference moves faster than `integrate_below` (m/s): a ramp
  would otherwise charge it with the ramp's lag, a charge that then takes K_u/K_i to discharge after
  the move; resting, it keeps the load it held and integrates once the reference has stopped;
* it rests while |e| <= `deadband` (m): set just over half an encoder count, each leg settles on the
  count nearest its reference instead of hunting between two counts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from rtcontrol.core.config import Section

M_TO_MM = 1000.0


class LegServo:
    """Six eq-21 regulators with shared gains. step() writes into a preallocated list."""

    def __init__(
        self,
        kp: float = 17.993,
        kd: float = 0.0256,
        ku: float = 1.0128,
        ki: float = 0.0255,
        u_max: float = 24.0,
        legs: int = 6,
        integrate_below: float = math.inf,
        deadband: float = 0.0,
    ) -> None:
        if u_max <= 0:
            raise ValueError("u_max must be > 0")
        if not integrate_below > 0:
            raise ValueError("integrate_below must be > 0")
        if not deadband >= 0:
            raise ValueError("deadband must be >= 0")
        self.deadband = deadband  # m of leg error inside which the integrator rests
        self.kp, self.kd, self.ku, self.ki, self.u_max = kp, kd, ku, ki, u_max
        self.integrate_below = integrate_below  # m/s of leg reference speed
        self.integral = [0.0] * legs  # integral of (K_p e - K_d ldot), V s (per unit K_i)
        self.output = [0.0] * legs
        self.saturated = [False] * legs
        self.holding = [False] * legs  # the integrator held this period: the leg reference was moving
        self._previous: list[float] | None = None  # last period's leg references (None: just reset)

    @classmethod
    def from_section(cls, s: Section, u_max: float) -> LegServo:
        """`servo: {kp_V_per_mm, kd_V_s_per_mm, ku, ki_per_s, u_max_V?}` (u_max defaults to the supply)."""
        s.reject_unknown({"kp_V_per_mm", "kd_V_s_per_mm", "ku", "ki_per_s", "u_max_V", "integrate_below_mm_per_s",
                          "integral_deadband_um"})
        return cls(
            kp=s.number("kp_V_per_mm", ge=0),
            kd=s.number("kd_V_s_per_mm", ge=0),
            ku=s.number("ku", ge=0),
            ki=s.number("ki_per_s", ge=0),
            u_max=s.number("u_max_V", u_max, gt=0, le=u_max),
            integrate_below=s.number("integrate_below_mm_per_s", gt=0) / M_TO_MM
            if "integrate_below_mm_per_s" in s else math.inf,
            deadband=s.number("integral_deadband_um", 0.0, ge=0, le=1000) / 1e6,
        )

    def reset(self) -> None:
        for i in range(len(self.integral)):
            self.integral[i] = 0.0
            self.output[i] = 0.0
            self.saturated[i] = False
            self.holding[i] = False
        self._previous = None

    def step(
        self, reference: Sequence[float], lengths: Sequence[float], rates: Sequence[float], dt: float
    ) -> list[float]:
        """One period: references and lengths in m, rates in m/s; returns volts (the same list each call)."""
        kp, kd, ku, ki, umax = self.kp, self.kd, self.ku, self.ki, self.u_max
        integral, out, sat, holding = self.integral, self.output, self.saturated, self.holding
        prev = self._previous
        if prev is None:
            prev = self._previous = [float(r) for r in reference]
        step_max, band = self.integrate_below * dt, self.deadband
        for i in range(len(out)):
            r = reference[i]
            e = r - lengths[i]
            v = kp * e * M_TO_MM - kd * rates[i] * M_TO_MM
            acc = integral[i]
            u = ku * v + ki * acc
            held = holding[i] = abs(r - prev[i]) > step_max or -band <= e <= band
            prev[i] = r
            if u > umax:
                sat[i] = True
                if v < 0.0 and not held:  # integrating pulls the output back out of saturation: allowed
                    acc += v * dt
                u = umax
            elif u < -umax:
                sat[i] = True
                if v > 0.0 and not held:
                    acc += v * dt
                u = -umax
            else:
                sat[i] = False
                if not held:  # a moving reference: the integrator keeps the load it holds
                    acc += v * dt
            integral[i] = acc
            out[i] = u
        return out
