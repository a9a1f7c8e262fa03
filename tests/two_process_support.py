"""Shared by tests/test_two_processes.py (localcan) and tests/vcan (SocketCAN): one experiment
in-process and across processes (`hil-sim serve` + `rtcontrol run --sim-info`), compared."""

from __future__ import annotations

import csv
from pathlib import Path

from hil_sim.spawn import SimulatorChild
from rtcontrol.runs.run import run_experiment

# Real time differs between the runs; everything else in a record must be equal.
TIMING_COLUMNS = {"wakeup_latency_us", "compute_us"}


def short_fig9(config: Path, folder: Path, duration_s: float, surface_mm: float | None = None) -> Path:
    """Fig 9 cut to `duration_s`; `surface_mm`: the sponge that high (the reference pose 2 mm past it), so a
    short run touches early (the shipped law approaches a 5 N contact at ~8 mm/s: Fig 9's 9 mm at ~1.1 s)."""
    text = (config / "experiments" / "fig9-sponge-5N.yaml").read_text()
    assert "duration_s: 2.0" in text
    text = text.replace("duration_s: 2.0", f"duration_s: {duration_s}")
    if surface_mm is not None:
        assert "pose: {z_mm: 11.0}" in text and "object: {z_mm: 9.0," in text
        text = text.replace("pose: {z_mm: 11.0}", f"pose: {{z_mm: {surface_mm + 2.0}}}")
        text = text.replace("object: {z_mm: 9.0,", f"object: {{z_mm: {surface_mm},")
    path = folder / "fig9-short.yaml"
    path.write_text(text + f"\nplatform: {config / 'platform.yaml'}\ncontroller: {config / 'controller.yaml'}\n")
    return path


def telemetry(folder: Path) -> list[dict[str, str]]:
    with open(folder / "telemetry.csv", newline="") as f:
        return list(csv.DictReader(f))


def first_difference(a: list[dict[str, str]], b: list[dict[str, str]]) -> str | None:
    for name, rows in (("in-process", a), ("across processes", b)):
        cycles = [int(float(r["cycle"])) for r in rows]
        if cycles != list(range(1, len(cycles) + 1)):  # e.g. rows written twice (the drainer, docs/vcan.md)
            at = next(i for i, c in enumerate(cycles) if c != i + 1)
            return f"{name}: telemetry.csv row {at + 1} is cycle {cycles[at]}, not one record per cycle"
    if len(a) != len(b):
        return f"{len(a)} rows in-process, {len(b)} across processes"
    for ra, rb in zip(a, b, strict=True):
        diff = {k: (ra[k], rb[k]) for k in ra if k not in TIMING_COLUMNS and ra[k] != rb[k]}
        if diff:
            return f"cycle {ra['cycle']}: {dict(list(diff.items())[:6])}"
    return None


def compare_runs(config: Path, tmp: Path, duration_s: float,
                 surface_mm: float | None = None) -> tuple[dict, dict, str | None]:
    """Both runs; the first differing telemetry record of the whole run (None: every record equal)."""
    exp = short_fig9(config, tmp, duration_s, surface_mm)
    local = run_experiment(exp, tmp / "local", plot=False, config_dir=config)
    with SimulatorChild(config, exp, lockstep=True) as sim:
        remote = run_experiment(exp, tmp / "remote", plot=False, config_dir=config, sim_info=sim.info)
    return local.summary, remote.summary, first_difference(telemetry(local.folder), telemetry(remote.folder))
