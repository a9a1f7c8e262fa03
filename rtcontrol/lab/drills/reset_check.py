"""After a drill: with the cause cleared, `reset` must reach DISABLED and must not move the platform.

Over the N = RESET_WINDOW_S cycles from the reset command the loop must command 0 V, no amplifier may
come on, and the plate's displacement d_after must not exceed its displacement d_before over the N
cycles before the command plus what the speed it gained in that window would add again, with a little
slack: d_after <= d_before (1 + RESET_REL) + max(0, v1 - v0) T + RESET_ABS_M (v0, v1 the plate's speed
at the before-window's ends, T the window): passive sinking or falling only, nothing driven.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from rtcontrol.control.supervisor import State
from rtcontrol.runtime.loop import ControlLoop

RESET_WINDOW_S = 0.05  # N cycles before / after the reset command
RESET_REL = 0.1  # slack on the passive-motion allowance: the fall's acceleration still changes a little
RESET_ABS_M = 20e-6  # and absolute (numerical noise, encoder quantisation)


def check_reset(loop: ControlLoop, sim: Any, run: Callable[..., int], n: int,  # noqa: ANN401 - Simulator
                dt: float) -> tuple[dict[str, Any], list[str]]:
    """Release the button, watch n cycles, reset, watch n cycles; `run(seconds, until=...)` runs the loop.

    Returns the row's `reset` / `reset_motion_um` fields and the problems found (empty: ok).
    """
    if sim.estop.button_pressed:
        sim.estop.release()
    window = n * dt
    p0, v0 = sim.plant.pose(), math.hypot(*sim.plant.twist()[:3])
    run(window)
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

    run(n * dt, until=watch)
    p2 = sim.plant.pose()
    after = math.dist(p1[:3], p2[:3])
    problems = []
    if loop.sup.state is not State.DISABLED:
        problems.append(f"state {loop.sup.state.name} after reset")
    if volts != 0.0:
        problems.append(f"{volts:.3f} V commanded")
    if amps_on:
        problems.append("an amplifier came on")
    if after > allowed:
        problems.append(f"moved {after * 1e6:.1f} um after vs {before * 1e6:.1f} um before "
                        f"(passive allowance {allowed * 1e6:.1f} um)")
    row = {"reset": "ok" if not problems else "; ".join(problems),
           "reset_motion_um": {"before": round(before * 1e6, 2), "after": round(after * 1e6, 2),
                               "allowed": round(allowed * 1e6, 2)}}
    return row, problems
