"""What a tuning run scores: config/tuning.yaml (ranges, PSO settings, bounds) and its scenarios."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtcontrol.control.experiment import Experiment
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.errors import RtControlError
from rtcontrol.core.paths import CONFIG_DIR


class TuningError(RtControlError):
    """A tuning or sweep run could not proceed (executor missing, nothing to evaluate)."""



@dataclass(frozen=True)
class Bounds:
    """The Fig 9 acceptance bounds (overshoot, settling, steady-state error)."""

    overshoot_N: float = 0.5
    settling_time_s: float = 0.3
    steady_state_error_N: float = 0.05


@dataclass(frozen=True)
class Scenario:
    """One experiment to score a candidate on; plain data so it pickles to any worker."""

    name: str
    kind: str  # "servo" (leg RMS) or "force" (force-response metrics)
    experiment: dict[str, Any]  # an experiment mapping (rtcontrol.control.experiment schema)
    source: str = "<tuning>"  # where it came from, for error messages
    shaping: dict[str, Any] | None = None  # replaces controller.yaml `shaping` (a step: no rate limit)
    bounds: Bounds = field(default_factory=Bounds)
    approach_s: float = 0.0  # > 0: first move to home and come to rest (servo scenarios start from home)


@dataclass(frozen=True)
class Paths:
    """The config files a worker reads (they must exist at the same paths on every worker)."""

    controller: str
    config_dir: str = str(CONFIG_DIR)


@dataclass(frozen=True)
class Param:
    key: str  # dotted controller.yaml key, e.g. "servo.kp_V_per_mm"
    lo: float
    hi: float


@dataclass(frozen=True)
class TuningConfig:
    servo_params: tuple[Param, ...]
    force_params: tuple[Param, ...]
    scenarios: tuple[Scenario, ...]
    force_scenarios: tuple[Scenario, ...]
    force_weight_um: float
    penalty_um: float
    inertia: float
    cognitive: float
    social: float
    max_velocity_fraction: float
    swarm: int
    iterations: int
    significant_digits: int
    bounds: Bounds
    fig9_settling_time_s: float
    file: str

    @classmethod
    def from_yaml(cls, path: str | Path) -> TuningConfig:
        return cls.from_section(load_yaml(path))

    @classmethod
    def from_section(cls, s: Section) -> TuningConfig:
        s.reject_unknown({"pso", "servo_gains", "force_gains", "scenarios", "force", "bounds", "penalty_um"})
        b = s.section("bounds", {})
        b.reject_unknown({"overshoot_N", "settling_time_s", "settling_time_fig9_s", "steady_state_error_N"})
        bounds = Bounds(b.number("overshoot_N", 0.5, gt=0), b.number("settling_time_s", 0.3, gt=0),
                        b.number("steady_state_error_N", 0.05, gt=0))
        pso = s.section("pso", {})
        pso.reject_unknown({"swarm", "iterations", "inertia", "cognitive", "social", "max_velocity_fraction",
                            "significant_digits"})
        f = s.section("force", {})
        f.reject_unknown({"scenarios", "weight_um"})
        base = Path(s.file).parent
        force_scenarios = []
        raw = f.raw("scenarios", [])
        if not isinstance(raw, list):
            raise f.error("scenarios", "must be a list of experiment files", raw)
        for i, item in enumerate(raw):
            if not isinstance(item, str):
                raise f.error(f"scenarios[{i}]", "must be an experiment file (relative to this file)", item)
            force_scenarios.append(experiment_scenario(base / item, "force", bounds))
        return cls(
            servo_params=_params(s.section("servo_gains")),
            force_params=_params(s.section("force_gains", {})),
            scenarios=tuple(_servo_scenarios(s)),
            force_scenarios=tuple(force_scenarios),
            force_weight_um=f.number("weight_um", 10.0, ge=0),
            penalty_um=s.number("penalty_um", 1.0e4, gt=0),
            inertia=pso.number("inertia", 0.7298, ge=0, lt=1),
            cognitive=pso.number("cognitive", 1.49618, ge=0),
            social=pso.number("social", 1.49618, ge=0),
            max_velocity_fraction=pso.number("max_velocity_fraction", 0.2, gt=0, le=1),
            swarm=pso.integer("swarm", 10, ge=2),
            iterations=pso.integer("iterations", 10, ge=1),
            significant_digits=pso.integer("significant_digits", 5, ge=2, le=15),
            bounds=bounds,
            fig9_settling_time_s=b.number("settling_time_fig9_s", 0.1, gt=0),
            file=s.file,
        )

    def params(self, force: bool) -> tuple[Param, ...]:
        return self.servo_params + (self.force_params if force else ())


def _params(s: Section) -> tuple[Param, ...]:
    out = []
    for key in s:
        lo, hi = s.vector(key, 2)
        section, _, name = key.partition(".")
        if section not in ("servo", "force_law") or not name:
            raise s.error(key, "must name a controller key as servo.<key> or force_law.<key>")
        if not lo < hi:
            raise s.error(key, "must be [low, high] with low < high", [lo, hi])
        out.append(Param(key, lo, hi))
    return tuple(out)


def _servo_scenarios(s: Section) -> list[Scenario]:
    raw = s.raw("scenarios")
    if not isinstance(raw, list) or not raw:
        raise s.error("scenarios", "must be a non-empty list of {name, experiment, shaping?}", raw)
    out = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict):
            raise s.error(f"scenarios[{i}]", "must be a mapping", item)
        sc = Section(item, s.file, s.key(f"scenarios[{i}]"))
        sc.reject_unknown({"name", "experiment", "shaping", "approach_s"})
        name = sc.string("name")
        exp = dict(sc.section("experiment").data)
        exp.setdefault("name", name)
        Experiment.from_section(Section(exp, s.file, sc.key("experiment")))  # validate now, not in a worker
        shaping = dict(sc.section("shaping").data) if "shaping" in sc else None
        out.append(Scenario(name, "servo", exp, f"{s.file}: {sc.key('experiment')}", shaping, Bounds(),
                            sc.number("approach_s", 0.5, ge=0)))
    return out


def experiment_scenario(path: str | Path, kind: str, bounds: Bounds = Bounds()) -> Scenario:  # noqa: B008
    """A scenario from an experiment file (validated here)."""
    s = load_yaml(path)
    exp = Experiment.from_section(s)
    if exp.platform_file is not None or exp.controller_file is not None:
        raise s.error("platform", "tuning scenarios use the tuned controller and the config folder's platform")
    return Scenario(exp.name, kind, dict(s.data), str(path), None, bounds)
