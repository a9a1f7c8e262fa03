"""The paper's fuzzy gain scheduler: Mamdani max-min inference with an exact centroid.

Two inputs (force error ``e = f_r - f`` in N, rate of force ``df/dt`` in N/s), one output (the
impedance filter gain), seven trapezoidal sets each (NL NM NS Z PS PM PL) and the 49 rules of the
paper's Table, read from the ``fuzzy:`` section of config/controller.yaml.

Inference, as MATLAB's ``mamfis`` defaults and scikit-fuzzy: AND = min, implication = min (clip),
aggregation = max, defuzzification = centroid. The aggregate is piecewise linear in the output,
so its centroid is computed exactly (area and first moment per linear piece), not on a grid.

Conventions:
* Inputs outside their universe are clipped to it (shoulder sets then hold their value).
* If no rule fires (a gap between sets, or a NaN input) the output is the centre of the gain
  universe (MATLAB's convention), ``last_fired`` is False and ``no_rule_fired`` counts it.
* A set's core ``[b, c]`` is closed: at a vertical edge (``a == b`` or ``c == d``) the membership is 1.
* Hot path: ``evaluate`` is pure Python on floats (numpy's per-call overhead would dominate), keeps
  no state between calls other than the two diagnostics above, and is not thread-safe for them.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtcontrol.core.config import Section, load_yaml

LABELS: tuple[str, ...] = ("NL", "NM", "NS", "Z", "PS", "PM", "PL")
VARIABLES: tuple[str, ...] = ("force_error", "force_rate", "gain")

# A set after precomputation: (a, b, c, d, 1/(b-a), 1/(d-c)); a slope is 0.0 for a vertical edge
# (never used: a point strictly inside a zero-width edge does not exist).
_SetParams = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class FuzzyVariable:
    """One linguistic variable: a universe and the seven trapezoids, in LABELS order."""

    name: str
    universe: tuple[float, float]
    sets: tuple[tuple[float, float, float, float], ...]

    @classmethod
    def from_section(cls, s: Section, name: str) -> FuzzyVariable:
        s.reject_unknown({"universe", "sets"})
        lo, hi = s.vector("universe", 2)
        if not lo < hi:
            raise s.error("universe", "must be [low, high] with low < high", [lo, hi])
        sets_s = s.section("sets")
        sets_s.reject_unknown(set(LABELS))
        sets = []
        prev_centre = -math.inf
        prev_label = ""
        for label in LABELS:
            a, b, c, d = sets_s.vector(label, 4)
            shown = [a, b, c, d]
            if not a <= b <= c <= d:
                raise sets_s.error(label, "must be a trapezoid [a, b, c, d] with a <= b <= c <= d", shown)
            if not a < d:
                raise sets_s.error(label, "has zero width (needs a < d)", shown)
            if a < lo or d > hi:
                raise sets_s.error(label, f"lies outside the universe [{lo:g}, {hi:g}]", shown)
            centre = 0.5 * (b + c)
            if not centre > prev_centre:
                problem = f"core centre {centre:g} must lie right of {prev_label}'s ({prev_centre:g}): sets go NL..PL"
                raise sets_s.error(label, problem, shown)
            prev_centre = centre
            prev_label = label
            sets.append((a, b, c, d))
        return cls(name, (lo, hi), tuple(sets))

    def membership(self, label: str, x: float) -> float:
        """Membership of x (not clipped) in one set: slow, for tests and plots."""
        return _membership(trapezoid_params(self.sets[LABELS.index(label)]), x)

    def peak(self, label: str) -> float:
        """The centre of a set's core (membership 1 there)."""
        _, b, c, _ = self.sets[LABELS.index(label)]
        return 0.5 * (b + c)

    def to_config(self) -> dict[str, Any]:
        sets = {lab: list(t) for lab, t in zip(LABELS, self.sets, strict=True)}
        return {"universe": list(self.universe), "sets": sets}


@dataclass(frozen=True)
class FuzzyDetail:
    """Everything one inference computed (for tests, plots and tuning; not the hot path)."""

    output: float
    fired: bool
    force_error: float  # the inputs after clipping
    force_rate: float
    mu_force_error: tuple[float, ...]  # per set, LABELS order
    mu_force_rate: tuple[float, ...]
    rule_strengths: tuple[tuple[float, ...], ...]  # [error set][rate set], the Table's layout
    gain_levels: tuple[float, ...]  # clip level alpha_k of each gain set (max over its rules)


