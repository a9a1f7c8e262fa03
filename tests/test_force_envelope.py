"""Issue 18's coarse envelope grid in lockstep: every cell inside its bounds, with the shipped config.

20 cells of the force-control envelope (rtcontrol.lab.tuning.envelope_sweep PRESETS["coarse"]): object
stiffness 500-50 000 N/m x force reference 0.5-50 N (both ends of both ranges), compression f_r / K_e up
to 12 mm, the object's surface 2, 8 and 14 mm above home, the reference pose 2 mm short of it (the search
move must find the surface: 7 cells), 1 mm or 4 mm past it. Each
cell is fig9-sponge-5N.yaml with the object, the force and the pose replaced, run just long enough to
judge (approach + the settling bound + the 0.5 s steady-state window). Per cell, after first contact:
overshoot <= max(0.5 N, 10 % f_r), steady-state error <= max(0.05 N, 1 % f_r), settling <= 0.3 s +
compression / (50 mm/s), no fault, no e-stop (rtcontrol.lab.tuning.envelope.judge).

The grid runs once per session, over a process pool (2 workers: CI's cores), before the per-cell asserts;
the same grid is `rtcontrol sweep config/experiments/fig9-sponge-5N.yaml --envelope coarse`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from rtcontrol.lab import tuning
from rtcontrol.lab.tuning import envelope, envelope_sweep

CONFIG = Path(__file__).resolve().parents[1] / "config"
BASE = CONFIG / "experiments" / "fig9-sponge-5N.yaml"
GRID = envelope_sweep.PRESETS["coarse"]
CELLS = envelope_sweep.cells(GRID)
WORKERS = 2


def test_the_coarse_grid_spans_the_envelope() -> None:
    ks = {c.stiffness_N_per_m for c in CELLS}
    fs = {c.force_N for c in CELLS}
    assert len(CELLS) >= 20
    assert min(ks) == envelope.STIFFNESS_RANGE_N_PER_M[0] and max(ks) == envelope.STIFFNESS_RANGE_N_PER_M[1]
    assert min(fs) == envelope.FORCE_RANGE_N[0] and max(fs) == envelope.FORCE_RANGE_N[1]
    assert {c.surface_mm for c in CELLS} >= set(envelope.SURFACE_RANGE_MM)
    assert max(c.compression_mm for c in CELLS) == pytest.approx(10.0)  # 50 N on 5000 N/m
    assert all(c.compression_mm <= envelope.MAX_COMPRESSION_MM for c in CELLS)
    # the stiffest object at the smallest and the largest force, the softest at the smallest
    assert {(50000.0, 0.5), (50000.0, 50.0), (500.0, 0.5)} <= {(c.stiffness_N_per_m, c.force_N) for c in CELLS}
    # reference poses short of the surface (position control alone never touches) and past it
    assert min(c.ref_above_mm for c in CELLS) < 0 < max(c.ref_above_mm for c in CELLS)


def test_a_reference_below_home_gets_the_way_out_and_back_in_its_run() -> None:
    speed = 5.0  # mm/s
    at_home = envelope.Cell(500.0, 0.5, 2.0, -2.0)  # reference z 0: the approach is the surface's 2 mm
    below = envelope.Cell(500.0, 0.5, 2.0, -3.0)  # reference z -1 mm: 1 mm away from the surface and back
    assert envelope.duration_s(below, speed) - envelope.duration_s(at_home, speed) == pytest.approx(
        2 * 1.0 / speed, abs=0.05)  # rounded up to 50 ms


@pytest.fixture(scope="module")
def results() -> dict[str, dict[str, Any]]:
    cfg = tuning.TuningConfig.from_yaml(CONFIG / "tuning.yaml")
    paths = tuning.Paths(str(CONFIG / "controller.yaml"), str(CONFIG))
    with tuning.Executor("process", WORKERS) as ex:
        result = envelope_sweep.run_envelope(BASE, GRID, paths, cfg, executor=ex, progress=False)
    assert [(r["stiffness_N_per_m"], r["force_N"]) for r in result.rows] == \
        [(c.stiffness_N_per_m, c.force_N) for c in CELLS]
    return {c.label: r for c, r in zip(result.cells, result.rows, strict=True)}


@pytest.mark.parametrize("cell", CELLS, ids=[c.label for c in CELLS])
def test_cell_inside_the_envelope_bounds(results: dict[str, dict[str, Any]], cell: envelope.Cell) -> None:
    r = results[cell.label]
    assert r["contact_time_s"] is not None, f"{cell.label}: no contact"
    assert r["pass"], f"{cell.label}: {r['reasons']}"
    b = envelope.bounds(cell.force_N, cell.stiffness_N_per_m)
    assert r["final_state"] not in ("FAULT", "ESTOP") and not r["fault"]
    assert r["overshoot_N"] <= b.overshoot_N
    assert r["settling_time_s"] is not None and r["settling_time_s"] <= b.settling_time_s
    assert r["steady_state_error_N"] <= b.steady_state_error_N
