"""One scenario in lockstep on the embedded simulator: its Setup, the session, the leg RMS and force metrics."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.wiring import DeviceConfig
from rtcontrol.control.experiment import Experiment
from rtcontrol.control.shaping import RateLimiter
from rtcontrol.control.supervisor import State
from rtcontrol.core.config import Section
from rtcontrol.core.errors import ConfigError, RtControlError
from rtcontrol.lab.tuning.config import Paths, Scenario
from rtcontrol.lab.tuning.controller import load_controller, with_gains
from rtcontrol.model.platform import Platform
from rtcontrol.runs import metrics
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.setup import Setup

if TYPE_CHECKING:
    from rtcontrol.runtime.loop import ControlLoop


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


def simulate(scenario: Scenario, controller: dict[str, Any], paths: Paths, *,
             on_cycle: Callable[[SimSession], None] | None = None) -> dict[str, Any]:
    """Run one scenario in lockstep: the leg RMS error and the run summary's force metrics.

    `on_cycle(session)`, if given, is called after each scored RUNNING cycle (diagnostics that read the
    embedded simulator beside the loop, e.g. scripts/force_truth.py; it must not change either).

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
                if on_cycle is not None:
                    on_cycle(session)
        final = sup.state
        fault = sup.active.describe() if final in (State.FAULT, State.ESTOP) and sup.active is not None else None
    finally:
        session.close()
    arrays = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
    arrays["wakeup_latency_us"] = np.full(ran, math.nan)
    arrays["compute_us"] = np.zeros(ran)
    arrays["missed_total"] = np.zeros(ran)
    # the averaged settling option beside the shipped metric (metrics.SETTLING_AVERAGE_S; the envelope
    # sweeps report both, judge on the shipped one unless asked)
    out: dict[str, Any] = metrics.summarize(arrays, s.law.force_law.contact_threshold,
                                            settling_average_s=metrics.SETTLING_AVERAGE_S) if ran else {}
    out.pop("timing", None)
    out["leg_rms_um"] = math.sqrt(sq / n_legs) * 1e6 if n_legs else math.nan
    out["fraction_run"] = min(1.0, ran / cycles) if cycles else 0.0
    out["completed"] = bool(armed and ran >= cycles and final in (State.STOPPING, State.HOLD, State.RUNNING))
    out["final_state"] = final.name
    out["fault"] = fault
    return out


def _open_session(s: Setup, attempts: int = 3) -> SimSession:
    """SimSession, retried when bringing the devices up times out (an SDO answer late on a loaded host).

    The one place tuning builds the session and its loop. Start-up is not part of the score:
    lockstep begins once the session exists.
    """
    for attempt in range(attempts):
        try:
            return SimSession(s, None, telemetry=False)
        except ConfigError:
            raise
        except RtControlError:
            if attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")


def _run_to_hold(loop: ControlLoop, experiment: Experiment, dt: float) -> bool:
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
