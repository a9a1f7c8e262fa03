"""FuzzyController against scikit-fuzzy built from the same YAML, and its two exact centroids against each other."""

from __future__ import annotations

import copy
import itertools
import random

import numpy as np
import pytest

# scikit-fuzzy is a declared test dependency: its absence fails here rather than skipping the comparison.
# (skfuzzy.control needs networkx, which scikit-fuzzy 0.5.0 does not declare.)
import skfuzzy.control  # noqa: F401

from rtcontrol.control.fuzzy import (
    LABELS,
    FuzzyController,
    clipped_centroid,
    level_coefficients,
    sliced_moments,
    trapezoid_params,
)
from rtcontrol.lab.fuzzy_bench import (
    DEFAULT_CONFIG,
    build_skfuzzy,
    load_fuzzy_mapping,
    random_inputs,
    reference_universe,
    skfuzzy_outputs,
)

TOL = 1e-3  # the agreement bound (measured: below 1e-6)


@pytest.fixture(scope="module")
def fuzzy() -> dict:
    return load_fuzzy_mapping(DEFAULT_CONFIG)


@pytest.fixture(scope="module")
def array_sim(fuzzy):
    """One skfuzzy simulation for array inputs, shared (building one takes seconds: O(rules^2) graph work)."""
    return build_skfuzzy(fuzzy)


@pytest.fixture(scope="module")
def fc() -> FuzzyController:
    return FuzzyController.from_yaml(DEFAULT_CONFIG)


def _vertex_inputs(fuzzy: dict) -> tuple[np.ndarray, np.ndarray]:
    """Every combination of set vertices and peaks, plus points beyond both ends of each universe."""
    axes = []
    for name in ("force_error", "force_rate"):
        lo, hi = fuzzy[name]["universe"]
        pts = {float(v) for t in fuzzy[name]["sets"].values() for v in t}
        pts |= {0.5 * (t[1] + t[2]) for t in fuzzy[name]["sets"].values()}
        pts |= {lo - 1.0, hi + 1.0, 10.0 * lo, 10.0 * hi}
        axes.append(sorted(pts))
    grid = np.array(list(itertools.product(*axes)))
    return grid[:, 0], grid[:, 1]


def test_reference_universe_has_at_least_2001_points(fuzzy):
    for name in ("force_error", "force_rate", "gain"):
        u = reference_universe(fuzzy[name])
        assert len(u) >= 2001
        assert u[0] == fuzzy[name]["universe"][0] and u[-1] == fuzzy[name]["universe"][1]


def test_skfuzzy_array_input_equals_scalar_input(fuzzy, array_sim):
    e, r = random_inputs(fuzzy, 4, seed=7)
    array = skfuzzy_outputs(array_sim, fuzzy, e, r)
    scalar_sim = build_skfuzzy(fuzzy)
    scalar = [float(skfuzzy_outputs(scalar_sim, fuzzy, x, y)) for x, y in zip(e, r, strict=True)]
    np.testing.assert_allclose(array, scalar, rtol=0, atol=1e-12)


def test_matches_skfuzzy_on_random_and_vertex_inputs(fuzzy, array_sim, fc):
    e, r = random_inputs(fuzzy, 1000, seed=2)
    ve, vr = _vertex_inputs(fuzzy)
    e = np.concatenate([e, ve])
    r = np.concatenate([r, vr])
    lo, hi = fuzzy["force_error"]["universe"]
    assert np.count_nonzero((e < lo) | (e > hi)) > 100  # out-of-range inputs are part of the comparison
    ref = skfuzzy_outputs(array_sim, fuzzy, e, r)
    ours = np.array([fc.evaluate(x, y) for x, y in zip(e.tolist(), r.tolist(), strict=True)])
    assert fc.no_rule_fired == 0
    err = np.abs(ours - ref)
    worst = int(np.argmax(err))
    assert err[worst] <= TOL, f"e={e[worst]} rate={r[worst]}: ours {ours[worst]} skfuzzy {ref[worst]}"
    assert ours.std() > 0.1  # the comparison covers the output range, not one constant


def _overlapping_config(base: dict) -> dict:
    """Gain sets where three overlap at once and cores overlap: not a chain, so the general envelope runs."""
    cfg = copy.deepcopy(base)
    cfg["gain"]["sets"] = {
        "NL": [-1.0, -1.0, -0.6, -0.1],
        "NM": [-0.9, -0.5, -0.4, 0.2],
        "NS": [-0.6, -0.3, -0.3, 0.1],
        "Z": [-0.4, -0.05, 0.1, 0.5],
        "PS": [-0.2, 0.3, 0.3, 0.6],
        "PM": [0.0, 0.45, 0.6, 0.95],
        "PL": [0.4, 0.9, 1.0, 1.0],
    }
    # and input sets overlapping beyond their neighbours (still no gaps)
    cfg["force_error"]["sets"]["NS"] = [-12.0, -1.0, -1.0, 3.0]
    cfg["force_rate"]["sets"]["PS"] = [-10.0, 5.0, 5.0, 60.0]
    return cfg


