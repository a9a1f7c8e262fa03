"""The in-process drills whose input is not a simulator fault: the overrun burst and the modelled kill.

`overrun_burst` makes every cycle take 2.5 periods and runs the loop's own wall-clock policy (the
one periodic timer) until the supervisor trips; in lockstep on the simulator's clock, where sleeping
sets the time. `model_kill` stops the controller dead and keeps the simulator running without it.
"""

from __future__ import annotations

import time
from typing import Any

from rtcontrol.control.supervisor import State
from rtcontrol.core.clock import MonotonicClock
from rtcontrol.lab.drills.definitions import Bounds
from rtcontrol.lab.drills.observer import Observer, ms_between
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
