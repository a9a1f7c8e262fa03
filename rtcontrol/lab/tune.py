"""Gain tuning by particle swarm optimisation on the lockstep simulator (the paper's method).

Every candidate gain set is scored by running scenarios through `rtcontrol.runs.run.SimSession`: the
real drivers and control loop against the embedded simulator over the real wire protocols, in
lockstep, so a score depends only on the gains and the config files (the simulated sensor noise
has its own fixed seed in platform.yaml `simulation.ft_sensor.seed`). The swarm's random numbers
come from one seeded numpy Generator and results are gathered in submission order, so a tuning
run is reproducible from its seed whatever the number of workers.

The cost (lower is better):

* servo scenarios (a step and a trajectory in free space, config/tuning.yaml `scenarios`):
  the paper's measure, the RMS over every RUNNING cycle and all six legs of
  (leg reference - measured leg length), in um; the mean over the scenarios;
* force scenarios (only when force gains are tuned, `force.scenarios`): per experiment
  overshoot / bound + settling time / bound + steady-state error / bound with the Fig 9 bounds
  (rtcontrol.runs.metrics definitions, as in summary.json), times `force.weight_um`, averaged;
* a scenario that does not complete (a fault, no contact, never settles) adds `penalty_um`.

`evaluate(gains, scenario, paths)` is a plain top-level function of picklable arguments, so any
executor can run it: a local process pool by default, or Ray / Dask across machines.
"""

from __future__ import annotations

import copy
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from drivers.wiring import DeviceConfig
from rtcontrol.control.experiment import Experiment
from rtcontrol.control.shaping import RateLimiter
from rtcontrol.control.supervisor import State
from rtcontrol.core import overlay
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.errors import ConfigError, RtControlError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import Platform
from rtcontrol.runs import metrics
from rtcontrol.runs.setup import Setup

_CONTROLLER_KEYS = {"rate_hz", "impedance", "force_law", "servo", "fuzzy", "limits", "shaping", "timing"}


class TuningError(RtControlError):
    """A tuning or sweep run could not proceed (executor missing, nothing to evaluate)."""


# --- what to run -------------------------------------------------------------------------------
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


# --- one simulated run -------------------------------------------------------------------------
def load_controller(path: str | Path) -> dict[str, Any]:
    """A controller.yaml as plain data (validated with its own platform on use)."""
    data = dict(load_yaml(path).data)
    unknown = set(data) - _CONTROLLER_KEYS
    if unknown:
        raise ConfigError(str(path), sorted(unknown)[0], f"not a controller key (allowed: {sorted(_CONTROLLER_KEYS)})")
    return data


def with_gains(controller: dict[str, Any], gains: dict[str, float]) -> dict[str, Any]:
    """A deep copy of controller data with dotted keys ("servo.kp_V_per_mm") replaced."""
    out = copy.deepcopy(controller)
    for key, value in gains.items():
        section, _, name = key.partition(".")
        if not isinstance(out.get(section), dict):
            raise ConfigError("<gains>", key, "no such controller section")
        out[section][name] = float(value)
    return out


def build_setup(scenario: Scenario, controller: dict[str, Any], paths: Paths) -> Setup:
    """The Setup of one scenario: its in-memory experiment, the candidate controller (the scenario's
    shaping in place of the controller's) and the config folder's platform and devices."""
    config_dir = Path(paths.config_dir)
    pf, df = config_dir / "platform.yaml", config_dir / "devices.yaml"
    exp = Experiment.from_section(Section(scenario.experiment, scenario.source, ""))
    platform = Platform.from_yaml(pf)
    data = dict(controller)
    if scenario.shaping is not None:
        data["shaping"] = dict(scenario.shaping)
    return Setup.build(exp, platform, Section(data, paths.controller, ""), DeviceConfig.from_yaml(df),
                       platform_file=pf, controller_file=paths.controller, devices_file=df)


_COLUMNS = ("t_s", "force_N", "force_ref_N", "ref_x", "ref_y", "ref_z", "ref_roll", "ref_pitch", "ref_yaw",
            "cmd_z", "meas_x", "meas_y", "meas_z", "meas_roll", "meas_pitch", "meas_yaw")


