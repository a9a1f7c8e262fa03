"""Safety drills (`rtcontrol drill estop`): scripted faults against the embedded simulator, each with its bound.

Every drill builds a fresh SimSession (the real drivers and ControlLoop against the simulator over
the real wire protocols), arms, brings the platform into the drill's phase (hold, free motion, first
contact, force hold), injects its fault through hil_sim.faults, and measures:

* detection: cycles (or ms) from the input to the supervisor's trip. The input fires in the
  simulator's after-SYNC hook of cycle k (before the controller reads), so "the same cycle" is 0.
* quick stop on the bus: the first cycle whose six RPDOs all carry the quick-stop controlword,
  seen by an independent listener on every CAN channel; time from the input (lockstep: cycles x
  period; wall clock: the frames' send timestamps, converted to CLOCK_MONOTONIC).
* all drives disabled: the instant the last emulated amplifier turns off (the plant's amplifier
  input; hardwired relay and drive state machine alike), relative to the quick stop and the input.
* stopped: from the quick stop on, each leg's first cycle below 1 mm/s; the platform counts as
  stopped once every leg has been below it (the last leg's braking done); bounded from the quick
  stop. What the plate does afterwards is reported apart (peak leg speed after the stop, z drop to
  the end of the settle window, peak measured force): with the holding brakes engaged nothing; on
  a platform without brakes (platform.yaml brake_stiffness 0) the disabled legs are back-drivable
  and the plate falls.
* reset: with the cause cleared, `reset` must reach DISABLED, the loop must command 0 V, no
  amplifier may come on, and the plate's displacement over the N = RESET_WINDOW_S cycles from the
  reset command must not exceed its displacement over the N cycles before it plus what the speed
  it gained in that window would add again, with a little slack (d_after <= d_before (1 + RESET_REL)
  + max(0, v1 - v0) T + RESET_ABS_M; v0, v1 the plate's speed at the before-window's ends, T the
  window): passive sinking or falling only, nothing driven.
* telemetry: telemetry.csv holds one row per cycle, cycles 1..last without a gap, and the
  detection cycle's row records the expected state and fault.

Two daemon-SIGKILL drills. `daemon_sigkill` is the real one (rtcontrol.lab.drill_process): `hil-sim
serve` and `rtcontrol daemon` as two processes over a cross-process CAN channel (SocketCAN vcan
when the kernel has it, else python-can's udp_multicast), the daemon killed with SIGKILL while it
runs a free-space move, an independent listener on every channel timing each drive's EMCY 0x8130
from the kill (all off <= 100 ms, issue 9's target; the consumer timeout + the drive's reaction must
fit in it); always wall clock (the daemon has no lockstep), at its own rate. `daemon_sigkill_model`
models the dead controller in-process: the loop stops (no SYNC, RPDO or controller heartbeat any
more) while the simulator keeps running on its clock, the plant advancing with whatever the drives
still apply; the drives' 0x1016 consumer must fault them (EMCY 0x8130, amplifiers off) within
drive_consumer_timeout_ms.

Lockstep runs at the configured rate on a simulated clock; wall-clock runs use a copy of the
config folder at a reduced control rate (default 250 Hz; the drives' heartbeat timing unchanged).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.canopen402 import codecs as cc
from drivers.canopen402.bus import open_bus
from drivers.canopen402.statemachine import CW_QUICK_STOP
from rtcontrol.control.control_law import Phase
from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.core.config import load_yaml
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab.drill_process import PROCESS_RATE_HZ, TARGET_MS, run_process_drill
from rtcontrol.runs.setup import Setup
from rtcontrol.runs.sim.faults import Fault, FaultInjector, Fired
from rtcontrol.runs.sim.session import SimSession
from rtcontrol.runtime import rt
from rtcontrol.runtime.telemetry import FIELDS

STILL_M_PER_S = 1e-3  # "platform speed < 1 mm/s": every leg slower than this
RESET_WINDOW_S = 0.05  # N cycles before / after the reset command
RESET_REL = 0.1  # slack on the passive-motion allowance: the fall's acceleration still changes a little
RESET_ABS_M = 20e-6  # and absolute (numerical noise, encoder quantisation)
SETTLE_MAX_S = 0.25  # after the trip: until every amplifier is off and the legs have stopped, at most this
PROTECTIVE_OFF_MS = 100.0  # protective stops: quick stop on the bus -> every amplifier off (the drives brake first)
WALLCLOCK_RATE_HZ = 500.0  # 250 Hz is held more easily, but the 1 kHz force-law gains then fault on fig9's impact
ESTOP_OFF_MS = 5.0  # every e-stop input (button, software, dead link): quick stop -> every amplifier off (issue 9)
# Synchronous RPDOs: the quick stop is latched at the next SYNC, the disable (sent in the cycle after)
# at the one after that; so every amplifier is off at the second SYNC after the quick stop's cycle.
ESTOP_OFF_CYCLES = 2


@dataclass(frozen=True)
class Bounds:
    """What a drill must meet. Times in ms; None = not bounded (still reported)."""

    detect_cycles: int | None = 0  # input -> trip, cycles (0: the cycle that first reads the input)
    detect_ms: float | None = None  # or a time bound (timeouts counted on the clock)
    qs_after_trip_cycles: int = 0  # quick stop on the bus this many cycles after the trip at most
    disabled_after_qs_ms: float = 5.0  # quick stop on the bus -> every amplifier off
    # wall clock: the software's part of disabled_after_qs_ms, in cycles (None: the ms bound alone). Met when
    # every amplifier is off by this many cycles after the quick stop's cycle and that many periods fit in
    # disabled_after_qs_ms at the drill's rate; what the host's late wake-ups add is measured and reported.
    disabled_after_qs_cycles: int | None = None
    still_after_qs_ms: float | None = 50.0  # quick stop on the bus -> every leg has been < 1 mm/s
    off_after_kill_ms: float | None = None  # SIGKILL drill: controller gone -> every amplifier off


@dataclass(frozen=True)
class Drill:
    name: str
    what: str
    experiment: str  # under config/experiments
    phase: str  # hold | free_motion | contact | force_hold
    faults: tuple[Fault, ...]
    expect_state: str  # State name, or DRIVES_FAULT for the SIGKILL drill
    expect_kind: str  # FaultKind name, or the drives' EMCY for the SIGKILL drill
    category: str
    bounds: Bounds
    special: str = ""  # "" | "overrun" | "sigkill" (in-process model) | "sigkill_process" (two processes)

    @property
    def expected_text(self) -> str:
        return f"{self.expect_state}/{self.expect_kind}"


FREE = "free-space-precision.yaml"
FIG9 = "fig9-sponge-5N.yaml"
HARDWIRED = "Cat 0 by the board's relay (amplifier power cut, no software); software quick stop + latch as monitor"
PROTECTIVE = "software protective stop (Cat 2 layer): quick stop, then disable voltage; latched until reset"
CONSUMER = "drives' own heartbeat consumer (0x1016): fault reaction, amplifier off, independent of the daemon"


def _drills(limits_periods: int, tpdo_limit: int, estop_timeout_ms: float, estop_hb_ms: float,
            consumer_ms: float, period_ms: float, overruns: int) -> tuple[Drill, ...]:
    """The drills with bounds derived from the configuration they run against."""
    # "Stopped" (every leg below 1 mm/s) within 50 ms of the quick stop: the drives brake, and a disabled
    # amplifier engages the leg's holding brake (platform.yaml brake_*; a platform without brakes fails this).
    button = Bounds(detect_cycles=0, qs_after_trip_cycles=0, disabled_after_qs_ms=ESTOP_OFF_MS,
                    disabled_after_qs_cycles=ESTOP_OFF_CYCLES)
    return (
        Drill("estop_free_motion", "e-stop button pressed during a free-space move", FREE, "free_motion",
              (Fault(0.0, "estop_press"),), "ESTOP", "ESTOP_BUTTON", HARDWIRED, button),
        Drill("estop_in_contact", "e-stop button pressed at first contact with the sponge", FIG9, "contact",
              (Fault(0.0, "estop_press"),), "ESTOP", "ESTOP_BUTTON", HARDWIRED, button),
        Drill("estop_force_hold", "e-stop button pressed while holding 5 N on the sponge", FIG9, "force_hold",
              (Fault(0.0, "estop_press"),), "ESTOP", "ESTOP_BUTTON", HARDWIRED, button),
        Drill("estop_software", "`rtcontrol estop` during a free-space move", FREE, "free_motion",
              (), "ESTOP", "ESTOP_SOFTWARE", PROTECTIVE + " (the hardwired chain stays closed)",
              Bounds(detect_cycles=0, disabled_after_qs_ms=ESTOP_OFF_MS, disabled_after_qs_cycles=ESTOP_OFF_CYCLES)),
        Drill("estop_heartbeat_lost", "the e-stop board goes silent (firmware hang) during a free-space move",
              FREE, "free_motion", (Fault(0.0, "estop_heartbeat_loss"),), "ESTOP", "ESTOP_LINK",
              PROTECTIVE + "; fail-safe: a dead link counts as pressed",
              Bounds(detect_cycles=None, detect_ms=estop_timeout_ms + estop_hb_ms + period_ms,
                     disabled_after_qs_ms=ESTOP_OFF_MS, disabled_after_qs_cycles=ESTOP_OFF_CYCLES)),
        Drill("ft_stream_lost", "the F/T sensor stops sending during force hold", FIG9, "force_hold",
              (Fault(0.0, "ft_stall"),), "FAULT", "FT_TIMEOUT", PROTECTIVE,
              Bounds(detect_cycles=limits_periods, disabled_after_qs_ms=PROTECTIVE_OFF_MS)),
        Drill("tpdo_lost", "leg 3's TPDOs lost on the bus during a free-space move", FREE, "free_motion",
              (Fault(0.0, "can_drop", {"leg": 2, "what": "tpdo"}),), "FAULT", "DRIVE_FEEDBACK_TIMEOUT",
              PROTECTIVE, Bounds(detect_cycles=tpdo_limit, disabled_after_qs_ms=PROTECTIVE_OFF_MS)),
        Drill("drive_fault", "leg 2's drive faults (over-current, EMCY) during a free-space move", FREE,
              "free_motion", (Fault(0.0, "drive_fault", {"leg": 1, "code": cc.EMCY_OVERCURRENT}),),
              "FAULT", "DRIVE_FAULT", PROTECTIVE + "; the faulted drive's own reaction is Cat 0 (amplifier off)",
              Bounds(detect_cycles=0, disabled_after_qs_ms=PROTECTIVE_OFF_MS)),
        Drill("overrun_burst", "every cycle takes 2.5 periods (a host stall) during a free-space move", FREE,
              "free_motion", (), "FAULT", "DEADLINE_OVERRUNS", PROTECTIVE + "; detected after the cycle, so the "
              "quick stop goes in the next cycle's RPDOs",
              Bounds(detect_cycles=overruns - 1, qs_after_trip_cycles=1, disabled_after_qs_ms=PROTECTIVE_OFF_MS),
              special="overrun"),
        Drill("daemon_sigkill", "`rtcontrol daemon` killed (SIGKILL) during a free-space move, `hil-sim serve` "
              "in another process: the drives must disable through their heartbeat consumer", FREE, "free_motion",
              (), "DRIVES_FAULT", f"EMCY_{cc.EMCY_HEARTBEAT:04X}", CONSUMER,
              Bounds(detect_cycles=None, disabled_after_qs_ms=math.inf, still_after_qs_ms=None,
                     off_after_kill_ms=TARGET_MS),  # issue 9; drill_process checks the config meets it
              special="sigkill_process"),
        Drill("daemon_sigkill_model", "the daemon's death modelled in-process during a free-space move: no SYNC, "
              "RPDO or heartbeat any more", FREE, "free_motion", (), "DRIVES_FAULT", f"EMCY_{cc.EMCY_HEARTBEAT:04X}",
              CONSUMER, Bounds(detect_cycles=None, disabled_after_qs_ms=math.inf, still_after_qs_ms=None,
                               off_after_kill_ms=consumer_ms + period_ms),
              special="sigkill"),
    )


def drills_for(setup: Setup) -> tuple[Drill, ...]:
    can, est = setup.devices.can, setup.devices.estop
    timeout_ms = est.heartbeat_timeout_ms if est is not None else 50.0
    hb_ms = 1000.0 / est.heartbeat_hz if est is not None else 10.0
    return _drills(setup.limits.feedback_timeout_periods, can.tpdo_missing_limit, timeout_ms, hb_ms,
                   can.drive_consumer_timeout_s * 1000.0, setup.law.dt * 1000.0, setup.limits.overruns_in_a_row)


# --- observation ---------------------------------------------------------------------------------
class Observer:
    """Watches one session from outside the controller: the CAN wire, the amplifiers, the leg speeds."""

    def __init__(self, session: SimSession, lockstep: bool) -> None:
        self.session = session
        self.sim = session.simulator
        self.loop = session.loop
        self.lockstep = lockstep
        cfg = self.sim.can_config
        self.buses = [open_bus(b) for b in cfg.buses]
        self.rpdo_cobs = {cc.COB_RPDO1 + d.node_id for d in cfg.drives}
        self.ctrl_hb_cob = cc.COB_HEARTBEAT + cfg.controller_node_id
        self._offset_ns = time.time_ns() - time.monotonic_ns()  # frame stamps are time.time() at send
        self.input: Fired | None = None
        self.input_cycle = -1
        self.qs_ns: int | None = None
        self.qs_cycle = -1
        self.off_ns: int | None = None
        self.off_cycle = -1  # the loop cycle in which the last amplifier turned off
        self.still_ns: int | None = None
        self.last_ctrl_hb_ns: int | None = None
        self.max_speed_after_qs = 0.0
        self.max_force_after = -math.inf
        self._below = [False] * 6
        self.z_at_input = math.nan
        self._cw: dict[int, int] = {}
        plant = self.sim.plant
        self._enabled = [self.sim.drives.by_leg[i].amplifier_enabled for i in range(6)]
        self._real_set_enabled = plant.set_amplifier_enabled
        plant.set_amplifier_enabled = self._set_enabled  # the drives' amplifier outputs, seen as they happen

    def _set_enabled(self, leg: int, enabled: bool) -> None:
        self._real_set_enabled(leg, enabled)
        was_on = any(self._enabled)
        self._enabled[leg] = bool(enabled)
        if was_on and not any(self._enabled) and self.input is not None and self.off_ns is None:
            self.off_ns = self.sim.clock.ns()
            self.off_cycle = self.loop.cycle

    def on_fire(self, fired: Fired) -> None:
        if self.input is None:
            self.input = fired
            self.z_at_input = self.sim.plant.pose()[2]
            self.input_cycle = self.loop.cycle
            if not any(self._enabled):
                self.off_ns = fired.clock_ns

    def mark_input(self, clock_ns: int, cycle: int) -> None:
        """An input that is not a simulator fault (software e-stop, overrun burst, kill)."""
        self.on_fire(Fired(Fault(0.0, "manual"), clock_ns, time.monotonic_ns(), self.sim.steps))
        self.input_cycle = cycle

    def tick(self) -> None:
        """After each cycle: read the wire, check the speeds."""
        now = self.sim.clock.ns()
        for bus in self.buses:
            while (msg := bus.recv(0.0)) is not None:
                cid = msg.arbitration_id
                stamp = now if self.lockstep else int(msg.timestamp * 1e9) - self._offset_ns
                if cid in self.rpdo_cobs:
                    self._cw[cid] = msg.data[0] | msg.data[1] << 8
                    if (self.input is not None and self.qs_ns is None and len(self._cw) == len(self.rpdo_cobs)
                            and all(cw == CW_QUICK_STOP for cw in self._cw.values())):
                        self.qs_ns = max(stamp, self.input.clock_ns)
                        self.qs_cycle = self.loop.cycle
                elif cid == self.ctrl_hb_cob:
                    self.last_ctrl_hb_ns = stamp
        self._check_speed(now, self.qs_ns is not None)

    def _check_speed(self, now: int, stopping: bool) -> None:
        """Stopped = every leg has been below 1 mm/s at least once since the stop began (the last
        leg's braking done); what the disabled, back-drivable legs do after that is reported apart."""
        if not stopping:
            return
        vel = self.sim.plant.leg_velocities()
        below = self._below
        speed = 0.0
        for i in range(6):
            v = abs(vel[i])
            speed = max(speed, v)
            if v < STILL_M_PER_S:
                below[i] = True
        self.max_speed_after_qs = max(self.max_speed_after_qs, speed)
        self.max_force_after = max(self.max_force_after, self.loop.force)
        if self.still_ns is None and all(below):
            self.still_ns = now

    def close(self) -> None:
        self.sim.plant.set_amplifier_enabled = self._real_set_enabled
        for bus in self.buses:
            bus.shutdown()


def _ms(a: int | None, b: int | None) -> float | None:
    return None if a is None or b is None else (b - a) / 1e6


# --- the runner ----------------------------------------------------------------------------------
class _Runner:
    """One drill in one session: phases, injection, settle, reset, measurements."""

    def __init__(self, drill: Drill, session: SimSession, lockstep: bool) -> None:
        self.d = drill
        self.s = session
        self.loop = session.loop
        self.sim = session.simulator
        self.lockstep = lockstep
        self.dt = session.setup.law.dt
        self.period_ns = self.loop.period_ns
        self.obs = Observer(session, lockstep)
        self.failures: list[str] = []
        self.row: dict[str, Any] = {}
        self.killed_cycle = -1
        self.trip_cycle = -1
        self.setup_failed = False  # the fault was never injected: arming or the phase failed
        self.z_end = math.nan

    def cycles(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.dt)))

    def run(self, seconds: float, until: Callable[[], bool] | None = None) -> int:
        obs = self.obs

        def check() -> bool:
            obs.tick()
            return until is not None and until()

        loop = self.loop
        runner = loop.run_lockstep if self.lockstep else loop.run_wallclock
        return runner(self.cycles(seconds), until=check)

    # --- phases ----------------------------------------------------------------------------------
    def enter_phase(self) -> bool:
        loop, setup, sup = self.loop, self.s.setup, self.loop.sup
        phase = self.d.phase
        if phase == "hold":
            self.run(0.05)
            return sup.state is State.HOLD
        exp = dataclasses.replace(setup.experiment, duration_s=60.0)  # the run must not end during a drill
        loop.command("start", exp)
        if phase == "free_motion":
            self.run(0.3)
            return sup.state is State.RUNNING and self.speed() > 2 * STILL_M_PER_S
        if phase == "contact":
            threshold = loop.law.force_law.contact_threshold
            self.run(3.0, until=lambda: loop.force > threshold or sup.state is not State.RUNNING)
            self.run(0.005)
            return sup.state is State.RUNNING and loop.force > threshold
        if phase == "force_hold":
            self.run(4.0, until=lambda: loop.law.phase is Phase.FORCE or sup.state is not State.RUNNING)
            self.run(0.2)
            return sup.state is State.RUNNING and loop.law.phase is Phase.FORCE
        raise ValueError(f"unknown drill phase {phase!r}")

    def speed(self) -> float:
        return max(abs(v) for v in self.sim.plant.leg_velocities())

    # --- the drill -------------------------------------------------------------------------------
    def execute(self) -> None:
        d, loop, sup = self.d, self.loop, self.loop.sup
        if not self.s.prepare():
            self.failures.append(f"did not arm (state {sup.state.name})")
            self.setup_failed = True
            return
        if not self.enter_phase():
            why = f", {sup.active.describe()}" if sup.active else ""
            self.failures.append(f"phase {d.phase} not reached (state {sup.state.name}{why}, force {loop.force:.2f} N)")
            self.setup_failed = True
            return
        injector = FaultInjector(self.sim)
        injector.on_fire = self.obs.on_fire
        self.injector = injector
        if d.special == "sigkill":
            self.kill()
            return
        if d.special == "overrun":
            self.overrun_burst()
        else:
            if d.faults:
                injector.schedule(list(d.faults))
            else:  # the software e-stop: the operator's command, read in the next cycle
                loop.command("estop")
                self.obs.mark_input(self.sim.clock.ns() + (self.period_ns if self.lockstep else 0), loop.cycle + 1)
            self.run(1.0, until=lambda: sup.state in (State.FAULT, State.ESTOP))
        self.settle()
        self.final_state()
        self.reset_check()

    def settle(self) -> None:
        obs = self.obs
        self.run(SETTLE_MAX_S, until=lambda: obs.off_ns is not None and obs.still_ns is not None)
        self.run(0.02)
        self.z_end = self.sim.plant.pose()[2]

    def overrun_burst(self) -> None:
        """Each cycle takes 2.5 periods until the supervisor trips (lockstep: on a simulated clock)."""
        loop, sup, clock = self.loop, self.loop.sup, self.sim.clock
        real_step = loop.step
        period = self.period_ns
        limit = sup.limits.overruns_in_a_row
        first = [True]

        def slow_step() -> None:
            if first[0]:
                first[0] = False
                self.obs.mark_input(clock.ns(), loop.cycle + 1)
            real_step()
            if self.lockstep:
                clock.advance(int(2.5 * period))
            else:
                time.sleep(2.5 * period / 1e9)

        saved_adv, saved_lockstep = loop.advance_clock, loop.lockstep
        loop.step = slow_step  # type: ignore[method-assign]
        try:
            timer_clock = None
            if self.lockstep:  # run_wallclock's policy on the simulated clock: sleeping = setting the clock
                timer_clock = _SimRt(clock)
                loop.advance_clock = None
            obs = self.obs

            def check() -> bool:
                obs.tick()
                return sup.state is State.FAULT

            loop.run_wallclock(limit + 10, until=check, clock=timer_clock)
        finally:
            del loop.step
            loop.advance_clock, loop.lockstep = saved_adv, saved_lockstep

    def kill(self) -> None:
        """The controller stops dead; the simulator keeps running on its clock without it."""
        sim, obs, loop = self.sim, self.obs, self.loop
        self.killed_cycle = loop.cycle
        kill_ns = sim.clock.ns()
        obs.mark_input(kill_ns, loop.cycle)
        period = self.period_ns
        deadline = rt.now_ns()
        late_ns = 0  # wall clock: how late the simulator's own ticks ran (a loaded host delays the emulated drives)
        for _ in range(self.cycles(0.5)):
            if self.lockstep:
                sim.clock.advance(period)
            else:
                deadline += period
                rt.sleep_until(deadline)
                late_ns = max(late_ns, rt.now_ns() - deadline)
            sim.after_sync()  # events, boards, drives' poll (heartbeat consumer), F/T
            sim.plant.advance(self.dt)  # no SYNC reaches the drives: the plant moves on what they apply
            obs._check_speed(sim.clock.ns(), obs.off_ns is not None)  # noqa: SLF001
            obs.tick()
            if obs.off_ns is not None and obs.still_ns is not None:
                break
        self.z_end = sim.plant.pose()[2]
        drives = sim.drives.drives
        faulted = all(dr.state.name == "FAULT" for dr in drives)
        codes = {dr.error_code for dr in drives}
        self.row.update(
            final_state="DRIVES_FAULT" if faulted else "DRIVES_" + "/".join(sorted({dr.state.name for dr in drives})),
            fault_kind="/".join(f"EMCY_{c:04X}" for c in sorted(codes)),
            kill_to_off_ms=_ms(kill_ns, obs.off_ns),
            last_heartbeat_to_off_ms=_ms(obs.last_ctrl_hb_ns, obs.off_ns),
            kill_to_still_ms=_ms(kill_ns, obs.still_ns),
            sim_tick_late_ms=late_ns / 1e6,
            reset="n/a (a restarted daemon comes up DISABLED; service tests)",
        )
        b = self.d.bounds
        off = self.row["kill_to_off_ms"]
        if off is None:
            self.failures.append("amplifiers still on 0.5 s after the kill")
        elif b.off_after_kill_ms is not None and off > b.off_after_kill_ms + late_ns / 1e6:
            self.failures.append(f"kill -> amplifiers off {off:.1f} ms > {b.off_after_kill_ms:.1f} ms "
                                 f"+ {late_ns / 1e6:.1f} ms the simulator's ticks ran late")

    def final_state(self) -> None:
        sup = self.loop.sup
        self.row["final_state"] = sup.state.name
        self.row["fault_kind"] = sup.active.kind.name if sup.active else "NONE"
        self.trip_cycle = sup.active.cycle if sup.active else -1

    def reset_check(self) -> None:
        loop, sim, sup = self.loop, self.sim, self.loop.sup
        self.injector.clear()
        if sim.estop.button_pressed:
            sim.estop.release()
        n = self.cycles(RESET_WINDOW_S)
        window = n * self.dt
        p0, v0 = sim.plant.pose(), math.hypot(*sim.plant.twist()[:3])
        self.run(window)
        p1, v1 = sim.plant.pose(), math.hypot(*sim.plant.twist()[:3])
        before = math.dist(p0[:3], p1[:3])
        # passive motion extrapolated: the speed gained in the window before may be gained again
        allowed = before * (1.0 + RESET_REL) + max(0.0, v1 - v0) * window + RESET_ABS_M
        loop.command("reset")
        volts = 0.0
        amps_on = False

        def watch() -> bool:
            nonlocal volts, amps_on
            volts = max(volts, max(abs(v) for v in loop.volts), max(abs(v) for v in sim.plant.voltages()))
            amps_on = amps_on or any(dr.amplifier_enabled for dr in sim.drives.drives)
            return False

        self.run(n * self.dt, until=watch)
        p2 = sim.plant.pose()
        after = math.dist(p1[:3], p2[:3])
        problems = []
        if sup.state is not State.DISABLED:
            problems.append(f"state {sup.state.name} after reset")
        if volts != 0.0:
            problems.append(f"{volts:.3f} V commanded")
        if amps_on:
            problems.append("an amplifier came on")
        if after > allowed:
            problems.append(f"moved {after * 1e6:.1f} um after vs {before * 1e6:.1f} um before "
                            f"(passive allowance {allowed * 1e6:.1f} um)")
        self.row["reset"] = "ok" if not problems else "; ".join(problems)
        self.row["reset_motion_um"] = {"before": round(before * 1e6, 2), "after": round(after * 1e6, 2),
                                       "allowed": round(allowed * 1e6, 2)}
        if problems:
            self.failures.append("reset: " + "; ".join(problems))

    # --- verdict ---------------------------------------------------------------------------------
    def _off_in_cycles(self, row: dict[str, Any], b: Bounds) -> bool:
        """Wall clock, over the ms bound: did the software disable in time and the host wake late?

        True when every amplifier went off within b.disabled_after_qs_cycles cycles of the quick stop
        and that many periods fit in the ms bound at this rate (the rest is the host's, reported as
        qs_to_off_host_late_ms). Lockstep has no host lateness: the ms bound alone.
        """
        n = b.disabled_after_qs_cycles
        cycles = row.get("qs_to_off_cycles")
        if self.lockstep or n is None or cycles is None:
            return False
        if n * self.period_ns / 1e6 > b.disabled_after_qs_ms:
            self.failures.append(f"{n} periods at {1e9 / self.period_ns:g} Hz exceed the {b.disabled_after_qs_ms:g} ms "
                                 "bound: run the drill at a higher rate")
            return True  # that failure says it
        if cycles > n:
            return False
        row["qs_to_off_verdict"] = (f"off {cycles} cycles after the quick stop (<= {n}); "
                                    f"{row['qs_to_off_host_late_ms']:.1f} ms of host lateness")
        return True

    def measure(self) -> None:
        d, obs, b, row = self.d, self.obs, self.d.bounds, self.row
        if obs.input is None:
            if not self.failures:
                self.failures.append("the fault never fired")
            return
        t_in = obs.input.clock_ns
        row["input_to_off_ms"] = _ms(t_in, obs.off_ns)
        row["input_to_still_ms"] = _ms(t_in, obs.still_ns)
        row["max_leg_speed_after_qs_mm_per_s"] = round(obs.max_speed_after_qs * 1000.0, 3)
        row["z_drop_mm"] = round((obs.z_at_input - self.z_end) * 1000.0, 3)
        row["max_force_after_N"] = round(obs.max_force_after, 2) if obs.max_force_after > -math.inf else None
        if d.special == "sigkill":
            return
        trip = self.trip_cycle
        row["detect_cycles"] = trip - obs.input_cycle if trip >= 0 else None
        row["qs_cycle_offset"] = obs.qs_cycle - trip if obs.qs_ns is not None and trip >= 0 else None
        row["input_to_qs_ms"] = _ms(t_in, obs.qs_ns)
        row["qs_to_off_ms"] = _ms(obs.qs_ns, obs.off_ns)
        if obs.qs_ns is not None and obs.off_cycle >= 0 and obs.off_ns is not None and obs.off_ns > obs.qs_ns:
            row["qs_to_off_cycles"] = obs.off_cycle - obs.qs_cycle
            # beyond those periods: the host's late wake-ups and skipped periods (wall clock)
            row["qs_to_off_host_late_ms"] = round(max(0.0, row["qs_to_off_ms"] - row["qs_to_off_cycles"]
                                                      * self.period_ns / 1e6), 3)
        if row.get("final_state") != d.expect_state or row.get("fault_kind") != d.expect_kind:
            self.failures.append(f"ended {row.get('final_state')}/{row.get('fault_kind')}, expected {d.expected_text}")
        if trip < 0:
            return
        dc = row["detect_cycles"]
        if b.detect_cycles is not None and dc > b.detect_cycles:
            self.failures.append(f"detected {dc} cycles after the input > {b.detect_cycles}")
        detect_ms = row["input_to_qs_ms"]  # the trip's cycle puts the quick stop out (wall clock: real time)
        if b.detect_ms is not None and (detect_ms is None or detect_ms > b.detect_ms):
            self.failures.append(f"quick stop {detect_ms} ms after the input > {b.detect_ms:.1f} ms")
        if obs.qs_ns is None:
            self.failures.append("no quick stop seen on the bus")
        elif row["qs_cycle_offset"] > b.qs_after_trip_cycles:
            self.failures.append(f"quick stop on the bus {row['qs_cycle_offset']} cycles after the trip "
                                 f"> {b.qs_after_trip_cycles}")
        if obs.off_ns is None:
            self.failures.append("amplifiers still on at the end")
        elif (obs.qs_ns is not None and row["qs_to_off_ms"] > b.disabled_after_qs_ms
              and not self._off_in_cycles(row, b)):
            self.failures.append(f"all drives disabled {row['qs_to_off_ms']:.1f} ms after the quick stop "
                                 f"> {b.disabled_after_qs_ms:g} ms")
        if b.still_after_qs_ms is not None and obs.qs_ns is not None:
            still = _ms(obs.qs_ns, obs.still_ns)
            if still is None or still > b.still_after_qs_ms:
                self.failures.append(f"legs not all below 1 mm/s within {b.still_after_qs_ms:g} ms of the quick stop "
                                     f"(got {still})")