def test_general_sets_match_skfuzzy(fuzzy):
    cfg = _overlapping_config(fuzzy)
    fc = FuzzyController.from_dict(cfg)
    assert fc.method == "envelope"
    e, r = random_inputs(cfg, 400, seed=5)
    rng = np.random.default_rng(6)  # and a dense sample where most sets overlap
    e = np.concatenate([e, rng.uniform(-15, 15, 200)])
    r = np.concatenate([r, rng.uniform(-80, 80, 200)])
    ref = skfuzzy_outputs(build_skfuzzy(cfg), cfg, e, r)
    ours = np.array([fc.evaluate(x, y) for x, y in zip(e.tolist(), r.tolist(), strict=True)])
    np.testing.assert_allclose(ours, ref, rtol=0, atol=TOL)


def _chain_set_families() -> list[list[list[float]]]:
    fam = [load_fuzzy_mapping(DEFAULT_CONFIG)["gain"]["sets"][lab] for lab in LABELS]
    edges = [-1.0 + 2 * k / 7 for k in range(8)]
    rectangles = [[edges[k], edges[k], edges[k + 1], edges[k + 1]] for k in range(7)]
    # irregular: vertical edges, gaps, plateaus, touching supports
    irregular = [
        [-1.0, -1.0, -0.9, -0.7],
        [-0.8, -0.8, -0.6, -0.5],
        [-0.6, -0.5, -0.5, -0.5],
        [-0.5, -0.2, 0.0, 0.1],
        [0.2, 0.3, 0.3, 0.4],
        [0.35, 0.5, 0.6, 0.9],
        [0.6, 0.95, 1.0, 1.0],
    ]
    return [fam, rectangles, irregular]


@pytest.mark.parametrize("family", range(3))
def test_sliced_centroid_equals_general_envelope(family):
    sets = [trapezoid_params(t) for t in _chain_set_families()[family]]
    chain = level_coefficients(sets)
    assert chain is not None
    coefs, pairs = chain
    rng = random.Random(family)
    for trial in range(3000):
        levels = [0.0] * 7
        for k in rng.sample(range(7), rng.randint(1, 7)):
            levels[k] = rng.choice((1.0, 0.5, rng.random()))
        if trial % 10 == 0:  # equal levels on neighbours
            levels = [0.7 if lv else 0.0 for lv in levels]
        a1, m1 = sliced_moments(coefs, pairs, levels)
        a2, m2 = clipped_centroid(sets, [(k, lv) for k, lv in enumerate(levels) if lv > 0])
        assert a1 == pytest.approx(a2, rel=1e-9, abs=1e-12)
        assert m1 / a1 == pytest.approx(m2 / a2, rel=1e-9, abs=1e-12), levels


def test_general_envelope_against_dense_numeric_integral():
    """The envelope with vertical edges and triple overlaps, against a dense trapezoid-rule integral."""
    raw = list(_overlapping_config(load_fuzzy_mapping(DEFAULT_CONFIG))["gain"]["sets"].values())
    raw[2] = [-0.6, -0.6, -0.3, -0.3]  # a rectangle: vertical edges inside the universe
    sets = [trapezoid_params(t) for t in raw]
    assert level_coefficients(sets) is None
    y = np.linspace(-1.0, 1.0, 400_001)
    mus = []
    for a, b, c, d in raw:
        rise = np.where(y < b, (y - a) / (b - a) if b > a else 0.0, 1.0) if b > a else np.where(y >= a, 1.0, 0.0)
        fall = np.where(y > c, (d - y) / (d - c) if d > c else 0.0, 1.0) if d > c else np.where(y <= d, 1.0, 0.0)
        mus.append(np.clip(np.minimum(rise, fall), 0.0, 1.0))
    rng = random.Random(11)
    cases = [[0.7354732653155476, 0.27564536179392846, 0.27564536179392846, 0, 0, 0, 0]]  # equal plateaus (was a bug)
    cases += [[rng.choice((0.0, 1.0, 0.4, rng.random())) for _ in range(7)] for _ in range(20)]
    for levels in cases:
        if not any(levels):
            continue
        agg = np.max([np.minimum(lv, mu) for lv, mu in zip(levels, mus, strict=True)], axis=0)
        expected = np.trapezoid(agg * y, y) / np.trapezoid(agg, y)
        area, mom = clipped_centroid(sets, [(k, lv) for k, lv in enumerate(levels) if lv > 0])
        assert mom / area == pytest.approx(expected, abs=1e-5)