def trapezoid_params(t: Sequence[float]) -> _SetParams:
    """[a, b, c, d] -> (a, b, c, d, rising slope, falling slope), the form every function here takes."""
    a, b, c, d = (float(v) for v in t)
    return (a, b, c, d, 1.0 / (b - a) if b > a else 0.0, 1.0 / (d - c) if d > c else 0.0)


def _membership(p: _SetParams, x: float) -> float:
    a, b, c, d, rs, fs = p
    if x < b:
        return (x - a) * rs if x > a else 0.0
    if x <= c:
        return 1.0
    return (d - x) * fs if x < d else 0.0


def _candidates(sets: Sequence[_SetParams], lo: float, hi: float) -> tuple[list[float], list[tuple[Any, ...]]]:
    """Sorted breakpoints of a universe and, per interval between them, the sets that can be nonzero there.

    A set is a candidate for the closed interval if its closed support meets it; evaluate() then
    computes the exact membership of only those (typically 2 or 3 of the 7).
    """
    edges = sorted({lo, hi, *(v for p in sets for v in p[:4])})
    cands = []
    for x0, x1 in zip(edges, edges[1:], strict=False):
        cands.append(tuple((i, p) for i, p in enumerate(sets) if p[0] <= x1 and p[3] >= x0))
    return edges, cands


def _line_piece(vm: float, s: float, m: float, u: float, v: float) -> tuple[float, float]:
    """Area and first moment over [u, v] of the line through (m, vm) with slope s."""
    w = v - u
    c = 0.5 * (u + v)
    area = (vm + s * (c - m)) * w
    return area, area * c + s * w * w * w / 12.0


def _envelope(lines: list[tuple[float, float]], m: float, x0: float, x1: float) -> tuple[float, float]:
    """Area and moment of the upper envelope of >= 3 lines on [x0, x1] (rare: 3 sets overlapping)."""
    cuts = [x0, x1]
    for i, (vi, si) in enumerate(lines):
        for vj, sj in lines[i + 1 :]:
            if si != sj:
                xc = m - (vi - vj) / (si - sj)
                if x0 < xc < x1:
                    cuts.append(xc)
    cuts.sort()
    area = mom = 0.0
    for u, v in zip(cuts, cuts[1:], strict=False):
        if v > u:
            c = 0.5 * (u + v)
            vm, s = max(lines, key=lambda ln: ln[0] + ln[1] * (c - m))
            da, dm = _line_piece(vm, s, m, u, v)
            area += da
            mom += dm
    return area, mom


def clipped_centroid(sets: Sequence[_SetParams], levels: Any) -> tuple[float, float]:
    """Area and first moment of max_k min(alpha_k, mu_k(y)) over the sets with alpha_k > 0.

    Breakpoints are each set's a, d and the points p, q where its edges reach its clip level.
    Between consecutive breakpoints every clipped set is one straight line, so the aggregate is
    the upper envelope of at most a few lines: integrated exactly, splitting where two lines cross.
    Each piece is evaluated at its midpoint (never at a breakpoint), so vertical edges need no care.
    ``levels`` yields (set index, alpha) pairs, alpha > 0.
    """
    shapes = []
    pts: list[float] = []
    for k, al in levels:
        a, b, c, d, rs, fs = sets[k]
        p = a + al * (b - a)
        q = d - al * (d - c)
        shapes.append((a, p, q, d, al, rs, fs))
        pts += (a, p, q, d)
    pts.sort()
    area = mom = 0.0
    x0 = pts[0]
    for x1 in pts:
        if x1 <= x0:
            continue
        m = 0.5 * (x0 + x1)
        n = 0
        v1 = s1 = v2 = s2 = 0.0
        more: list[tuple[float, float]] | None = None
        for a, p, q, d, al, rs, fs in shapes:
            if m <= a or m >= d:
                continue
            if m < p:
                v = (m - a) * rs
                s = rs
            elif m <= q:
                v = al
                s = 0.0
            else:
                v = (d - m) * fs
                s = -fs
            if n == 0:
                v1, s1 = v, s
            elif n == 1:
                v2, s2 = v, s
            else:
                if more is None:
                    more = [(v1, s1), (v2, s2)]
                more.append((v, s))
            n += 1
        if n == 1:
            w = x1 - x0
            da = v1 * w
            area += da
            mom += da * m + s1 * w * w * w / 12.0
        elif n == 2:
            xc = m - (v1 - v2) / (s1 - s2) if s1 != s2 else x0
            if x0 < xc < x1:
                # They cross inside: the flatter line is on top before xc, the steeper after (decided by
                # slope, not by values at x0, which tie when xc rounds to just inside the segment).
                if s1 < s2:
                    da, dm = _line_piece(v1, s1, m, x0, xc)
                    db, dn = _line_piece(v2, s2, m, xc, x1)
                else:
                    da, dm = _line_piece(v2, s2, m, x0, xc)
                    db, dn = _line_piece(v1, s1, m, xc, x1)
                area += da + db
                mom += dm + dn
            else:
                w = x1 - x0
                if v2 > v1:
                    v1, s1 = v2, s2
                da = v1 * w
                area += da
                mom += da * m + s1 * w * w * w / 12.0
        elif n > 2 and more is not None:
            da, dm = _envelope(more, m, x0, x1)
            area += da
            mom += dm
        x0 = x1
    return area, mom


