"""The tuned controller file, its comment header and <out>.meta.yaml."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import yaml

from rtcontrol.core import overlay
from rtcontrol.lab.tuning.config import TuningError
from rtcontrol.lab.tuning.controller import load_controller
from rtcontrol.lab.tuning.tuner import TuneResult, round_or_none


def write_gains(out: str | Path, controller_file: str | Path, result: TuneResult, record: dict[str, Any]) -> Path:
    """The controller file with the tuned values, a comment header recording how, and <out>.meta.yaml.

    Written from the parsed controller file (rtcontrol.core.overlay), so every other value is the
    source's and its comments are not carried over; the result is re-read and checked.
    """
    out = Path(out)
    data = overlay.load(controller_file)
    for key in result.gains:
        section = key.partition(".")[0]
        if not isinstance(data.get(section), dict):
            raise TuningError(f"{key}: no top-level '{section}:' section in the controller file")
    # create=True: a gain the source leaves at its default is written in, inside its existing section
    tuned = overlay.apply(data, result.gains, create=True, where=str(controller_file))
    header = "\n".join([f"Tuned by `rtcontrol tune` (PSO on the lockstep simulator) from {controller_file};",
                        f"record in {out.name}.meta.yaml.", *yaml.safe_dump(record, sort_keys=False).splitlines()])
    overlay.dump(tuned, out, header)
    loaded = load_controller(out)
    for key, value in result.gains.items():
        sec, _, name = key.partition(".")
        if float(loaded[sec][name]) != value:
            raise TuningError(f"{out}: {key} did not round-trip ({loaded[sec][name]!r} != {value!r})")
    meta = out.with_name(out.name + ".meta.yaml")
    meta.write_text(yaml.safe_dump({"tuning": record}, sort_keys=False))
    return out


def record(result: TuneResult, *, seed: int, swarm: int, iterations: int, executor: str,
           controller: str, tuning_file: str, force_gains: bool, resumed_from: str | None = None) -> dict[str, Any]:
    """The tuning record; `executor` as Executor.describe() states it (the real worker count)."""
    rec = {
        "cost": round_or_none(result.cost),
        "cost_units": "um (leg RMS; force terms weighted into um)",
        "start_gains": result.start_gains,
        "start_cost": round_or_none(result.start_cost),
        "gains": result.gains,
        "seed": seed,
        "method": f"PSO, swarm {swarm}, {iterations} swarm evaluations, {result.evaluations} simulator runs",
        "executor": executor,
        "wall_s": round(result.wall_s, 1),
        "force_gains": force_gains,
        "controller": str(controller),
        "tuning_config": str(tuning_file),
        "history": [round_or_none(h) for h in result.history],
        "scenarios": result.details,
        "host": os.uname().nodename,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if resumed_from is not None:
        rec["resumed_from"] = resumed_from  # wall_s then counts the checkpointed part as well
    return rec
