"""The run folders the service writes: telemetry.csv as the rows are drained, can.log beside it,
summary.json, plot.png and run.mcap when the run ends (or from the rows it left, if the real-time process died).

Time base (docs/run-folder.md): the rows' t_s is rewritten here, in the service process, to (cycle - t0) * dt,
t = 0 at the run's first RUNNING cycle; the real-time process keeps writing cycle * dt (no cost to the cycle).
can.log's frames are written at their kernel stamp less the wall-clock time of that cycle's deadline
(rtcontrol.service.cycle_clock), so the same base holds there too."""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from rtcontrol.control.supervisor import State
from rtcontrol.runs import export_mcap, metrics
from rtcontrol.runs.folder import TIME_BASE, mark_complete, note_time_base, write_summary_json
from rtcontrol.runs.plot import load_csv, plot_run
from rtcontrol.runtime import ipc
from rtcontrol.runtime.telemetry import FIELDS, format_row
from rtcontrol.service import canlog
from rtcontrol.service.cycle_clock import CycleClock
from rtcontrol.service.protocol import kind_name


class RunRecorder:
    """One run folder: rows of the run appended to telemetry.csv as they are drained; can.log beside it.

    `can_log` (an rtcontrol.service.canlog.CanRecorder, already started, or None) records the CAN buses
    until `finish_can_log()`; `can_log_reason` says why there is none (summary.json `can_log`).
    """

    TAIL_S = 0.25  # rows kept after the run leaves RUNNING/STOPPING (the stop shows in the record)

    def __init__(self, folder: Path, experiment: Any, token: int, t0_cycle: int, finished_before: int,
                 rate_hz: float, can_log: canlog.CanRecorder | None = None, can_log_reason: str | None = None,
                 can_log_skipped: dict[str, str] | None = None) -> None:
        self.can_log = can_log
        self.can_log_reason = can_log_reason
        self.can_log_skipped = dict(can_log_skipped or {})
        self.folder = folder
        self.experiment = experiment
        self.token = token
        self.t0 = t0_cycle
        self.finished_before = finished_before
        self.end: int | None = None
        self.tail = int(self.TAIL_S * rate_hz)
        self.dt = 1.0 / rate_hz
        # the wall clock at t = 0, the deadline of cycle t0 (can.log's kernel stamps are wall clock): RunFolders.begin
        self.t0_unix_s: float | None = None
        self.last_cycle = -1
        self.rows = 0
        self.stop_reason: str | None = None  # why the run was cut short (a `stop`, SIGTERM), if it was
        self.io_error: str | None = None  # the run folder could not be written (disk full, read-only)
        self.stop_sent = False  # the service asked the loop to stop because of io_error
        self.csv: Any = None
        try:
            self.csv = (folder / "telemetry.csv").open("w", buffering=1 << 16)
            self.csv.write(",".join(FIELDS) + "\n")
        except OSError as exc:
            self._failed(exc)

    def _failed(self, exc: OSError) -> None:
        """Writing the folder failed: record nothing more (what is on disk stays), and say why."""
        if self.io_error is None:
            self.io_error = f"{exc.strerror or exc} writing {self.folder / 'telemetry.csv'}"
        if self.csv is not None:
            with contextlib.suppress(OSError, ValueError):
                self.csv.close()

    def feed(self, rows: list[tuple[float, ...]]) -> None:
        if self.io_error is not None:
            return
        lines = []
        for r in rows:
            c = int(r[0])
            if c < self.t0 or (self.end is not None and c > self.end + self.tail) or c <= self.last_cycle:
                continue
            lines.append(format_row((r[0], (c - self.t0) * self.dt, *r[2:])))  # t = 0 at the run's start
            self.last_cycle = c
        if lines:
            try:
                self.csv.write("\n".join(lines) + "\n")
                self.csv.flush()
            except OSError as exc:
                self._failed(exc)
                return
            self.rows += len(lines)

    @property
    def complete(self) -> bool:
        return self.end is not None and (self.io_error is not None or self.last_cycle >= self.end + self.tail)

    def close(self) -> None:
        if self.csv is not None and not self.csv.closed:
            try:
                self.csv.flush()
                os.fsync(self.csv.fileno())
                self.csv.close()
            except OSError as exc:
                self._failed(exc)

    def finish_can_log(self) -> dict[str, Any]:
        """Stop the CAN recording (idempotent); summary.json's `can_log` entry."""
        if self.can_log is None:
            return {"file": None, "reason": self.can_log_reason or "not recorded"}
        entry = self.can_log.stop()
        if self.can_log_skipped:
            entry["not_recorded"] = dict(self.can_log_skipped)
        return entry


