"""FuzzyController: the Table at its set peaks, clipping, the no-rule default, config errors, round trips."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import yaml

from rtcontrol.control.fuzzy import LABELS, FuzzyController
from rtcontrol.core.config import load_yaml
from rtcontrol.core.errors import ConfigError
from rtcontrol.lab.fuzzy_bench import DEFAULT_CONFIG, bench, load_fuzzy_mapping

PAPER_TABLE = """
    z  ns nm nl nl nl nl
    z  z  ns nm nl nl nl
    z  z  z  ns ns nm nl
    pl pm ps z  ns nm nl
    pl pm ps ps z  z  z
    pl pl pm pm ps z  z
    pl pl pl pl pm ps z
"""


@pytest.fixture(scope="module")
def fc() -> FuzzyController:
    return FuzzyController.from_yaml(DEFAULT_CONFIG)


@pytest.fixture
def base() -> dict:
    return load_fuzzy_mapping(DEFAULT_CONFIG)


def trapezoid_centroid(a: float, b: float, c: float, d: float) -> float:
    """Centroid of the unclipped trapezoid: rising triangle + rectangle + falling triangle."""
    parts = [(0.5 * (b - a), a + 2 * (b - a) / 3), (c - b, 0.5 * (b + c)), (0.5 * (d - c), c + (d - c) / 3)]
    return sum(w * x for w, x in parts) / sum(w for w, _ in parts)


def test_config_holds_the_papers_table_and_z_spans_1N(base, fc):
    assert base["rules"] == [row.split() for row in PAPER_TABLE.strip().splitlines()]
    assert [[LABELS[k].lower() for k in row] for row in fc.rules] == base["rules"]
    assert fc.force_error.universe == (-50.0, 50.0)
    assert fc.force_error.sets[LABELS.index("Z")] == (-1.0, 0.0, 0.0, 1.0)
    assert fc.force_error.membership("Z", 1.0) == 0.0 and fc.force_error.membership("Z", 0.999) > 0.0


@pytest.mark.parametrize("i", range(7))
@pytest.mark.parametrize("j", range(7))
def test_every_rule_fires_alone_at_its_set_peaks(fc, i, j):
    e, r = fc.force_error.peak(LABELS[i]), fc.force_rate.peak(LABELS[j])
    d = fc.evaluate_detail(e, r)
    assert d.rule_strengths[i][j] == 1.0
    assert sum(map(sum, d.rule_strengths)) == 1.0  # no other rule fires
    k = fc.rules[i][j]
    assert d.gain_levels[k] == 1.0 and sum(d.gain_levels) == 1.0
    expected = trapezoid_centroid(*fc.gain.sets[k])
    assert fc.evaluate(e, r) == pytest.approx(expected, abs=1e-12)
    assert d.output == pytest.approx(expected, abs=1e-12)
    assert fc.last_fired


def test_inputs_outside_the_universe_are_clipped(fc):
    e_lo, e_hi = fc.force_error.universe
    r_lo, r_hi = fc.force_rate.universe
    for r in (2 * r_lo, 0.1 * r_lo, 0.0, 0.01 * r_hi, 0.5 * r_hi):
        assert fc.evaluate(1e6, r) == fc.evaluate(e_hi, r)
        assert fc.evaluate(-math.inf, r) == fc.evaluate(e_lo, r)
    for e in (-30.0, -0.4, 2.0):
        assert fc.evaluate(e, 1e9) == fc.evaluate(e, r_hi)
        assert fc.evaluate(e, r_lo - 1.0) == fc.evaluate(e, r_lo)
    d = fc.evaluate_detail(e_hi + 30.0, r_lo - 400.0)
    assert (d.force_error, d.force_rate) == (e_hi, r_lo)


def test_output_stays_in_the_gain_universe_and_varies(fc):
    rng = np.random.default_rng(4)
    r_lo, r_hi = fc.force_rate.universe
    rates = rng.uniform(1.2 * r_lo, 1.2 * r_hi, 500)
    out = [fc.evaluate(e, r) for e, r in zip(rng.uniform(-60, 60, 500), rates, strict=True)]
    assert min(out) >= -1.0 and max(out) <= 1.0
    assert max(out) - min(out) > 1.0


def _gappy(base: dict) -> dict:
    """Force-error sets with a gap on (2, 4) N, and a gain universe whose centre is not 0."""
    cfg = copy.deepcopy(base)
    cfg["force_error"]["sets"]["PS"] = [0, 1, 1, 2]
    cfg["force_error"]["sets"]["PM"] = [4, 5, 5, 20]
    cfg["gain"] = {
        "universe": [0, 2],
        "sets": {lab: [t + 1 for t in base["gain"]["sets"][lab]] for lab in LABELS},
    }
    return cfg


def test_no_rule_fired_gives_the_centre_of_the_gain_universe_and_counts(base):
    fc = FuzzyController.from_dict(_gappy(base))
    assert fc.default_output == 1.0
    assert fc.evaluate(3.0, 10.0) == 1.0
    assert not fc.last_fired and fc.no_rule_fired == 1
    d = fc.evaluate_detail(3.0, 10.0)
    assert not d.fired and d.output == 1.0 and not any(d.gain_levels)
    # at the PS peak, below the gap, with the rate at NL's peak only rule (PS, NL) -> PL fires
    assert fc.evaluate(1.0, fc.force_rate.peak("NL")) > 1.5
    assert fc.last_fired and fc.no_rule_fired == 1
    assert fc.evaluate(math.nan, 0.0) == 1.0 and fc.evaluate(0.0, math.nan) == 1.0
    assert not fc.last_fired and fc.no_rule_fired == 3


def test_detail_agrees_with_evaluate(fc):
    rng = np.random.default_rng(9)
    for e, r in zip(rng.uniform(-20, 20, 200), rng.uniform(-150, 150, 200), strict=True):
        d = fc.evaluate_detail(e, r)
        assert d.output == pytest.approx(fc.evaluate(e, r), abs=1e-12)
        assert all(0.0 <= mu <= 1.0 for mu in d.mu_force_error + d.mu_force_rate)
        # memberships of each input sum to 1: the configured sets leave no gaps
        assert sum(d.mu_force_error) == pytest.approx(1.0) and sum(d.mu_force_rate) == pytest.approx(1.0)


def test_surface_is_evaluate_on_the_grid_and_leaves_diagnostics(base):
    fc = FuzzyController.from_dict(_gappy(base))
    fc.evaluate(3.0, 0.0)
    e = [-60.0, -3.0, 0.2, 3.0, 1.5, 60.0]
    r = np.linspace(*fc.force_rate.universe, 7)
    s = fc.surface(e, r)
    assert s.shape == (6, 7)
    assert fc.no_rule_fired == 1 and not fc.last_fired  # untouched by the surface's own gap points
    assert np.all(s[3] == fc.default_output)
    assert [[fc.evaluate(x, y) for y in r] for x in e] == s.tolist()


def test_from_section_and_from_dict_and_to_config_rebuild_the_same_controller(fc, base):
    whole = FuzzyController.from_section(load_yaml(DEFAULT_CONFIG))
    part = FuzzyController.from_section(load_yaml(DEFAULT_CONFIG).section("fuzzy"))
    again = FuzzyController.from_dict(fc.to_config())
    yaml_again = FuzzyController.from_dict(yaml.safe_load(yaml.safe_dump(fc.to_config())))
    for x in (whole, part, again, yaml_again):
        assert x.rules == fc.rules and x.gain == fc.gain and x.force_rate == fc.force_rate
        for e, r in ((0.3, -2.0), (-12.0, 40.0), (7.0, 300.0)):
            assert x.evaluate(e, r) == fc.evaluate(e, r)
    assert fc.to_config()["rules"] == base["rules"]
    assert fc.method == "sliced"


def _write(tmp_path, fuzzy: object) -> str:
    path = tmp_path / "controller.yaml"
    path.write_text(yaml.safe_dump({"rate_hz": 1000, "fuzzy": fuzzy}))
    return str(path)


def _drop(d: dict, *keys: str) -> dict:
    for k in keys[:-1]:
        d = d[k]
    del d[keys[-1]]


BAD_CONFIGS = [
    # (mutation, key named in the error, words of the problem, value shown or None)
    (lambda f: _drop(f, "gain"), "fuzzy.gain", "missing", None),
    (lambda f: _drop(f, "force_rate", "sets", "PM"), "fuzzy.force_rate.sets.PM", "missing", None),
    (lambda f: _drop(f, "force_error", "universe"), "fuzzy.force_error.universe", "missing", None),
    (lambda f: f["force_error"]["sets"].update(NL="wide"), "fuzzy.force_error.sets.NL", "list of 4", "'wide'"),
    (lambda f: f["force_rate"]["sets"]["Z"].__setitem__(1, "0"), "fuzzy.force_rate.sets.Z[1]", "number", "'0'"),
    (lambda f: f["gain"].update(universe=5), "fuzzy.gain.universe", "list of 2", "5"),
    (lambda f: f["gain"].update(universe=[1, -1]), "fuzzy.gain.universe", "low < high", "[1.0, -1.0]"),
    (lambda f: f.update(force_rate=[1, 2]), "fuzzy.force_rate", "mapping", "[1, 2]"),
    (lambda f: f["force_error"]["sets"].update(PL=[5, 20, 60, 60]), "fuzzy.force_error.sets.PL", "outside", "60.0"),
    (lambda f: f["gain"]["sets"].update(NL=[-1.5, -1, -0.75, -0.5]), "fuzzy.gain.sets.NL", "outside", "-1.5"),
    (lambda f: f["force_error"]["sets"].update(Z=[-1, 1, 0, 1]), "fuzzy.force_error.sets.Z", "a <= b <= c <= d", "1.0"),
    (lambda f: f["force_error"]["sets"].update(Z=[1, 1, 1, 1]), "fuzzy.force_error.sets.Z", "zero width", "1.0"),
    (lambda f: f["gain"]["sets"].update(NS=[0.5, 0.6, 0.6, 0.7]), "fuzzy.gain.sets.Z", "right of NS's (0.6)", None),
    (lambda f: f["force_error"]["sets"].update(ZE=[-1, 0, 0, 1]), "fuzzy.force_error.sets.ZE", "unknown key", None),
    (lambda f: f.update(gian={}), "fuzzy.gian", "unknown key", None),
    (lambda f: f.update(rules="table"), "fuzzy.rules", "7 rows", "'table'"),
    (lambda f: f["rules"].pop(), "fuzzy.rules", "7 rows", "not 6 rows"),
    (lambda f: f["rules"][2].append("z"), "fuzzy.rules[2]", "7 gain set names", "not 8"),
    (lambda f: f["rules"][2].__setitem__(3, "zz"), "fuzzy.rules[2][3]", "must name a gain set", "'zz'"),
    (lambda f: f["rules"][6].__setitem__(0, False), "fuzzy.rules[6][0]", "must name a gain set", "False"),
]


@pytest.mark.parametrize(("mutate", "key", "problem", "shown"), BAD_CONFIGS)
def test_config_errors_name_file_key_and_value(tmp_path, base, mutate, key, problem, shown):
    mutate(base)
    path = _write(tmp_path, base)
    with pytest.raises(ConfigError) as info:
        FuzzyController.from_yaml(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: {key}")
    assert problem in msg
    if shown is not None:
        assert shown in msg


def test_missing_fuzzy_section_and_file(tmp_path):
    path = tmp_path / "controller.yaml"
    path.write_text("rate_hz: 1000\n")
    with pytest.raises(ConfigError, match="fuzzy: missing required key"):
        FuzzyController.from_yaml(path)
    with pytest.raises(ConfigError, match="cannot read"):
        FuzzyController.from_yaml(tmp_path / "nope.yaml")


def test_rule_names_are_case_insensitive(base):
    base["rules"] = [[name.upper() for name in row] for row in base["rules"]]
    assert FuzzyController.from_dict(base).rules == FuzzyController.from_yaml(DEFAULT_CONFIG).rules


def test_bench_reports_both_figures():
    out = bench(calls=50, skfuzzy_calls=2)  # scikit-fuzzy is a test dependency: skfuzzy_us must be there
    assert set(out) == {"fuzzy_us", "skfuzzy_us"}
    assert out["fuzzy_us"] > 0 and out["skfuzzy_us"] > out["fuzzy_us"]