# Area and first moment of a trapezoid clipped at level al, as polynomials in al:
# area = al (c1 - al c2), moment = al (m1 - al (m2 - al m3)).
_Coef = tuple[float, float, float, float, float]
_PairCoef = tuple[float, _Coef]


def _level_coef(a: float, d: float, wl: float, wr: float) -> _Coef:
    """Coefficients for the shape whose slice at height y is [a + y wl, d - y wr].

    Slicing horizontally: area = int_0^al (d - a - y (wl + wr)) dy and
    moment = int_0^al ((d - y wr)^2 - (a + y wl)^2) / 2 dy.
    """
    return (d - a, 0.5 * (wl + wr), 0.5 * (d * d - a * a), 0.5 * (d * wr + a * wl), (wr * wr - wl * wl) / 6.0)


def level_coefficients(sets: Sequence[_SetParams]) -> tuple[tuple[_Coef, ...], tuple[_PairCoef | None, ...]] | None:
    """Coefficients of the fast exact centroid, or None if the sets are not an ordered chain.

    Chain: a, b, c, d each non-decreasing from one set to the next, and no point in three
    supports (d_k <= a_k+2). Then at every height y the aggregate's slice is the union of the
    active sets' slices, where only neighbours overlap, on [a_k+1 + y wl_k+1, d_k - y wr_k] while
    y < y_e = (d_k - a_k+1) / (wr_k + wl_k+1). By inclusion-exclusion the aggregate's area and
    moment are the clipped sets' minus, per active neighbour pair, that overlap shape clipped at
    min(alpha_k, alpha_k+1, y_e). Per pair: (y_e, coefficients), or None when they do not overlap.
    """
    n = len(sets)
    for k in range(n - 1):
        if any(sets[k][i] > sets[k + 1][i] for i in range(4)):
            return None
        if k + 2 < n and sets[k][3] > sets[k + 2][0]:
            return None
    coefs = tuple(_level_coef(a, d, b - a, d - c) for a, b, c, d, _, _ in sets)
    pairs: list[_PairCoef | None] = []
    for k in range(n - 1):
        _, _, c1, d1, _, _ = sets[k]
        a2, b2, _, _, _, _ = sets[k + 1]
        if a2 >= d1:
            pairs.append(None)
            continue
        slopes = (d1 - c1) + (b2 - a2)
        ye = (d1 - a2) / slopes if slopes > 0.0 else math.inf
        pairs.append((ye, _level_coef(a2, d1, b2 - a2, d1 - c1)))
    return coefs, tuple(pairs)


def sliced_moments(
    coefs: Sequence[_Coef], pairs: Sequence[_PairCoef | None], levels: Sequence[float]
) -> tuple[float, float]:
    """Area and first moment of the max-min aggregate of chained sets (see level_coefficients).

    ``levels`` holds every set's clip level alpha_k, 0 for those no rule fired.
    """
    area = mom = 0.0
    prev = 0.0
    for k, al in enumerate(levels):
        if al > 0.0:
            c1, c2, m1, m2, m3 = coefs[k]
            area += al * (c1 - al * c2)
            mom += al * (m1 - al * (m2 - al * m3))
            if prev > 0.0:
                pair = pairs[k - 1]
                if pair is not None:
                    h, (c1, c2, m1, m2, m3) = pair
                    if prev < h:
                        h = prev
                    if al < h:
                        h = al
                    area -= h * (c1 - h * c2)
                    mom -= h * (m1 - h * (m2 - h * m3))
        prev = al
    return area, mom