def end_reason(rec: RunRecorder, final: str, events: list[dict], rt_died: bool,
               ran_s: float | None, dt: float) -> str | None:
    """Why the run did not run its course (summary.json `safety.end_reason`), or None if it did.

    `ran_s`: the RUNNING time telemetry.csv shows; a run that reached the experiment's duration ran its
    course, whatever came after (a `stop` or SIGTERM in its STOPPING phase)."""
    if rt_died:
        return "the real-time process died during the run"
    if rec.io_error:
        return f"the run folder could not be written ({rec.io_error}): stopped; telemetry.csv holds what was recorded"
    if final in ("FAULT", "ESTOP"):
        kinds = ", ".join(dict.fromkeys(e["kind"] for e in events)) or "latched"
        return f"{final.lower().replace('estop', 'e-stop')}: {kinds}"
    if rec.end is None:
        return rec.stop_reason or "the run had not ended when its folder was finished"
    if ran_s is not None and ran_s < float(rec.experiment.duration_s) - 1.5 * dt:
        return rec.stop_reason or f"cut short after {ran_s:.3f} s of {rec.experiment.duration_s:g} s"
    return None


def time_base(rec: RunRecorder) -> dict[str, Any]:
    """summary.json's `time_base` of a daemon run: can.log was written on it (its kernel stamps less the wall
    clock of t = 0, the service's estimate of cycle t0's deadline: rtcontrol.service.cycle_clock)."""
    clock = rec.can_log.clock_at_t0_s if rec.can_log is not None else None
    return {"definition": TIME_BASE, "t0_cycle": rec.t0, "dt_s": rec.dt, "started": True,
            "t0_unix_ns": None if rec.t0_unix_s is None else int(round(rec.t0_unix_s * 1e9)),
            "can_log_t0_s": None if clock is None else 0.0,
            "can_log_clock_at_t0_s": None if clock is None else round(clock, 6)}


def write_summary(rec: RunRecorder, setup: Any, snap: ipc.Snapshot, rt_died: bool, plot: bool = True,
                  mcap: bool = True, mcap_timeout_s: float = 3600.0) -> dict:
    """summary.json (+ plot.png, run.mcap) from the run's telemetry.csv and the last status the loop left."""
    exp = rec.experiment
    can_entry = rec.finish_can_log()  # first: the frames up to the end of the run, not the plot's time
    summary: dict[str, Any] = {"name": exp.name, "experiment": str(exp.file)}
    cols = load_csv(rec.folder / "telemetry.csv") if rec.rows else {}
    summary["metrics_window"] = metrics.WINDOW_LABEL
    if rec.rows and cols and cols["t_s"].size:
        running = cols["state"] == int(State.RUNNING)
        sel = {k: v[running] for k, v in cols.items()} if running.any() else dict(cols)
        if sel["t_s"].size:
            sel["t_s"] = sel["t_s"] - sel["t_s"][0]
        summary.update(metrics.summarize(sel, setup.law.force_law.contact_threshold))
        summary["timing"]["mode"] = "wallclock"
        summary["timing"]["deadline_misses"] = int(np.max(cols["missed_total"]) - np.min(cols["missed_total"]))
        summary["whole_run"] = metrics.whole_run(cols)
    # the events of this run only: a latch before it (the daemon's start-up ESTOP_LINK) was cleared by a reset
    events = [{"kind": kind_name(k), "cycle": c, "value": v, "limit": lim, "index": i}
              for k, c, v, lim, i in snap.events if c >= rec.t0]
    final = State(int(snap["state"])).name
    ran_s = None
    if cols and cols["t_s"].size:
        run_t = cols["t_s"][cols["state"] == int(State.RUNNING)]
        ran_s = float(run_t[-1] - run_t[0]) + setup.law.dt if run_t.size else 0.0
    reason = end_reason(rec, final, events, rt_died, ran_s, setup.law.dt)
    summary["safety"] = {
        "final_state": final,
        "events": events,
        "completed": bool(int(snap["finished_runs"]) > rec.finished_before and rec.end is not None
                          and reason is None),
        "end_reason": reason,
        "daemon_died": rt_died,
        "startup_events": [],  # the daemon arms before a run: the events before it belong to no run folder
    }
    if rec.io_error:
        summary["safety"]["io_error"] = rec.io_error
    summary["reference"] = {"force_N": exp.force_N}
    summary["rows"] = rec.rows
    summary["can_log"] = can_entry
    summary["cycles"] = [rec.t0, rec.last_cycle]
    summary["time_base"] = time_base(rec)
    write_summary_json(rec.folder, summary)
    mark_complete(rec.folder)
    if plot and rec.rows > 1:
        obj = exp.environment.get("object", {}) if isinstance(exp.environment, dict) else {}
        try:
            plot_run(cols, rec.folder / "plot.png", exp.name, float(setup.platform.home[2]),
                     obj.get("z_mm") if isinstance(obj, dict) else None)
        except Exception:  # noqa: BLE001 - a plot failure must not lose the summary
            logging.getLogger("rtcontrol.service").exception("plot of %s failed", rec.folder)
    if mcap and rec.rows:
        try:  # in a child process: the service keeps draining and answering meanwhile
            export_mcap.export_in_child(rec.folder, timeout_s=mcap_timeout_s)
        except Exception as exc:  # noqa: BLE001 - run.mcap is derived from the folder: `rtcontrol export` redoes it
            logging.getLogger("rtcontrol.service").error("%s", exc)
    return summary


