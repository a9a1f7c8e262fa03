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

import dataclasses
import json
import math
import multiprocessing
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from rtcontrol.runs import metrics
from rtcontrol.runtime import rt
from rtcontrol.core.config import load_yaml
from rtcontrol.control.control_law import ControlLaw
from drivers.wiring import DeviceConfig
from rtcontrol.core.errors import RtControlError
from rtcontrol.control.experiment import Experiment
from rtcontrol.control.impedance import stability_margin
from rtcontrol.runtime.loop import ControlLoop, Devices
from rtcontrol.model.platform import Platform
from rtcontrol.control.shaping import RateLimiter
from rtcontrol.control.supervisor import Limits, State, Supervisor
from rtcontrol.runtime.telemetry import TelemetryRing, drain_to_csv
from rtcontrol.core.paths import CONFIG_DIR

# Lockstep against `hil-sim serve`: how long (wall time) a cycle waits for the simulator's answer to its
# SYNC (every TPDO, the F/T datagram) before the run fails. Typically ms; 0.3-1.6 s in the emulated VM
# under load. It was 1 s, after which the cycle went on with stale feedback: a silent divergence.
REMOTE_ANSWER_S = 30.0


@dataclass
class RunResult:
    folder: Path
    summary: dict


@dataclass
class Setup:
    """Everything a run needs, loaded and validated once."""

    experiment: Experiment
    platform_file: Path
    controller_file: Path
    devices_file: Path
    platform: Platform
    law: ControlLaw
    limits: Limits
    shaper: RateLimiter
    devices: DeviceConfig
    timing: rt.RtSettings

    @classmethod
    def load(cls, experiment_file: str | Path, config_dir: Path = CONFIG_DIR) -> Setup:
        exp = Experiment.from_yaml(experiment_file)
        pf = exp.platform_file or config_dir / "platform.yaml"
        cf = exp.controller_file or config_dir / "controller.yaml"
        df = config_dir / "devices.yaml"
        platform = Platform.from_yaml(pf)
        ctl = load_yaml(cf)
        law = ControlLaw.from_section(platform, ctl)
        limits = Limits.from_sections(platform.legs, ctl.section("limits"))
        shaper = RateLimiter.from_section(ctl.section("shaping"), law.dt)
        t = ctl.section("timing", {})
        t.reject_unknown({"sched_fifo_priority", "cpu", "lock_memory", "freeze_gc", "dma_latency"})
        cpu = t.raw("cpu", None)
        if cpu is not None and (not isinstance(cpu, int) or isinstance(cpu, bool) or cpu < 0):
            raise t.error("cpu", "must be a CPU number or null", cpu)
        timing = rt.RtSettings(
            priority=t.integer("sched_fifo_priority", 80, ge=0, le=99),
            cpu=cpu,
            lock_memory=t.boolean("lock_memory", True),
            freeze_gc=t.boolean("freeze_gc", True),
            dma_latency=t.boolean("dma_latency", True),
        )
        check_environment(exp, law)
        from hil_sim.faults import load_faults  # validated at load like everything else (simulator-side schema)

        load_faults(exp.file)
        return cls(exp, Path(pf), Path(cf), df, platform, law, limits, shaper, DeviceConfig.from_yaml(df), timing)


def check_environment(exp: Experiment, law: ControlLaw) -> None:
    """Eq 19 for each declared object: xi >= 0.5 (sqrt(1 + 2 K_e/K) - 1), else a config error.

    The objects' numbers are validated here too (the simulator reads the rest of `environment`).
    """
    from rtcontrol.core.config import Section

    env = Section(exp.environment, exp.file, "environment")
    objects = []
    if "object" in env:
        objects.append(env.section("object"))
    if "objects" in env:
        raw = env.raw("objects")
        if not isinstance(raw, list):
            raise env.error("objects", "must be a list of mappings", raw)
        for i, item in enumerate(raw):
            if not isinstance(item, dict):
                raise env.error(f"objects[{i}]", "must be a mapping", item)
            objects.append(Section(item, exp.file, env.key(f"objects[{i}]")))
    xi, k_filter = law.impedance.damping_ratio, law.impedance.stiffness
    for o in objects:
        o.number("z_mm")
        ke = o.number("stiffness_N_per_m", gt=0)
        margin = stability_margin(xi, ke, k_filter)
        if margin < 0:
            raise o.error("stiffness_N_per_m", f"eq 19 stability needs xi >= {xi - margin:.3f} against the "
                          f"filter's K = {k_filter:g} N/m, the controller has xi = {xi:.3f}", ke)


