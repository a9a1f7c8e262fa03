"""The simulator's own sections, parsed by the simulator's parsers so check-config and runs refuse what
`hil-sim` would: platform.yaml `simulation:`, an experiment's `environment:` (objects, scripted stylus,
the plant's deviations) and its `faults:`. The one module of rtcontrol.runs.sim that rtcontrol.runs.setup imports."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hil_sim.contact import parse_environment
from hil_sim.plant import load_simulation
from hil_sim.plant_overrides import parse_plant
from hil_sim.sensors import FtSampler
from rtcontrol.core.config import Section
from rtcontrol.runs.sim.faults import load_faults


def check_simulation(platform_file: str | Path) -> None:
    """platform.yaml `simulation:` (physics and the simulated F/T sensor), as `Simulator` reads it."""
    platform, _, sim = load_simulation(platform_file)
    FtSampler.from_section(sim.section("ft_sensor", {}), platform.ft_sensor)


def check_environment(environment: Mapping[str, Any], file: str) -> None:
    """An experiment's `environment:`, as `Simulator` reads it (its `haptic:` stylus script included)."""
    env = dict(environment)
    stylus = env.pop("haptic", None)
    if "plant" in env:  # the simulated plant's deviations from platform.yaml
        parse_plant(Section({"plant": env.pop("plant")}, file, "environment"))
    parse_environment(Section(env, file, "environment"))
    if stylus is not None:
        from hil_sim.simulator import parse_stylus  # the emulators: only for experiments that script a stylus

        parse_stylus(Section({"haptic": stylus}, file, "environment"), "haptic")


def check_faults(experiment_file: str | Path) -> None:
    """An experiment's `faults:` (fault injection), by the simulator's light schema."""
    load_faults(experiment_file)
