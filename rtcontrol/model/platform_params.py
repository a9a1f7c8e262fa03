"""Typed, validated parameters of config/platform.yaml (everything except the kinematics)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rtcontrol.core.config import Section

LEG_LENGTH_MAX_M = 10.0  # a sanity bound: a typo in units (mm for m) is refused
LEG_VELOCITY_MAX_M_PER_S = 2.0


@dataclass(frozen=True)
class Geometry:
    r_t: float
    r_b: float
    theta_t: float  # rad
    theta_b: float  # rad
    home_height: float
    tool_point: tuple[float, float, float]

    @classmethod
    def from_section(cls, s: Section) -> Geometry:
        s.reject_unknown({"r_t_m", "r_b_m", "theta_t_deg", "theta_b_deg", "home_height_m", "tool_point_m"})
        return cls(
            r_t=s.number("r_t_m", gt=0),
            r_b=s.number("r_b_m", gt=0),
            theta_t=math.radians(s.number("theta_t_deg", ge=0, lt=120)),
            theta_b=math.radians(s.number("theta_b_deg", ge=0, lt=120)),
            home_height=s.number("home_height_m", gt=0),
            tool_point=s.vector("tool_point_m", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
        )


@dataclass(frozen=True)
class LegLimits:
    length_min: float
    length_max: float
    soft_margin: float
    velocity_max: float

    @classmethod
    def from_section(cls, s: Section) -> LegLimits:
        s.reject_unknown({"length_min_m", "length_max_m", "soft_margin_m", "velocity_max_m_per_s"})
        lo = s.number("length_min_m", gt=0, le=LEG_LENGTH_MAX_M)
        hi = s.number("length_max_m", gt=lo, le=LEG_LENGTH_MAX_M)
        margin = s.number("soft_margin_m", 0.0, ge=0)
        if 2 * margin >= hi - lo:
            raise s.error("soft_margin_m", "leaves no stroke between the soft limits", margin)
        # the supervisor's leg speed limit: a value no leg can reach switches LEG_VELOCITY off
        # (validate.check_platform also bounds it by the actuator's no-load speed)
        return cls(lo, hi, margin, s.number("velocity_max_m_per_s", gt=0, le=LEG_VELOCITY_MAX_M_PER_S))


@dataclass(frozen=True)
class MovingMass:
    mass: float
    inertia: tuple[float, float, float]
    com: tuple[float, float, float]
    gravity: float

    @classmethod
    def from_section(cls, s: Section) -> MovingMass:
        s.reject_unknown({"mass_kg", "inertia_kg_m2", "com_m", "gravity_m_per_s2"})
        inertia = s.vector("inertia_kg_m2", 3)
        for i, v in enumerate(inertia):
            if v <= 0:
                raise s.error(f"inertia_kg_m2[{i}]", "must be > 0", v)
        return cls(
            mass=s.number("mass_kg", gt=0),
            inertia=inertia,  # type: ignore[arg-type]
            com=s.vector("com_m", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
            gravity=s.number("gravity_m_per_s2", 9.81, ge=0),
        )


@dataclass(frozen=True)
class Motor:
    R: float
    L: float
    Kt: float
    Kb: float
    J: float
    B: float

    @classmethod
    def from_section(cls, s: Section) -> Motor:
        s.reject_unknown({"R_ohm", "L_H", "Kt_Nm_per_A", "Kb_V_s_per_rad", "J_kg_m2", "B_Nm_s_per_rad"})
        return cls(
            R=s.number("R_ohm", gt=0),
            L=s.number("L_H", gt=0),
            Kt=s.number("Kt_Nm_per_A", gt=0),
            Kb=s.number("Kb_V_s_per_rad", gt=0),
            J=s.number("J_kg_m2", gt=0),
            B=s.number("B_Nm_s_per_rad", ge=0),
        )


@dataclass(frozen=True)
class Actuator:
    motor: Motor
    pitch: float  # m of leg travel per motor revolution
    screw_efficiency: float
    counts_per_rev: int
    supply_V: float
    current_limit_A: float
    leg_moving_mass: float

    @property
    def metres_per_count(self) -> float:
        return self.pitch / self.counts_per_rev

    @classmethod
    def from_section(cls, s: Section) -> Actuator:
        s.reject_unknown({
            "motor", "ball_screw_pitch_m", "screw_efficiency", "encoder_counts_per_rev",
            "supply_V", "current_limit_A", "leg_moving_mass_kg",
        })  # fmt: skip
        return cls(
            motor=Motor.from_section(s.section("motor")),
            pitch=s.number("ball_screw_pitch_m", gt=0),
            screw_efficiency=s.number("screw_efficiency", 1.0, gt=0, le=1),
            counts_per_rev=s.integer("encoder_counts_per_rev", ge=1),
            supply_V=s.number("supply_V", gt=0),
            current_limit_A=s.number("current_limit_A", gt=0),
            leg_moving_mass=s.number("leg_moving_mass_kg", 0.0, ge=0),
        )


@dataclass(frozen=True)
class FtMount:
    offset: tuple[float, float, float]
    rpy: tuple[float, float, float]  # rad
    range_N: tuple[float, float, float]
    range_Nm: tuple[float, float, float]
    tool_mass: float
    tool_com: tuple[float, float, float]

    @classmethod
    def from_section(cls, s: Section) -> FtMount:
        s.reject_unknown({"mount_offset_m", "mount_rpy_deg", "range_N", "range_Nm", "tool_mass_kg", "tool_com_m"})
        rpy = s.vector("mount_rpy_deg", 3, [0.0, 0.0, 0.0])
        for key in ("range_N", "range_Nm"):  # the supervisor's force ceiling and the saturation check use them
            for i, v in enumerate(s.vector(key, 3)):
                if v <= 0:
                    raise s.error(f"{key}[{i}]", "must be > 0", v)
        return cls(
            offset=s.vector("mount_offset_m", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
            rpy=tuple(math.radians(v) for v in rpy),  # type: ignore[arg-type]
            range_N=s.vector("range_N", 3),  # type: ignore[arg-type]
            range_Nm=s.vector("range_Nm", 3),  # type: ignore[arg-type]
            tool_mass=s.number("tool_mass_kg", 0.0, ge=0),
            tool_com=s.vector("tool_com_m", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
        )