class FuzzyController:
    """Mamdani 7x7 gain scheduler: ``evaluate(force_error_N, force_rate_N_per_s) -> gain``."""

    def __init__(
        self,
        force_error: FuzzyVariable,
        force_rate: FuzzyVariable,
        gain: FuzzyVariable,
        rules: Sequence[Sequence[int]],
        source: str = "<memory>",
    ) -> None:
        if len(rules) != len(LABELS) or any(len(r) != len(LABELS) for r in rules):
            raise ValueError("rules must be a 7x7 table of gain set indices")
        self.force_error = force_error
        self.force_rate = force_rate
        self.gain = gain
        self.rules: tuple[tuple[int, ...], ...] = tuple(tuple(int(k) for k in r) for r in rules)
        self.source = source
        self.default_output = 0.5 * (gain.universe[0] + gain.universe[1])
        self.last_fired = True
        self.no_rule_fired = 0  # evaluations in which no rule fired (output = default_output)

        self._e_lo, self._e_hi = force_error.universe
        self._r_lo, self._r_hi = force_rate.universe
        self._e_sets = tuple(trapezoid_params(t) for t in force_error.sets)
        self._r_sets = tuple(trapezoid_params(t) for t in force_rate.sets)
        self._g_sets = tuple(trapezoid_params(t) for t in gain.sets)
        self._e_edges, self._e_cands = _candidates(self._e_sets, self._e_lo, self._e_hi)
        self._r_edges, self._r_cands = _candidates(self._r_sets, self._r_lo, self._r_hi)
        self._e_last = len(self._e_cands) - 1
        self._r_last = len(self._r_cands) - 1
        self._n_gain = len(self._g_sets)
        chain = level_coefficients(self._g_sets)  # None: general sets, the slower exact envelope
        self._g_coefs: tuple[_Coef, ...] | None
        self._g_pairs: tuple[_PairCoef | None, ...]
        self._g_coefs, self._g_pairs = chain if chain is not None else (None, ())
        self.method = "sliced" if chain is not None else "envelope"  # which exact centroid evaluate() uses

    # --- construction -------------------------------------------------------------------

    @classmethod
    def from_yaml(cls, path: str | Path) -> FuzzyController:
        """Read the ``fuzzy:`` section of a controller YAML (config/controller.yaml)."""
        return cls.from_section(load_yaml(path).section("fuzzy"))

    @classmethod
    def from_section(cls, s: Section) -> FuzzyController:
        """From the ``fuzzy:`` Section, or from the whole file's Section (it then descends into ``fuzzy``)."""
        if "rules" not in s and "fuzzy" in s:
            s = s.section("fuzzy")
        s.reject_unknown(set(VARIABLES) | {"rules"})
        fe = FuzzyVariable.from_section(s.section("force_error"), "force_error")
        fr = FuzzyVariable.from_section(s.section("force_rate"), "force_rate")
        g = FuzzyVariable.from_section(s.section("gain"), "gain")
        return cls(fe, fr, g, _parse_rules(s), source=s.file)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<dict>") -> FuzzyController:
        """From a mapping shaped like the YAML ``fuzzy:`` section (e.g. a tuner's candidate)."""
        return cls.from_section(Section(data, source, "fuzzy"))

    def to_config(self) -> dict[str, Any]:
        """The ``fuzzy:`` section that rebuilds this controller (for a run's resolved config)."""
        out: dict[str, Any] = {name: getattr(self, name).to_config() for name in VARIABLES}
        out["rules"] = [[LABELS[k].lower() for k in row] for row in self.rules]
        return out

    # --- the hot path -------------------------------------------------------------------

    def evaluate(self, force_error_N: float, force_rate_N_per_s: float) -> float:
        """The gain for one control cycle (3-4 us median on these 2-core VMs; allocates two small lists)."""
        e = force_error_N
        r = force_rate_N_per_s
        if not self._e_lo <= e <= self._e_hi:
            if e < self._e_lo:
                e = self._e_lo
            elif e > self._e_hi:
                e = self._e_hi
            else:  # NaN
                return self._no_rule()
        if not self._r_lo <= r <= self._r_hi:
            if r < self._r_lo:
                r = self._r_lo
            elif r > self._r_hi:
                r = self._r_hi
            else:
                return self._no_rule()
        i = bisect_right(self._e_edges, e) - 1
        j = bisect_right(self._r_edges, r) - 1
        mu_r = []
        for jj, p in self._r_cands[j if j < self._r_last else self._r_last]:
            a, b, c, d, rs, fs = p
            if r < b:
                mu = (r - a) * rs if r > a else 0.0
            elif r <= c:
                mu = 1.0
            else:
                mu = (d - r) * fs if r < d else 0.0
            if mu > 0.0:
                mu_r.append((jj, mu))
        levels = [0.0] * self._n_gain
        fired = False
        if mu_r:
            for ii, p in self._e_cands[i if i < self._e_last else self._e_last]:
                a, b, c, d, rs, fs = p
                if e < b:
                    mu = (e - a) * rs if e > a else 0.0
                elif e <= c:
                    mu = 1.0
                else:
                    mu = (d - e) * fs if e < d else 0.0
                if mu > 0.0:
                    fired = True
                    row = self.rules[ii]
                    for jj, m2 in mu_r:
                        w = mu if mu < m2 else m2
                        g = row[jj]
                        if w > levels[g]:
                            levels[g] = w
        if not fired:
            return self._no_rule()
        area, mom = self._moments(levels)
        if not area > 0.0:  # only if every firing strength underflows (an input a few ulp inside a set)
            return self._no_rule()
        self.last_fired = True
        return mom / area

    def _moments(self, levels: list[float]) -> tuple[float, float]:
        if self._g_coefs is not None:
            return sliced_moments(self._g_coefs, self._g_pairs, levels)
        return clipped_centroid(self._g_sets, [(k, al) for k, al in enumerate(levels) if al > 0.0])

    def _no_rule(self) -> float:
        self.last_fired = False
        self.no_rule_fired += 1
        return self.default_output

    # --- slow paths: diagnostics, tests, plots ------------------------------------------

    def evaluate_detail(self, force_error_N: float, force_rate_N_per_s: float) -> FuzzyDetail:
        """Like evaluate() but computes and returns every membership, rule strength and clip level."""
        e = _clip(force_error_N, self._e_lo, self._e_hi)
        r = _clip(force_rate_N_per_s, self._r_lo, self._r_hi)
        mu_e = tuple(_membership(p, e) for p in self._e_sets)
        mu_r = tuple(_membership(p, r) for p in self._r_sets)
        strengths = tuple(tuple(min(me, mr) for mr in mu_r) for me in mu_e)
        levels = [0.0] * len(LABELS)
        for i, row in enumerate(self.rules):
            for j, k in enumerate(row):
                levels[k] = max(levels[k], strengths[i][j])
        area, mom = self._moments(levels) if any(al > 0.0 for al in levels) else (0.0, 0.0)
        fired = area > 0.0
        output = mom / area if fired else self.default_output
        return FuzzyDetail(output, fired, e, r, mu_e, mu_r, strengths, tuple(levels))

    def surface(self, e_grid: Sequence[float], rate_grid: Sequence[float]) -> np.ndarray:
        """Output on a grid: ``out[i, j] = evaluate(e_grid[i], rate_grid[j])`` (rows = force error, as the Table).

        Use ``np.meshgrid(e_grid, rate_grid, indexing="ij")`` to plot it. Does not touch the diagnostics.
        """
        saved = self.last_fired, self.no_rule_fired
        out = np.empty((len(e_grid), len(rate_grid)))
        for i, e in enumerate(e_grid):
            for j, r in enumerate(rate_grid):
                out[i, j] = self.evaluate(float(e), float(r))
        self.last_fired, self.no_rule_fired = saved
        return out


