"""The in-process drills whose input is not a simulator fault: overruns, a stall, a NaN sample, the modelled kill.

`overrun_burst` makes every cycle take 2.5 periods and runs the loop's own wall-clock policy (the
one periodic timer) until the supervisor trips; in lockstep on the simulator's clock, where sleeping
sets the time. `stall` does the same with one cycle that takes longer than the feedback timeouts.
`NonFiniteFt` hands the loop NaN F/T samples (the RDT wire carries int32 counts, so a NaN can only
come from the controller's side: calibration, bias, frames, the filter). `model_kill` stops the
controller dead and keeps the simulator running without it.
"""

from __future__ import annotations

import time
from typing import Any

from rtcontrol.control.supervisor import State
from rtcontrol.core.clock import MonotonicClock
from rtcontrol.lab.drills.definitions import Bounds
from rtcontrol.lab.drills.observer import Observer, ms_between
from rtcontrol.runtime.devices import ForceSensorPort, FtReading
from rtcontrol.runtime.loop import ControlLoop
from rtcontrol.runtime.timer import PeriodicTimer


def overrun_burst(loop: ControlLoop, sim_clock: Any, obs: Observer, lockstep: bool) -> None:  # noqa: ANN401
    """Each cycle takes 2.5 periods until the supervisor trips (lockstep: on the simulated clock)."""
    sup = loop.sup
    real_step = loop.step
    period = loop.period_ns
    limit = sup.limits.overruns_in_a_row
    first = [True]

    def slow_step() -> None:
        if first[0]:
            first[0] = False
            obs.mark_input(sim_clock.ns(), loop.cycle + 1)
        real_step()
        if lockstep:
            sim_clock.advance(int(2.5 * period))
        else:
            time.sleep(2.5 * period / 1e9)

    saved_adv, saved_lockstep = loop.advance_clock, loop.lockstep
    loop.step = slow_step  # type: ignore[method-assign]
    try:
        timer_clock = None
        if lockstep:  # run_wallclock's policy on the simulated clock: sleeping = setting the clock
            timer_clock = sim_clock  # a SteppedClock: sleeping to a deadline sets the time
            loop.advance_clock = None

        def check() -> bool:
            obs.tick()
            return sup.state is State.FAULT

        loop.run_wallclock(limit + 10, until=check, clock=timer_clock)
    finally:
        del loop.step
        loop.advance_clock, loop.lockstep = saved_adv, saved_lockstep


def stall(loop: ControlLoop, sim_clock: Any, obs: Observer, lockstep: bool, stall_periods: float) -> None:  # noqa: ANN401
    """One cycle takes `stall_periods` periods (the real-time process stalled), then the loop runs on.

    Lockstep: on the simulated clock (the simulator does not advance in the stall, as the embedded one
    in wall clock does not: its plant steps per SYNC). The supervisor must trip after that cycle.
    """
    sup = loop.sup
    real_step = loop.step
    period = loop.period_ns
    first = [True]

    def slow_step() -> None:
        if not first[0]:
            real_step()
            return
        first[0] = False
        obs.mark_input(sim_clock.ns(), loop.cycle + 1)
        real_step()
        if lockstep:
            sim_clock.advance(int(stall_periods * period))
        else:
            time.sleep(stall_periods * period / 1e9)

    saved_adv, saved_lockstep = loop.advance_clock, loop.lockstep
    loop.step = slow_step  # type: ignore[method-assign]
    try:
        timer_clock = None
        if lockstep:
            timer_clock = sim_clock
            loop.advance_clock = None

        def check() -> bool:
            obs.tick()
            return sup.state is State.FAULT or not first[0] and loop.cycle > obs.input_cycle + 10

        loop.run_wallclock(20, until=check, clock=timer_clock)
    finally:
        del loop.step
        loop.advance_clock, loop.lockstep = saved_adv, saved_lockstep


class _NanSample:
    """An F/T reading with every axis NaN; age, fault and status copied from the real one."""

    def __init__(self) -> None:
        nan = float("nan")
        self.sensor = [nan] * 6
        self.wrench = [nan] * 6
        self.fz_base = nan
        self.age = 0
        self.fault = 0
        self.status = 0


class NonFiniteFt:
    """The loop's F/T device with its next `samples` readings NaN on every axis (then the real ones)."""

    def __init__(self, inner: ForceSensorPort, samples: int) -> None:
        self.inner = inner
        self.left = samples
        self._nan = _NanSample()

    @property
    def fault(self) -> int:
        return self.inner.fault

    @property
    def biasing(self) -> bool:
        return self.inner.biasing

    def read(self, orientation: Any = None) -> FtReading:  # noqa: ANN401 - as ForceSensorPort.read
        s = self.inner.read(orientation)
        if self.left <= 0:
            return s
        self.left -= 1
        n = self._nan
        n.age, n.fault, n.status = s.age, s.fault, s.status
        return n

    def reset_fault(self) -> bool:
        return self.inner.reset_fault()

    def close(self) -> None:
        self.inner.close()


def model_kill(sim: Any, obs: Observer, period_ns: int, cycles: int, lockstep: bool,  # noqa: ANN401 - Simulator
               bounds: Bounds) -> tuple[dict[str, Any], list[str]]:
    """The controller stops dead; the simulator keeps running on its clock without it, up to `cycles`
    periods or until every amplifier is off and the legs have stopped. Returns (row fields, failures)."""
    kill_ns = sim.clock.ns()
    obs.mark_input(kill_ns, obs.loop.cycle)
    dt = period_ns * 1e-9
    # lockstep: sleeping to the deadline advances the simulated clock one period
    timer = PeriodicTimer(period_ns, sim.clock if lockstep else MonotonicClock())
    late_ns = 0  # wall clock: how late the simulator's own ticks ran (a loaded host delays the emulated drives)
    skipped = 0
    for _ in range(cycles):
        late_ns = max(late_ns, timer.wait())
        sim.after_sync()  # events, boards, drives' poll (heartbeat consumer), F/T
        # no SYNC reaches the drives: the plant moves on what they apply, over every period that passed
        sim.plant.advance(dt * (1 + skipped))
        obs.check_speed(sim.clock.ns(), obs.off_ns is not None)
        obs.tick()
        if obs.off_ns is not None and obs.still_ns is not None:
            break
        skipped = timer.finish()
    drives = sim.drives.drives
    faulted = all(dr.state.name == "FAULT" for dr in drives)
    codes = {dr.error_code for dr in drives}
    row: dict[str, Any] = dict(
        final_state="DRIVES_FAULT" if faulted else "DRIVES_" + "/".join(sorted({dr.state.name for dr in drives})),
        fault_kind="/".join(f"EMCY_{c:04X}" for c in sorted(codes)),
        kill_to_off_ms=ms_between(kill_ns, obs.off_ns),
        last_heartbeat_to_off_ms=ms_between(obs.last_ctrl_hb_ns, obs.off_ns),
        kill_to_still_ms=ms_between(kill_ns, obs.still_ns),
        sim_tick_late_ms=late_ns / 1e6,
        reset="n/a (a restarted daemon comes up DISABLED; service tests)",
    )
    failures = []
    off = row["kill_to_off_ms"]
    if off is None:
        failures.append(f"amplifiers still on {cycles * dt:g} s after the kill")
    elif bounds.off_after_kill_ms is not None and off > bounds.off_after_kill_ms + late_ns / 1e6:
        failures.append(f"kill -> amplifiers off {off:.1f} ms > {bounds.off_after_kill_ms:.1f} ms "
                        f"+ {late_ns / 1e6:.1f} ms the simulator's ticks ran late")
    return row, failures
