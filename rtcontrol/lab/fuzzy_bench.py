"""Benchmark of the fuzzy controller, and scikit-fuzzy built from the same YAML as its reference.

The reference is deliberately independent of rtcontrol.control.fuzzy: it reads the raw ``fuzzy:`` mapping
with PyYAML and builds a scikit-fuzzy ``ControlSystem`` (trapmf per set, one Rule per Table cell,
min/max Mamdani, centroid). It is slow (about 20 ms per scalar call, megabytes of garbage), so it
is for tests and this benchmark only, never the control loop.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rtcontrol.control.fuzzy import LABELS, FuzzyController
from rtcontrol.core.paths import CONFIG_DIR

DEFAULT_CONFIG = CONFIG_DIR / "controller.yaml"
INPUTS = ("force_error", "force_rate")


def load_fuzzy_mapping(path: str | Path) -> dict[str, Any]:
    """The raw ``fuzzy:`` mapping of a controller YAML (no validation: that is rtcontrol.control.fuzzy's job)."""
    with open(path) as f:
        return yaml.safe_load(f)["fuzzy"]


def reference_universe(var: Mapping[str, Any], points: int = 2001) -> np.ndarray:
    """``points`` evenly spaced samples of the universe, plus every set vertex.

    The vertices make scikit-fuzzy's sampled trapmf exactly the configured trapezoid (without
    them a peak between two samples is shaved off by up to slope * step).
    """
    lo, hi = (float(v) for v in var["universe"])
    vertices = [float(v) for t in var["sets"].values() for v in t]
    return np.union1d(np.linspace(lo, hi, points), vertices)


def build_skfuzzy(fuzzy: Mapping[str, Any], points: int = 2001) -> Any:
    """A scikit-fuzzy ControlSystemSimulation equivalent to FuzzyController.from_dict(fuzzy)."""
    import skfuzzy as fz
    from skfuzzy import control as ctrl

    variables = {}
    for name in (*INPUTS, "gain"):
        universe = reference_universe(fuzzy[name], points)
        var = ctrl.Consequent(universe, name, defuzzify_method="centroid") if name == "gain" else ctrl.Antecedent(
            universe, name
        )
        for label in LABELS:
            var[label] = fz.trapmf(universe, [float(v) for v in fuzzy[name]["sets"][label]])
        variables[name] = var
    fe, fr, gain = variables["force_error"], variables["force_rate"], variables["gain"]
    rules = [
        ctrl.Rule(fe[le] & fr[lr], gain[str(cons).upper()])
        for le, row in zip(LABELS, fuzzy["rules"], strict=True)
        for lr, cons in zip(LABELS, row, strict=True)
    ]
    return ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules), clip_to_bounds=True)


def skfuzzy_outputs(sim: Any, fuzzy: Mapping[str, Any], e: Any, rate: Any) -> np.ndarray:
    """Reference outputs for arrays (or scalars) of inputs, clipped to their universes first.

    Use one simulation for arrays and another for scalars: skfuzzy resets a simulation that
    switches between the two.
    """
    e_lo, e_hi = fuzzy["force_error"]["universe"]
    r_lo, r_hi = fuzzy["force_rate"]["universe"]
    e = np.clip(np.asarray(e, dtype=float), e_lo, e_hi)
    rate = np.clip(np.asarray(rate, dtype=float), r_lo, r_hi)
    with warnings.catch_warnings():
        # Both inputs are always replaced together, so a change of array shape is harmless; and
        # skfuzzy 0.5 calls np.maximum(a, b, out) positionally, which numpy 2 deprecates.
        warnings.filterwarnings("ignore", "Input array is shape", UserWarning)
        warnings.filterwarnings("ignore", "Passing more than 2 positional", DeprecationWarning)
        sim.input["force_error"] = e if e.ndim else float(e)
        sim.input["force_rate"] = rate if rate.ndim else float(rate)
        sim.compute()
    return np.asarray(sim.output["gain"], dtype=float)


def random_inputs(fuzzy: Mapping[str, Any], n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Inputs spread over 1.2x each universe (so about 1 in 6 is out of range), reproducibly."""
    rng = np.random.default_rng(seed)
    out = []
    for name in INPUTS:
        lo, hi = (float(v) for v in fuzzy[name]["universe"])
        mid, half = 0.5 * (lo + hi), 0.6 * (hi - lo)
        out.append(rng.uniform(mid - half, mid + half, n))
    return out[0], out[1]


def _median_us(samples_ns: list[int]) -> float:
    return float(np.median(samples_ns)) / 1000.0


def bench(path: str | Path = DEFAULT_CONFIG, calls: int = 2000, skfuzzy_calls: int = 1000) -> dict[str, float]:
    """Median per-call times (us) of FuzzyController.evaluate and of scalar scikit-fuzzy on the same inputs.

    ``skfuzzy_us`` is left out when scikit-fuzzy is not installed. skfuzzy is timed on the first
    ``skfuzzy_calls`` of the same inputs (>= 1000 for a median worth quoting; ~20 ms each).
    """
    fuzzy = load_fuzzy_mapping(path)
    fc = FuzzyController.from_yaml(path)
    e, r = random_inputs(fuzzy, max(calls, skfuzzy_calls))
    pairs = list(zip(e.tolist(), r.tolist(), strict=True))
    evaluate = fc.evaluate
    clock = time.perf_counter_ns
    for x, y in pairs[:200]:  # warm-up
        evaluate(x, y)
    samples = []
    for x, y in pairs[:calls]:
        t0 = clock()
        evaluate(x, y)
        samples.append(clock() - t0)
    out = {"fuzzy_us": _median_us(samples)}
    try:
        sim = build_skfuzzy(fuzzy)
    except ImportError:
        return out
    samples = []
    for x, y in pairs[:skfuzzy_calls]:
        t0 = clock()
        skfuzzy_outputs(sim, fuzzy, x, y)
        samples.append(clock() - t0)
    out["skfuzzy_us"] = _median_us(samples)
    return out


if __name__ == "__main__":
    print(bench())