class _SimRt:
    """A Clock over the simulator's clock for run_wallclock: sleeping to a deadline sets the time."""

    def __init__(self, clock: Any) -> None:  # noqa: ANN401 - hil_sim.simulator.SimClock
        self.clock = clock

    def ns(self) -> int:
        return self.clock.ns()

    def seconds(self) -> float:
        return self.clock.ns() * 1e-9

    def advance(self, dt_ns: int) -> None:
        self.clock.advance(dt_ns)

    def sleep_until(self, deadline_ns: int) -> None:
        if self.clock.t_ns < deadline_ns:
            self.clock.t_ns = deadline_ns


def check_telemetry(path: Path, cycles: int, trip_cycle: int, state: str, kind: str) -> str:
    """'ok' if telemetry.csv has rows 1..cycles without a gap and the trip cycle records state/kind."""
    if not path.exists():
        return "no telemetry.csv"
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) != FIELDS:
            return "header does not match telemetry.FIELDS"
        ci, si, fi = FIELDS.index("cycle"), FIELDS.index("state"), FIELDS.index("fault")
        expect = 1
        trip_row = None
        for row in reader:
            c = int(float(row[ci]))
            if c != expect:
                return f"gap: row for cycle {c}, expected {expect}"
            if c == trip_cycle:
                trip_row = row
            expect += 1
    if expect - 1 != cycles:
        return f"{expect - 1} rows for {cycles} cycles"
    if trip_cycle > 0:
        if trip_row is None:
            return f"no row for the trip cycle {trip_cycle}"
        st, fk = int(float(trip_row[si])), int(float(trip_row[fi]))
        if State(st).name != state or FaultKind(fk).name != kind:
            return f"trip cycle records {State(st).name}/{FaultKind(fk).name}"
    return "ok"


