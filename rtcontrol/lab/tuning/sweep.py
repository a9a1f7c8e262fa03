"""Robustness sweeps: one experiment over a grid of object stiffness x force reference, in lockstep.

Each cell is the experiment with `environment.object.stiffness_N_per_m` and `reference.force_N`
replaced (and `limits.max_force_N` raised to twice the force if needed, at most to the controller's
own hard limit, which an experiment may not exceed), run by `rtcontrol.lab.tuning.simulate`
(SimSession: the real drivers and loop against the embedded simulator). The table holds the run
summary's force metrics per cell and flags each cell against the Fig 9 bounds (config/tuning.yaml
`bounds`): overshoot, settling time (the tighter Fig 9 bound for the Fig 9 object and force itself)
and steady-state error.
"""

from __future__ import annotations

import copy
import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtcontrol.core.errors import ConfigError
from rtcontrol.lab.tuning.config import Paths, Scenario, TuningConfig, experiment_scenario
from rtcontrol.lab.tuning.controller import load_controller
from rtcontrol.lab.tuning.executors import Executor
from rtcontrol.lab.tuning.progress import Progress
from rtcontrol.lab.tuning.simulate import simulate

FIG9_OBJECT = (4700.0, 5.0)  # N/m, N: the case whose settling bound is the tight one
COLUMNS = ("stiffness_N_per_m", "force_N", "overshoot_N", "settling_time_s", "steady_state_error_N", "max_force_N",
           "contact_time_s", "penetration_needed_mm", "final_state", "completed", "pass", "reasons")


def parse_grid(text: str, name: str) -> np.ndarray:
    """'lo:hi:n' -> n evenly spaced values (n >= 1; n = 1 gives lo); 'lo:hi:n:log' -> n log-spaced
    (0 < lo); 'a,b,c' -> those values."""
    try:
        if ":" in text:
            parts = text.split(":")
            if len(parts) == 4 and parts[3] == "log":
                parts = parts[:3]
                log = True
            else:
                log = False
            lo, hi, n = parts
            count = int(n)
            if count < 1 or (log and not 0 < float(lo) <= float(hi)):
                raise ValueError
            if count == 1:
                return np.array([float(lo)])
            return np.geomspace(float(lo), float(hi), count) if log else np.linspace(float(lo), float(hi), count)
        return np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise ConfigError("<command line>", name, "must be lo:hi:n[:log] (n >= 1) or a comma list of numbers",
                          text) from None


def cell(base: Scenario, stiffness: float, force: float, hard_limit: float | None = None) -> Scenario:
    """The base experiment with one object stiffness and force reference (`hard_limit`: the controller's
    limits.max_force_N, which the cell's max_force_N may not exceed)."""
    exp = copy.deepcopy(base.experiment)
    env = exp.get("environment") or {}
    if "object" not in env or "objects" in env:
        raise ConfigError(base.source, "environment.object", "a sweep needs exactly one `object` to vary")
    env["object"]["stiffness_N_per_m"] = float(stiffness)
    exp["environment"] = env
    exp.setdefault("reference", {})["force_N"] = float(force)
    limits = exp.setdefault("limits", {})
    limits["max_force_N"] = max(float(limits.get("max_force_N", 30.0)), 2.0 * force)
    if hard_limit is not None:
        limits["max_force_N"] = min(limits["max_force_N"], hard_limit)
    exp["name"] = f"{base.name}-k{stiffness:g}-f{force:g}"
    return Scenario(exp["name"], "force", exp, base.source, None, base.bounds)


@dataclass
class SweepResult:
    stiffness: np.ndarray
    forces: np.ndarray
    rows: list[dict[str, Any]]  # stiffness-major: rows[i * len(forces) + j]

    def grid(self, key: str) -> np.ndarray:
        """(len(forces), len(stiffness)) array of a numeric column (NaN where missing)."""
        vals = np.array([math.nan if r[key] is None else float(r[key]) for r in self.rows], dtype=float)
        return vals.reshape(len(self.stiffness), len(self.forces)).T

    @property
    def failing(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if not r["pass"]]


def judge(result: dict[str, Any], stiffness: float, force: float, cfg: TuningConfig) -> list[str]:
    """The reasons a cell is outside the Fig 9 bounds (empty: inside)."""
    b = cfg.bounds
    settle_bound = cfg.fig9_settling_time_s if (stiffness, force) == FIG9_OBJECT else b.settling_time_s
    f = result.get("force") or {}
    reasons = []
    if not result.get("completed"):
        reasons.append(f"fault: {result.get('fault') or result.get('final_state')}")
    if (result.get("contact") or {}).get("time_s") is None:
        reasons.append("no contact")
        return reasons
    os_, st, sse = f.get("overshoot_N"), f.get("settling_time_s"), f.get("steady_state_error_N")
    if os_ is not None and os_ > b.overshoot_N:
        reasons.append(f"overshoot {os_:.3g} N > {b.overshoot_N:g}")
    if st is None:
        reasons.append("never settles")
    elif st > settle_bound:
        reasons.append(f"settling {st:.3g} s > {settle_bound:g}")
    if sse is not None and sse > b.steady_state_error_N:
        reasons.append(f"steady-state error {sse:.3g} N > {b.steady_state_error_N:g}")
    return reasons


def row(result: dict[str, Any], stiffness: float, force: float, cfg: TuningConfig) -> dict[str, Any]:
    f = result.get("force") or {}
    reasons = judge(result, stiffness, force, cfg)
    return {
        "stiffness_N_per_m": float(stiffness), "force_N": float(force),
        "overshoot_N": f.get("overshoot_N"), "settling_time_s": f.get("settling_time_s"),
        "steady_state_error_N": f.get("steady_state_error_N"), "max_force_N": f.get("max_N"),
        "contact_time_s": (result.get("contact") or {}).get("time_s"),
        "penetration_needed_mm": round(1000.0 * force / stiffness, 3),
        "final_state": result.get("final_state"), "completed": bool(result.get("completed")),
        "pass": not reasons, "reasons": "; ".join(reasons),
    }


