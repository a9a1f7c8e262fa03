"""One control cycle's mathematics (paper Fig 5), with no I/O: the `update` of read-update-write.

    measured legs --FK--> measured pose
    measured force f --Z(s)--> z_out                         (impedance filter, eq 22)
    (f_r - f, df/dt) --fuzzy--> u_fz   (rate-limited)        (Mamdani, the paper's Table)
    x_r, u_fz, z_out --eq 20--> modified reference z         (force law with threshold integrator)
    modified pose --IK--> leg references --eq 21--> volts    (six leg servos)

The force acts along the base z axis: `force` is the contact force the object exerts on the
tool, positive when pressing (the F/T driver delivers it in that sign). The modification is
applied to the z coordinate of the reference pose.

Guarded approach (our decision; the paper leaves the reference's own motion in contact open):
while in contact under force control, the z reference may not advance further into the object
(+z) than where it was when contact began; it may still withdraw (and the guard follows it). The
force law alone then decides how far to press, so a reference that keeps moving into the surface
is not a ramp disturbance the integrator has to chase. While the reference withdraws below the
guard the force law's integrator is held, so the platform follows the reference out of contact
instead of chasing the falling force. Contact lost -> the guard is released.

With no force reference (force control off) the modification is zero and the law is pure
position control; in free space (f = 0) z_out = 0, so it is pure position control even with a
force reference set (the paper's point).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum
from pathlib import Path

from rtcontrol.control.force_law import ForceLaw
from rtcontrol.control.fuzzy import FuzzyController
from rtcontrol.control.impedance import ImpedanceFilter
from rtcontrol.control.servo import LegServo
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.model.platform import ForwardTracker, Platform


class Phase(IntEnum):
    """The paper's three tasks, as recorded per cycle."""

    FREE_SPACE = 0  # no contact: position control
    IMPACT = 1  # in contact, force still far from its reference: impedance control
    FORCE = 2  # in contact, force within the band around its reference: force control


