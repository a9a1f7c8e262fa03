"""`rtcontrol bench --json`: hot-path figures of every part, measured in one run on this host.

Each part owns a `bench() -> dict[str, float]` next to its code (the drivers' beside their emulators,
in hil_sim.benches); this module only runs them and merges the figures, so peers (e.g. scikit-fuzzy
against our fuzzy inference) share one run.
"""

from __future__ import annotations

import importlib
import json
import os
import platform as host
import sys
import time
from collections.abc import Callable

# (module, what it measures): the module's bench(), or "module:function". Parts are imported lazily so one slow
# import does not skew another. The simulator's benches (each driver against its emulator) are reached through
# rtcontrol.runs.sim.benches, the one place rtcontrol imports hil_sim.
PARTS: tuple[tuple[str, str], ...] = (
    ("rtcontrol.lab.model_bench", "kinematics and control-law maths"),
    ("rtcontrol.lab.fuzzy_bench", "fuzzy inference against scikit-fuzzy"),
    ("rtcontrol.runs.sim.benches:plant", "HIL plant: lockstep 1 kHz, 5 kHz physics, real-time factor"),
    ("rtcontrol.runs.sim.benches:can", "CAN leg drives cycle on the inproc bus (and python-can virtual)"),
    ("rtcontrol.runs.sim.benches:netft", "Net F/T sample read, transform and filter"),
    ("rtcontrol.lab.loop_bench", "whole control cycle, lockstep against the embedded simulator"),
    ("rtcontrol.runs.sim.benches:estop", "e-stop board poll over a pty"),
    ("rtcontrol.runs.sim.benches:haptic", "haptic bridge poll, mapping and force feedback over a pty"),
)


def run(parts: tuple[tuple[str, str], ...] = PARTS, progress: Callable[[str], None] | None = None) -> dict:
    figures: dict[str, object] = {}
    for module, what in parts:
        if progress:
            progress(f"bench: {what} ({module})")
        t0 = time.perf_counter()
        name, _, function = module.partition(":")
        result = getattr(importlib.import_module(name), function or "bench")()
        figures.update({k: round(v, 3) if isinstance(v, float) else v for k, v in result.items()})
        if progress:
            progress(f"bench:   done in {time.perf_counter() - t0:.1f} s")
    figures["host"] = {
        "python": sys.version.split()[0],
        "machine": host.machine(),
        "cpus": os.cpu_count(),
        "calibration_us": round(calibration_us(), 3),
    }
    return figures


CALIBRATION = "sum(x * 1.0001 for x in a)", "a = [1.0] * 36"


def calibration_us() -> float:
    """This host's pure-Python speed now: best of 5 x 20000 runs of CALIBRATION (us per run).

    Figures from hosts (or hours: a shared VM's speed drifts ~2x) compare after dividing by it; the
    docs quote it as `python3 -m timeit -s 'a=[1.0]*36' 'sum(x*1.0001 for x in a)'`.
    """
    import timeit

    stmt, setup = CALIBRATION
    return min(timeit.repeat(stmt, setup, number=20000, repeat=5)) / 20000 * 1e6


def main(as_json: bool) -> int:
    figures = run(progress=lambda m: print(m, file=sys.stderr))
    if as_json:
        print(json.dumps(figures, sort_keys=True))
    else:
        for key, value in sorted(figures.items()):
            print(f"{key:28s} {value}")
    return 0
