"""Global-best particle swarm optimisation over a box, seeded, one swarm evaluation at a time."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def quantize(x: float, digits: int) -> float:
    """Round to `digits` significant digits: candidates are evaluated exactly as they are written out."""
    return float(f"{x:.{digits}g}")


def pso(
    cost_batch: Callable[[np.ndarray], list[float]],
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    swarm: int,
    iterations: int,
    seed: int,
    start: np.ndarray | None = None,
    inertia: float = 0.7298,
    cognitive: float = 1.49618,
    social: float = 1.49618,
    max_velocity_fraction: float = 0.2,
    on_iteration: Callable[[int, float], None] | None = None,
    on_state: Callable[[dict[str, Any]], None] | None = None,
    resume: dict[str, Any] | None = None,
) -> tuple[np.ndarray, float, list[float]]:
    """Global-best PSO (Clerc-Kennedy constriction coefficients by default), bounds by reflection.

    `cost_batch(X)` scores every row of X (one swarm at a time, so it can run them in parallel).
    `iterations` counts swarm evaluations including the initial one. Returns (best, cost, history).
    `on_state(state)` gets, after every swarm evaluation, plain data (JSON-able) from which
    `resume=state` continues exactly as if never stopped: positions, velocities, personal bests,
    history and the generator's state.
    """
    rng = np.random.default_rng(seed)
    span = hi - lo
    vmax = max_velocity_fraction * span
    if resume is None:
        x = lo + rng.random((swarm, lo.size)) * span
        if start is not None:
            x[0] = np.clip(start, lo, hi)
        v = (rng.random((swarm, lo.size)) * 2.0 - 1.0) * vmax
        f = np.asarray(cost_batch(x), dtype=float)
        pbest, pbest_f = x.copy(), f.copy()
        g = int(np.argmin(pbest_f))
        history = [float(pbest_f[g])]
        if on_iteration:
            on_iteration(0, history[-1])
        if on_state:
            on_state(_state(0, x, v, pbest, pbest_f, history, rng))
        first = 1
    else:
        x, v, pbest, pbest_f = (np.array(resume[k], dtype=float) for k in ("x", "v", "pbest", "pbest_f"))
        if x.shape != (swarm, lo.size):
            raise ValueError(f"resume: a swarm of shape {x.shape}, not ({swarm}, {lo.size})")
        history = [float(h) for h in resume["history"]]
        rng.bit_generator.state = resume["rng"]
        g = int(np.argmin(pbest_f))
        first = int(resume["iteration"]) + 1
    for it in range(first, iterations):
        r1, r2 = rng.random(x.shape), rng.random(x.shape)
        v = inertia * v + cognitive * r1 * (pbest - x) + social * r2 * (pbest[g] - x)
        v = np.clip(v, -vmax, vmax)
        x = x + v
        below, above = x < lo, x > hi  # reflect off the walls, reversing the velocity component
        x = np.where(below, 2 * lo - x, np.where(above, 2 * hi - x, x))
        v = np.where(below | above, -v, v)
        x = np.clip(x, lo, hi)
        f = np.asarray(cost_batch(x), dtype=float)
        better = f < pbest_f
        pbest[better], pbest_f[better] = x[better], f[better]
        g = int(np.argmin(pbest_f))
        history.append(float(pbest_f[g]))
        if on_iteration:
            on_iteration(it, history[-1])
        if on_state:
            on_state(_state(it, x, v, pbest, pbest_f, history, rng))
    return pbest[g].copy(), float(pbest_f[g]), history


def _state(it: int, x: np.ndarray, v: np.ndarray, pbest: np.ndarray, pbest_f: np.ndarray, history: list[float],
           rng: np.random.Generator) -> dict[str, Any]:
    # lists of Python floats: JSON writes them with repr, which reads back bit for bit
    return {"iteration": it, "x": x.tolist(), "v": v.tolist(), "pbest": pbest.tolist(), "pbest_f": pbest_f.tolist(),
            "history": list(history), "rng": rng.bit_generator.state}
