"""The force-control envelope of issue 18: its bounds as a function of a run's result, and its cells.

The envelope (with the shipped config, no per-experiment tuning): force reference 0.5-50 N, object
stiffness 500-50 000 N/m, required compression f_r / K_e up to 12 mm, the object's surface 2-14 mm
above home, the reference pose anywhere above the surface. Per run, after first contact:

* overshoot <= max(0.5 N, 10 % of f_r);
* steady-state error <= max(0.05 N, 1 % of f_r);
* settling <= 0.3 s + compression / (50 mm/s), compression = f_r / K_e;
* no fault, no e-stop (leg tracking inside the supervisor's limits is one of its faults).

The metrics are the run summary's (rtcontrol.runs.metrics: overshoot and settling from first contact,
the steady-state error over the last 0.5 s of contact). `bounds` and `judge` are pure; `cell` builds
one experiment mapping from a base experiment with rtcontrol.core.overlay (parsed data, never text).
Object stiffness, surface height and the plant's deviations go in `environment:`, which only the
simulator reads: the controller is never told where the object is or how stiff it is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rtcontrol.core import overlay
from rtcontrol.core.errors import ConfigError
from rtcontrol.lab.tuning.config import Scenario

FORCE_RANGE_N = (0.5, 50.0)
STIFFNESS_RANGE_N_PER_M = (500.0, 50_000.0)
SURFACE_RANGE_MM = (2.0, 14.0)
MAX_COMPRESSION_MM = 12.0

OVERSHOOT_FLOOR_N, OVERSHOOT_FRACTION = 0.5, 0.10
STEADY_FLOOR_N, STEADY_FRACTION = 0.05, 0.01
SETTLING_BASE_S, SETTLING_SPEED_MM_PER_S = 0.3, 50.0
STEADY_WINDOW_S = 0.5  # rtcontrol.runs.metrics: the steady-state error is the mean over the last 0.5 s
DURATION_MARGIN_S = 0.1  # after the settling bound and the steady-state window: a late settle still shows


@dataclass(frozen=True)
class CellBounds:
    """The bounds of one cell (force reference f_r, object stiffness K_e)."""

    overshoot_N: float
    steady_state_error_N: float
    settling_time_s: float


def compression_mm(force_N: float, stiffness_N_per_m: float) -> float:
    """f_r / K_e in mm: how far the object must be pressed in to give the force."""
    return 1000.0 * force_N / stiffness_N_per_m


def bounds(force_N: float, stiffness_N_per_m: float) -> CellBounds:
    """The envelope's bounds for one force reference and object stiffness."""
    return CellBounds(
        overshoot_N=max(OVERSHOOT_FLOOR_N, OVERSHOOT_FRACTION * force_N),
        steady_state_error_N=max(STEADY_FLOOR_N, STEADY_FRACTION * force_N),
        settling_time_s=SETTLING_BASE_S + compression_mm(force_N, stiffness_N_per_m) / SETTLING_SPEED_MM_PER_S,
    )


# The settling rule the envelope is judged on (docs/control-law.md, "The settling gap"): "averaged", the
# settling band on the force error's 5 ms trailing mean (rtcontrol.runs.metrics settling_time_averaged_s);
# "per_sample", the same band on every 1 ms sample (settling_time_s, the run summary's). With the F/T noise
# tripled the per-sample rule judges the sensor: the plant's true contact force settles in every cell of the
# robust fine grid, and on some noise seeds the measurement alone leaves the band in more than 5 % of cells
# whatever the controller does. The 5 ms mean keeps a 25 Hz leg-mode ringing at 97.5 % of its amplitude.
SETTLING_KEYS = {"averaged": "settling_time_averaged_s", "per_sample": "settling_time_s"}
SETTLING_RULE = "averaged"


def judge(result: Mapping[str, Any], force_N: float, stiffness_N_per_m: float, *,
          settling: str = SETTLING_RULE) -> list[str]:
    """The reasons a run is outside its cell's bounds; [] = inside. `result` is simulate()'s (final_state,
    completed, fault at its top level) or a run folder's summary.json (them under `safety`).

    `settling` is the rule the settling bound is judged on (SETTLING_KEYS): "averaged" (the envelope's)
    or "per_sample"; a result without the averaged figure (a run folder's summary.json) is judged per
    sample, the stricter rule. Every other bound is the same under both.

    A fault, an e-stop or a run that did not reach its end fails the cell whatever the metrics; no
    contact and never settling fail it too.
    """
    b = bounds(force_N, stiffness_N_per_m)
    reasons = []
    safety = result.get("safety") or result
    final = safety.get("final_state")
    fault = result.get("fault") or safety.get("end_reason")
    if fault or final in ("FAULT", "ESTOP") or not safety.get("completed", False):
        what = str(fault or final)
        reasons.append(what if what.startswith(("fault:", "e-stop:")) else f"fault: {what}")
    if (result.get("contact") or {}).get("time_s") is None:
        reasons.append("no contact")
        return reasons
    f = result.get("force") or {}
    key = SETTLING_KEYS[settling]
    if key not in f:
        key = SETTLING_KEYS["per_sample"]
    os_, st, sse = f.get("overshoot_N"), f.get(key), f.get("steady_state_error_N")
    if os_ is None or not os_ <= b.overshoot_N:
        reasons.append(f"overshoot {_num(os_)} N > {b.overshoot_N:.3g}")
    if st is None:
        reasons.append("never settles")
    elif not st <= b.settling_time_s:
        reasons.append(f"settling {_num(st)} s > {b.settling_time_s:.3g}")
    if sse is None or not sse <= b.steady_state_error_N:
        reasons.append(f"steady-state error {_num(sse)} N > {b.steady_state_error_N:.3g}")
    return reasons


