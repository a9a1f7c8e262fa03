"""Running the drills: each in a fresh session (or, the real SIGKILL drill, in two processes).

Lockstep runs at the configured rate on a simulated clock; wall-clock runs use a copy of the
config folder at the given rate (default WALLCLOCK_RATE_HZ, 1 kHz; the drives' heartbeat timing
unchanged).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab.drills.configs import WALLCLOCK_HOST_STALL_MS, config_for_rate
from rtcontrol.lab.drills.definitions import FREE, Drill, drills_for
from rtcontrol.lab.drills.process import PROCESS_RATE_HZ, run_process_drill
from rtcontrol.lab.drills.report import DrillReport, check_telemetry, json_value
from rtcontrol.lab.drills.runner import DrillRunner
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.setup import Setup
from rtcontrol.runtime import rt

# The platform's own rate (issue 19): the e-stop -> all drives disabled bound (5 ms) is 2 periods + the host's
# late wake-ups, which 500 Hz (4 ms) barely leaves room for. Lower with --rate-hz on a host that cannot hold it.
WALLCLOCK_RATE_HZ = 1000.0


def run_drill(drill: Drill, setup: Setup, folder: Path, *, lockstep: bool = True,
              realtime: bool = False, process_rate_hz: float = PROCESS_RATE_HZ,
              can_interface: str = "auto", can_log: bool = True) -> dict[str, Any]:
    """One drill in a fresh session; returns its report row (passed, failures, measurements).

    `realtime`: controller.yaml's timing applied for the drill (after the session forked its
    telemetry drainer, which must not inherit SCHED_FIFO or the pinned CPU), released after.
    The two-process SIGKILL drill runs in wall clock whatever `lockstep` says, at `process_rate_hz`,
    over `can_interface` (auto: vcan if present, else udp_multicast), from the setup's config folder.
    `can_log`: the in-process drills record can.log in `folder` (run_drills: only when the folders are kept).
    """
    if drill.special == "sigkill_process":
        return run_process_drill(drill, Path(setup.devices_file).parent, folder, rate_hz=process_rate_hz,
                                 interface=can_interface, realtime=realtime)
    (folder / "config").mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    session = SimSession(setup, folder, lockstep=lockstep, can_log=can_log)
    runner = None
    try:
        runner = DrillRunner(drill, session, lockstep)
        host = rt.RtHost(setup.timing) if realtime else None
        try:
            if host is not None:
                r = host.apply()
                runner.row["realtime"] = {"applied": r.applied, "warnings": r.warnings}
            runner.execute()
        finally:
            if host is not None:
                host.release()
            runner.obs.close()
        runner.measure()
        busy = runner.busy_figures()
        if busy is not None:  # wall clock: what each cycle left of the period (the drill's margin)
            runner.row["cycle_busy_us"] = busy
    finally:
        session.close()
    loop = session.loop
    row = runner.row
    last = runner.killed_cycle if runner.killed_cycle >= 0 else loop.cycle
    if drill.special == "sigkill":
        row["telemetry"] = check_telemetry(folder / "telemetry.csv", last, -1, "", "")
    else:
        # the row of the cycle the loop acted in (the trip cycle; for overruns, detected after the
        # cycle's record, the next one)
        acted = runner.obs.qs_cycle if runner.obs.qs_cycle > 0 else runner.trip_cycle
        row["telemetry"] = check_telemetry(folder / "telemetry.csv", last, acted, drill.expect_state,
                                           drill.expect_kind)
    if row["telemetry"] != "ok":
        runner.failures.append("telemetry: " + row["telemetry"])
    row.update(
        name=drill.name,
        what=drill.what,
        category=drill.category,
        expected=drill.expected_text,
        bounds={k: v for k, v in dataclasses.asdict(drill.bounds).items() if v is not None and v != math.inf},
        cycles=last,
        missed_deadlines=loop.missed_total,
        wall_s=round(time.monotonic() - t0, 2),
        failures=runner.failures,
        setup_failed=runner.setup_failed,
        passed=not runner.failures,
    )
    return {k: json_value(v) for k, v in row.items()}


def run_drills(
    *,
    lockstep: bool = True,
    rate_hz: float | None = None,
    only: list[str] | None = None,
    out: Path | None = None,
    config_dir: Path = CONFIG_DIR,
    progress: Callable[[str], None] | None = None,
    realtime: bool = False,
    process_rate_hz: float = PROCESS_RATE_HZ,
    can_interface: str = "auto",
) -> DrillReport:
    """Every drill (or those named in `only`), each in its own session; wall clock at `rate_hz`.

    `realtime`: apply controller.yaml's timing section (SCHED_FIFO, affinity, mlockall, gc freeze,
    cpu_dma_latency) for the wall-clock drills, as the daemon does; what was refused is reported.
    The two-process SIGKILL drill always runs in wall clock, at `process_rate_hz`, over `can_interface`.
    """
    if not lockstep and rate_hz is None:
        rate_hz = WALLCLOCK_RATE_HZ
    stall_ms = 0.0 if lockstep else WALLCLOCK_HOST_STALL_MS
    cfg = config_for_rate(rate_hz, config_dir, stall_ms) if rate_hz is not None else config_dir
    base = Path(tempfile.mkdtemp(prefix="rtcontrol-drills-")) if out is None else Path(out)
    try:
        probe = Setup.load(cfg / "experiments" / FREE, cfg)
        drills = drills_for(probe)
        names = [d.name for d in drills]
        for n in only or []:
            if n not in names:
                raise ValueError(f"no drill named {n!r} (drills: {', '.join(names)})")
        report = DrillReport("lockstep" if lockstep else "wallclock", 1.0 / probe.law.dt)
        process = {"process_rate_hz": process_rate_hz, "can_interface": can_interface, "config_dir": config_dir,
                   # a temporary folder is removed at the end: in wall clock no can.log to record in it (its
                   # record costs the 1 kHz cycle ~16 appends); lockstep records it as it always did
                   "can_log": out is not None or lockstep}
        _run_all(report, drills, only, cfg, base, lockstep, progress, realtime and not lockstep, process)
        return report
    finally:
        if rate_hz is not None:
            shutil.rmtree(cfg.parent, ignore_errors=True)
        if out is None:
            shutil.rmtree(base, ignore_errors=True)


def _run_all(report: DrillReport, drills: tuple[Drill, ...], only: list[str] | None, cfg: Path, base: Path,
             lockstep: bool, progress: Callable[[str], None] | None, realtime: bool,
             process: dict[str, Any]) -> None:
    for d in drills:
        if only and d.name not in only:
            continue
        two = d.special == "sigkill_process"
        # the two-process drill makes its own copy (rate, channels) of the caller's config folder
        c = Path(process["config_dir"]) if two else cfg
        setup = Setup.load(c / "experiments" / d.experiment, c)
        folder = base / f"{d.name}-{'wallclock' if two else report.mode}"
        kw = {"lockstep": lockstep, "realtime": realtime, "process_rate_hz": process["process_rate_hz"],
              "can_interface": process["can_interface"], "can_log": process["can_log"]}
        row = run_drill(d, setup, folder, **kw)
        if row["setup_failed"] and (two or not lockstep):
            # the host stalled before the fault was injected (e.g. > drive_consumer_timeout without a
            # cycle): once more, and the report says so
            first = row["failures"]
            row = run_drill(d, setup, folder.with_name(folder.name + "-2"), **kw)
            row["first_attempt_failures"] = first
        if realtime and "realtime" in row:
            report.realtime = row.pop("realtime")
        report.rows.append(row)
        if progress:
            progress(f"{d.name}: {'pass' if row['passed'] else 'FAIL'}")
