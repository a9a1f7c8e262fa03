"""One in-process drill in one session: arm, reach the phase, inject, settle, reset, measure.

The input fires in the simulator's after-SYNC hook of cycle k (before the controller reads), so "the
same cycle" is 0. What is measured is seen from outside the controller (rtcontrol.lab.drills.observer);
the overrun burst and the modelled kill are in rtcontrol.lab.drills.special, the reset check in
rtcontrol.lab.drills.reset_check.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

from rtcontrol.control.control_law import Phase
from rtcontrol.control.supervisor import State
from rtcontrol.lab.drills.definitions import FT_NAN_SAMPLES, STALL_EXTRA_PERIODS, Bounds, Drill
from rtcontrol.lab.drills.observer import STILL_M_PER_S, Observer, ms_between
from rtcontrol.lab.drills.reset_check import RESET_WINDOW_S, check_reset
from rtcontrol.lab.drills.special import NonFiniteFt, model_kill, overrun_burst, stall
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.sim.faults import FaultInjector

SETTLE_MAX_S = 0.25  # after the trip: until every amplifier is off and the legs have stopped, at most this
KILL_WATCH_S = 0.5  # the modelled kill: the simulator runs on without the controller this long at most


class DrillRunner:
    """One drill in one session: phases, injection, settle, reset, measurements (the row and failures)."""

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
        self._real_ft: Any = None  # the loop's F/T device while the NaN drill stands in for it
        # wall clock: each cycle's busy time, from its deadline (its start) to the end of the drill's own check
        # (wake-up, the controller, the embedded simulator's step, the observer): what the period leaves over
        self.busy_ns: list[int] = []

    def cycles(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.dt)))

    def run(self, seconds: float, until: Callable[[], bool] | None = None) -> int:
        obs = self.obs
        loop = self.loop
        busy, now = self.busy_ns, self.s.clock.ns

        def check() -> bool:
            obs.tick()
            if not self.lockstep:
                busy.append(now() - loop.deadline_ns)
            return until is not None and until()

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
        self.obs.listen()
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
            overrun_burst(loop, self.sim.clock, self.obs, self.lockstep)
        elif d.special == "stall":
            periods = sup.limits.feedback_timeout_periods + STALL_EXTRA_PERIODS
            stall(loop, self.sim.clock, self.obs, self.lockstep, periods)
        elif d.special == "ft_nan":  # read in the next cycle, as the software e-stop's command
            self._real_ft = loop.dev.ft
            loop.dev.ft = NonFiniteFt(self._real_ft, FT_NAN_SAMPLES)
            self.obs.mark_input(self.sim.clock.ns() + (self.period_ns if self.lockstep else 0), loop.cycle + 1)
            self.run(1.0, until=lambda: sup.state in (State.FAULT, State.ESTOP))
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

    def kill(self) -> None:
        """The modelled daemon death: the loop stops, the simulator runs on."""
        self.killed_cycle = self.loop.cycle
        row, failures = model_kill(self.sim, self.obs, self.period_ns, self.cycles(KILL_WATCH_S), self.lockstep,
                                   self.d.bounds)
        self.z_end = self.sim.plant.pose()[2]
        self.row.update(row)
        self.failures += failures

    def settle(self) -> None:
        obs = self.obs
        self.run(SETTLE_MAX_S, until=lambda: obs.off_ns is not None and obs.still_ns is not None)
        self.run(0.02)
        self.z_end = self.sim.plant.pose()[2]

    def final_state(self) -> None:
        sup = self.loop.sup
        self.row["final_state"] = sup.state.name
        self.row["fault_kind"] = sup.active.kind.name if sup.active else "NONE"
        self.trip_cycle = sup.active.cycle if sup.active else -1

    def reset_check(self) -> None:
        self.injector.clear()
        if self._real_ft is not None:  # the NaN samples' cause cleared
            self.loop.dev.ft = self._real_ft
        row, problems = check_reset(self.loop, self.sim, self.run, self.cycles(RESET_WINDOW_S), self.dt)
        self.row.update(row)
        if problems:
            self.failures.append("reset: " + "; ".join(problems))

    def busy_figures(self) -> dict[str, float] | None:
        """Wall clock: p50 / p99 / max of the cycles' busy time (us; see busy_ns) and the period, or None."""
        if not self.busy_ns:
            return None
        v = sorted(self.busy_ns)
        p99 = v[min(len(v) - 1, int(0.99 * len(v)))]
        return {"p50": round(v[len(v) // 2] / 1000, 1), "p99": round(p99 / 1000, 1), "max": round(v[-1] / 1000, 1),
                "period": round(self.period_ns / 1000, 1)}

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
        row["input_to_off_ms"] = ms_between(t_in, obs.off_ns)
        row["input_to_still_ms"] = ms_between(t_in, obs.still_ns)
        row["max_leg_speed_after_qs_mm_per_s"] = round(obs.max_speed_after_qs * 1000.0, 3)
        row["z_drop_mm"] = round((obs.z_at_input - self.z_end) * 1000.0, 3)
        row["max_force_after_N"] = round(obs.max_force_after, 2) if obs.max_force_after > -math.inf else None
        if d.special == "sigkill":
            return
        trip = self.trip_cycle
        row["detect_cycles"] = trip - obs.input_cycle if trip >= 0 else None
        row["qs_cycle_offset"] = obs.qs_cycle - trip if obs.qs_ns is not None and trip >= 0 else None
        row["input_to_qs_ms"] = ms_between(t_in, obs.qs_ns)
        row["qs_to_off_ms"] = ms_between(obs.qs_ns, obs.off_ns)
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
            still = ms_between(obs.qs_ns, obs.still_ns)
            if still is None or still > b.still_after_qs_ms:
                self.failures.append(f"legs not all below 1 mm/s within {b.still_after_qs_ms:g} ms of the quick stop "
                                     f"(got {still})")