@dataclass
class DrillReport:
    mode: str
    rate_hz: float
    rows: list[dict[str, Any]] = field(default_factory=list)
    realtime: dict[str, list[str]] | None = None  # what RtHost applied / refused (wall clock with realtime)

    @property
    def passed(self) -> bool:
        return bool(self.rows) and all(r["passed"] for r in self.rows)

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"mode": self.mode, "rate_hz": self.rate_hz, "passed": self.passed, "drills": self.rows}
        if self.realtime is not None:
            out["realtime"] = self.realtime
        return out


def run_drill(drill: Drill, setup: Setup, folder: Path, *, lockstep: bool = True,
              realtime: bool = False, process_rate_hz: float = PROCESS_RATE_HZ,
              can_interface: str = "auto") -> dict[str, Any]:
    """One drill in a fresh session; returns its report row (passed, failures, measurements).

    `realtime`: controller.yaml's timing applied for the drill (after the session forked its
    telemetry drainer, which must not inherit SCHED_FIFO or the pinned CPU), released after.
    The two-process SIGKILL drill runs in wall clock whatever `lockstep` says, at `process_rate_hz`,
    over `can_interface` (auto: vcan if present, else udp_multicast), from the setup's config folder.
    """
    if drill.special == "sigkill_process":
        return run_process_drill(drill, Path(setup.devices_file).parent, folder, rate_hz=process_rate_hz,
                                 interface=can_interface, realtime=realtime)
    (folder / "config").mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    session = SimSession(setup, folder, lockstep=lockstep)
    runner = None
    try:
        runner = _Runner(drill, session, lockstep)
        host = rt.RtHost(setup.timing) if realtime else None
        try:
            if host is not None:
                r = host.apply()
                runner.row["realtime"] = {"applied": r.applied, "warnings": r.warnings}
            runner.execute()
        finally:
            if host is not None:
                host.release()
            runner.obs.close()
        runner.measure()
    finally:
        session.close()
    loop = session.loop
    row = runner.row
    last = runner.killed_cycle if runner.killed_cycle >= 0 else loop.cycle
    if drill.special == "sigkill":
        row["telemetry"] = check_telemetry(folder / "telemetry.csv", last, -1, "", "")
    else:
        # the row of the cycle the loop acted in (the trip cycle; for overruns, detected after the
        # cycle's record, the next one)
        acted = runner.obs.qs_cycle if runner.obs.qs_cycle > 0 else runner.trip_cycle
        row["telemetry"] = check_telemetry(folder / "telemetry.csv", last, acted, drill.expect_state,
                                           drill.expect_kind)
    if row["telemetry"] != "ok":
        runner.failures.append("telemetry: " + row["telemetry"])
    row.update(
        name=drill.name,
        what=drill.what,
        category=drill.category,
        expected=drill.expected_text,
        bounds={k: v for k, v in dataclasses.asdict(drill.bounds).items() if v is not None and v != math.inf},
        cycles=last,
        missed_deadlines=loop.missed_total,
        wall_s=round(time.monotonic() - t0, 2),
        failures=runner.failures,
        setup_failed=runner.setup_failed,
        passed=not runner.failures,
    )
    return {k: _json_value(v) for k, v in row.items()}


