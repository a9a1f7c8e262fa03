"""The envelope sweep (`rtcontrol sweep EXPERIMENT --envelope`): issue 18's grid, run, tabled and mapped.

A grid is stiffness x force, each cell with a surface height and a reference pose offset above the
surface; cells whose compression f_r / K_e exceeds the envelope's 12 mm are skipped (outside the
envelope, and mostly outside the workspace too). Presets spread the surface heights and offsets
round-robin over the stiffness x force cells, so every value appears without multiplying the cell
count; explicit grids (`surfaces`/`offsets` with `spread=False`) take the full product. `robust`
gives each cell one corner of the plant's deviations (mass, motor constants, friction each +-30 %,
round-robin over the 8 corners) and the F/T noise tripled: simulator-only `environment.plant`.

Cells run through rtcontrol.lab.tuning.sweep.run_scenarios (simulate in lockstep, over any Executor).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtcontrol.lab.tuning import envelope
from rtcontrol.lab.tuning.config import Paths, TuningConfig, experiment_scenario
from rtcontrol.lab.tuning.controller import load_controller
from rtcontrol.lab.tuning.envelope import Cell
from rtcontrol.lab.tuning.executors import Executor
from rtcontrol.lab.tuning.sweep import run_scenarios, write_rows
from rtcontrol.runs.metrics import SETTLING_AVERAGE_S


@dataclass(frozen=True)
class Grid:
    """The axes of an envelope sweep (N/m, N, mm, mm)."""

    stiffness: tuple[float, ...]
    forces: tuple[float, ...]
    surfaces: tuple[float, ...] = (2.0, 8.0, 14.0)
    offsets: tuple[float, ...] = (2.0,)  # reference pose z minus the surface's z (< 0: short of the surface)
    spread: bool = True  # surfaces x offsets round-robin over the stiffness x force cells, else the product


def _log(lo: float, hi: float, n: int) -> tuple[float, ...]:
    return tuple(float(f"{v:.3g}") for v in np.geomspace(lo, hi, n))


# coarse: 20 cells (25 minus the 5 over 12 mm), both ends of both ranges, every surface height, a
# reference pose 2 mm short of the surface (the search move must find it), 1 mm past it (the law must
# find the rest) and 4 mm (the law must hold back)
# fine: 12 x 12 log-spaced, 123 cells inside the envelope, three surface heights, reference poses from
# 3 mm short of the surface to 6 mm past it
PRESETS = {
    "coarse": Grid((500.0, 1500.0, 5000.0, 15000.0, 50000.0), (0.5, 2.0, 8.0, 20.0, 50.0),
                   (2.0, 8.0, 14.0), (-2.0, 1.0, 4.0)),
    "fine": Grid(_log(500.0, 50000.0, 12), _log(0.5, 50.0, 12), (2.0, 8.0, 14.0), (-3.0, 0.5, 2.0, 6.0)),
}

ROBUST_DEVIATION = 0.3
ROBUST_NOISE_SCALE = 3.0
_CORNERS = tuple(itertools.product((1, -1), repeat=3))  # signs of (mass, motor constants, friction)


def cells(grid: Grid, *, robust: bool = False, deviation: float = ROBUST_DEVIATION,
          noise_scale: float = ROBUST_NOISE_SCALE) -> list[Cell]:
    """The grid's cells inside the envelope (compression <= 12 mm), stiffness-major."""
    out = []
    pairs = [(k, f) for k in grid.stiffness for f in grid.forces
             if envelope.compression_mm(f, k) <= envelope.MAX_COMPRESSION_MM + 1e-9]
    placements = list(itertools.product(grid.surfaces, grid.offsets))
    for i, (k, f) in enumerate(pairs):
        chosen = [placements[i % len(placements)]] if grid.spread else placements
        for surface, offset in chosen:
            plant: tuple[tuple[str, float], ...] = ()
            if robust:
                sm, sk, sf = _CORNERS[len(out) % len(_CORNERS)]
                plant = (("mass_scale", round(1 + sm * deviation, 6)),
                         ("motor_constant_scale", round(1 + sk * deviation, 6)),
                         ("friction_scale", round(1 + sf * deviation, 6)), ("ft_noise_scale", noise_scale))
            out.append(Cell(float(k), float(f), float(surface), float(offset), plant))
    return out


