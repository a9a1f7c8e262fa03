"""`rtcontrol run EXPERIMENT.yaml --sim [--lockstep | --wallclock] [--out DIR]`: one experiment, one run folder.

(Without --sim the experiment goes to the daemon, which runs it on the platform: rtcontrol.cli.run_on_daemon.)

Lockstep (default) is deterministic; `--wallclock` runs the same sequence on absolute deadlines with
controller.yaml's real-time settings (the embedded simulator steps inline in the cycle, so the host
must hold the rate with it: the wall-clock drills use 500 Hz on the shared test machines).

A run folder holds:
    config/                 the resolved experiment, platform, controller and device files
    telemetry.csv           one row per cycle (written by the drainer process, flushed every 0.05 s)
    can.log                 the CAN traffic, python-can/candump -L format (simulator runs)
    plot.png                force and z position against time with their references
    summary.json            rtcontrol.runs.metrics definitions, plus timing and safety

Sequence: bring the devices up (SDO configuration of the drives, F/T streaming and software
bias, e-stop board), reset the e-stop chain (the board closes its relay), arm (drives to
Operation enabled, the law re-seeded from the measured pose), run the experiment, stop, hold,
disarm.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from rtcontrol.control.supervisor import State
from rtcontrol.core.errors import RtControlError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs import metrics
from rtcontrol.runs.folder import clean_json, run_folder
from rtcontrol.runs.plot import load_csv, plot_run  # matplotlib itself is imported when a plot is drawn
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.setup import Setup
from rtcontrol.runs.sim import faults
from rtcontrol.runtime import rt
from rtcontrol.runtime.loop import ControlLoop


@dataclass
class RunResult:
    folder: Path
    summary: dict


def run_experiment(
    experiment_file: str | Path,
    out: str | Path = "runs",
    *,
    sim: bool = True,
    lockstep: bool = True,
    config_dir: Path = CONFIG_DIR,
    plot: bool = True,
    progress=None,  # noqa: ANN001 - callable(str) or None
    sim_info: dict | None = None,
) -> RunResult:
    """One experiment against the embedded simulator, or (sim_info) against `hil-sim serve`.

    lockstep=False: wall clock, the real-time settings of controller.yaml `timing:` applied (warnings
    in the progress output when not permitted); with the embedded simulator its step runs inline in
    the cycle (one busy thread), so the host must hold the rate with the simulator's time in it.
    """
    s = Setup.load(experiment_file, config_dir)
    if not sim and sim_info is None:
        raise RtControlError("runs on the real platform go through `rtcontrol daemon`; use --sim here")
    folder = run_folder(Path(out), s.experiment.name)
    cycles = int(round(s.experiment.duration_s / s.law.dt))
    session = SimSession(s, folder, lockstep=lockstep, progress=progress, remote_info=sim_info)
    host = None
    try:
        if not lockstep:
            host = rt.RtHost(s.timing)
            for warning in host.apply().warnings:
                if progress:
                    progress(f"warning: {warning}")
        if session.prepare():
            if session.simulator is not None:
                # the experiment's `faults:` (fault injection), times counted from the start of the run
                faults.schedule_experiment_faults(session.simulator, s.experiment.file)
            script(session.loop, s, cycles)  # type: ignore[arg-type]
    finally:
        if host is not None:
            host.release()
        session.close()
    loop = session.loop
    summary = summarize(folder, s, loop)
    if plot:
        obj = s.experiment.environment.get("object", {}) if isinstance(s.experiment.environment, dict) else {}
        plot_run(load_csv(folder / "telemetry.csv"), folder / "plot.png", s.experiment.name,
                 float(s.platform.home[2]), obj.get("z_mm") if isinstance(obj, dict) else None)
    return RunResult(folder, summary)


def script(loop: ControlLoop, s: Setup, cycles: int) -> None:
    """The operator's sequence once the loop holds: start, run, stop, hold, disarm (in the loop's mode)."""
    sup = loop.sup
    rate = 1.0 / s.law.dt
    run = loop.run_lockstep if loop.lockstep else loop.run_wallclock
    run(int(rate * 0.05))
    loop.command("start", s.experiment)
    run(cycles + 1, until=lambda: sup.state is not State.RUNNING)
    # a controlled stop, or a force trip's back-off off the object (the loop's retreat)
    run(int(rate * 1.0), until=lambda: sup.state is not State.STOPPING and not loop.retreating)
    run(int(rate * 0.05))
    loop.command("disarm")
    run(5)


def summarize(folder: Path, s: Setup, loop: ControlLoop | None) -> dict:
    cols = load_csv(folder / "telemetry.csv")
    # metrics cover the experiment itself: the RUNNING cycles
    running = cols["state"] == int(State.RUNNING)
    if running.any():
        t0 = cols["t_s"][running][0]
        sel = {k: v[running] for k, v in cols.items()}
        sel["t_s"] = sel["t_s"] - t0
    else:
        sel = cols
    summary = {"name": s.experiment.name, "experiment": str(s.experiment.file)}
    summary.update(metrics.summarize(sel, s.law.force_law.contact_threshold))
    summary["timing"]["mode"] = "lockstep" if loop is None or loop.lockstep else "wallclock"  # as the daemon says
    sup = loop.sup if loop is not None else None
    summary["safety"] = {
        "final_state": sup.state.name if sup else "UNKNOWN",
        "events": [e.as_dict() for e in sup.events] if sup else [],
        "completed": bool(loop is not None and loop.finished_runs > 0),
    }
    summary["reference"] = {"force_N": s.experiment.force_N}
    (folder / "summary.json").write_text(json.dumps(clean_json(summary), indent=2, sort_keys=True))
    return summary