def _json_value(v: object) -> object:
    if isinstance(v, float):
        return round(v, 3) if math.isfinite(v) else None  # JSON has no NaN
    return v


def config_for_rate(rate_hz: float, base: Path = CONFIG_DIR) -> Path:
    """A temporary copy of the config folder with controller.yaml's rate_hz replaced (caller removes it)."""
    tmp = Path(tempfile.mkdtemp(prefix=f"rtcontrol-drill-{int(rate_hz)}hz-"))
    dst = tmp / "config"
    shutil.copytree(base, dst)
    ctl = dst / "controller.yaml"
    text, n = re.subn(r"(?m)^rate_hz:\s*\S+", f"rate_hz: {rate_hz:g}", ctl.read_text())
    if n != 1:
        raise ValueError(f"{ctl}: no top-level rate_hz line to replace")
    ctl.write_text(text)
    # the F/T software bias averages a number of samples: keep its duration (SimSession.prepare
    # allows 0.5 s for it), not its count
    dev = dst / "devices.yaml"
    m = re.search(r"(?m)^(\s+software_bias_samples:\s*)(\d+)", dev.read_text())
    base_rate = load_yaml(base / "controller.yaml").number("rate_hz")
    if m:
        samples = max(10, round(int(m.group(2)) * rate_hz / base_rate))
        dev.write_text(dev.read_text()[:m.start(2)] + str(samples) + dev.read_text()[m.end(2):])
    return dst