class RunFolders:
    """The service's runs: the last two seconds of rows (a run's first cycles are drained before the loop
    confirms its start), the one run being recorded, and the summaries being written behind the socket."""

    def __init__(self, setup: Any, rate_hz: float, log: logging.Logger) -> None:  # noqa: ANN401 - runs.setup.Setup
        self.setup = setup
        self.rate = rate_hz
        self.log = log
        self.backlog: deque[tuple[float, ...]] = deque(maxlen=int(rate_hz * 2))
        self.cycle_clock = CycleClock(1.0 / rate_hz)
        self.wall = time.time  # the clock of can.log's kernel stamps
        self.recorder: RunRecorder | None = None
        self.last_run: Path | None = None
        self.finishers: list[threading.Thread] = []

    def feed(self, rows: list[tuple[float, ...]]) -> None:
        if rows:  # the latest record had been pushed by now: a sample of where the loop's deadlines fall
            r = rows[-1]
            self.cycle_clock.sample(self.wall(), int(r[0]), *(_field(r, k) for k in _CLOCK_FIELDS))
        self.backlog.extend(rows)
        if self.recorder is not None:
            self.recorder.feed(rows)

    def begin(self, folder: Path, experiment: Any, token: int, t0_cycle: int, finished_before: int,  # noqa: ANN401
              can_log: canlog.CanRecorder | None, can_log_reason: str | None,
              can_log_skipped: dict[str, str]) -> RunRecorder:
        """The loop confirmed the run `token` from `t0_cycle`: record it, starting with the rows already drained."""
        rec = self.recorder = RunRecorder(folder, experiment, token, t0_cycle, finished_before, self.rate,
                                          can_log, can_log_reason, can_log_skipped)
        rec.t0_unix_s = self._t0_wall(rec.t0, rec.dt)
        if can_log is not None:
            can_log.set_t0(rec.t0_unix_s)  # from here on it writes can.log on the run's base
        with contextlib.suppress(OSError):  # for `summarize` if the service is killed before summary.json
            note_time_base(folder, time_base(rec))
        rec.feed([r for r in self.backlog if int(r[0]) >= rec.t0])
        self.last_run = folder
        self.log.info("run %s started at cycle %d: %s", experiment.name, rec.t0, folder)
        return rec

    def _t0_wall(self, t0: int, dt: float) -> float:
        """The wall-clock time of cycle t0's deadline: from the drains' samples (cycle_clock), else (none yet,
        or a loop not on the wall clock) now less the cycles drained since: a drain interval late."""
        latest = int(self.backlog[-1][0]) if self.backlog else t0
        rough = self.wall() - max(0, latest - t0) * dt
        row = next((r for r in reversed(self.backlog) if int(r[0]) == t0), None)
        est = self.cycle_clock.deadline(t0, _field(row, "missed_total") if row is not None else 0.0)
        return est if est is not None and abs(est - rough) < 1.0 else rough

    def update(self, s: ipc.Snapshot, rt_died: bool) -> None:
        """Note the run's last cycle once the loop published it; finish the folder once its tail is in."""
        rec = self.recorder
        if rec is None:
            return
        if rec.end is None and int(s["exiting"]) and rec.stop_reason is None:
            rec.stop_reason = "the daemon shut down (SIGTERM) during the run"  # before the end it may bring
        if rec.end is None and int(s["run_token"]) == rec.token and int(s["run_end_cycle"]) >= rec.t0:
            rec.end = int(s["run_end_cycle"])
        if rec.complete or rt_died or int(s["exiting"]) >= 2:
            self.finish(s, rt_died, background=not (rt_died or int(s["exiting"]) >= 2))

    def finish(self, snap: ipc.Snapshot, rt_died: bool, background: bool = True) -> None:
        """Close telemetry.csv and write the summary (in a thread unless the daemon is going)."""
        rec, self.recorder = self.recorder, None
        if rec is None:
            return
        if rec.end is None and int(snap["exiting"]) and rec.stop_reason is None:
            rec.stop_reason = "the daemon shut down (SIGTERM) during the run"
        rec.close()
        self.log.info("run %s: %d rows in %s", rec.experiment.name, rec.rows, rec.folder)
        if background:
            t = threading.Thread(target=self._write_summary, args=(rec, snap, rt_died, 3600.0), daemon=True)
            t.start()
            self.finishers.append(t)
        else:
            # the daemon is going (systemd's TimeoutStopSec is 30 s): run.mcap only if it is quick,
            # else `rtcontrol export RUN --mcap` writes it later
            self._write_summary(rec, snap, rt_died, 10.0)

    def _write_summary(self, rec: RunRecorder, snap: ipc.Snapshot, rt_died: bool, mcap_timeout_s: float) -> None:
        try:
            write_summary(rec, self.setup, snap, rt_died, mcap_timeout_s=mcap_timeout_s)
        except OSError as exc:  # a full or read-only disk: the folder keeps its `incomplete` marker
            rec.finish_can_log()
            self.log.error("run %s: summary.json not written (%s); the folder stays marked incomplete",
                           rec.folder, exc.strerror or exc)
        except Exception:  # noqa: BLE001 - a bad telemetry file must not take the service down
            rec.finish_can_log()
            self.log.exception("run %s: summary.json not written; the folder stays marked incomplete", rec.folder)

    def join(self, timeout_s: float) -> None:
        for t in self.finishers:
            t.join(timeout=timeout_s)


