"""The control loop: one cycle = read -> update -> write -> record (ros2_control's read/update/write).

    read    drives.send_sync()          SYNC on every bus (the drives sample and answer)
            drives.collect()            drive TPDOs
            ft.read(), estop.poll()     newest F/T sample, e-stop board
            operator commands           queued by command(), applied here
            -> MeasuredState            one preallocated snapshot, refilled in place
    update  supervise                   e-stop, drive/F/T faults, FK, limits  (rtcontrol.control.supervisor);
                                        every input finite, the six F/T axes, encoder jumps (MeasurementChecks)
            state actions + the law     FK, force law, impedance, fuzzy gain, IK, leg servos (a `Law`)
            -> six volts, checked finite (else zeros and a quick stop in this cycle)
    write   drives.write(volts)         RPDOs [+ haptic force feedback]
    record  one fixed-size telemetry record into the shared-memory ring

The update is libfranka's control callback over RobotState: it sees only the MeasuredState and
returns the command. The devices are Protocols (rtcontrol.runtime.devices): real drivers, or the
embedded simulator's wrapper (rtcontrol.runs.sim.devices), whose SYNC and write run the
simulator's step; the loop does not know which. The time such a device spends on work that is
not the controller's comes back in `Devices.foreign` and is left out of compute_us.

Wall-clock mode sleeps to absolute deadlines (clock_nanosleep TIMER_ABSTIME); a cycle that
overruns skips whole periods (counted; never caught up in a burst) and `overruns_in_a_row`
consecutive overruns are a fault, and so is one cycle whose gap exceeds the feedback timeout (a
stall: the timeouts count cycles, so they cannot see it). Lockstep mode runs the same cycle without sleeping on a
stepped clock, advanced one period at the start of each cycle, so runs are deterministic and
machine-speed independent.

The law never touches I/O and the drivers never decide anything: this module is the only place
where the two meet, and it owns the state actions (quick stop on an e-stop in the same cycle,
disable after the stop, hold the measured pose on FK failure, re-seed on enable).

After a contact-force trip the loop does not quick-stop with the tool pressed into the object
(the brakes would hold whatever force the stop ended at): it backs off along -z with the drives
still enabled and the law in position control, at the shaping speed, until the contact is
released, then stops and disables as after any fault (docs/control-law.md, "After a force trip").
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import cast

from rtcontrol.control.experiment import Experiment, ReferenceTrack
from rtcontrol.control.shaping import RateLimiter
from rtcontrol.control.supervisor import FaultKind, MeasurementChecks, State, Supervisor, first_non_finite
from rtcontrol.core.clock import Clock, MonotonicClock
from rtcontrol.core.errors import KinematicsError
from rtcontrol.runtime.devices import ESTOP_BUTTON, ESTOP_RELAY_OPEN, FT_STATUS, Devices, MeasuredState, Named
from rtcontrol.runtime.law import Law
from rtcontrol.runtime.telemetry import INDEX, TelemetryRing
from rtcontrol.runtime.timer import PeriodicTimer

isfinite = math.isfinite

_I = INDEX
# the record layout _record writes by offset (checked against telemetry.FIELDS at import)
assert (_I["ref_x"], _I["cmd_z"], _I["meas_x"], _I["force_ref_N"], _I["force_integral_m"], _I["leg_ref_1"],
        _I["leg_1"], _I["leg_rate_1"], _I["volt_1"], _I["fault"], _I["ft_age_periods"]) == (
        8, 14, 15, 21, 26, 27, 33, 39, 45, 51, 53), "telemetry.FIELDS changed: update ControlLoop._record"
_RELAY_OPEN = ESTOP_RELAY_OPEN
_BUTTON = ESTOP_BUTTON
_ARMED = frozenset({State.ENABLING, State.HOLD, State.RUNNING, State.STOPPING})
_ENERGISED = frozenset({State.HOLD, State.RUNNING, State.STOPPING})  # drives enabled and the law running
_STOPPED = frozenset({State.FAULT, State.ESTOP})
# the states and kinds the update compares every cycle, bound once: an enum member looked up on its class
# costs ~0.3 us on 3.11 (a module global ~0.02), and the RUNNING path compares six of them
_ESTOP, _FAULT, _DISABLED, _ENABLING, _HOLD, _RUNNING, _STOPPING = (
    State.ESTOP, State.FAULT, State.DISABLED, State.ENABLING, State.HOLD, State.RUNNING, State.STOPPING)
_CONTACT_FORCE = FaultKind.CONTACT_FORCE
# Faults that leave the drives, the encoders and the F/T usable: tripped in contact, the loop backs off
# the object as after CONTACT_FORCE instead of braking where it is (the brakes would hold whatever the
# stop ended at, above the reference: issue 18). Drive, CAN, F/T and non-finite faults still quick-stop
# (nothing to back off with, or no force to see the release by); so do leg-length and workspace
# faults (the back-off's own motion could be what they guard).
_BACK_OFF_IN_CONTACT = frozenset({FaultKind.TRACKING_ERROR, FaultKind.LEG_VELOCITY, FaultKind.DEADLINE_OVERRUNS,
                                  FaultKind.HAPTIC_LOST, FaultKind.LATERAL_FORCE, FaultKind.TORQUE_LIMIT})

# Where one cycle's time went (ControlLoop.split_ns, ns, the embedded simulator's foreign time removed):
# SYNC out, the wait for (and dispatch of) the TPDOs, the F/T read, the e-stop poll, the update (operator
# commands, supervisor, law), the RPDO write, the telemetry record (after compute_us is taken: not in it).
CYCLE_SPLIT: tuple[str, ...] = ("sync", "tpdo_wait", "ft", "estop", "update", "rpdo", "record")
SPLIT_SYNC, SPLIT_TPDO, SPLIT_FT, SPLIT_ESTOP, SPLIT_UPDATE, SPLIT_RPDO, SPLIT_RECORD = range(len(CYCLE_SPLIT))
_pc = time.perf_counter_ns


class ControlLoop:
    """Runs cycles; operator commands arrive through `command()` (queued, applied in the next read)."""

    def __init__(
        self,
        law: Law,
        supervisor: Supervisor,
        devices: Devices,
        shaper: RateLimiter,
        ring: TelemetryRing | None = None,
        *,
        lockstep: bool = True,
        clock: Clock | None = None,
    ) -> None:
        """`clock`: the cycle's time (MonotonicClock by default). Lockstep advances it one period
        at the start of every cycle (a SteppedClock); in wall-clock mode it moves by itself."""
        self.law = law
        self.platform = law.platform
        self.sup = supervisor
        ft_mount = law.platform.ft_sensor
        # finiteness, the F/T axes besides +z, encoder jumps, stalls (issue 17)
        self.checks = MeasurementChecks(supervisor, None if ft_mount is None else
                                        (*ft_mount.range_N, *ft_mount.range_Nm))
        self.dev = devices
        self.shaper = shaper
        self.ring = ring
        self.lockstep = lockstep
        self.period_ns = round(law.dt * 1e9)
        self.clock: Clock = clock or MonotonicClock()
        self.clock_ns: Callable[[], int] = self.clock.ns
        # lockstep: called with one period at the start of each cycle (a drill sets it None to drive the clock itself)
        self.advance_clock: Callable[[int], None] | None = self.clock.advance if lockstep else None
        self.measured = MeasuredState()
        self._collect_wait_ns = devices.drives.collect_deadline_ns
        self._drive_faults = devices.drive_faults
        self.cycle = 0
        self.missed_total = 0
        self.overruns_in_a_row = 0
        self.commands: deque[tuple[str, object]] = deque()
        self.home = [float(v) for v in self.platform.home]
        self.hold_pose = list(self.home)
        self.offset = [0.0] * 6
        self.experiment: Experiment | None = None
        self.track: ReferenceTrack | None = None
        self.run_t0_cycle = 0
        self.run_time = 0.0
        self.force_ref = 0.0
        self.zeros = [0.0] * 6
        self.volts: Sequence[float] = [0.0] * 6
        self.leg_reference = self.platform.inverse_list(self.home)
        self.reference: Sequence[float] = self.hold_pose  # the pose reference of this cycle (recorded)
        self._last_state = supervisor.state
        self._retreating = False  # backing off the object after a contact-force trip
        self._retreat_cycle = 0
        self._retreat_start_z = 0.0
        self._retreat_events = 0
        self._stop_cycle = -1
        self._enable_cycle = 0
        self._software_estop = False
        self._estop_cycle = -1  # the cycle whose commands last asked for a software e-stop
        self._haptic_ref = [0.0] * 6
        self.wakeup_latency_us = math.nan
        self.compute_us = 0.0
        # this cycle's time per CYCLE_SPLIT part (ns), refilled in place; qualify reads it after each step
        self.split_ns = [0] * len(CYCLE_SPLIT)
        self.foreign_us = 0.0  # this cycle's time in devices' foreign work (the embedded simulator), not in compute_us
        self.deadline_ns = 0
        self.finished_runs = 0
        self.on_event: Callable[[str], None] | None = None  # non-RT observers (daemon), may be None
        self.wall_clock: Clock = MonotonicClock()  # run_wallclock's deadlines

    @property
    def retreating(self) -> bool:
        """Backing off the object after a contact-force trip (FAULT, drives still enabled)."""
        return self._retreating

    @property
    def force(self) -> float:
        """This cycle's contact force (N, positive when pressing)."""
        return self.measured.force

    # --- operator commands (called from the same thread, between cycles) -------------------------
    def command(self, name: str, arg: object = None) -> None:
        self.commands.append((name, arg))

    def _apply_commands(self, now: int) -> None:
        while self.commands:
            name, arg = self.commands.popleft()
            sup = self.sup
            if name == "estop":
                self._software_estop = True
                self._estop_cycle = self.cycle  # a reset in this same cycle must not discard it
            elif name == "arm":
                estop = self.dev.estop
                if estop is not None and estop.pressed:
                    self._notify("arm refused: the e-stop chain is open (reset it first)")
                elif sup.arm():
                    self._enable_cycle = self.cycle
            elif name == "start":
                self._start_experiment(cast(Experiment, arg))
            elif name == "stop":
                sup.stop()
            elif name == "disarm":
                sup.disarm()
            elif name == "reset":
                self._reset(now)

    def _start_experiment(self, experiment: Experiment) -> None:
        if self.sup.state is not State.HOLD:
            return
        self.experiment = experiment
        self.track = ReferenceTrack(experiment, self.home)
        self.sup.max_force = min(self.sup.limits.max_force, experiment.max_force_N)
        self.law.limit_force(self.sup.max_force)
        self.law.allow_search(experiment.source != "haptic")  # the operator drives the approach
        self.shaper.reset(self.law.command_pose)  # every move starts where the platform is held
        self.run_t0_cycle = self.cycle
        self.sup.start()

    def _reset(self, now: int) -> None:
        """Clear a latched FAULT/ESTOP if the causes are gone. Never moves: drives stay disabled."""
        sup = self.sup
        if sup.state not in (State.FAULT, State.ESTOP):
            return
        if self._estop_cycle == self.cycle:  # an e-stop always wins over a reset of the same cycle
            self._notify("reset refused: a software e-stop arrived in the same cycle")
            return
        estop, ft = self.dev.estop, self.dev.ft
        cleared = True
        if estop is not None and estop.pressed:
            cleared = estop.reset(now)
        self._software_estop = False if cleared else self._software_estop
        if ft.fault == FT_STATUS:
            cleared = ft.reset_fault() and cleared
        if cleared:
            self.dev.drives.fault_reset()
            self.dev.drives.disable()
            sup.reset(True)

    # --- one period ------------------------------------------------------------------------------
    def step(self) -> None:
        """One control cycle: read -> update -> write -> record (lockstep: the clock advances one period first)."""
        t_start = _pc()
        if self.lockstep and self.advance_clock is not None:
            self.advance_clock(self.period_ns)
        now = self.clock_ns()
        self.cycle += 1
        m = self.read(now)
        split = self.split_ns
        t = _pc()
        volts = self.update(m)
        t_update = _pc()
        split[SPLIT_UPDATE] = t_update - t
        foreign = self.dev.foreign
        foreign_sync = foreign.ns  # the simulator's time in send_sync (the embedded one's step)
        self.dev.drives.write(volts)  # write: every drive's RPDO (inline: one call less per cycle)
        t_end = _pc()
        foreign_ns = foreign.ns
        split[SPLIT_RPDO] = t_end - t_update - (foreign_ns - foreign_sync)
        self.compute_us = (t_end - t_start - foreign_ns) / 1000.0
        self.foreign_us = foreign_ns / 1000.0
        ring = self.ring
        if ring is not None:
            self._record(ring, m)
            split[SPLIT_RECORD] = _pc() - t_end
        else:
            split[SPLIT_RECORD] = 0

    def read(self, now: int) -> MeasuredState:
        """SYNC, every device's input and the operator's commands, into the one MeasuredState."""
        dev, m, split = self.dev, self.measured, self.split_ns
        drives = dev.drives
        t0 = _pc()
        drives.send_sync()
        t1 = _pc()
        split[SPLIT_SYNC] = t1 - t0 - dev.foreign.ns
        fb = drives.collect(None if self.lockstep else now + self._collect_wait_ns)
        t2 = _pc()
        split[SPLIT_TPDO] = t2 - t1
        mp = self.law.measured_pose
        ft = dev.ft.read((mp[3], mp[4], mp[5]))
        t3 = _pc()
        split[SPLIT_FT] = t3 - t2
        estop = dev.estop
        if estop is not None:
            estop.poll(now)
        split[SPLIT_ESTOP] = _pc() - t3
        if self.commands:  # rare: no call in the usual cycle
            self._apply_commands(now)
        m.cycle = self.cycle
        m.now_ns = now
        m.drives = fb
        m.ft = ft
        m.force = -ft.fz_base  # the object pushes the tool down: pressing is positive
        m.estop_bits = estop.reason_bits if estop is not None else 0  # after a reset command of this cycle
        return m

    @property
    def sync_to_last_tpdo_us(self) -> float:
        """This cycle's SYNC -> last TPDO, as the controller saw it (us; NaN when a TPDO did not come)."""
        ns = self.measured.drives.sync_to_last_tpdo_ns
        return ns / 1000.0 if ns >= 0 else math.nan

    def update(self, m: MeasuredState) -> Sequence[float]:
        """Supervise, act on the state, run the law: this cycle's six volts (zeros unless energised)."""
        k = m.cycle
        sup, law = self.sup, self.law
        drives = self.dev.drives
        fb, ft, force = m.drives, m.ft, m.force

        # --- supervise -------------------------------------------------------------------------
        reason = m.estop_bits
        latched = reason & ~_RELAY_OPEN
        if latched:
            # a dead link is reported as such even though the driver also assumes the button pressed
            kind = FaultKind.ESTOP_LINK if latched & ~_BUTTON else FaultKind.ESTOP_BUTTON
            sup.trip(kind, k, float(reason), 0.0)
        elif reason & _RELAY_OPEN and sup.state in _ARMED:
            sup.trip(FaultKind.ESTOP_POWER_CUT, k, float(reason), 0.0)
        if self._software_estop:
            sup.trip(FaultKind.ESTOP_SOFTWARE, k, 1.0, 0.0)
        for ev in drives.drain_events():  # rare: a dict lookup per event
            sup.trip(self._drive_faults.get(ev.kind, FaultKind.DRIVE_FAULT), k, float(ev.code), float(ev.limit), ev.leg)
        energised = sup.state in _ENERGISED
        if energised:
            if ft.fault == FT_STATUS:
                sup.trip(FaultKind.FT_STATUS, k, float(ft.status), 0.0)
            elif ft.age >= sup.limits.feedback_timeout_periods:
                sup.trip(FaultKind.FT_TIMEOUT, k, float(ft.age), float(sup.limits.feedback_timeout_periods))
        fk_ok = self._check_measurements(m, energised)
        if fb.all_fresh and fk_ok:
            fk_ok = self._estimate_pose(k, fb.length_m)
        mp = law.measured_pose
        off, home = self.offset, self.home
        for i in range(6):
            off[i] = mp[i] - home[i]
        if fk_ok and sup.state in _ENERGISED:
            sup.check_motion(k, fb.length_m, fb.velocity_m_per_s, off, force)

        # --- act on the state ------------------------------------------------------------------
        state = sup.state
        entered = state is not self._last_state
        was_energised = self._last_state in _ENERGISED
        self._last_state = state
        volts: Sequence[float] = self.zeros
        force_ref: float | None = None
        self.reference = self.hold_pose
        if state is _ESTOP or state is _FAULT:
            if entered and state is _FAULT and was_energised and sup.active is not None and fk_ok \
                    and (sup.active.kind is _CONTACT_FORCE
                         or (sup.active.kind in _BACK_OFF_IN_CONTACT and force > self.RETREAT_RELEASED_N)):
                self._begin_retreat(k)
                self._notify(f"FAULT: {sup.active.describe()}; backing off the object")
                volts = self._retreat(m)
            elif self._retreating and not entered:
                volts = self._retreat(m)
            elif entered:
                self._retreating = False
                drives.quick_stop()  # in this cycle's RPDO
                self._stop_cycle = k
                if k <= 2 and sup.active is not None and sup.active.kind is FaultKind.ESTOP_LINK:
                    self._notify("ESTOP latched at start-up (fail-safe: no e-stop board heartbeat yet); reset to clear")
                else:
                    self._notify(f"{state.name}: {sup.active.describe() if sup.active else ''}")
            elif self._stop_done(state, fb.state, k):
                drives.disable()
        elif state is _DISABLED:
            if entered:
                self._retreating = False  # a reset ends a back-off: the drives go off
                drives.disable()
        elif state is _ENABLING:
            if entered:
                drives.enable()
            if fb.all_enabled and fb.all_fresh:
                law.reset(law.measured_pose)
                law.limit_force(sup.max_force)
                self.hold_pose = list(law.measured_pose)
                self.shaper.reset(self.hold_pose)
                sup.enabled()
                self._notify("HOLD: drives enabled, holding the measured pose")
            elif (k - self._enable_cycle) * law.dt > sup.limits.enable_timeout_s:
                sup.trip(FaultKind.ENABLE_TIMEOUT, k, (k - self._enable_cycle) * law.dt, sup.limits.enable_timeout_s)
        elif state is _HOLD:
            # holding still: a rising force is pushed at the platform, not pressed by it, so a stop decided
            # now would not lower it; the measured force against the limit (check_motion) stands. An impulse
            # (a tap on the tool) would otherwise be extrapolated far past the limit.
            volts = law.step(self.hold_pose, None, fb.length_m, fb.velocity_m_per_s, force)
        elif state is _RUNNING:
            exp, track = self.experiment, self.track
            assert exp is not None and track is not None  # RUNNING only after _start_experiment
            self.run_time = (k - self.run_t0_cycle) * law.dt
            target = track.at(self.run_time)
            if exp.source == "haptic" and self.dev.haptic is not None:
                target = self._haptic_target(m.now_ns, target, force)
            ref = self.shaper.step(target)
            self.reference = ref
            force_ref = track.force if exp.force_control else None
            volts = law.step(ref, force_ref, fb.length_m, fb.velocity_m_per_s, force)
            sup.check_predicted_force(k, law.predicted_force)
            sup.check_tracking(k, law.leg_reference, fb.length_m)
            if law.no_contact_found:  # the search move found no object inside the workspace
                sup.trip(FaultKind.NO_CONTACT, k, law.command_pose[2] - self.home[2], law.search_limit - self.home[2])
            if self.run_time >= exp.duration_s:
                sup.stop()
        elif state is _STOPPING:
            if entered:
                self.hold_pose = list(law.command_pose)
                self.reference = self.hold_pose
            volts = law.step(self.hold_pose, None, fb.length_m, fb.velocity_m_per_s, force)
            sup.check_predicted_force(k, law.predicted_force)
            if all(-sup.limits.stop_speed < v < sup.limits.stop_speed for v in fb.velocity_m_per_s):
                sup.stopped()
                self.finished_runs += 1
                self._notify("HOLD: run finished")
        if volts is not self.zeros and first_non_finite(volts) >= 0:
            volts = self._non_finite_command(k, volts)
        if volts is not self.zeros and not entered and sup.state in _STOPPED and not self._retreating:
            # tripped after the law ran this cycle: nothing more is driven, except that a
            # contact-force trip keeps this cycle's command (the law already stopped pressing)
            active = sup.active
            if sup.state is _ESTOP or active is None or active.kind is not _CONTACT_FORCE:
                volts = self.zeros
        self.volts = volts
        self.force_ref = force_ref if force_ref is not None else 0.0
        return volts

    def _check_measurements(self, m: MeasuredState, energised: bool) -> bool:
        """This cycle's F/T sample and leg feedback: finite (every state), the F/T's other axes and the
        encoders (enabled states). False when the legs must not go into FK (non-finite)."""
        checks, ft, fb, k = self.checks, m.ft, m.drives, m.cycle
        lengths, rates = fb.length_m, fb.velocity_m_per_s
        # one sum is non-finite if any of its terms is: the scan for which one only when it is
        if isfinite(sum(ft.sensor) + sum(ft.wrench) + ft.fz_base + sum(lengths) + sum(rates)):
            ft_ok = legs_ok = True
        else:
            ft_ok = checks.ft_finite(k, ft.sensor, ft.wrench, ft.fz_base)
            legs_ok = checks.legs_finite(k, lengths, rates)
        if legs_ok:
            checks.encoders(k, m.now_ns, lengths, rates, fb.fresh, energised)
        if ft_ok and energised:
            checks.wrench(k, ft.sensor, ft.wrench, ft.fz_base)
        return legs_ok

    def _estimate_pose(self, k: int, lengths: Sequence[float]) -> bool:
        """FK of this cycle's legs; a failed or non-finite pose trips and leaves the law on the last good one."""
        law = self.law
        before = law.measured_pose  # FK returns a new list: this one stays the last good estimate
        try:
            pose = law.estimate_pose(lengths)
        except KinematicsError as exc:
            self.sup.trip(FaultKind.FK_NOT_CONVERGED, k, exc.residual, law.platform.fk_tolerance)
            return False
        # the legs did not move: FK hands back the pose it made before, checked finite in the cycle it was
        # made (a non-finite one re-seeds the law below, which clears FK's cache)
        if pose is before or self.checks.pose_finite(k, pose):
            return True
        # never leave NaN in the law (its FK warm start, the F/T's orientation): re-seed it at the last good pose
        law.reset(before if first_non_finite(before) < 0 else self.hold_pose)
        return False

    def _non_finite_command(self, k: int, volts: Sequence[float]) -> Sequence[float]:
        """The law produced NaN/inf volts: trip, write zeros and put the quick stop in this cycle's RPDOs
        (the FAULT state's own entry repeats it next cycle). The driver's NaN->0 mV stays a last resort."""
        self.checks.command_finite(k, volts)
        self.dev.drives.quick_stop()
        return self.zeros

    # --- after a contact-force trip (or another fault in contact): back off along -z, then stop ----
    RETREAT_RELEASED_N = 0.3  # contact released below this force (the force law's contact threshold)
    RETREAT_MAX_M = 0.010  # at most this far back: a force that does not fall by then is not the contact's
    RETREAT_TIMEOUT_S = 1.0
    RETREAT_ABORT_FACTOR = 1.5  # the force rising past 1.5 x the limit while backing off: stop at once

    def _begin_retreat(self, k: int) -> None:
        """Hold x, y and the angles of the last command; z from wherever is further out of the object
        (command or measured), so the first retreat command never presses deeper."""
        law = self.law
        pose = [float(v) for v in law.command_pose]
        pose[2] = min(pose[2], law.measured_pose[2])
        self.hold_pose = pose
        self._retreat_start_z = pose[2]
        self._retreat_cycle = k
        self._retreat_events = len(self.sup.events)
        self._retreating = True

    def _retreat(self, m: MeasuredState) -> Sequence[float]:
        """One period of the back-off: position control on a -z ramp at the shaping speed until the
        force is released and the legs are slow, then the ordinary protective stop (quick stop,
        disable). Any further fault, stale feedback, the distance or time bound, or a force that
        rises instead of falling ends it with that stop at once."""
        sup, law, fb, k = self.sup, self.law, m.drives, m.cycle
        pose = self.hold_pose
        self.reference = pose
        released = m.force <= self.RETREAT_RELEASED_N
        if not released and self._retreat_start_z - pose[2] < self.RETREAT_MAX_M:
            pose[2] -= self.shaper.steps[2]  # the shaping speed (controller.yaml shaping.max_speed_mm_per_s)
        volts = law.step(pose, None, fb.length_m, fb.velocity_m_per_s, m.force)
        # the supervise block checks only energised states: the retreat's own checks (its force is
        # over the limit by construction and falling; watched below instead)
        sup.check_motion(k, fb.length_m, fb.velocity_m_per_s, self.offset, 0.0)
        sup.check_tracking(k, law.leg_reference, fb.length_m)
        lim = sup.limits
        abort = (len(sup.events) != self._retreat_events or len(sup.events) >= sup.MAX_EVENTS
                 or not fb.all_fresh or m.ft.fault == FT_STATUS or m.ft.age >= lim.feedback_timeout_periods
                 or m.force > self.RETREAT_ABORT_FACTOR * sup.max_force
                 or (k - self._retreat_cycle) * law.dt > self.RETREAT_TIMEOUT_S)
        done = (released or self._retreat_start_z - pose[2] >= self.RETREAT_MAX_M) and all(
            -lim.stop_speed < v < lim.stop_speed for v in fb.velocity_m_per_s)
        if abort or done:
            self._retreating = False
            self.dev.drives.quick_stop()
            self._stop_cycle = k
            self._notify("FAULT: " + ("backed off, contact released" if released else "back-off ended") +
                         "; stopping")
            return self.zeros
        return volts

    def _haptic_target(self, now: int, target: list[float], force: float) -> list[float]:
        # the object pushes the platform down: the operator feels that force along -z
        haptic = self.dev.haptic
        assert haptic is not None
        ref = haptic.step(now, self.law.dt, 0.0, 0.0, -force)
        out = self._haptic_ref
        for i in range(3):
            out[i] = target[i] + ref[i] * 1e-3
            out[3 + i] = target[3 + i] + math.radians(ref[3 + i])
        return out

    def _record(self, ring: TelemetryRing, m: MeasuredState) -> None:
        """Fill the ring's preallocated record (slice copies at fixed offsets: no lookups, no allocation)."""
        v = ring.values
        law = self.law
        v[0] = self.cycle
        v[1] = self.cycle * law.dt
        v[2] = self.sup.state
        v[3] = law.phase
        v[4] = self.wakeup_latency_us
        v[5] = self.compute_us
        v[6] = 1.0 if self._missed_this_cycle else 0.0
        v[7] = self.missed_total
        v[8:14] = self.reference
        v[14] = law.command_pose[2]
        v[15:21] = law.measured_pose
        v[21] = self.force_ref
        v[22] = m.force
        v[23] = law.force_rate
        v[24] = law.z_out
        v[25] = law.u_fz
        v[26] = law.force_integral_m
        v[27:33] = law.leg_reference
        fb = m.drives
        v[33:39] = fb.length_m
        v[39:45] = fb.velocity_m_per_s
        v[45:51] = self.volts
        active = self.sup.active
        v[51] = active.kind if active is not None else 0
        v[52] = fb.fresh.count(False)
        v[53] = m.ft.age
        ring.push()

    _missed_this_cycle = False
    QUICK_STOP_TIMEOUT_S = 0.3  # a protective stop disables the drives after this even if one never reports

    def _stop_done(self, state: State, drive_state: Sequence[Named], k: int) -> bool:
        """When to disable after the quick stop.

        E-stop: in the next cycle, without waiting for the drives to report the quick stop (that
        report takes another period: 6 ms at 500 Hz): the quick stop is latched at the next SYNC
        and the disable at the one after, so every amplifier is off two periods after the quick
        stop went out; the holding brakes stop the legs (stop category 0 for the drives; the
        board's relay has cut their power already when the button was pressed). Disable voltage
        is honoured from Quick stop active and from Operation enabled alike (CiA 402 transitions
        12 and 9), so a lost quick-stop frame does not delay it. Protective FAULT: a controlled
        stop — wait until every drive has finished its quick-stop ramp (none enabled or
        quick-stopping), or QUICK_STOP_TIMEOUT_S, e.g. when a drive's feedback is lost and its
        state is stale.
        """
        if state is State.ESTOP:
            return k > self._stop_cycle
        if (k - self._stop_cycle) * self.law.dt >= self.QUICK_STOP_TIMEOUT_S:
            return True
        return not any(s.name in _BRAKING for s in drive_state)

    def _notify(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)

    # --- running -------------------------------------------------------------------------------
    def run_lockstep(self, cycles: int, until: Callable[[], bool] | None = None) -> int:
        """Run up to `cycles` cycles back to back (lockstep); stop early when until() is true."""
        for n in range(cycles):
            self.step()
            if until is not None and until():
                return n + 1
        return cycles

    def run_wallclock(self, cycles: int, until: Callable[[], bool] | None = None, clock: Clock | None = None) -> int:
        """Run at the control rate on absolute deadlines; skips (and counts) whole missed periods.

        `clock`: what the deadlines are slept on (CLOCK_MONOTONIC by default; a drill passes its
        simulated clock, on which sleeping sets the time).
        """
        timer_clock = clock or self.wall_clock
        # against the real clock, a board that can write off the cycle does (a tty write stalls now
        # and then); on from the first wall-clock run until the board is closed (starting it is not a
        # cycle's business: before the timer's first deadline). A drill's simulated clock keeps every
        # write in the cycle, deterministic.
        if isinstance(timer_clock, MonotonicClock):
            off_cycle = getattr(self.dev.estop, "writes_off_cycle", None)
            if off_cycle is not None:
                off_cycle(True)
        return self._run_wallclock(PeriodicTimer(self.period_ns, timer_clock), cycles, until)

    def _run_wallclock(self, timer: PeriodicTimer, cycles: int, until: Callable[[], bool] | None) -> int:
        limit = self.sup.limits.overruns_in_a_row
        done = 0
        while done < cycles:
            self.wakeup_latency_us = timer.wait() / 1000.0
            self.deadline_ns = timer.deadline_ns
            self.step()
            done += 1
            missed = timer.finish()
            self._missed_this_cycle = missed > 0
            if missed:  # overran into the next period(s): skipped, the command held
                self.missed_total += missed
                if self.sup.state in _ARMED:  # longer than the feedback timeouts: nothing measured is current
                    self.checks.stall(self.cycle, missed)
                self.overruns_in_a_row += 1
                if self.overruns_in_a_row >= limit:
                    self.sup.trip(FaultKind.DEADLINE_OVERRUNS, self.cycle, self.overruns_in_a_row, limit)
            else:
                self.overruns_in_a_row = 0
            if until is not None and until():
                break
        return done


_BRAKING = frozenset({"OPERATION_ENABLED", "QUICK_STOP_ACTIVE"})
