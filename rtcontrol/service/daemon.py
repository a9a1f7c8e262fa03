"""`rtcontrol daemon`: the real-time process. One busy thread runs the control loop forever.

Start-up, in this order (the fork must come before any thread exists):
    load and validate the configuration (rtcontrol.runs.run.Setup); with --sim-info, the devices re-addressed
        to a simulator process (`hil-sim serve --info FILE`: DeviceConfig.with_addresses)
    create the status block, the telemetry ring, the command and event channels (rtcontrol.runtime.ipc)
    fork the service process (rtcontrol.service.service: control socket, sd_notify, run folders)
    bring the devices up (drives configured but disabled, F/T streaming, e-stop board)
    apply the real-time host settings (controller.yaml `timing:`), run the loop on wall-clock deadlines

It comes up DISABLED and never moves until an operator resets the e-stop chain and arms it. After
every cycle it publishes the status block and checks the command pipe without blocking (poll(0));
it never formats text, touches disk or takes a lock in the cycle (the state-change messages the
loop produces go to the service through a non-blocking pipe).

SIGTERM/SIGINT: stop a running experiment (controlled stop to HOLD), disarm (drives disabled),
publish `exiting`, close the devices, then wait for the service process to finish the run folder.
If the service process dies, the daemon stops and disarms the same way and exits non-zero.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from rtcontrol.control.supervisor import State, Supervisor
from rtcontrol.core import logs
from rtcontrol.core.clock import MonotonicClock
from rtcontrol.core.errors import ConfigError, RtControlError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs.devices import open_devices
from rtcontrol.runs.setup import Setup
from rtcontrol.runtime import ipc, rt
from rtcontrol.runtime.loop import ControlLoop
from rtcontrol.runtime.telemetry import INDEX, TelemetryRing
from rtcontrol.service import live, service

EXIT_OK, EXIT_FAILED, EXIT_CONFIG = 0, 1, 2
_RUN_STATES = (State.RUNNING, State.STOPPING)
_I = ipc.CYCLE_INDEX
_DRIVE_MISSING = INDEX["drive_missing"]
_FT_AGE = INDEX["ft_age_periods"]


@dataclass
class DaemonOptions:
    config_dir: Path
    sim: bool
    environment: Path  # the experiment whose environment the simulator builds (and the Setup loads)
    socket_path: str | None  # None: service.yaml's
    runs_dir: str | None
    sim_info: Path | None = None  # `hil-sim serve --info` JSON: the hardware path against a simulator process
    live: tuple[str, int] | None = None  # --live HOST:PORT: the service process's Foxglove server


def load_sim_info(path: Path) -> dict:
    """The addresses `hil-sim serve --info FILE` wrote (CAN channels, F/T host/port, ptys), checked."""
    try:
        info = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(str(path), "--sim-info", f"cannot read it ({exc.strerror})") from None
    except ValueError as exc:
        raise ConfigError(str(path), "--sim-info", f"not JSON: {exc}") from None
    if not isinstance(info, dict) or not isinstance(info.get("can", []), list) or not (
            info.get("can") or info.get("ft_sensor")):
        raise ConfigError(str(path), "--sim-info", "not a `hil-sim serve --info` file (no can / ft_sensor)")
    return info


def default_environment(config_dir: Path) -> Path:
    """The simulator's default environment: fig 9's sponge, from this config folder or the shipped one."""
    for folder in (config_dir, CONFIG_DIR):
        path = folder / "experiments" / "fig9-sponge-5N.yaml"
        if path.exists():
            return path
    return config_dir / "experiments" / "fig9-sponge-5N.yaml"


class HardwareSession:
    """The loop against the real devices of devices.yaml (SimSession's counterpart without a simulator)."""

    def __init__(self, s: Setup) -> None:
        self.setup = s
        self.devices = s.devices
        clock = MonotonicClock()
        self.opened = open_devices(s.platform, s.devices, clock.ns, period_s=s.law.dt)
        try:
            self.loop = ControlLoop(s.law, Supervisor(s.limits), self.opened.loop_devices(), s.shaper, None,
                                    lockstep=False, clock=clock)
        except BaseException:
            self.opened.close()
            raise

    def close(self) -> None:
        self.opened.close()


class RtDriver:
    """The per-cycle glue between the loop and the service: status out, commands in (the `until` hook)."""

    def __init__(self, loop, status: ipc.StatusBlock, conn, events: ipc.EventPipe, ring: TelemetryRing,
                 rate_hz: float, service_pid: int) -> None:  # noqa: ANN001
        self.loop = loop
        self.status = status
        self.conn = conn
        self.events = events
        self.ring = ring
        self.service_pid = service_pid
        self.stop_requested = False
        self.service_gone = False
        self.heartbeat = 0
        self.ready = 0
        self.exiting = 0
        self.cmd_ack = 0
        self.run_token = 0
        self.run_end_cycle = -1
        self._inflight: list[tuple[int, str]] = []
        self._last_t0 = loop.run_t0_cycle
        self._was_running = False
        self._wake_max = 0.0
        self._compute_max = 0.0
        self._check_every = max(1, int(rate_hz))
        self._live_every = ipc.live_every(rate_hz)
        v = status.values
        v[_I["pid"]] = os.getpid()
        v[_I["rate_hz"]] = float(rate_hz)
        v[_I["run_end_cycle"]] = -1

    # called after every cycle (run_wallclock's `until`)
    def between(self) -> bool:
        loop, sup = self.loop, self.loop.sup
        state = sup.state
        if self._inflight:  # the commands queued last time were applied in the cycle that just ran
            for seq, name in self._inflight:
                if name == "start" and loop.run_t0_cycle != self._last_t0 and state is State.RUNNING:
                    self._last_t0 = loop.run_t0_cycle
                    self.run_token = seq
                    self.run_end_cycle = -1
                    self._wake_max = self._compute_max = 0.0
                self.cmd_ack = seq
            self._inflight.clear()
        running = state is State.RUNNING or state is State.STOPPING
        if self._was_running and not running:
            self.run_end_cycle = loop.cycle
        self._was_running = running
        self.heartbeat += 1
        if not self.ready and loop.cycle > 20 and not loop.dev.ft.biasing:
            self.ready = 1
        wake, comp = loop.wakeup_latency_us, loop.compute_us
        if wake > self._wake_max:
            self._wake_max = wake
        if comp > self._compute_max:
            self._compute_max = comp
        v = self.status.values
        v[0] = self.heartbeat
        v[2] = self.ready
        v[3] = self.exiting
        v[4] = int(state)
        v[5] = loop.cycle
        v[7] = self.cmd_ack
        v[8] = self.run_token
        v[9] = loop.run_t0_cycle
        v[10] = self.run_end_cycle
        v[11] = loop.run_time
        v[12] = loop.finished_runs
        active = sup.active
        if active is not None:
            v[13] = int(active.kind)
            v[14] = active.cycle
            v[15] = active.value
            v[16] = active.limit
            v[17] = active.index
        else:
            v[13] = v[14] = v[17] = 0
            v[15] = v[16] = 0.0
        n_events = len(sup.events)
        v[18] = n_events
        v[19] = wake if wake == wake else 0.0  # NaN before the first wall-clock cycle
        v[20] = self._wake_max
        v[21] = comp
        v[22] = self._compute_max
        v[23] = loop.missed_total
        v[24] = loop.overruns_in_a_row
        rv = self.ring.values
        v[25] = int(rv[_DRIVE_MISSING])
        v[26] = int(rv[_FT_AGE])
        estop = loop.dev.estop
        if estop is not None:
            v[27] = int(estop.reason)
            v[28] = 1 if estop.pressed else 0
        v[29] = loop.force
        v[30:36] = loop.law.measured_pose  # a slice copy: no allocation, cheaper than six stores
        v[36] = self.ring.count
        if n_events != self.status._events_written:
            self.status.publish_events(sup.events)
        if loop.cycle % self._live_every:
            self.status.publish()
        else:  # the live view's part, at >= ipc.LIVE_HZ only (slice copies at fixed offsets)
            lv = self.status.live_values
            lv[0] = loop.cycle
            lv[1:7] = loop.reference
            lv[7] = loop.force_ref
            m = loop.measured
            lv[8:14] = m.drives.length_m
            lv[14:20] = m.ft.wrench
            self.status.publish(True)
        if self.conn.poll(0):
            self._receive()
        if loop.cycle % self._check_every == 0:
            self._check_service()
        return self.stop_requested

    def _receive(self) -> None:
        while self.conn.poll(0):
            try:
                seq, name, arg = self.conn.recv()
            except (EOFError, OSError):
                self.service_gone = self.stop_requested = True
                return
            if name == "start":
                exp_name = getattr(arg, "name", "")
                self.status.publish_events(self.loop.sup.events, exp_name.encode("utf-8", "replace"))
            self.loop.command(name, arg)
            self._inflight.append((seq, name))

    def _check_service(self) -> None:
        try:
            pid, _ = os.waitpid(self.service_pid, os.WNOHANG)
        except ChildProcessError:
            pid = self.service_pid
        if pid == self.service_pid:
            self.service_gone = self.stop_requested = True

    def shutdown_cycles(self, loop, seconds: float) -> None:  # noqa: ANN001
        """Controlled stop, then disarm; keeps publishing status and accepting commands (an e-stop)."""
        sup = loop.sup
        rate = 1.0 / loop.law.dt
        if sup.state is State.RUNNING:
            loop.command("stop")
        loop.run_wallclock(int(rate * seconds), until=lambda: self.between() or sup.state not in _RUN_STATES)
        if sup.state in (State.HOLD, State.ENABLING):
            loop.command("disarm")
        loop.run_wallclock(int(rate * 0.5), until=lambda: self.between() or sup.state in
                           (State.DISABLED, State.FAULT, State.ESTOP))
        loop.run_wallclock(3, until=self.between)  # the disable reaches the drives; final status published


def run(opts: DaemonOptions) -> int:
    log = logs.setup("rtcontrol.rt")
    setup = Setup.load(opts.environment, opts.config_dir)
    if opts.sim_info is not None:  # the real platform's path, at the simulator process's addresses
        info = load_sim_info(opts.sim_info)
        served = {b.get("name") for b in info.get("can", [])}
        unserved = [b.name for b in setup.devices.can.buses if b.name not in served]
        if unserved:
            raise ConfigError(str(opts.sim_info), "can", f"the simulator process serves no bus named "
                              f"{', '.join(unserved)} of {setup.devices.file}", sorted(n for n in served if n))
        setup = dataclasses.replace(setup, devices=setup.devices.with_addresses(info))
        log.info("devices at the simulator process's addresses (%s): %s", opts.sim_info, ", ".join(
            f"{b.name} {b.interface} {b.channel}" for b in setup.devices.can.buses))
    svc_cfg = service.ServiceConfig.load(opts.config_dir)
    svc_cfg = svc_cfg.override(opts.socket_path, opts.runs_dir)
    svc_cfg.check_runtime()
    service.preflight(svc_cfg)  # the socket path and the runs folder, before anything starts
    if opts.live is not None:
        live.preflight(*opts.live)  # foxglove-sdk installed, the address free: exit 2 now, not after the fork
    rate = 1.0 / setup.law.dt
    status = ipc.StatusBlock()
    ring = TelemetryRing(capacity=1 << 15)
    events = ipc.EventPipe()
    rx, tx = multiprocessing.Pipe(duplex=False)
    stop = {"flag": False}

    def on_signal(signum: int, frame: object) -> None:
        stop["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    pid = os.fork()  # before any thread exists
    if pid == 0:  # the service process
        code = 1
        try:
            rx.close()
            code = service.serve(service.ServiceContext(
                setup=setup, config=svc_cfg, status=status, ring=ring, conn=tx, events=events,
                rt_pid=os.getppid(), sim=opts.sim, environment=opts.environment, config_dir=opts.config_dir,
                live=opts.live))
        except BaseException:
            logging.getLogger("rtcontrol.service").exception("service process failed")
        finally:
            os._exit(code)
    tx.close()
    os.close(events.r)
    session = None
    host = None
    code = EXIT_OK
    driver: RtDriver | None = None
    try:
        if opts.sim:
            # the simulator (plant, emulators, numpy) only for --sim: the real platform's daemon never loads it
            from rtcontrol.runs.session import SimSession

            session = SimSession(setup, None, lockstep=False, telemetry=False)  # simulator steps inline
        else:
            session = HardwareSession(setup)
        loop = session.loop
        loop.ring = ring
        loop.on_event = events.send
        driver = RtDriver(loop, status, rx, events, ring, rate, pid)
        host = rt.RtHost(setup.timing)
        report = host.apply()
        for line in report.applied:
            log.info("real-time: %s", line)
        for line in report.warnings:
            log.warning("real-time: %s", line)
        log.info("loop running at %.0f Hz, state %s (arm needs an operator's reset and arm)", rate,
                 loop.sup.state.name)
        while not driver.stop_requested:
            driver.stop_requested = stop["flag"]

            def until() -> bool:
                return driver.between() or stop["flag"]

            loop.run_wallclock(1 << 62, until=until)
            driver.stop_requested = driver.stop_requested or stop["flag"]
        driver.exiting = 1
        driver.shutdown_cycles(loop, 2.0)
        if driver.service_gone:
            log.error("the service process is gone: stopped and disarmed, exiting")
            code = EXIT_FAILED
    except Exception:
        log.exception("real-time loop failed")
        if driver is not None:
            driver.exiting = 2
            status.values[3] = 2
            status.publish()
        code = EXIT_FAILED
    finally:
        if host is not None:
            host.release()
        if session is not None:
            try:
                session.loop.dev.drives.disable()  # type: ignore[union-attr]
            except Exception:  # noqa: BLE001 - shutting down regardless
                log.warning("could not send the final disable")
            session.close()
        if status.values[3] != 2:
            status.values[3] = 3  # the loop has ended: the service finishes the run folder and exits
        status.publish()
        _wait_child(pid, 30.0)
        ring.close()
        status.close()
    return code


def _wait_child(pid: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            return
        if done == pid:
            return
        time.sleep(0.05)
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass


def main(config_dir: str | Path = CONFIG_DIR, sim: bool = False, environment: str | None = None,
         socket_path: str | None = None, runs_dir: str | None = None, sim_info: str | None = None,
         live_address: str | None = None) -> int:
    if sim and sim_info:
        raise RtControlError("daemon: --sim (the embedded simulator) and --sim-info (a simulator process) "
                             "exclude each other")
    cdir = Path(config_dir)
    env = Path(environment) if environment else default_environment(cdir)
    addr = live.parse_address(live_address) if live_address is not None else None
    return run(DaemonOptions(cdir, sim, env, socket_path, runs_dir, Path(sim_info) if sim_info else None, addr))