def _clip(x: float, lo: float, hi: float) -> float:
    if math.isnan(x):
        return x  # no set contains NaN: no rule fires
    return lo if x < lo else hi if x > hi else x


def _parse_rules(s: Section) -> tuple[tuple[int, ...], ...]:
    names = {lab.lower(): k for k, lab in enumerate(LABELS)}
    expected = ", ".join(lab.lower() for lab in LABELS)
    table = s.raw("rules")
    if not isinstance(table, list):
        raise s.error("rules", "must be a list of 7 rows (force error NL..PL)", table)
    if len(table) != len(LABELS):
        raise s.error("rules", f"must be a list of 7 rows (force error NL..PL), not {len(table)} rows")
    rows = []
    for i, row in enumerate(table):
        if not isinstance(row, list) or len(row) != len(LABELS):
            n = f", not {len(row)}" if isinstance(row, list) else ""
            raise s.error(f"rules[{i}]", f"must be a list of 7 gain set names (rate of force NL..PL){n}", row)
        out = []
        for j, name in enumerate(row):
            k = names.get(name.lower()) if isinstance(name, str) else None
            if k is None:
                raise s.error(f"rules[{i}][{j}]", f"must name a gain set (one of {expected})", name)
            out.append(k)
        rows.append(tuple(out))
    return tuple(rows)