def _num(x: object) -> str:
    return "?" if not isinstance(x, int | float) else f"{x:.3g}"


@dataclass(frozen=True)
class Cell:
    """One point of the envelope: the object, the force reference, where the reference pose asks for it,
    and the plant's deviations (simulator-only `environment.plant` scale factors; empty = nominal)."""

    stiffness_N_per_m: float
    force_N: float
    surface_mm: float
    ref_above_mm: float  # reference pose z minus the surface's z (> 0: beyond the surface; < 0: short of it)
    plant: tuple[tuple[str, float], ...] = ()

    @property
    def compression_mm(self) -> float:
        return compression_mm(self.force_N, self.stiffness_N_per_m)

    @property
    def label(self) -> str:
        extra = "".join(f"-{k.removesuffix('_scale')}{v:g}" for k, v in self.plant)
        return (f"k{self.stiffness_N_per_m:g}-f{self.force_N:g}-s{self.surface_mm:g}-r{self.ref_above_mm:g}"
                f"{extra}")


def duration_s(c: Cell, approach_speed_mm_per_s: float) -> float:
    """A run just long enough to judge the cell: the approach to the surface, the settling bound, the
    steady-state window and a margin (a shorter run could not show that the force stays settled)."""
    # a reference pose below home (ref_z < 0) takes the platform away from the surface before the search
    # move brings it back: at most |ref_z| out and |ref_z| back on top of the surface's height
    below_home = max(0.0, -(c.surface_mm + c.ref_above_mm))
    approach = (max(0.0, c.surface_mm) + 2.0 * below_home) / approach_speed_mm_per_s
    settle = bounds(c.force_N, c.stiffness_N_per_m).settling_time_s
    return round(math.ceil((approach + settle + STEADY_WINDOW_S + DURATION_MARGIN_S) * 20.0) / 20.0, 3)


def approach_speed(controller: Mapping[str, Any], force_N: float | None = None) -> float:
    """How fast the platform reaches an object (mm/s): the slower of the reference shaping and the force
    law's approach speed, when the controller has them (40 mm/s, the shipped value, otherwise). Under
    `force_law.kind: scheduled` the approach speed depends on the force reference (`force_N`; ~2 mm/s
    at 0.5 N): a run sized for 40 mm/s would end before a small force's contact."""
    speeds = []
    for section, key in (("shaping", "max_speed_mm_per_s"), ("force_law", "approach_speed_mm_per_s")):
        v = (controller.get(section) or {}).get(key)
        if isinstance(v, int | float) and not isinstance(v, bool) and v > 0:
            speeds.append(float(v))
    fl = controller.get("force_law") or {}
    if force_N is not None and isinstance(fl, Mapping) and fl.get("kind") == "scheduled":
        v = _scheduled_approach_mm_per_s(fl, force_N)
        if v is not None:
            speeds.append(v)
    return min(speeds) if speeds else 40.0


def _scheduled_approach_mm_per_s(fl: Mapping[str, Any], force_N: float) -> float | None:
    """The scheduled law's approach speed for this force (control_law.ApproachSpeed), None if the section
    is incomplete (the controller's own validation reports that when the cell runs)."""
    from rtcontrol.control.control_law import ApproachSpeed

    try:
        ap = fl["scheduled"]["approach"]
        law = ApproachSpeed(float(ap["design_stiffness_N_per_m"]), float(ap["reaction_ms"]) / 1000.0,
                            float(ap["overshoot_floor_N"]), float(ap["overshoot_fraction"]),
                            float(fl["contact_threshold_N"]), float(ap["min_speed_mm_per_s"]) / 1000.0,
                            float(fl.get("approach_speed_mm_per_s", 40.0)) / 1000.0)
    except (KeyError, TypeError, ValueError):
        return None
    return 1000.0 * law.speed(force_N)


def cell(base: Scenario, c: Cell, *, approach_speed_mm_per_s: float = 40.0,
         hard_limit_N: float | None = None) -> Scenario:
    """The base experiment overlaid with one cell: object stiffness and surface height, the force
    reference, the reference pose's z (its x, y and angles kept), a run long enough to judge it, and
    `limits.max_force_N` raised to twice the force if needed (never above the controller's hard limit
    `hard_limit_N`). The base must have exactly one `environment.object`."""
    env = base.experiment.get("environment") or {}
    if not isinstance(env, dict) or "object" not in env or "objects" in env:
        raise ConfigError(base.source, "environment.object", "an envelope cell needs exactly one `object`")
    if "waypoints" in (base.experiment.get("reference") or {}):
        raise ConfigError(base.source, "reference.waypoints", "an envelope cell needs a fixed `reference.pose`")
    limit = max(float((base.experiment.get("limits") or {}).get("max_force_N", 30.0)), 2.0 * c.force_N)
    if hard_limit_N is not None:
        limit = min(limit, hard_limit_N)
    changes: dict[str, Any] = {
        "name": f"{base.name}-{c.label}",
        "duration_s": duration_s(c, approach_speed_mm_per_s),
        "environment.object.stiffness_N_per_m": float(c.stiffness_N_per_m),
        "environment.object.z_mm": float(c.surface_mm),
        "reference.force_N": float(c.force_N),
        "reference.pose.z_mm": round(float(c.surface_mm + c.ref_above_mm), 6),
        "limits.max_force_N": float(limit),
    }
    if c.plant:
        changes["environment.plant"] = dict(c.plant)
    exp = overlay.apply(base.experiment, changes, create=True, where=base.source)
    return Scenario(exp["name"], "force", exp, base.source, None, base.bounds)