def simulate(scenario: Scenario, controller: dict[str, Any], paths: Paths) -> dict[str, Any]:
    """Run one scenario in lockstep: the leg RMS error and the run summary's force metrics.

    With `scenario.approach_s` > 0 the platform first moves to home at the controller's own rate
    limits and comes to rest (a disabled platform sags under its weight before it is armed), and
    the scored experiment starts from there with the scenario's shaping; else it starts from the
    held pose, as `rtcontrol run` does. Returns {"leg_rms_um", "completed", "fraction_run",
    "final_state", "fault", "force": {...}, "contact": {...}, "position": {...}, "orientation": {...}}
    (metrics as in summary.json, over the scored experiment's RUNNING cycles).
    """
    s = build_setup(scenario, controller, paths)
    dt = s.law.dt
    cycles = int(round(s.experiment.duration_s / dt))
    cols: dict[str, list[float]] = {k: [] for k in _COLUMNS}
    sq, n_legs, ran = 0.0, 0, 0
    session = _open_session(s)
    try:
        loop = session.loop
        assert loop is not None
        sup, law, fb = loop.sup, loop.law, loop.dev.drives.fb  # type: ignore[attr-defined]
        armed = session.prepare()
        if armed and scenario.approach_s > 0:
            own = RateLimiter.from_section(Section(controller["shaping"], paths.controller, "shaping"), dt)
            scored = loop.shaper
            loop.shaper = own
            approach = Experiment.from_section(Section({"name": "approach", "duration_s": scenario.approach_s,
                                                        "reference": {}}, scenario.source, "approach"))
            armed = _run_to_hold(loop, approach, dt)
            loop.shaper = scored
        if armed:
            loop.run_lockstep(int(0.05 / dt))
            loop.command("start", s.experiment)
            for _ in range(cycles + 1):
                loop.step()
                if sup.state is not State.RUNNING:
                    if ran > 0 or sup.state in (State.FAULT, State.ESTOP):
                        break
                    continue
                ran += 1
                ref, lengths = law.leg_reference, fb.length_m
                for i in range(6):
                    e = ref[i] - lengths[i]
                    sq += e * e
                n_legs += 6
                r, m = loop.reference, law.measured_pose
                row = (loop.run_time, loop.force, loop.force_ref, r[0], r[1], r[2], r[3], r[4], r[5],
                       law.command_pose[2], m[0], m[1], m[2], m[3], m[4], m[5])
                for k, v in zip(_COLUMNS, row, strict=True):
                    cols[k].append(v)
        final = sup.state
        fault = sup.active.describe() if final in (State.FAULT, State.ESTOP) and sup.active is not None else None
    finally:
        session.close()
    arrays = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
    arrays["wakeup_latency_us"] = np.full(ran, math.nan)
    arrays["compute_us"] = np.zeros(ran)
    arrays["missed_total"] = np.zeros(ran)
    out: dict[str, Any] = metrics.summarize(arrays, s.law.force_law.contact_threshold) if ran else {}
    out.pop("timing", None)
    out["leg_rms_um"] = math.sqrt(sq / n_legs) * 1e6 if n_legs else math.nan
    out["fraction_run"] = min(1.0, ran / cycles) if cycles else 0.0
    out["completed"] = bool(armed and ran >= cycles and final in (State.STOPPING, State.HOLD, State.RUNNING))
    out["final_state"] = final.name
    out["fault"] = fault
    return out


def _open_session(s, attempts: int = 3):  # noqa: ANN001, ANN202 - run.Setup -> run.SimSession
    """SimSession, retried when bringing the devices up times out (an SDO answer late on a loaded host).

    Start-up is not part of the score: lockstep begins once the session exists.
    """
    from rtcontrol.runs.sim.session import SimSession

    for attempt in range(attempts):
        try:
            return SimSession(s, None, telemetry=False)
        except ConfigError:
            raise
        except RtControlError:
            if attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")


