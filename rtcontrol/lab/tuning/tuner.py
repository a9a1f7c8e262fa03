"""A tuning run: PSO over the configured gains, every candidate scored on the scenarios (and a gain set's score)."""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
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
    checkpoint: str | Path | None = None,
    resume: str | Path | None = None,
) -> TuneResult:
    """PSO over the configured gains; particle 0 starts at the controller file's own gains.

    With `checkpoint`, the state after every swarm evaluation (the swarm, the generator, every score so
    far) is written there as JSON, atomically. `resume` continues from such a file: with the same
    seed, swarm, ranges and scenarios the result is the one an uninterrupted run gives (checked);
    `iterations` may be larger than the checkpointed run's, which extends it.
    """
    base = load_controller(paths.controller)
    if force_gains:
        _require_paper_law(base, paths.controller)
    params = cfg.params(force_gains)
    scenarios = cfg.scenarios + (cfg.force_scenarios if force_gains else ())
    if force_gains and not cfg.force_scenarios:
        raise TuningError(f"{cfg.file}: force.scenarios is empty: nothing scores the force gains")
    swarm = swarm or cfg.swarm
    iterations = iterations or cfg.iterations
    start = np.array([float(base[p.key.split(".")[0]][p.key.split(".")[1]]) for p in params])
    lo = np.array([p.lo for p in params])
    hi = np.array([p.hi for p in params])
    run = {"seed": seed, "swarm": swarm, "params": [[p.key, p.lo, p.hi] for p in params],
           "start": start.tolist(), "scenarios": [sc.name for sc in scenarios], "force_gains": force_gains,
           "significant_digits": cfg.significant_digits,
           "pso": [cfg.inertia, cfg.cognitive, cfg.social, cfg.max_velocity_fraction]}
    seen: dict[tuple[float, ...], float] = {}
    best: list[Any] = [math.inf, None, None]  # cost, gains, per-scenario briefs
    state: dict[str, Any] | None = None
    before_s = 0.0  # wall time of the checkpointed part
    if resume is not None:
        ck = _read_checkpoint(resume)
        if ck["run"] != json.loads(json.dumps(run)):
            diff = sorted(k for k in run if ck["run"].get(k) != json.loads(json.dumps(run[k])))
            raise TuningError(f"{resume}: checkpoint of a different tuning run ({', '.join(diff)} differ)")
        state = ck["pso"]
        if state["iteration"] + 1 >= iterations:
            raise TuningError(f"{resume}: {state['iteration'] + 1} swarm evaluations already done; "
                              f"--iterations {iterations} adds none")
        seen = {tuple(k): float(c) for k, c in ck["scores"]}
        best = [ck["best"]["cost"], ck["best"]["gains"], ck["best"]["details"]]
        before_s = float(ck["wall_s"])
    done_before = 0 if state is None else (state["iteration"] + 1) * swarm * len(scenarios)
    ex = executor or Executor("process", 1)
    bar = Progress(swarm * iterations * len(scenarios) - done_before, "tune", progress)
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
        briefs: dict[tuple[float, ...], list[dict[str, Any]]] = {}
        for i, c in enumerate(todo):
            rs = results[i * len(scenarios):(i + 1) * len(scenarios)]
            seen[c] = total_cost(rs, scenarios, cfg)
            briefs[c] = [_brief(r, sc) for r, sc in zip(rs, scenarios, strict=True)]
        costs = []
        for c in cands:
            key = tuple(c.values())
            costs.append(seen[key])
            if seen[key] < best[0]:  # a new best is always a fresh candidate: an old one was seen already
                best[:] = [seen[key], c, briefs[key]]
        bar.set_best(best[0])
        return costs

    def save(pso_state: dict[str, Any]) -> None:
        if checkpoint is not None:
            _write_checkpoint(Path(checkpoint), {
                "format": CHECKPOINT_FORMAT, "run": run, "pso": pso_state,
                "scores": [[list(k), c] for k, c in seen.items()],
                "best": {"cost": best[0], "gains": best[1], "details": best[2]},
                "wall_s": before_s + time.perf_counter() - t0})

    try:
        _, _, history = pso(batch, lo, hi, swarm=swarm, iterations=iterations, seed=seed, start=start,
                            inertia=cfg.inertia, cognitive=cfg.cognitive, social=cfg.social,
                            max_velocity_fraction=cfg.max_velocity_fraction, on_state=save, resume=state)
    finally:
        bar.close()
        if executor is None:
            ex.close()
    start_g = gains_of(start)
    start_cost = seen.get(tuple(start_g.values()), math.nan)
    return TuneResult(best[1], best[0], start_g, start_cost, history, len(seen) * len(scenarios),
                      before_s + time.perf_counter() - t0, best[2])


CHECKPOINT_FORMAT = "rtcontrol tune checkpoint 1"


def _write_checkpoint(path: Path, data: dict[str, Any]) -> None:
    # tmp + rename in the same folder: an interrupt mid-write leaves the previous checkpoint whole
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("w") as f:
        json.dump(data, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_checkpoint(path: str | Path) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise TuningError(f"{path}: cannot read the checkpoint ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise TuningError(f"{path}: not a tune checkpoint (format {CHECKPOINT_FORMAT!r})")
    return data


def _require_paper_law(controller: dict[str, Any], file: str) -> None:
    """--force-gains tunes force_law.k_f and k_int_per_s, which only eq 20 (`kind: paper`) uses: under the
    scheduled law a tuned set would differ from the start only in gains the controller ignores."""
    fl = controller.get("force_law")
    kind = fl.get("kind", "paper") if isinstance(fl, dict) else "paper"
    if kind != "paper":
        raise TuningError(f"{file}: force_law.kind is {kind!r}: --force-gains tunes force_law.k_f and "
                          "k_int_per_s, which only kind: paper uses (the scheduled law is set by "
                          "force_law.scheduled, docs/control-law.md); tune the servo alone, or set kind: paper")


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