_CLOCK_FIELDS = ("missed_total", "wakeup_latency_us", "compute_us")
_INDEX = {name: i for i, name in enumerate(FIELDS)}


def _field(row: tuple[float, ...], name: str) -> float:
    i = _INDEX.get(name)
    return float(row[i]) if i is not None and i < len(row) else 0.0


def can_log_plan(buses: Any, sim: bool) -> tuple[list[Any], dict[str, str]]:  # noqa: ANN401
    """The CAN buses (BusConfig) the service records to each run's can.log, and {name: why not} for the others."""
    if sim:
        why = ("--sim: the embedded simulator's CAN buses are inproc, inside the real-time process; no other "
               "process can see them (`rtcontrol run --sim` writes can.log)")
        return [], {b.name: why for b in buses}
    skipped = {b.name: why for b in buses if (why := canlog.not_recordable(b.interface)) is not None}
    return [b for b in buses if b.name not in skipped], skipped


def skipped_reason(skipped: dict[str, str]) -> str:
    """Why the buses of `skipped` have no can.log, in one phrase."""
    reasons = set(skipped.values())
    if len(reasons) == 1:
        return reasons.pop()
    return "; ".join(f"{name}: {why}" for name, why in skipped.items()) or "no CAN bus configured"


def can_log_line(buses: list[Any], skipped: dict[str, str]) -> str:
    """The daemon's one log line about can.log."""
    if not buses:
        return f"can.log: not recorded in the run folders: {skipped_reason(skipped)}"
    line = "can.log: recording " + ", ".join(f"{b.name} ({b.interface} {b.channel})" for b in buses)
    if skipped:
        line += "; not " + ", ".join(skipped) + ": " + skipped_reason(skipped)
    return line


def open_can_log(folder: Path, buses: list[Any], skipped: dict[str, str],
                 log: logging.Logger) -> tuple[canlog.CanRecorder | None, str | None]:
    """A recorder of the run's CAN traffic into folder/can.log, started; or None and why not."""
    if not buses:
        return None, skipped_reason(skipped)
    try:
        return canlog.CanRecorder.open(folder / "can.log", buses).start(), None
    except Exception as exc:  # noqa: BLE001 - a run without can.log beats a refused start
        log.warning("can.log: not recorded for %s: %s", folder.name, exc)
        return None, f"could not open the buses: {exc}"
