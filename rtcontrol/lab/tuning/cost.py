"""The tuning cost of a candidate's scenario results (lower is better, in um)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from rtcontrol.lab.tuning.config import Bounds, Scenario, TuningConfig


def servo_cost(result: dict[str, Any], penalty_um: float) -> float:
    """The paper's measure in um, plus a penalty graded by how much of the run was lost."""
    rms = result.get("leg_rms_um", math.nan)
    cost = rms if math.isfinite(rms) else 0.0
    if not result.get("completed") or not math.isfinite(rms):
        cost += penalty_um * (2.0 - result.get("fraction_run", 0.0))
    return cost


def force_cost(result: dict[str, Any], bounds: Bounds, penalty_units: float) -> float:
    """Overshoot, settling time and steady-state error, each divided by its bound (1.0 = at the bound)."""
    f = result.get("force") or {}
    os_, st, sse = f.get("overshoot_N"), f.get("settling_time_s"), f.get("steady_state_error_N")
    cost = 0.0
    cost += os_ / bounds.overshoot_N if os_ is not None else penalty_units
    cost += st / bounds.settling_time_s if st is not None else penalty_units
    cost += sse / bounds.steady_state_error_N if sse is not None else penalty_units
    if not result.get("completed"):
        cost += penalty_units
    return cost


def total_cost(results: Sequence[dict[str, Any]], scenarios: Sequence[Scenario], cfg: TuningConfig) -> float:
    servo = [servo_cost(r, cfg.penalty_um) for r, sc in zip(results, scenarios, strict=True) if sc.kind == "servo"]
    force_units = cfg.penalty_um / max(cfg.force_weight_um, 1e-9)
    force = [force_cost(r, sc.bounds, force_units) for r, sc in zip(results, scenarios, strict=True)
             if sc.kind == "force"]
    cost = float(np.mean(servo)) if servo else 0.0
    if force:
        cost += cfg.force_weight_um * float(np.mean(force))
    return cost
