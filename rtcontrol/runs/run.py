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
    summary.json            rtcontrol.runs.metrics definitions, plus timing, safety and time_base
    run.mcap                all of it for Foxglove and PlotJuggler (rtcontrol.runs.export_mcap)

One time base (docs/run-folder.md): t = 0 at the experiment's first RUNNING cycle; telemetry's t_s and
can.log's timestamps are put on it once the run is over (the drainer and the simulator's CAN log write
their own clocks: the loop cannot know in advance when the start will come); summary.json's time_base
says where t = 0 was on those clocks.

Sequence: bring the devices up (SDO configuration of the drives, F/T streaming and software
bias, e-stop board), reset the e-stop chain (the board closes its relay), arm (drives to
Operation enabled, the law re-seeded from the measured pose), run the experiment, stop, hold,
disarm.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtcontrol.control.control_law import ControlLaw
from rtcontrol.control.experiment import Experiment
from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.core.config import load_yaml
from rtcontrol.core.errors import RtControlError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import Platform
from rtcontrol.runs import export_mcap, metrics
from rtcontrol.runs.folder import (
    INCOMPLETE,
    TIME_BASE,
    mark_complete,
    mark_incomplete,
    marker_time_base,
    rebase_can_log,
    rebase_telemetry,
    run_folder,
    write_summary_json,
)
from rtcontrol.runs.plot import load_csv, plot_run  # matplotlib itself is imported when a plot is drawn
from rtcontrol.runs.session import LOCKSTEP_START_NS, SimSession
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
    mcap: bool = True,
) -> RunResult:
    """One experiment against the embedded simulator, or (sim_info) against `hil-sim serve`.

    lockstep=False: wall clock, the real-time settings of controller.yaml `timing:` applied (warnings
    in the progress output when not permitted); with the embedded simulator its step runs inline in
    the cycle (one busy thread), so the host must hold the rate with the simulator's time in it.
    `mcap`: write run.mcap beside telemetry.csv (rtcontrol.runs.export_mcap), after the run.
    """
    s = Setup.load(experiment_file, config_dir)
    if not sim and sim_info is None:
        raise RtControlError("runs on the real platform go through `rtcontrol daemon`; use --sim here")
    folder = run_folder(Path(out), s.experiment.name)
    mark_incomplete(folder, "started: the run has not finished, or its process was killed "
                            "(`rtcontrol summarize FOLDER` summarizes what telemetry.csv holds)")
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
    # the folder's one time base (docs/run-folder.md): t = 0 at the first RUNNING cycle, after the drainer is done
    t0_cycle = rebase_telemetry(folder / "telemetry.csv", s.law.dt)
    can_t0 = None
    if t0_cycle is not None and loop is not None and (folder / "can.log").is_file():
        can_t0 = _can_log_t0(folder, loop, session.clock.seconds(), t0_cycle, s.law.dt)
        rebase_can_log(folder / "can.log", can_t0)  # the simulator stamped its own clock: now t = 0 at the start
    summary = summarize(folder, s, loop, time_base(s.law.dt, t0_cycle, can_t0))
    if plot:
        obj = s.experiment.environment.get("object", {}) if isinstance(s.experiment.environment, dict) else {}
        plot_run(load_csv(folder / "telemetry.csv"), folder / "plot.png", s.experiment.name,
                 float(s.platform.home[2]), obj.get("z_mm") if isinstance(obj, dict) else None)
    if mcap:
        export_mcap.export(folder)
    mark_complete(folder)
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


def _can_log_t0(folder: Path, loop: ControlLoop, clock_s: float, t0_cycle: int, dt: float) -> float:
    """The simulator's can.log timestamp of t = 0: it stamps frames with the loop's clock. Lockstep: the
    clock moves one period a cycle, exact. Wall clock: the last cycle's deadline less the periods since
    the start, the skipped ones included (telemetry's missed_total)."""
    if loop.lockstep:
        return round(clock_s - (loop.cycle - t0_cycle) * dt, 9)
    cols = load_csv(folder / "telemetry.csv")
    at = cols["cycle"] >= t0_cycle
    skipped = int(cols["missed_total"][-1] - cols["missed_total"][at][0]) if at.any() else 0
    return round(loop.deadline_ns * 1e-9 - (loop.cycle - t0_cycle + skipped) * dt, 6)