def _run_to_hold(loop, experiment: Experiment, dt: float) -> bool:  # noqa: ANN001 - loop.ControlLoop
    """Run an experiment as `rtcontrol run` does, to HOLD again; False on a fault."""
    sup = loop.sup
    loop.run_lockstep(int(0.05 / dt))
    loop.command("start", experiment)
    loop.run_lockstep(int(round(experiment.duration_s / dt)) + 2, until=lambda: sup.state is not State.RUNNING)
    loop.run_lockstep(int(1.0 / dt), until=lambda: sup.state is not State.STOPPING)
    return sup.state is State.HOLD


def evaluate(gains: dict[str, float], scenario: Scenario, paths: Paths) -> dict[str, Any]:
    """One candidate on one scenario: `simulate` with the gains applied to the controller file.

    Top-level and pure in its arguments (plain data), so it pickles to any worker process.
    """
    return simulate(scenario, with_gains(load_controller(paths.controller), gains), paths)


# --- cost ----------------------------------------------------------------------------------------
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


# --- executors -----------------------------------------------------------------------------------
class Executor:
    """submit(fn, *args) -> a future with .result(); workers=1 with "process" runs inline in this process.

    "process": concurrent.futures.ProcessPoolExecutor (spawned workers); "dask": a dask.distributed
    Client (at `address`, else a local cluster of `workers` processes); "ray": ray.remote tasks
    (ray.init(address) or a local Ray with `workers` CPUs). Ray and Dask are imported only here.
    """

    def __init__(self, kind: str = "process", workers: int = 1, address: str | None = None) -> None:
        self.kind = kind
        self._close: Callable[[], None] = lambda: None
        if kind == "process":
            if workers <= 1:
                self.submit = _inline_submit
            else:
                import multiprocessing

                pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
                self.submit = pool.submit  # type: ignore[assignment]
                self._close = lambda: pool.shutdown(wait=True, cancel_futures=True)
        elif kind == "dask":
            try:
                from dask.distributed import Client
            except ImportError as exc:
                raise TuningError("--executor dask needs dask[distributed]: pip install 'dask[distributed]'") from exc
            client = Client(address) if address else Client(n_workers=workers, threads_per_worker=1)
            # distributed.Future has .result(); pure=False: never merged with an identical earlier task
            self.submit = lambda fn, *a: client.submit(fn, *a, pure=False)  # type: ignore[assignment]
            self._close = client.close
        elif kind == "ray":
            try:
                import ray
            except ImportError as exc:
                raise TuningError("--executor ray needs ray: pip install 'ray[default]'") from exc
            if not ray.is_initialized():
                ray.init(address=address) if address else ray.init(num_cpus=workers)
            remotes: dict[Callable[..., Any], Any] = {}

            def submit(fn: Callable[..., Any], *a: Any) -> _RayResult:
                if fn not in remotes:
                    remotes[fn] = ray.remote(num_cpus=1)(fn)
                return _RayResult(ray, remotes[fn].remote(*a))

            self.submit = submit  # type: ignore[assignment]
        else:
            raise TuningError(f"unknown executor {kind!r} (process, ray or dask)")

    def map(self, fn: Callable[..., Any], args: Iterable[tuple], on_done: Callable[[], None] | None = None) -> list:
        """Results in submission order (so the outcome never depends on which worker was first)."""
        futures = [self.submit(fn, *a) for a in args]
        out = []
        for fut in futures:
            out.append(fut.result())
            if on_done is not None:
                on_done()
        return out

    def close(self) -> None:
        self._close()

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _RayResult:
    """An ObjectRef behind the .result() of a future."""

    def __init__(self, ray: Any, ref: Any) -> None:
        self._ray, self._ref = ray, ref

    def result(self) -> Any:
        return self._ray.get(self._ref)


def _inline_submit(fn: Callable[..., Any], *args: Any) -> Future:
    fut: Future = Future()
    try:
        fut.set_result(fn(*args))
    except BaseException as exc:  # noqa: BLE001 - delivered through the future like a pool would
        fut.set_exception(exc)
    return fut