@dataclass
class EnvelopeResult:
    grid: Grid
    cells: list[Cell]
    rows: list[dict[str, Any]]
    wall_s: float = 0.0
    robust: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def passed(self) -> int:
        return sum(1 for r in self.rows if r["pass"])

    @property
    def pass_fraction(self) -> float:
        return self.passed / len(self.rows) if self.rows else math.nan

    @property
    def failing(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if not r["pass"]]

    @property
    def passed_per_sample(self) -> int:
        """Cells inside their bounds with settling judged on every sample (the run summary's settling_time_s)."""
        return sum(1 for r in self.rows if r.get("pass_per_sample"))


COLUMNS = ("stiffness_N_per_m", "force_N", "surface_mm", "ref_above_mm", "compression_mm", "plant", "duration_s",
           "overshoot_N", "overshoot_bound_N", "settling_time_s", "settling_bound_s", "steady_state_error_N",
           "steady_state_bound_N", "max_force_N", "contact_time_s", "final_state", "fault", "worst_ratio", "pass",
           "reasons", "settling_time_averaged_s", "pass_per_sample")  # pass: settling on the 5 ms mean (envelope.py)


def worst_ratio(result: dict[str, Any], b: envelope.CellBounds) -> float:
    """The largest metric / bound of a run over the metrics it has (<= 1 inside those bounds; NaN with none:
    no contact). A run that never settles has no settling time: the judge fails it, the ratio shows the rest."""
    f = result.get("force") or {}
    settling = envelope.SETTLING_KEYS[envelope.SETTLING_RULE]
    if settling not in f:
        settling = envelope.SETTLING_KEYS["per_sample"]
    ratios = [float(f[key]) / bound for key, bound in
              (("overshoot_N", b.overshoot_N), (settling, b.settling_time_s),
               ("steady_state_error_N", b.steady_state_error_N)) if f.get(key) is not None]
    return max(ratios) if ratios else math.nan


def _code(r: dict[str, Any]) -> str:
    """What the heat map writes under a failing cell's ratio: F a fault, U never settled, N no contact."""
    if r["contact_time_s"] is None:
        return "N"
    return (("F" if r["fault"] or r["final_state"] in ("FAULT", "ESTOP") else "")
            + ("U" if "never settles" in r["reasons"] else ""))  # the judge's verdict, on its settling rule


def row(result: dict[str, Any], c: Cell, duration: float) -> dict[str, Any]:
    f = result.get("force") or {}
    b = envelope.bounds(c.force_N, c.stiffness_N_per_m)
    reasons = envelope.judge(result, c.force_N, c.stiffness_N_per_m)
    return {
        "stiffness_N_per_m": c.stiffness_N_per_m, "force_N": c.force_N, "surface_mm": c.surface_mm,
        "ref_above_mm": c.ref_above_mm, "compression_mm": round(c.compression_mm, 4),
        "plant": " ".join(f"{k}={v:g}" for k, v in c.plant), "duration_s": duration,
        "overshoot_N": f.get("overshoot_N"), "overshoot_bound_N": round(b.overshoot_N, 6),
        "settling_time_s": f.get("settling_time_s"), "settling_bound_s": round(b.settling_time_s, 6),
        "steady_state_error_N": f.get("steady_state_error_N"), "steady_state_bound_N": round(b.steady_state_error_N, 6),
        "max_force_N": f.get("max_N"), "contact_time_s": (result.get("contact") or {}).get("time_s"),
        "final_state": result.get("final_state"), "fault": result.get("fault"),
        "worst_ratio": round(worst_ratio(result, b), 4), "pass": not reasons, "reasons": "; ".join(reasons),
        # settling_time_s is the per-sample figure; the envelope judges the averaged one (envelope.SETTLING_RULE)
        "settling_time_averaged_s": f.get("settling_time_averaged_s"),
        "pass_per_sample": not envelope.judge(result, c.force_N, c.stiffness_N_per_m, settling="per_sample"),
    }