class ControlLaw:
    """Stateful composition of the blocks; `step` is called once per period and allocates little."""

    def __init__(
        self,
        platform: Platform,
        fuzzy: FuzzyController,
        impedance: ImpedanceFilter,
        force_law: ForceLaw,
        servo: LegServo,
        dt: float,
        gain_rate_limit: float = math.inf,
        force_rate_cutoff_hz: float = 0.0,
        force_band: float = 0.5,
    ) -> None:
        self.platform = platform
        self.fuzzy = fuzzy
        self.impedance = impedance
        self.force_law = force_law
        self.servo = servo
        self.dt = dt
        self.gain_step = gain_rate_limit * dt
        # first-order low-pass on the force derivative (exact discretisation of 1/(tau s + 1))
        self._rate_alpha = 1.0 - math.exp(-2.0 * math.pi * force_rate_cutoff_hz * dt) if force_rate_cutoff_hz else 1.0
        self.force_band = force_band
        self.measured_pose = list(platform.home)
        self.fk = ForwardTracker(platform)
        self.command_pose = list(platform.home)
        self.leg_reference = platform.inverse_list(platform.home)
        self.force_rate = 0.0
        self.u_fz = 0.0
        self.z_out = 0.0
        self.phase = Phase.FREE_SPACE
        self._last_force = 0.0
        self.guard_z = math.inf  # z the reference may not exceed while in contact (inf: no contact)

    @classmethod
    def from_yaml(cls, platform: Platform, path: str | Path) -> ControlLaw:
        return cls.from_section(platform, load_yaml(path))

    @classmethod
    def from_section(cls, platform: Platform, s: Section) -> ControlLaw:
        s.reject_unknown({"rate_hz", "impedance", "force_law", "servo", "fuzzy", "limits", "shaping", "timing"})
        rate = s.number("rate_hz", gt=0, le=20000)
        dt = 1.0 / rate
        fl = s.section("force_law")
        law_keys = {"k_f", "k_int_per_s", "contact_threshold_N", "integral_limit_mm", "release_speed_mm_per_s"}
        extra = {"gain_rate_limit_per_s", "force_rate_filter_hz", "force_band_N"}
        law = ForceLaw.from_section(Section({k: v for k, v in fl.data.items() if k in law_keys}, fl.file, fl.prefix))
        fl.reject_unknown(law_keys | extra)
        supply = platform.actuator.supply_V if platform.actuator else 24.0
        return cls(
            platform,
            FuzzyController.from_section(s.section("fuzzy")),
            ImpedanceFilter.from_section(s.section("impedance"), dt),
            law,
            LegServo.from_section(s.section("servo"), supply),
            dt,
            gain_rate_limit=fl.number("gain_rate_limit_per_s", gt=0) if "gain_rate_limit_per_s" in fl else math.inf,
            force_rate_cutoff_hz=fl.number("force_rate_filter_hz", 0.0, ge=0),
            force_band=fl.number("force_band_N", 0.5, gt=0),
        )

    @property
    def force_integral_m(self) -> float:
        """The force law's integral term (m), as recorded every cycle."""
        fl = self.force_law
        return fl.k_int * fl.integral

    def reset(self, measured_pose: Sequence[float]) -> None:
        """Re-seed every state from the measured pose: the next command starts where the platform is."""
        self.impedance.reset()
        self.force_law.reset()
        self.servo.reset()
        self.measured_pose = [float(v) for v in measured_pose]
        self.fk.reset(self.measured_pose)
        self.command_pose = list(self.measured_pose)
        self.leg_reference = self.platform.inverse_list(self.measured_pose)
        self.force_rate = 0.0
        self.u_fz = 0.0
        self.z_out = 0.0
        self._last_force = 0.0
        self.phase = Phase.FREE_SPACE
        self.guard_z = math.inf

    def estimate_pose(self, lengths: Sequence[float]) -> list[float]:
        """FK of the measured legs, warm-started from the last estimate (raises KinematicsError)."""
        self.measured_pose = self.fk.update(lengths)
        return self.measured_pose

    def step(
        self,
        reference_pose: Sequence[float],
        force_reference: float | None,
        lengths: Sequence[float],
        rates: Sequence[float],
        force: float,
    ) -> list[float]:
        """One cycle: returns the six amplifier voltages (the servo's list, reused every call).

        `estimate_pose` must have been called for this cycle's lengths first (the supervisor
        checks the pose before the law runs).
        """
        dt = self.dt
        raw_rate = (force - self._last_force) / dt
        self._last_force = force
        self.force_rate += self._rate_alpha * (raw_rate - self.force_rate)
        self.z_out = self.impedance.step(force)
        cmd = self.command_pose
        for k in range(6):
            cmd[k] = reference_pose[k]
        if force_reference is None:
            target = 0.0
            self.force_law.reset()
        else:
            target = self.fuzzy.evaluate(force_reference - force, self.force_rate)
            step = self.gain_step
            target = min(self.u_fz + step, max(self.u_fz - step, target))
            z_ref = reference_pose[2]
            withdrawing = False
            if force > self.force_law.contact_threshold:
                if z_ref < self.guard_z:
                    withdrawing = self.guard_z != math.inf  # the reference moves out of the object
                    self.guard_z = z_ref
                z_ref = self.guard_z
            else:
                self.guard_z = math.inf
            cmd[2] = self.force_law.step(z_ref, target, self.z_out, force, dt, hold=withdrawing)
        self.u_fz = target
        if force <= self.force_law.contact_threshold:
            self.phase = Phase.FREE_SPACE
        elif force_reference is not None and abs(force_reference - force) <= self.force_band:
            self.phase = Phase.FORCE
        else:
            self.phase = Phase.IMPACT
        self.leg_reference = self.platform.inverse_list(cmd)
        return self.servo.step(self.leg_reference, lengths, rates, dt)