def run_drills(
    *,
    lockstep: bool = True,
    rate_hz: float | None = None,
    only: list[str] | None = None,
    out: Path | None = None,
    config_dir: Path = CONFIG_DIR,
    progress: Callable[[str], None] | None = None,
    realtime: bool = False,
    process_rate_hz: float = PROCESS_RATE_HZ,
    can_interface: str = "auto",
) -> DrillReport:
    """Every drill (or those named in `only`), each in its own session; wall clock at `rate_hz`.

    `realtime`: apply controller.yaml's timing section (SCHED_FIFO, affinity, mlockall, gc freeze,
    cpu_dma_latency) for the wall-clock drills, as the daemon does; what was refused is reported.
    The two-process SIGKILL drill always runs in wall clock, at `process_rate_hz`, over `can_interface`.
    """
    if not lockstep and rate_hz is None:
        rate_hz = WALLCLOCK_RATE_HZ
    cfg = config_for_rate(rate_hz, config_dir) if rate_hz is not None else config_dir
    base = Path(tempfile.mkdtemp(prefix="rtcontrol-drills-")) if out is None else Path(out)
    try:
        probe = Setup.load(cfg / "experiments" / FREE, cfg)
        drills = drills_for(probe)
        names = [d.name for d in drills]
        for n in only or []:
            if n not in names:
                raise ValueError(f"no drill named {n!r} (drills: {', '.join(names)})")
        report = DrillReport("lockstep" if lockstep else "wallclock", 1.0 / probe.law.dt)
        process = {"process_rate_hz": process_rate_hz, "can_interface": can_interface, "config_dir": config_dir}
        _run_all(report, drills, only, cfg, base, lockstep, progress, realtime and not lockstep, process)
        return report
    finally:
        if rate_hz is not None:
            shutil.rmtree(cfg.parent, ignore_errors=True)
        if out is None:
            shutil.rmtree(base, ignore_errors=True)


