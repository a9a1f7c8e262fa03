"""An experiment's `environment.plant:`: the simulated plant's deviations from platform.yaml, as scale factors.

Simulator-only, like the objects: the controller keeps reading platform.yaml's nominal values, so a run
with `plant: {mass_scale: 1.3}` is the shipped controller on a plate 30 % heavier than it believes (the
robustness grid of issue 18). Keys, each a factor on the nominal value (1 = nominal):

* mass_scale: the moving plate's mass and inertia and each leg's moving mass;
* motor_constant_scale: the motors' torque and back-EMF constants together (equal in SI);
* friction_scale: the motors' viscous friction and the ball screws' loss (1 - efficiency);
* ft_noise_scale: the simulated F/T sensor's noise (force and torque).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from rtcontrol.core.config import Section
from rtcontrol.model.platform import Platform

KEYS = ("mass_scale", "motor_constant_scale", "friction_scale", "ft_noise_scale")
# a deviation, not another machine: past these the "same platform" no longer describes it
SCALE_RANGE = (0.25, 4.0)
NOISE_SCALE_MAX = 20.0


@dataclass(frozen=True)
class PlantOverrides:
    mass_scale: float = 1.0
    motor_constant_scale: float = 1.0
    friction_scale: float = 1.0
    ft_noise_scale: float = 1.0

    @classmethod
    def from_section(cls, s: Section) -> PlantOverrides:
        """`environment.plant` (every key optional); a number out of range names the file and key."""
        s.reject_unknown(set(KEYS))
        lo, hi = SCALE_RANGE
        return cls(
            mass_scale=s.number("mass_scale", 1.0, ge=lo, le=hi),
            motor_constant_scale=s.number("motor_constant_scale", 1.0, ge=lo, le=hi),
            friction_scale=s.number("friction_scale", 1.0, ge=0.0, le=hi),
            ft_noise_scale=s.number("ft_noise_scale", 1.0, ge=0.0, le=NOISE_SCALE_MAX),
        )

    def platform(self, p: Platform) -> Platform:
        """A copy of `p` whose physical parameters carry the deviations (its geometry unchanged)."""
        mm, act = p.moving_mass, p.actuator
        if mm is not None:
            mm = dataclasses.replace(mm, mass=mm.mass * self.mass_scale,
                                     inertia=tuple(v * self.mass_scale for v in mm.inertia))
        if act is not None:
            motor = dataclasses.replace(act.motor, Kt=act.motor.Kt * self.motor_constant_scale,
                                        Kb=act.motor.Kb * self.motor_constant_scale,
                                        B=act.motor.B * self.friction_scale)
            loss = min(0.99, (1.0 - act.screw_efficiency) * self.friction_scale)  # efficiency stays > 0
            act = dataclasses.replace(act, motor=motor, screw_efficiency=1.0 - loss,
                                      leg_moving_mass=act.leg_moving_mass * self.mass_scale)
        return Platform(p.geometry, p.legs, mm, act, p.ft_sensor, fk_tolerance=p.fk_tolerance,
                        fk_max_iterations=p.fk_max_iterations)


def parse_plant(s: Section, key: str = "plant") -> PlantOverrides:
    """The overrides under `key` of an `environment:` section (nominal when absent)."""
    return PlantOverrides.from_section(s.section(key)) if key in s else PlantOverrides()
