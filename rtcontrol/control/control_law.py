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

Approach-speed cap (ours): under force control the commanded z (reference + the force law's
correction) may advance into the object (+z) by at most `approach_speed` (controller.yaml
force_law.approach_speed_mm_per_s, the documented 40 mm/s approach); withdrawing is not capped.
The force law's integrator alone would otherwise drive into a stiff object at 80-140 mm/s,
bypassing the reference shaping, and the impact overshoot is about K_e x speed x reaction time.

Force guard (rtcontrol.control.force_guard): the commanded z's advance into the object is scaled
down by the headroom left to the soft limit (the run's force limit, `limit_force`, minus a margin)
over the force rise the guard predicts, down to no advance at all at the soft limit, in force and
position control alike; the same fraction bounds the command's lead over the measured z.

With no force reference (force control off) the modification is zero and the law is pure
position control; in free space (f = 0) z_out = 0, so it is pure position control even with a
force reference set (the paper's point).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum
from pathlib import Path

from rtcontrol.control.force_guard import ForceGuard
from rtcontrol.control.force_law import ForceLaw
from rtcontrol.control.fuzzy import FuzzyController
from rtcontrol.control.impedance import ImpedanceFilter
from rtcontrol.control.scheduled_force_law import ScheduledForceLaw
from rtcontrol.control.search_move import SearchMove
from rtcontrol.control.servo import LegServo
from rtcontrol.control.settled_gain import SettledGain
from rtcontrol.control.stiffness_estimate import StiffnessEstimate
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
        approach_speed: float = math.inf,
        guard: ForceGuard | None = None,
        scheduled: ScheduledForceLaw | None = None,
        approach: ApproachSpeed | None = None,
        z_bounds: tuple[float, float] = (-math.inf, math.inf),
        search: SearchMove | None = None,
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
        self.approach_step = approach_speed * dt  # m per period into the object, under force control
        self.guard = guard if guard is not None else ForceGuard(dt)
        self.pressing_stopped = False  # the guard held the command back this cycle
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
        # force_law.kind: scheduled -> this law replaces eq 20 in contact (None: the paper's law)
        self.scheduled = scheduled
        self.approach = approach
        self.z_bounds = z_bounds  # absolute z the commanded pose stays inside (the workspace)
        self.search = search  # kind scheduled: advance until contact when the reference does not reach it
        self.searching = False  # the search move set this period's z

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
        extra = {"gain_rate_limit_per_s", "force_rate_filter_hz", "force_band_N", "approach_speed_mm_per_s",
                 "force_guard", "kind", "scheduled"}
        law = ForceLaw.from_section(Section({k: v for k, v in fl.data.items() if k in law_keys}, fl.file, fl.prefix))
        fl.reject_unknown(law_keys | extra)
        supply = platform.actuator.supply_V if platform.actuator else 24.0
        approach_speed = fl.number("approach_speed_mm_per_s", 40.0, gt=0, le=1000) / 1000.0
        home_z = float(platform.home[2])
        z_lo, z_hi = -math.inf, math.inf
        if "limits" in s and "workspace" in s.section("limits"):
            ws = s.section("limits").section("workspace")
            if "z_mm" in ws:
                lo_mm, hi_mm = ws.vector("z_mm", 2)
                z_lo, z_hi = home_z + lo_mm / 1000.0, home_z + hi_mm / 1000.0
        scheduled, approach, search = None, None, None
        if fl.string("kind", "paper", choices=("paper", "scheduled")) == "scheduled":
            scheduled, approach = _scheduled_from_section(fl, law, approach_speed, (z_lo, z_hi))
            search = _search_from_section(fl.section("scheduled"), platform, z_hi, dt)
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
            approach_speed=approach_speed,
            guard=ForceGuard.from_section(fl.section("force_guard", {}), dt),
            scheduled=scheduled,
            approach=approach,
            z_bounds=(z_lo, z_hi),
            search=search,
        )

    @property
    def predicted_force(self) -> float:
        """The force a stop decided in the last step would end at (N, ForceGuard.predict)."""
        return self.guard.predict(self._last_force, self.force_rate)

    @property
    def no_contact_found(self) -> bool:
        """The search move reached its limit (workspace z edge or leg stroke) and felt no contact."""
        return self.search is not None and self.search.exhausted

    @property
    def search_limit(self) -> float:
        """The absolute z (m) the search move stops at (inf without one)."""
        return self.search.z_limit if self.search is not None else math.inf

    def allow_search(self, allowed: bool) -> None:
        """Whether the search move may run in the next experiment (off where the operator drives the pose)."""
        if self.search is not None:
            self.search.enabled = allowed

    def limit_force(self, max_force: float) -> None:
        """The run's hard contact-force limit (N); the guard stops pressing a margin below it."""
        self.guard.max_force = max_force

    @property
    def force_integral_m(self) -> float:
        """The force law's integral term (m), as recorded every cycle."""
        if self.scheduled is not None:
            return self.scheduled.offset
        fl = self.force_law
        return fl.k_int * fl.integral

    def reset(self, measured_pose: Sequence[float]) -> None:
        """Re-seed every state from the measured pose: the next command starts where the platform is."""
        self.impedance.reset()
        self.force_law.reset()
        if self.scheduled is not None:
            self.scheduled.reset()
        if self.search is not None:
            self.search.reset()
        self.searching = False
        self.servo.reset()
        self.measured_pose = [float(v) for v in measured_pose]
        self.fk.reset(self.measured_pose)
        self.command_pose = list(self.measured_pose)
        self.leg_reference = self.platform.inverse_list(self.measured_pose)
        self.force_rate = 0.0
        self.u_fz = 0.0
        self.z_out = 0.0
        self._last_force = 0.0
        self._rate_seeded = False  # the first step after a reset has no previous force to difference
        self.phase = Phase.FREE_SPACE
        self.guard_z = math.inf

    def _guarded_z(self, press: float, previous_z: float, z_max: float) -> float:
        """The guard's bound on the commanded z: `press` of the advance from the previous command to the
        allowed z_max, and `press` of the lead over the measured z. At press = 0 the command neither
        advances nor stays ahead of the plate: a plate lagging its command under load is otherwise
        still pushed by the lead (and catches up faster than the cap), while a command that only
        followed the plate could creep with it."""
        z = previous_z + press * (z_max - previous_z) if z_max > previous_z else z_max
        z_meas = self.measured_pose[2]
        if z > z_meas:
            z = min(z, z_meas + press * (z_max - z_meas))
        return z

    def _contact_guard(self, z_ref: float, force: float, in_contact: bool | None = None) -> tuple[float, bool]:
        """The guarded approach: in contact the reference z may not advance past where it was at contact.
        Returns the guarded z and whether the reference is withdrawing (the integrator is then held).
        `in_contact`: the law's own contact state (default: the force above the contact threshold)."""
        withdrawing = False
        if in_contact if in_contact is not None else force > self.force_law.contact_threshold:
            if z_ref < self.guard_z:
                withdrawing = self.guard_z != math.inf  # the reference moves out of the object
                self.guard_z = z_ref
            z_ref = self.guard_z
        else:
            self.guard_z = math.inf
        return z_ref, withdrawing

    def _scheduled_z(self, law: ScheduledForceLaw, z_ref: float, force_reference: float, force: float,
                     press: float, previous_z: float) -> float:
        """force_law.kind scheduled: the commanded z (approach speed from the force reference, the
        stiffness-scheduled integrator in contact, the force guard, the workspace)."""
        assert self.approach is not None
        speed = self.approach.speed(force_reference)
        thr = law.contact_threshold
        reference_z = z_ref
        z_ref, withdrawing = self._contact_guard(z_ref, force, force > thr or (law.in_contact and force > 0.5 * thr))
        x = law.step(z_ref, force_reference, force, self.force_rate, self.measured_pose[2], self.dt,
                     self.approach.in_contact, x_start=previous_z, hold=withdrawing)
        search = self.search
        searching = search is not None and search.update(reference_z, force_reference > thr) and not law.in_contact
        if searching:  # no contact felt: keep advancing past the reference, at the approach speed below
            assert search is not None
            x = max(x, search.z_limit)
        elif search is not None and law.in_contact:
            search.contact()
        self.searching = searching
        # before contact the approach speed; in contact the law bounds its own rate (the braking bound)
        z_max = previous_z + (self.approach.max_speed if law.in_contact else speed) * self.dt
        if (law.in_contact or searching) and True in self.servo.saturated and previous_z > self.measured_pose[2]:
            # a leg's servo was at its supply voltage last period: the legs already move as fast as
            # they can, so the correction may not press further ahead of the plate (conditional
            # integration, as the servo's own anti-windup; a slow, heavily damped plant otherwise
            # lets the lead grow at the law's rate until TRACKING_ERROR)
            z_max = min(z_max, previous_z)
        if press < 1.0:
            z_max = self._guarded_z(press, previous_z, z_max)
        lo, hi = self.z_bounds
        z_max = min(z_max, hi)
        if x > z_max:  # capped: the offset keeps only what the cap lets through (no wind-up behind it)
            x = z_max
            if law.in_contact:
                law.offset = x - z_ref
        if searching:
            # the offset carries the search (ramped out at the release speed once it is disarmed)
            law.offset = x - z_ref
        return max(x, lo)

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
        previous_z = self.command_pose[2]
        # re-armed in contact, a rate from the reset's 0 N would read as a 5000 N/s impact (and trip the guard)
        raw_rate = (force - self._last_force) / dt if self._rate_seeded else 0.0
        self._rate_seeded = True
        self._last_force = force
        self.force_rate += self._rate_alpha * (raw_rate - self.force_rate)
        self.z_out = self.impedance.step(force)
        cmd = self.command_pose
        for k in range(6):
            cmd[k] = reference_pose[k]
        press = self.guard.press_fraction(force, self.force_rate)
        self.pressing_stopped = press == 0.0
        if force_reference is None:
            target = 0.0
            self.force_law.reset()
            if self.scheduled is not None:
                self.scheduled.reset()
            if self.search is not None:
                self.search.reset()
                self.searching = False
            if press < 1.0:  # position control: the reference is shaped, only the guard applies
                cmd[2] = min(cmd[2], self._guarded_z(press, previous_z, cmd[2]))
        elif self.scheduled is not None:
            target = 0.0
            cmd[2] = self._scheduled_z(self.scheduled, reference_pose[2], force_reference, force, press, previous_z)
        else:
            target = self.fuzzy.evaluate(force_reference - force, self.force_rate)
            step = self.gain_step
            target = min(self.u_fz + step, max(self.u_fz - step, target))
            z_ref, withdrawing = self._contact_guard(reference_pose[2], force)
            z_max = previous_z + self.approach_step
            if press < 1.0:
                z_max = self._guarded_z(press, previous_z, z_max)
            cmd[2] = self.force_law.step(z_ref, target, self.z_out, force, dt, hold=withdrawing, x_max=z_max)
        self.u_fz = target
        if force <= self.force_law.contact_threshold:
            self.phase = Phase.FREE_SPACE
        elif force_reference is not None and abs(force_reference - force) <= self.force_band:
            self.phase = Phase.FORCE
        else:
            self.phase = Phase.IMPACT
        self.leg_reference = self.platform.inverse_list(cmd)
        if self.searching:
            self._search_stroke(cmd, previous_z)
        return self.servo.step(self.leg_reference, lengths, rates, dt)

    def _search_stroke(self, cmd: list[float], previous_z: float) -> None:
        """A searching command past the search's leg stroke (or its z limit) does not advance; at the
        limit the search counts towards `exhausted` (no contact inside the workspace)."""
        search = self.search
        assert search is not None and self.scheduled is not None
        at_limit = cmd[2] >= search.z_limit - 1e-9
        if not search.legs_ok(self.leg_reference):
            at_limit = True
            if cmd[2] > previous_z:
                self.scheduled.offset -= cmd[2] - previous_z
                cmd[2] = previous_z
                self.leg_reference = self.platform.inverse_list(cmd)
        search.count(at_limit)


class ApproachSpeed:
    """How fast the commanded z may advance into an object under force control, from the force reference.

    The controller does not know where the surface is or how stiff it is. Touching it at speed v,
    the force keeps rising for the reaction time T (F/T filter, a period of latency, the plate's
    stop) by about K_e v T, so with the stiffest object the envelope admits (design_stiffness) the
    impact peak stays inside the overshoot bound max(floor, fraction x f_r) above the reference when

        v <= (f_r + max(floor, fraction x f_r) - f_contact) / (design_stiffness x T)

    clipped to [min_speed, max_speed]: slow for a small force (0.5 N: ~2 mm/s), the full approach
    speed for a large one (docs/control-law.md, "contact transition").
    """

    def __init__(self, design_stiffness: float, reaction_s: float, overshoot_floor: float,
                 overshoot_fraction: float, contact_threshold: float, min_speed: float, max_speed: float,
                 contact_reaction_s: float | None = None) -> None:
        if design_stiffness <= 0 or reaction_s <= 0 or overshoot_floor < 0 or overshoot_fraction < 0:
            raise ValueError("design_stiffness, reaction_s > 0; overshoot floor and fraction >= 0")
        if contact_reaction_s is not None and contact_reaction_s <= 0:
            raise ValueError("contact_reaction_s > 0")
        # in contact the braking bound may assume a slower stop than the approach (a plant slower than
        # platform.yaml's: the robustness grid); None = the same
        self.contact_reaction_s = contact_reaction_s if contact_reaction_s is not None else reaction_s
        if not 0 < min_speed <= max_speed:
            raise ValueError("0 < min_speed <= max_speed")
        self.design_stiffness, self.reaction_s = design_stiffness, reaction_s
        self.overshoot_floor, self.overshoot_fraction = overshoot_floor, overshoot_fraction
        self.contact_threshold = contact_threshold
        self.min_speed, self.max_speed = min_speed, max_speed

    def speed(self, force_reference: float) -> float:
        """m/s: the approach speed for this force reference (N), before contact."""
        return self._bound(force_reference, self.contact_threshold, self.design_stiffness, self.reaction_s)

    def in_contact(self, force_reference: float, force: float, stiffness: float | None) -> float:
        """m/s: the braking bound at this force on this (estimated) stiffness, None = the design
        stiffness: a stop from it ends inside the overshoot budget above the reference."""
        return self._bound(force_reference, force, stiffness or self.design_stiffness, self.contact_reaction_s)

    def _bound(self, force_reference: float, force: float, stiffness: float, reaction: float) -> float:
        f = abs(force_reference)
        budget = f + max(self.overshoot_floor, self.overshoot_fraction * f) - force
        v = budget / (stiffness * reaction)
        return self.min_speed if v < self.min_speed else (self.max_speed if v > self.max_speed else v)


def _scheduled_from_section(fl: Section, law: ForceLaw, max_speed: float,
                            z_bounds: tuple[float, float]) -> tuple[ScheduledForceLaw, ApproachSpeed]:
    """`force_law.scheduled: {bandwidth_per_s, withdraw_speed_mm_per_s, stiffness_estimate: {...},
    approach: {design_stiffness_N_per_m, reaction_ms, overshoot_floor_N, overshoot_fraction, min_speed_mm_per_s}}`.

    The offset limit is the workspace's z span (a correction can never usefully exceed it; the
    command is also clamped inside the workspace), not a fixed number of millimetres."""
    sc = fl.section("scheduled")
    sc.reject_unknown({"bandwidth_per_s", "withdraw_speed_mm_per_s", "lead_ms", "lead_stiffness_N_per_m",
                       "lead_deadband_N_per_s",
                       "stiffness_estimate", "approach", "search", "settled"})
    ap = sc.section("approach")
    ap.reject_unknown({"design_stiffness_N_per_m", "reaction_ms", "contact_reaction_ms", "overshoot_floor_N",
                       "overshoot_fraction", "min_speed_mm_per_s"})
    min_speed = ap.number("min_speed_mm_per_s", gt=0) / 1000.0
    if min_speed > max_speed:
        raise ap.error("min_speed_mm_per_s", f"must be <= force_law.approach_speed_mm_per_s ({max_speed * 1000:g})",
                       min_speed * 1000)
    approach = ApproachSpeed(
        ap.number("design_stiffness_N_per_m", gt=0), ap.number("reaction_ms", gt=0, le=1000) / 1000.0,
        ap.number("overshoot_floor_N", ge=0), ap.number("overshoot_fraction", ge=0, le=1),
        law.contact_threshold, min_speed, max_speed,
        ap.number("contact_reaction_ms", gt=0, le=1000) / 1000.0 if "contact_reaction_ms" in ap else None)
    lo, hi = z_bounds
    span = hi - lo if math.isfinite(hi - lo) else law.integral_limit
    bandwidth = sc.number("bandwidth_per_s", gt=0, le=1000)
    settled = None
    if "settled" in sc:  # absent: the full bandwidth throughout
        st = sc.section("settled")
        st.reject_unknown({"bandwidth_per_s", "band_floor_N", "band_fraction", "dwell_ms", "exit_factor"})
        settled = SettledGain(st.number("bandwidth_per_s", gt=0, le=bandwidth) / bandwidth,
                              st.number("band_floor_N", gt=0, le=10), st.number("band_fraction", ge=0, lt=1),
                              st.number("dwell_ms", ge=0, le=10_000) / 1000.0, st.number("exit_factor", ge=1, le=100))
    scheduled = ScheduledForceLaw(
        bandwidth,
        StiffnessEstimate.from_section(sc.section("stiffness_estimate")),
        law.contact_threshold, span, law.release_speed if math.isfinite(law.release_speed) else 0.04,
        sc.number("withdraw_speed_mm_per_s", gt=0, le=1000) / 1000.0,
        lead=sc.number("lead_ms", 0.0, ge=0, le=100) / 1000.0,
        lead_stiffness=sc.number("lead_stiffness_N_per_m", 1.0, gt=0),
        lead_deadband=sc.number("lead_deadband_N_per_s", 0.0, ge=0, le=10000), settled=settled)
    return scheduled, approach


def _search_from_section(sc: Section, platform: Platform, z_hi: float, dt: float) -> SearchMove | None:
    """`force_law.scheduled.search: {margin_mm, dwell_ms}` (absent: no search move). The search stops
    `margin_mm` inside the workspace's z edge and the legs' soft stroke (the plate overtravels its
    command by ~ speed x 10 ms when it stops) and is exhausted after `dwell_ms` there without contact."""
    if "search" not in sc:
        return None
    se = sc.section("search")
    se.reject_unknown({"margin_mm", "dwell_ms"})
    margin = se.number("margin_mm", gt=0, le=10) / 1000.0
    dwell = se.number("dwell_ms", gt=0, le=10000) / 1000.0
    legs = platform.legs
    if legs is not None:
        leg_min, leg_max = legs.length_min + legs.soft_margin + margin, legs.length_max - legs.soft_margin - margin
    else:
        leg_min, leg_max = -math.inf, math.inf
    z_limit = z_hi - margin if math.isfinite(z_hi) else z_hi
    return SearchMove(z_limit, leg_min, leg_max, max(1, int(round(dwell / dt))))