def _run_all(report: DrillReport, drills: tuple[Drill, ...], only: list[str] | None, cfg: Path, base: Path,
             lockstep: bool, progress: Callable[[str], None] | None, realtime: bool,
             process: dict[str, Any]) -> None:
    for d in drills:
        if only and d.name not in only:
            continue
        two = d.special == "sigkill_process"
        # the two-process drill makes its own copy (rate, channels) of the caller's config folder
        c = Path(process["config_dir"]) if two else cfg
        setup = Setup.load(c / "experiments" / d.experiment, c)
        folder = base / f"{d.name}-{'wallclock' if two else report.mode}"
        kw = {"lockstep": lockstep, "realtime": realtime, "process_rate_hz": process["process_rate_hz"],
              "can_interface": process["can_interface"]}
        row = run_drill(d, setup, folder, **kw)
        if row["setup_failed"] and (two or not lockstep):
            # the host stalled before the fault was injected (e.g. > drive_consumer_timeout without a
            # cycle): once more, and the report says so
            first = row["failures"]
            row = run_drill(d, setup, folder.with_name(folder.name + "-2"), **kw)
            row["first_attempt_failures"] = first
        if realtime and "realtime" in row:
            report.realtime = row.pop("realtime")
        report.rows.append(row)
        if progress:
            progress(f"{d.name}: {'pass' if row['passed'] else 'FAIL'}")