def run_envelope(experiment_file: str | Path, grid: Grid, paths: Paths, cfg: TuningConfig, *, robust: bool = False,
                 executor: Executor | None = None, progress: bool = True) -> EnvelopeResult:
    """Every cell of `grid` (robust: with the plant's deviations) on the lockstep simulator, judged."""
    import time

    base = experiment_scenario(experiment_file, "force", cfg.bounds)
    controller = load_controller(paths.controller)
    hard = (controller.get("limits") or {}).get("max_force_N")
    todo = cells(grid, robust=robust)
    scenarios = [envelope.cell(base, c, approach_speed_mm_per_s=envelope.approach_speed(controller, c.force_N),
                               hard_limit_N=float(hard) if isinstance(hard, int | float) else None) for c in todo]
    t0 = time.perf_counter()
    results = run_scenarios(scenarios, controller, paths, executor=executor, progress=progress, label="envelope")
    wall = time.perf_counter() - t0
    rows = [row(r, c, sc.experiment["duration_s"]) for r, c, sc in zip(results, todo, scenarios, strict=True)]
    return EnvelopeResult(grid, todo, rows, wall, robust)


def write_csv(result: EnvelopeResult, path: str | Path) -> Path:
    return write_rows(result.rows, COLUMNS, path)


def summary_grid(result: EnvelopeResult) -> tuple[np.ndarray, np.ndarray, list[list[str]]]:
    """(len(forces), len(stiffness)) arrays: the worst ratio of each stiffness x force point over its cells
    (NaN where outside the envelope or nothing measured), 1 where any of its cells fails (0 where all pass,
    NaN where not run), and the failure codes of its cells (`_code`)."""
    ks, fs = list(result.grid.stiffness), list(result.grid.forces)
    worst = np.full((len(fs), len(ks)), np.nan)
    fail = np.full((len(fs), len(ks)), np.nan)
    codes = [["" for _ in ks] for _ in fs]
    for r in result.rows:
        j, i = fs.index(r["force_N"]), ks.index(r["stiffness_N_per_m"])
        v = float(r["worst_ratio"])
        worst[j, i] = np.fmax(worst[j, i], v)
        fail[j, i] = np.fmax(fail[j, i], 0.0 if r["pass"] else 1.0)
        if not r["pass"]:
            codes[j][i] = "".join(sorted(set(codes[j][i] + _code(r))))
    return worst, fail, codes


