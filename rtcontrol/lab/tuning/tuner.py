"""A tuning run: PSO over the configured gains, every candidate scored on the scenarios (and a gain set's score)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtcontrol.lab.tuning.config import Paths, Scenario, TuningConfig, TuningError
from rtcontrol.lab.tuning.controller import load_controller
from rtcontrol.lab.tuning.cost import total_cost
from rtcontrol.lab.tuning.executors import Executor
from rtcontrol.lab.tuning.progress import Progress
from rtcontrol.lab.tuning.simulate import evaluate
from rtcontrol.lab.tuning.swarm import pso, quantize


@dataclass
class TuneResult:
    gains: dict[str, float]
    cost: float
    start_gains: dict[str, float]
    start_cost: float
    history: list[float]  # best cost after each swarm evaluation
    evaluations: int
    wall_s: float
    details: list[dict[str, Any]]  # the best candidate's per-scenario results


def tune(
    paths: Paths,
    cfg: TuningConfig,
    *,
    force_gains: bool = False,
    swarm: int | None = None,
    iterations: int | None = None,
    seed: int = 0,
    executor: Executor | None = None,
    progress: bool = True,
) -> TuneResult:
    """PSO over the configured gains; particle 0 starts at the controller file's own gains."""
    params = cfg.params(force_gains)
    scenarios = cfg.scenarios + (cfg.force_scenarios if force_gains else ())
    if force_gains and not cfg.force_scenarios:
        raise TuningError(f"{cfg.file}: force.scenarios is empty: nothing scores the force gains")
    swarm = swarm or cfg.swarm
    iterations = iterations or cfg.iterations
    base = load_controller(paths.controller)
    start = np.array([float(base[p.key.split(".")[0]][p.key.split(".")[1]]) for p in params])
    lo = np.array([p.lo for p in params])
    hi = np.array([p.hi for p in params])
    ex = executor or Executor("process", 1)
    bar = Progress(swarm * iterations * len(scenarios), "tune", progress)
    seen: dict[tuple[float, ...], tuple[float, list]] = {}
    best: list[Any] = [math.inf, None, None]
    t0 = time.perf_counter()

    def gains_of(row: np.ndarray) -> dict[str, float]:
        return {p.key: quantize(float(v), cfg.significant_digits) for p, v in zip(params, row, strict=True)}

    def batch(x: np.ndarray) -> list[float]:
        cands = [gains_of(row) for row in x]
        todo = [c for c in dict.fromkeys(tuple(c.values()) for c in cands) if c not in seen]
        args = [(dict(zip([p.key for p in params], c, strict=True)), sc, paths) for c in todo for sc in scenarios]
        # longest runs first, so the swarm's last tasks do not leave a worker idle at the barrier
        order = sorted(range(len(args)), key=lambda i: -float(args[i][1].experiment.get("duration_s", 0.0)))
        done = ex.map(evaluate, [args[i] for i in order], bar.update)
        results: list[Any] = [None] * len(args)
        for i, r in zip(order, done, strict=True):
            results[i] = r
        for i, c in enumerate(todo):
            rs = results[i * len(scenarios):(i + 1) * len(scenarios)]
            seen[c] = (total_cost(rs, scenarios, cfg), rs)
        costs = []
        for c in cands:
            cost, rs = seen[tuple(c.values())]
            costs.append(cost)
            if cost < best[0]:
                best[:] = [cost, c, rs]
        bar.set_best(best[0])
        return costs

    try:
        _, _, history = pso(batch, lo, hi, swarm=swarm, iterations=iterations, seed=seed, start=start,
                            inertia=cfg.inertia, cognitive=cfg.cognitive, social=cfg.social,
                            max_velocity_fraction=cfg.max_velocity_fraction)
    finally:
        bar.close()
        if executor is None:
            ex.close()
    start_g = gains_of(start)
    start_cost = seen[tuple(start_g.values())][0] if tuple(start_g.values()) in seen else math.nan
    return TuneResult(best[1], best[0], start_g, start_cost, history, len(seen) * len(scenarios),
                      time.perf_counter() - t0, [_brief(r, sc) for r, sc in zip(best[2], scenarios, strict=True)])


def score(paths: Paths, cfg: TuningConfig, *, force_gains: bool = False, executor: Executor | None = None
          ) -> tuple[float, list[dict[str, Any]]]:
    """The tuning cost of the controller file's own gains (to compare against a tuned set)."""
    scenarios = cfg.scenarios + (cfg.force_scenarios if force_gains else ())
    ex = executor or Executor("process", 1)
    try:
        results = ex.map(evaluate, [({}, sc, paths) for sc in scenarios])
    finally:
        if executor is None:
            ex.close()
    return total_cost(results, scenarios, cfg), [_brief(r, sc) for r, sc in zip(results, scenarios, strict=True)]


def _brief(r: dict[str, Any], sc: Scenario) -> dict[str, Any]:
    out = {"scenario": sc.name, "kind": sc.kind, "leg_rms_um": round_or_none(r.get("leg_rms_um")),
           "completed": r.get("completed"), "final_state": r.get("final_state")}
    if sc.kind == "force":
        out.update({k: r.get("force", {}).get(k) for k in ("overshoot_N", "settling_time_s", "steady_state_error_N")})
    return out


def round_or_none(x: float | None, digits: int = 6) -> float | None:
    return None if x is None or not math.isfinite(x) else float(f"{x:.{digits}g}")
