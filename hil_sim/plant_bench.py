"""Plant speed figure for ``rtcontrol bench --json``: simulated seconds per wall-clock second.

Lockstep at the 1 kHz control rate with the configured physics sub-steps (config/platform.yaml
``simulation:``, default 5 kHz), on a working load: amplifiers on, voltages changing every period,
the tool pressing the paper's sponge (so the contact path runs too).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from hil_sim.contact import ContactObject
from hil_sim.plant import StewartPlant, load_simulation
from rtcontrol.core.paths import CONFIG_DIR

_CONFIG = CONFIG_DIR / "platform.yaml"


def bench(periods: int = 3000, control_period_s: float = 0.001, config: str | Path = _CONFIG) -> dict[str, float]:
    """plant_rtf (median period), plus the median and p99 cost of one control period in us."""
    platform, sim, _ = load_simulation(config)
    plant = StewartPlant(platform, sim, [ContactObject(z=-0.0005, stiffness=4700.0, damping=50.0)])
    plant.set_state(platform.home)
    hold = plant.holding_voltages()
    plant.set_all_enabled(True)
    volts = [0.0] * 6
    costs = []
    clock = time.perf_counter_ns
    for k in range(periods + 100):
        s = 0.3 * math.sin(k * 0.01)
        for i in range(6):
            volts[i] = hold[i] + s
        t0 = clock()
        plant.set_voltages(volts)
        plant.advance(control_period_s)
        costs.append(clock() - t0)
    costs = sorted(costs[100:])  # skip warm-up
    median_ns = costs[len(costs) // 2]
    return {
        "plant_rtf": control_period_s * 1e9 / median_ns,
        "plant_period_us_p50": median_ns / 1000.0,
        "plant_period_us_p99": costs[int(0.99 * (len(costs) - 1))] / 1000.0,
    }


if __name__ == "__main__":
    print(bench())