def time_base(dt: float, t0_cycle: int | None, can_clock_at_t0_s: float | None = None) -> dict:
    """summary.json's `time_base`: where t = 0 is, for telemetry.csv, can.log, plot.png and run.mcap.

    `can_clock_at_t0_s`: the CAN recorder's own clock at t = 0, subtracted from can.log's timestamps
    (rebase_can_log); can.log's timestamp of t = 0 (`can_log_t0_s`) is then 0.0, null if can.log was not
    put on the base (no can.log, the run never started, or a killed run whose recorder's clock is not known)."""
    return {"definition": TIME_BASE, "t0_cycle": t0_cycle, "dt_s": dt,
            "can_log_t0_s": None if can_clock_at_t0_s is None else 0.0,
            "can_log_clock_at_t0_s": can_clock_at_t0_s, "started": t0_cycle is not None}


def split_events(events: list[dict], t0_cycle: int | None) -> tuple[list[dict], list[dict]]:
    """(start-up events, events of the run): a latch before the experiment started (the e-stop board's
    ESTOP_LINK until its first heartbeat, cleared by the start-up reset) is not a fault of the run. A run
    that never started keeps every event as its own: whatever kept it from starting."""
    if t0_cycle is None:
        return [], list(events)
    before = [e for e in events if isinstance(e.get("cycle"), int) and e["cycle"] < t0_cycle]
    return before, [e for e in events if e not in before]


def summarize(folder: Path, s: Setup, loop: ControlLoop | None, tb: dict | None = None) -> dict:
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
    summary["metrics_window"] = metrics.WINDOW_LABEL
    summary["whole_run"] = metrics.whole_run(cols)
    sup = loop.sup if loop is not None else None
    tb = tb if tb is not None else time_base(s.law.dt, None)
    startup, events = split_events([e.as_dict() for e in sup.events] if sup else [], tb.get("t0_cycle"))
    completed = bool(loop is not None and loop.finished_runs > 0)
    final = sup.state.name if sup else "UNKNOWN"
    reason = None
    if final in ("FAULT", "ESTOP"):
        reason = f"{final.lower().replace('estop', 'e-stop')}: " + ", ".join(dict.fromkeys(
            str(e.get("kind")) for e in (events or startup)))
    elif not completed:
        reason = "the run did not reach its end"
    summary["safety"] = {
        "final_state": final,
        "events": events,
        "startup_events": startup,
        "completed": completed,
        "end_reason": reason,
    }
    summary["time_base"] = tb
    summary["reference"] = {"force_N": s.experiment.force_N}
    write_summary_json(folder, summary)
    return summary


