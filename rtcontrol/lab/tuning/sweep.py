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
    """'lo:hi:n' -> n evenly spaced values (n >= 1; n = 1 gives lo); 'a,b,c' -> those values."""
    try:
        if ":" in text:
            lo, hi, n = text.split(":")
            count = int(n)
            if count < 1:
                raise ValueError
            return np.linspace(float(lo), float(hi), count) if count > 1 else np.array([float(lo)])
        return np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise ConfigError("<command line>", name, "must be lo:hi:n (n >= 1) or a comma list of numbers", text) from None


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
    ex = executor or Executor("process", 1)
    bar = Progress(len(cells), "sweep", progress)
    try:
        results = ex.map(simulate, [(sc, controller, paths) for sc in scenarios], bar.update)
    finally:
        bar.close()
        if executor is None:
            ex.close()
    rows = [row(r, k, f, cfg) for r, (k, f) in zip(results, cells, strict=True)]
    return SweepResult(np.asarray(stiffness, float), np.asarray(forces, float), rows)


def write_csv(result: SweepResult, path: str | Path) -> Path:
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in result.rows:
            w.writerow({k: "" if r[k] is None else r[k] for k in COLUMNS})
    return path


def plot_heatmaps(result: SweepResult, folder: str | Path, title: str, cfg: TuningConfig) -> list[Path]:
    """One PNG per metric (overshoot, settling, steady-state error); failing cells are hatched and marked x."""
    import matplotlib  # only for the plots: slow to import, and a sweep's table needs none of it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    fail = np.array([not r["pass"] for r in result.rows]).reshape(len(result.stiffness), len(result.forces)).T
    out = []
    for key, label, bound in (("overshoot_N", "force overshoot (N)", cfg.bounds.overshoot_N),
                              ("settling_time_s", "settling time (s)", cfg.bounds.settling_time_s),
                              ("steady_state_error_N", "steady-state error (N)", cfg.bounds.steady_state_error_N)):
        z = result.grid(key)
        fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(result.stiffness), 1.2 + 0.5 * len(result.forces)))
        masked = np.ma.masked_invalid(z)
        im = ax.imshow(masked, origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(result.stiffness)), [f"{k:g}" for k in result.stiffness], rotation=45)
        ax.set_yticks(range(len(result.forces)), [f"{f:.3g}" for f in result.forces])
        ax.set_xlabel("object stiffness (N/m)")
        ax.set_ylabel("force reference (N)")
        ax.set_title(f"{title}: {label}\nbound {bound:g}; x = outside a Fig 9 bound, grey = no value")
        ax.set_facecolor("0.8")
        for j in range(z.shape[0]):
            for i in range(z.shape[1]):
                text = "-" if not math.isfinite(z[j, i]) else f"{z[j, i]:.2g}"
                ax.text(i, j, text + (" x" if fail[j, i] else ""), ha="center", va="center", fontsize=7,
                        color="red" if fail[j, i] else "white")
        fig.colorbar(im, ax=ax, label=label)
        fig.tight_layout()
        path = folder / f"heatmap-{key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)
    return out