def plot_heatmap(result: EnvelopeResult, path: str | Path, title: str) -> Path:
    """Stiffness x force: colour = the worst metric / bound of the cell (log scale, <= 1 inside every bound),
    a cross and red hatching where the cell fails (a fault fails it whatever its metrics), grey where the
    compression is beyond the envelope's 12 mm (not run)."""
    import matplotlib  # only for the plot: slow to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.patches import Rectangle

    worst, fail, codes = summary_grid(result)
    n_f, n_k = worst.shape
    # a failing cell with nothing measured (no contact) at the top of the scale; one not run stays grey
    shown = np.where(np.isnan(worst) & (fail == 1), 100.0, np.clip(worst, 0.01, 100.0))
    fig, ax = plt.subplots(figsize=(min(14.0, max(6.0, 2.5 + 0.75 * n_k)), min(10.0, max(4.5, 2.0 + 0.45 * n_f))),
                           layout="constrained")
    cmap = matplotlib.colormaps["RdYlGn_r"].copy()
    im = ax.imshow(np.ma.masked_invalid(shown), origin="lower", aspect="auto", cmap=cmap,
                   norm=LogNorm(vmin=0.1, vmax=10.0))
    ax.set_facecolor("0.85")
    ax.set_xticks(range(n_k), [f"{k:.0f}" for k in result.grid.stiffness], rotation=45, ha="right",
                  rotation_mode="anchor")
    ax.set_yticks(range(n_f), [f"{f:.3g}" for f in result.grid.forces])
    ax.set_xlabel("object stiffness K_e (N/m)")
    ax.set_ylabel("force reference f_r (N)")
    kind = "robustness grid (+-30 % mass, motor constants, friction; 3x F/T noise)" if result.robust else "envelope"
    ax.set_title(f"{title}: {kind}, {result.passed}/{len(result.rows)} cells pass "
                 f"({100 * result.pass_fraction:.0f} %)\ncolour and number: worst metric / bound (<= 1 inside); "
                 "hatched = fails (F fault, U never settles, N no contact); grey = compression > 12 mm, not run",
                 fontsize=9, wrap=True)
    small = n_k * n_f <= 200
    for j in range(n_f):
        for i in range(n_k):
            if math.isnan(fail[j, i]):
                continue
            failed = bool(fail[j, i])
            if failed:
                ax.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, fill=False, hatch="//", edgecolor="black",
                                       linewidth=0, alpha=0.4))
            if small:
                v = worst[j, i]
                text = "-" if math.isnan(v) else _ratio_text(v)
                ax.text(i, j, text + (f"\n{codes[j][i]}" if codes[j][i] else ""), ha="center", va="center",
                        fontsize=8 if n_k * n_f <= 40 else 6, fontweight="bold" if failed else "normal")
    fig.colorbar(im, ax=ax, label="worst of overshoot, settling, steady-state error / its bound")
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _ratio_text(v: float) -> str:
    """A ratio for a heat-map cell: never 1e+02, and never a failing 1.04 shown as a passing-looking 1."""
    if v > 100:
        return ">100"
    if v >= 10:
        return f"{v:.0f}"
    return f"{v:.3g}" if 0.95 <= v <= 1.05 else f"{v:.2g}"


def report(result: EnvelopeResult, name: str) -> list[str]:
    """The lines the CLI prints: the pass fraction, then each failing cell and why."""
    kind = "robustness grid" if result.robust else "envelope"
    lines = [f"{kind} {name}: {result.passed}/{len(result.rows)} cells pass ({100 * result.pass_fraction:.1f} %) "
             f"in {result.wall_s:.1f} s"]
    for r in result.failing:
        plant = f" [{r['plant']}]" if r["plant"] else ""
        lines.append(f"  K {r['stiffness_N_per_m']:g} N/m, F {r['force_N']:g} N, surface {r['surface_mm']:g} mm, "
                     f"ref {r['ref_above_mm']:+g} mm{plant}: {r['reasons']}")
    if any(r.get("settling_time_averaged_s") is not None for r in result.rows):
        n = len(result.rows)
        k = result.passed_per_sample
        lines.append(f"  (settling judged on the force error's {1000 * SETTLING_AVERAGE_S:g} ms mean; on every sample "
                     f"instead: {k}/{n} cells pass ({100 * k / n:.1f} %))")
    return lines


def grid_from(preset: str, stiffness: Sequence[float] | None = None, forces: Sequence[float] | None = None,
              surfaces: Sequence[float] | None = None, offsets: Sequence[float] | None = None) -> Grid:
    """A preset with any axis replaced; an explicit axis of surfaces or offsets makes the grid a full product."""
    g = PRESETS[preset]
    return Grid(tuple(float(v) for v in stiffness) if stiffness is not None else g.stiffness,
                tuple(float(v) for v in forces) if forces is not None else g.forces,
                tuple(float(v) for v in surfaces) if surfaces is not None else g.surfaces,
                tuple(float(v) for v in offsets) if offsets is not None else g.offsets,
                spread=g.spread and surfaces is None and offsets is None)