def summarize_interrupted(folder: Path, contact_threshold: float | None = None) -> dict:
    """summary.json for a run folder whose recorder was killed (SIGKILL, power loss): from telemetry.csv as
    far as it got (a half-written last line is left out), its config/ and the `incomplete` marker.

    `completed` is false and `end_reason` says the run was interrupted; the metrics are computed as for a
    finished run. Removes the marker once the summary is written.
    """
    folder = Path(folder)
    text = (folder / "telemetry.csv").read_text(errors="replace")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]  # the row being written when the process died
    data = np.genfromtxt(io.StringIO(text), delimiter=",", names=True, invalid_raise=False)
    if data.dtype.names is None or data.size == 0:
        raise RtControlError(f"{folder}: telemetry.csv holds no rows to summarize")
    data = data.reshape(-1)
    cols = {name: np.asarray(data[name], dtype=float) for name in data.dtype.names}
    cfg = folder / "config"
    name, exp_file, force_ref = folder.name, str(cfg / "experiment.yaml"), None
    threshold = contact_threshold
    try:  # the folder's own copies (not Setup.load: the drives' EDS is not copied into a run folder)
        exp = Experiment.from_yaml(cfg / "experiment.yaml")
        name, force_ref = exp.name, exp.force_N
        if threshold is None:
            law = ControlLaw.from_section(Platform.from_yaml(cfg / "platform.yaml"), load_yaml(cfg / "controller.yaml"))
            threshold = law.force_law.contact_threshold
    except Exception:  # noqa: BLE001 - a folder whose config no longer loads is still summarized
        pass
    running = cols["state"] == int(State.RUNNING)
    t0_cycle = int(cols["cycle"][running][0]) if running.any() else None
    dt = _period(cols)
    if t0_cycle is not None and dt is not None and float(cols["t_s"][running][0]) != 0.0:
        # a killed `run --sim` left the drainer's t_s (cycle * dt): put the folder on its time base
        rebase_telemetry(folder / "telemetry.csv", dt, t0_cycle)
        cols["t_s"] = (cols["cycle"] - t0_cycle) * dt
    sel = {k: v[running] for k, v in cols.items()} if running.any() else dict(cols)
    if sel["t_s"].size:
        sel["t_s"] = sel["t_s"] - sel["t_s"][0]
    summary: dict = {"name": name, "experiment": exp_file}
    summary.update(metrics.summarize(sel, 0.5 if threshold is None else threshold))
    lockstep = not np.isfinite(cols["wakeup_latency_us"]).any()  # no wake-up is measured in lockstep
    summary["timing"]["mode"] = "lockstep" if lockstep else "wallclock"
    summary["metrics_window"] = metrics.WINDOW_LABEL
    summary["whole_run"] = metrics.whole_run(cols)
    events = []
    faults = cols["fault"].astype(int)
    for i in np.nonzero((faults != 0) & (np.concatenate([[0], faults[:-1]]) != faults))[0]:
        k = int(faults[i])
        events.append({"kind": FaultKind(k).name if k in FaultKind._value2member_map_ else str(k),
                       "cycle": int(cols["cycle"][i])})
    marker = folder / INCOMPLETE
    why = marker.read_text().splitlines()[0].strip() if marker.exists() else "no summary.json was written"
    last = int(cols["state"][-1])
    startup, events = split_events(events, t0_cycle)
    summary["safety"] = {
        "final_state": State(last).name if last in State._value2member_map_ else str(last),
        "events": events,
        "startup_events": startup,
        "completed": False,
        "end_reason": f"interrupted: the recorder stopped before the run ended ({why})",
        "summarized_from_telemetry": True,
    }
    # whether can.log is on the base is not known from telemetry alone: the daemon writes it so from the
    # start and notes that in the marker; a killed lockstep `run --sim` left the stepped clock (below), a
    # killed wall-clock one the monotonic clock (can_log_t0_s null); a summary written before
    # (`summarize --force`) keeps what it said
    tb = time_base(dt or 0.0, t0_cycle)
    try:
        before = json.loads((folder / "summary.json").read_text()).get("time_base") or {}
    except (OSError, ValueError):
        before = {}
    if before.get("t0_cycle") != t0_cycle:  # a daemon's recorder notes it in the marker at the start
        before = marker_time_base(folder)
    if before.get("t0_cycle") == t0_cycle:
        tb.update({k: before[k] for k in ("can_log_t0_s", "can_log_clock_at_t0_s", "t0_unix_ns")
                   if before.get(k) is not None})
    can_log = folder / "can.log"
    if tb.get("can_log_t0_s") is None and t0_cycle is not None and dt and can_log.is_file() and lockstep:
        # a killed lockstep `run --sim` (no wake-up is measured in lockstep): the simulator stamped can.log with
        # the stepped clock, cycle c at LOCKSTEP_START_NS + c * dt, so it goes on the base as a finished run's
        clock = round(LOCKSTEP_START_NS * 1e-9 + t0_cycle * dt, 9)
        rebase_can_log(can_log, clock)
        tb.update({"can_log_t0_s": 0.0, "can_log_clock_at_t0_s": clock})
    summary["time_base"] = tb
    summary["reference"] = {"force_N": force_ref}
    summary["rows"] = int(cols["t_s"].size)
    summary["cycles"] = [int(cols["cycle"][0]), int(cols["cycle"][-1])]
    write_summary_json(folder, summary)
    mark_complete(folder)
    return summary


def _period(cols: dict) -> float | None:
    """The control period from telemetry's cycle and t_s columns (t_s = (cycle - t0) * dt on any base)."""
    c, t = cols["cycle"], cols["t_s"]
    if c.size < 2 or c[-1] == c[0]:
        return None
    return round(float((t[-1] - t[0]) / (c[-1] - c[0])), 12)