def run_folder(out: Path, name: str) -> Path:
    """A new `<name>-<time>[-n]/` folder with its config/ subfolder (never reuses one)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    folder = out / f"{name}-{stamp}"
    n = 1
    while folder.exists():
        n += 1
        folder = out / f"{name}-{stamp}-{n}"
    (folder / "config").mkdir(parents=True)
    return folder


def _write_resolved_config(folder: Path, s: Setup, devices: DeviceConfig) -> None:
    cfg = folder / "config"
    shutil.copyfile(s.experiment.file, cfg / "experiment.yaml")
    shutil.copyfile(s.platform_file, cfg / "platform.yaml")
    shutil.copyfile(s.controller_file, cfg / "controller.yaml")
    shutil.copyfile(s.devices_file, cfg / "devices.yaml")
    resolved = {
        "can": [dataclasses.asdict(b) for b in devices.can.buses],
        "ft_sensor": {"host": devices.ft.host, "port": devices.ft.port, "url": devices.ft.url},
        "estop": devices.estop.port if devices.estop else None,
        "haptic": devices.haptic.port if devices.haptic else None,
    }
    (cfg / "addresses.yaml").write_text(yaml.safe_dump(resolved, sort_keys=False))


class SimSession:
    """The controller's drivers and loop against the embedded simulator, built from one Setup.

    `lockstep=True`: a simulated clock advanced one period per cycle. `lockstep=False`: the real
    monotonic clock with absolute-deadline sleeping; the simulator's hooks still run inline in the
    same thread after SYNC and after the RPDOs (so the control process keeps one busy thread).
    """

    def __init__(self, s: Setup, folder: Path | None = None, *, lockstep: bool = True,
                 telemetry: bool = True, progress=None, remote_info: dict | None = None) -> None:  # noqa: ANN001
        """`remote_info`: addresses of a simulator in another process (`hil-sim serve --info`); else embedded."""
        from drivers.canopen402.driver import LegDrives
        from drivers.estop import EStopBoard
        from drivers.haptic import HapticBridge
        from drivers.netft.driver import NetFTSensor
        from hil_sim.simulator import SimClock, Simulator, WallClock

        self.setup = s
        dt = s.law.dt
        self.ring: TelemetryRing | None = None
        self.drainer = None
        if telemetry and folder is not None:
            self.ring = TelemetryRing(capacity=1 << 15)
            ctx = multiprocessing.get_context("fork")  # before any thread exists; the drainer only reads shm
            self.drainer = ctx.Process(target=drain_to_csv, args=(self.ring.name, str(folder / "telemetry.csv")),
                                       daemon=True)
            self.drainer.start()
        self.clock = SimClock() if lockstep else WallClock()
        clock_ns = self.clock.ns
        self.simulator = None
        if remote_info is None:
            self.simulator = Simulator(s.platform_file, s.devices, s.experiment.environment, dt, clock=self.clock,
                                       environment_file=s.experiment.file, haptic=s.experiment.source == "haptic")
        self.loop: ControlLoop | None = None
        try:
            if self.simulator is not None:
                self.devices = self.simulator.device_config(s.devices)
            else:
                self.devices = s.devices.with_addresses(remote_info)  # type: ignore[arg-type]
            if folder is not None:
                _write_resolved_config(folder, s, self.devices)
                if self.simulator is not None:
                    self.simulator.start_can_log(folder / "can.log")
            drives = LegDrives.from_config(self.devices.can, s.platform, dt, clock_ns=clock_ns)
            if self.simulator is not None:
                self.simulator.start_service_threads()
            try:
                drives.start(enable=False)
                ft = NetFTSensor(self.devices.ft, s.platform.ft_sensor, rate_hz=1.0 / dt,
                                 gravity=s.platform.moving_mass.gravity)
                ft.start(orientation=tuple(s.platform.home[3:]))
            finally:
                if self.simulator is not None:
                    self.simulator.stop_service_threads()
            estop = EStopBoard(self.devices.estop) if self.devices.estop is not None else None
            haptic = None
            if s.experiment.source == "haptic" and self.devices.haptic is not None:
                haptic = HapticBridge(self.devices.haptic)
                haptic.open()
            sup = Supervisor(s.limits)
            self.loop = ControlLoop(s.law, sup, Devices(drives, ft, estop, haptic, self.simulator), s.shaper,
                                    self.ring, lockstep=lockstep, clock_ns=clock_ns,
                                    advance_clock=self.clock.advance if lockstep else None)
            if remote_info is not None and lockstep:
                self.loop.remote_wait_s = REMOTE_ANSWER_S
            if progress:
                self.loop.on_event = progress
        except BaseException:
            self.close()
            raise

    def prepare(self) -> bool:
        """F/T bias at rest, e-stop reset, arm: True once the loop holds the measured pose.

        In lockstep every step takes a fixed number of cycles (not "until" a device answers), so a
        run against a simulator in another process repeats the in-process run cycle for cycle.
        """
        loop, s = self.loop, self.setup
        assert loop is not None
        sup, rate, ft, estop = loop.sup, 1.0 / s.law.dt, loop.dev.ft, loop.dev.estop
        if loop.lockstep:
            loop.run_lockstep(ft.config.software_bias_samples + 50)  # type: ignore[attr-defined]
            loop.command("reset")
            loop.run_lockstep(100)
        else:
            # the bias takes its samples (one per cycle), however low the rate: a count, as in lockstep
            loop.run_wallclock(ft.config.software_bias_samples + int(rate * 0.5),  # type: ignore[attr-defined]
                               until=lambda: not ft.biasing and loop.cycle > 20)  # type: ignore[attr-defined]
            loop.command("reset")
            loop.run_wallclock(int(rate * 0.5),
                               until=lambda: sup.state is State.DISABLED and not (estop and estop.pressed))
        if ft.biasing or sup.state is not State.DISABLED or (estop is not None and estop.pressed):  # type: ignore[attr-defined]
            why = ("the F/T bias is not done" if ft.biasing else  # type: ignore[attr-defined]
                   "the e-stop is still pressed" if estop is not None and estop.pressed else
                   f"{sup.state.name}" + (f": {sup.active.describe()}" if sup.active else ""))
            loop._notify(f"not armed: {why}")
            return False
        loop.command("arm")
        run = loop.run_lockstep if loop.lockstep else loop.run_wallclock
        run(int(rate * (s.limits.enable_timeout_s + 0.5)), until=lambda: sup.state is not State.ENABLING)
        if sup.state is not State.HOLD:
            cause = f": {sup.active.describe()}" if sup.active else ""
            loop._notify(f"not holding after arm: {sup.state.name}{cause}")
        return sup.state is State.HOLD

    def close(self) -> None:
        if self.ring is not None:
            self.ring.request_stop()
        if self.drainer is not None:
            self.drainer.join(timeout=10)
        if self.simulator is not None:
            self.simulator.close()
        if self.loop is not None:
            for part in (self.loop.dev.drives, self.loop.dev.ft, self.loop.dev.estop, self.loop.dev.haptic):
                if part is not None:
                    part.close()
        if self.ring is not None:
            self.ring.close()
            self.ring = None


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
                from hil_sim.faults import schedule_experiment_faults

                # the experiment's `faults:` (fault injection), times counted from the start of the run
                schedule_experiment_faults(session.simulator, s.experiment.file)
            script(session.loop, s, cycles)  # type: ignore[arg-type]
    finally:
        if host is not None:
            host.release()
        session.close()
    loop = session.loop
    summary = summarize(folder, s, loop)
    if plot:
        from rtcontrol.runs.plot import load_csv, plot_run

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
    run(int(rate * 1.0), until=lambda: sup.state is not State.STOPPING)
    run(int(rate * 0.05))
    loop.command("disarm")
    run(5)


def summarize(folder: Path, s: Setup, loop: ControlLoop | None) -> dict:
    from rtcontrol.runs.plot import load_csv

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
    (folder / "summary.json").write_text(json.dumps(_clean(summary), indent=2, sort_keys=True))
    return summary


def _clean(obj):  # noqa: ANN001, ANN202 - JSON has no NaN
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