def run_sweep(experiment_file: str | Path, stiffness: Sequence[float], forces: Sequence[float], paths: Paths,
              cfg: TuningConfig, *, executor: Executor | None = None, progress: bool = True) -> SweepResult:
    base = experiment_scenario(experiment_file, "force", cfg.bounds)
    cells = [(float(k), float(f)) for k in stiffness for f in forces]
    controller = load_controller(paths.controller)
    hard = controller.get("limits", {}).get("max_force_N")
    scenarios = [cell(base, k, f, float(hard) if isinstance(hard, int | float) else None) for k, f in cells]
    results = run_scenarios(scenarios, controller, paths, executor=executor, progress=progress)
    rows = [row(r, k, f, cfg) for r, (k, f) in zip(results, cells, strict=True)]
    return SweepResult(np.asarray(stiffness, float), np.asarray(forces, float), rows)


def run_scenarios(scenarios: Sequence[Scenario], controller: dict[str, Any], paths: Paths, *,
                  executor: Executor | None = None, progress: bool = True,
                  label: str = "sweep") -> list[dict[str, Any]]:
    """`simulate` on each scenario with one controller, over `executor` (inline when None), in order."""
    ex = executor or Executor("process", 1)
    bar = Progress(len(scenarios), label, progress)
    try:
        return ex.map(simulate, [(sc, controller, paths) for sc in scenarios], bar.update)
    finally:
        bar.close()
        if executor is None:
            ex.close()


def write_rows(rows: Sequence[dict[str, Any]], columns: Sequence[str], path: str | Path) -> Path:
    """A sweep's table as CSV (None as an empty field); shared by the stiffness x force and envelope sweeps."""
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r[k] is None else r[k] for k in columns})
    return path


def write_csv(result: SweepResult, path: str | Path) -> Path:
    return write_rows(result.rows, COLUMNS, path)


def plot_heatmaps(result: SweepResult, folder: str | Path, title: str, cfg: TuningConfig) -> list[Path]:
    """One PNG per metric (overshoot, settling, steady-state error); failing cells are hatched and marked x.

    Constrained layout sizes the margins to the wrapped title, the tick labels and the colour bar, so
    nothing is clipped whatever the grid; values are written in the cells of a small grid.
    """
    import matplotlib  # only for the plots: slow to import, and a sweep's table needs none of it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    folder = Path(folder)
    n_k, n_f = len(result.stiffness), len(result.forces)
    fail = np.array([not r["pass"] for r in result.rows]).reshape(n_k, n_f).T
    annotate = n_k * n_f <= 150  # above this the values are unreadable: colour and the fail hatching only
    out = []
    for key, label, unit, bound in (
            ("overshoot_N", "force overshoot", "N", cfg.bounds.overshoot_N),
            ("settling_time_s", "settling time", "s", cfg.bounds.settling_time_s),
            ("steady_state_error_N", "steady-state error", "N", cfg.bounds.steady_state_error_N)):
        z = result.grid(key)
        # room for the colour bar and a two-line title even on a 1 x 1 grid
        fig, ax = plt.subplots(figsize=(min(14.0, max(5.5, 2.5 + 0.8 * n_k)), min(10.0, max(4.0, 2.0 + 0.45 * n_f))),
                               layout="constrained")
        masked = np.ma.masked_invalid(z)
        cmap = matplotlib.colormaps["viridis"]
        im = ax.imshow(masked, origin="lower", aspect="auto", cmap=cmap)
        step_k = max(1, math.ceil(n_k / 20))  # at most ~20 tick labels per axis
        step_f = max(1, math.ceil(n_f / 20))
        k_labels = [f"{k:.0f}" if abs(k) >= 100 else f"{k:.3g}" for k in result.stiffness[::step_k]]  # no 1e+04
        ax.set_xticks(range(0, n_k, step_k), k_labels, rotation=45, ha="right", rotation_mode="anchor")
        ax.set_yticks(range(0, n_f, step_f), [f"{f:.3g}" for f in result.forces[::step_f]])
        ax.set_xlabel("object stiffness (N/m)")
        ax.set_ylabel("force reference (N)")
        ax.set_title(f"{title}: {label} ({unit})\nFig 9 bound {bound:g} {unit}; hatched x = outside a bound, "
                     "grey = no value", fontsize=10, wrap=True)
        ax.set_facecolor("0.8")
        norm = im.norm
        for j in range(z.shape[0]):
            for i in range(z.shape[1]):
                if fail[j, i]:
                    ax.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, fill=False, hatch="//", edgecolor="red",
                                           linewidth=0, alpha=0.6))
                if not annotate:
                    continue
                value = z[j, i]
                text = "-" if not math.isfinite(value) else f"{value:.2g}"
                # dark text on the light end of the map (and on grey), white on the dark end: red text
                # was unreadable on the dark cells, the red hatching marks the failing ones
                light = not math.isfinite(value) or sum(cmap(norm(value))[:3]) > 1.8
                ax.text(i, j, text + (" x" if fail[j, i] else ""), ha="center", va="center",
                        fontsize=8 if n_k * n_f <= 40 else 6, fontweight="bold" if fail[j, i] else "normal",
                        color="black" if light else "white")
        fig.colorbar(im, ax=ax, label=f"{label} ({unit})")
        path = folder / f"heatmap-{key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)
    return out