class Progress:
    """tqdm when installed, else one rewritten stderr line: evaluations done and the best cost."""

    def __init__(self, total: int, label: str, enabled: bool = True) -> None:
        self.total, self.label, self.enabled, self.n = total, label, enabled, 0
        self.best = math.inf
        self._bar = None
        if enabled:
            try:
                from tqdm import tqdm

                self._bar = tqdm(total=total, desc=label, file=sys.stderr)
            except ImportError:
                pass

    def update(self) -> None:
        self.n += 1
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(1)
        else:
            best = f"{self.best:.4g}" if math.isfinite(self.best) else "-"
            print(f"\r{self.label}: {self.n}/{self.total}  best {best}  ", end="", file=sys.stderr, flush=True)

    def set_best(self, best: float) -> None:
        self.best = best
        if self._bar is not None:
            self._bar.set_postfix(best=f"{best:.4g}")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self.enabled:
            print(file=sys.stderr)


# --- PSO -----------------------------------------------------------------------------------------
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
) -> tuple[np.ndarray, float, list[float]]:
    """Global-best PSO (Clerc-Kennedy constriction coefficients by default), bounds by reflection.

    `cost_batch(X)` scores every row of X (one swarm at a time, so it can run them in parallel).
    `iterations` counts swarm evaluations including the initial one. Returns (best, cost, history).
    """
    rng = np.random.default_rng(seed)
    span = hi - lo
    vmax = max_velocity_fraction * span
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
    for it in range(1, iterations):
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
    return pbest[g].copy(), float(pbest_f[g]), history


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
    out = {"scenario": sc.name, "kind": sc.kind, "leg_rms_um": _round(r.get("leg_rms_um")),
           "completed": r.get("completed"), "final_state": r.get("final_state")}
    if sc.kind == "force":
        out.update({k: r.get("force", {}).get(k) for k in ("overshoot_N", "settling_time_s", "steady_state_error_N")})
    return out


def _round(x: float | None, digits: int = 6) -> float | None:
    return None if x is None or not math.isfinite(x) else float(f"{x:.{digits}g}")


# --- output --------------------------------------------------------------------------------------
def write_gains(out: str | Path, controller_file: str | Path, result: TuneResult, record: dict[str, Any]) -> Path:
    """The controller file with the tuned values, a comment header recording how, and <out>.meta.yaml.

    Written from the parsed controller file (rtcontrol.core.overlay), so every other value is the
    source's and its comments are not carried over; the result is re-read and checked.
    """
    out = Path(out)
    data = overlay.load(controller_file)
    for key in result.gains:
        section = key.partition(".")[0]
        if not isinstance(data.get(section), dict):
            raise TuningError(f"{key}: no top-level '{section}:' section in the controller file")
    # create=True: a gain the source leaves at its default is written in, inside its existing section
    tuned = overlay.apply(data, result.gains, create=True, where=str(controller_file))
    header = "\n".join([f"Tuned by `rtcontrol tune` (PSO on the lockstep simulator) from {controller_file};",
                        f"record in {out.name}.meta.yaml.", *yaml.safe_dump(record, sort_keys=False).splitlines()])
    overlay.dump(tuned, out, header)
    loaded = load_controller(out)
    for key, value in result.gains.items():
        sec, _, name = key.partition(".")
        if float(loaded[sec][name]) != value:
            raise TuningError(f"{out}: {key} did not round-trip ({loaded[sec][name]!r} != {value!r})")
    meta = out.with_name(out.name + ".meta.yaml")
    meta.write_text(yaml.safe_dump({"tuning": record}, sort_keys=False))
    return out


def record(result: TuneResult, *, seed: int, swarm: int, iterations: int, workers: int, executor: str,
           controller: str, tuning_file: str, force_gains: bool) -> dict[str, Any]:
    return {
        "cost": _round(result.cost),
        "cost_units": "um (leg RMS; force terms weighted into um)",
        "start_gains": result.start_gains,
        "start_cost": _round(result.start_cost),
        "gains": result.gains,
        "seed": seed,
        "method": f"PSO, swarm {swarm}, {iterations} swarm evaluations, {result.evaluations} simulator runs",
        "executor": f"{executor}, {workers} worker(s)",
        "wall_s": round(result.wall_s, 1),
        "force_gains": force_gains,
        "controller": str(controller),
        "tuning_config": str(tuning_file),
        "history": [_round(h) for h in result.history],
        "scenarios": result.details,
        "host": os.uname().nodename,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