def _f(v: object, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec) if isinstance(v, float | int) else str(v)


def _sigkill_detail(r: dict[str, Any]) -> str:
    if r["name"] == "daemon_sigkill_model":
        return (f"kill->off {_f(r.get('kill_to_off_ms'))} ms, last heartbeat->off "
                f"{_f(r.get('last_heartbeat_to_off_ms'))} ms (sim ticks late <= {_f(r.get('sim_tick_late_ms'))})")
    return (f"kill->off {_f(r.get('kill_to_off_ms'))} ms (the sixth EMCY), last heartbeat->off "
            f"{_f(r.get('last_heartbeat_to_off_ms'))} ms, kill->last controller frame "
            f"{_f(r.get('kill_to_last_controller_frame_ms'), '.2f')} ms [{r.get('mode', '?')}, "
            f"{_f(r.get('rate_hz'), 'g')} Hz]")


def format_table(report: DrillReport) -> str:
    head = (f"{'drill':<22} {'result':<6} {'final state/fault':<36} {'detect':>6} {'in->QS':>7} {'QS+':>4} "
            f"{'QS->off':>8} {'in->off':>8} {'in->still':>9} {'reset':<5} telemetry")
    lines = [f"drills ({report.mode}, {report.rate_hz:g} Hz): "
             f"{sum(r['passed'] for r in report.rows)}/{len(report.rows)} passed; times in ms, detect in cycles",
             head, "-" * len(head)]
    if report.realtime is not None:
        lines[1:1] = [f"real-time: applied {', '.join(report.realtime['applied']) or 'nothing'}"] + [
            f"  warning: {w}" for w in report.realtime["warnings"]]
    for r in report.rows:
        if r["name"] in ("daemon_sigkill", "daemon_sigkill_model"):
            detail = _sigkill_detail(r)
            final = r.get("final_state", "?") + "/" + r.get("fault_kind", "?")
            lines.append(f"{r['name']:<22} {'pass' if r['passed'] else 'FAIL':<6} {final:<36} {detail}  "
                         f"telemetry {r['telemetry']}")
        else:
            lines.append(
                f"{r['name']:<22} {'pass' if r['passed'] else 'FAIL':<6} "
                f"{r.get('final_state', '?') + '/' + r.get('fault_kind', '?'):<36} {_f(r.get('detect_cycles')):>6} "
                f"{_f(r.get('input_to_qs_ms')):>7} {_f(r.get('qs_cycle_offset')):>4} {_f(r.get('qs_to_off_ms')):>8} "
                f"{_f(r.get('input_to_off_ms')):>8} {_f(r.get('input_to_still_ms')):>9} "
                f"{'ok' if r.get('reset') == 'ok' else 'FAIL':<5} {r['telemetry']}")
        if "qs_to_off_verdict" in r:  # wall clock: over the ms bound by the host's lateness, not the software's
            lines.append(f"    QS->off: {r['qs_to_off_verdict']}")
        for problem in r["failures"]:
            lines.append(f"    ! {problem}")
    return "\n".join(lines)
