"""The real daemon-SIGKILL drill: `hil-sim serve` and `rtcontrol daemon` as two processes, the daemon killed.

    hil-sim serve --config CFG --experiment EXP --info sim.json        (wall clock: the drives keep real time)
    rtcontrol daemon --config CFG --sim-info sim.json --socket S --runs R  (the devices at sim.json's addresses)
    reset, arm, start a free-space move (through the control socket, as an operator would)
    ... RUNNING, the legs moving: os.kill(daemon, SIGKILL)

An independent python-can listener on every CAN channel (opened shortly before the kill) measures,
from the frames' kernel receive timestamps and the instant of the kill (both CLOCK_REALTIME):

* kill -> the last frame the controller put on any bus (SYNC, RPDO, its heartbeat, NMT): ~0 or
  negative, the process is gone;
* kill -> each drive's EMCY 0x8130 (heartbeat consumer, 0x1016): the drive's fault reaction, its
  amplifier off in the same step; "all drives disabled" is the last of the six;
* the last controller heartbeat -> each EMCY: the consumer's own timeout, not luck;
* afterwards the listener asks every drive for its statusword (SDO upload of 0x6041): Fault, not
  Operation enabled; the drives' own heartbeats (NMT state) are reported as seen after the kill.

Before the kill it checks, from the same wire, that the drives were in Operation enabled and that
the legs were moving (TPDO statusword and velocity); afterwards that the daemon died of SIGKILL,
that its service process noticed and finished the run folder by itself (summary.json
`daemon_died`, telemetry.csv rows without a gap up to the cycle it last reported).

Cross-process CAN: SocketCAN vcan0..2 when the kernel has them, else localcan (rtcontrol.lab.drills.channel).

The bound and the verdict: rtcontrol.lab.drills.kill_judge. The wire listener and its analysis:
rtcontrol.lab.drills.wire. The config copy: rtcontrol.lab.drills.configs; the channel:
rtcontrol.lab.drills.channel.

Where the daemon's loop cannot run (the VM: Python ~15x slower, and the shipped gains need >= 200
Hz), `python -m rtcontrol.lab.drills.hold` is the controller process killed instead: the same
drivers, the e-stop chain reset, the drives enabled, SYNC + RPDO + heartbeat at a low rate.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.canopen402.config import CanConfig, load_can_config
from drivers.canopen402.statemachine import State402
from rtcontrol.core.procs import pid_alive
from rtcontrol.lab.drills.channel import cross_process_interface
from rtcontrol.lab.drills.children import ChildProcess, DrillSetupError, wait_for
from rtcontrol.lab.drills.configs import DAEMON_FIFO_PRIORITY, SIM_FIFO_PRIORITY, experiment_copy, make_configs
from rtcontrol.lab.drills.definitions import TARGET_MS, Drill
from rtcontrol.lab.drills.kill_judge import LATE_LIMIT_MS, REACTION_SLACK_MS, check_run_folder, judge
from rtcontrol.lab.drills.report import json_value
from rtcontrol.lab.drills.wire import WireListener, analyse, settled_enabled, wire_summary
from rtcontrol.runs.setup import Setup
from rtcontrol.service import client

# A controller frame stamped this long after os.kill returned: the process lived on. Between time_ns() and
# os.kill the runner can be preempted while the daemon runs on (measured 0.6 ms), and a loaded host's
# loopback delivers (stamps) a frame late (measured 2.8 ms after os.kill returned); a live controller
# would go on sending every cycle for the whole listening window.
STAMP_SLACK_MS = 10.0
KILL_AT_RUN_S = 0.3  # kill this long into the move (its first waypoint ramps over MOVE_SLOWER s: every leg moving)
# The drill's move is the free-space one 3x slower (legs at ~2 mm/s until 3 s into it). The kill comes
# when the runner's status polls see KILL_AT_RUN_S: once, on an idle host, that was 0.84 s into the move
# (the listener's start-up between two polls), the end of the 1 s ramp, with the legs nearly still
# (0.02 mm/s: the drill's "not moving").
MOVE_SLOWER = 3.0
LISTEN_BEFORE_S = 0.25  # the listener opens this long before the kill
LISTEN_AFTER_S = 0.6  # and records this long after it (at least; until every drive reacted + margin)
WINDOW_NS = 2_000_000_000  # the frames analysed: from this long before the kill
PROCESS_RATE_HZ = 250.0  # default control rate of the two-process drill (the daemon must hold it beside hil-sim)
FREE_MOVE = "free-space-precision.yaml"
HOLD_VOLTS = 0.3  # the bare controller's armature voltage on every leg (the legs move at a few mm/s)
HOLD_LISTEN_S = 0.5  # with the bare controller: listen at least this long before the kill


def run_process_drill(drill: Drill, config_dir: Path, folder: Path, *, rate_hz: float = PROCESS_RATE_HZ,
                      interface: str = "auto", realtime: bool = False, startup_s: float = 120.0,
                      listen_after_s: float = LISTEN_AFTER_S, sdo_timeout_s: float = 2.0,
                      controller: str = "daemon", hold_volts: float = HOLD_VOLTS,
                      physics_rate_hz: float | None = None, late_limit_ms: float = LATE_LIMIT_MS,
                      progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The daemon-SIGKILL drill across processes; returns its report row (see rtcontrol.lab.drills.suite.run_drill).

    `controller`: "daemon" (`rtcontrol daemon` RUNNING the free-space move, killed) or "hold" (the bare
    controller of `hold_drives`: drives enabled at `hold_volts`, killed; for the emulated VM).
    `late_limit_ms`: fail when the simulator process ran later than this behind the wire (the
    emulated VM, whose vCPUs the loaded host preempts for 100+ ms, passes inf: lateness measured
    and added to the bound, the figure then says how much of it is the VM).
    """
    t0 = time.monotonic()
    folder.mkdir(parents=True, exist_ok=True)
    failures: list[str] = []
    row: dict[str, Any] = {"reset": "n/a (a restarted daemon comes up DISABLED; service tests)",
                           "controller": controller}
    say = progress or (lambda m: None)
    if controller not in ("daemon", "hold"):
        raise ValueError(f"controller must be daemon or hold, not {controller!r}")
    iface = cross_process_interface(interface)
    if iface is None:
        failures.append(f"no cross-process CAN channel ({interface}): neither vcan0..2, localcan nor "
                        "udp_multicast (msgpack)")
        return _finish(row, drill, failures, t0, setup_failed=True)
    cfg = make_configs(config_dir, folder, rate_hz, iface, realtime, physics_rate_hz=physics_rate_hz)
    if physics_rate_hz is not None:
        row["sim_physics_rate_hz"] = physics_rate_hz
    setup = Setup.load(cfg / "experiments" / FREE_MOVE, cfg)
    can_cfg = load_can_config(cfg / "devices.yaml")
    consumer_ms = can_cfg.drive_consumer_timeout_s * 1000.0
    bound_ms = getattr(getattr(drill, "bounds", None), "off_after_kill_ms", None) or TARGET_MS
    row.update(mode=f"wallclock, two processes over {iface}", rate_hz=1.0 / setup.law.dt, interface=iface,
               channels=[f"{b.channel}" + (f":{b.options['port']}" if "port" in b.options else "")
                         for b in can_cfg.buses])
    exp = folder / "free-space-sigkill.yaml"  # the move must still be running at the kill
    experiment_copy(cfg / "experiments" / FREE_MOVE, exp, 60.0, slower=MOVE_SLOWER)
    info_file = folder / "sim.json"
    for stale in (info_file, folder / "hold-ready.json", folder / "control.sock"):  # a reused folder
        stale.unlink(missing_ok=True)
    procs: list[ChildProcess] = []
    listeners: list[WireListener] = []  # closed at the end whatever happened
    sim = None
    service_pid = None
    kill_ns = None
    setup_failed = True
    try:
        sim = ChildProcess("hil-sim serve", [sys.executable, "-m", "hil_sim.cli", "serve", "--config", str(cfg),
                                      "--experiment", str(exp), "--info", str(info_file),
                                      "--max-seconds", str(startup_s * 3 + 120)], folder / "hil-sim.log",
                    fifo_priority=SIM_FIFO_PRIORITY)
        procs.append(sim)
        row["sim_sched_fifo"] = sim.fifo
        say("sigkill: starting hil-sim serve")
        wait_for("hil-sim serve's addresses", info_file.exists, startup_s, procs)
        time.sleep(0.2)  # written in one go; the serving loop is entered right after
        if controller == "daemon":
            daemon, service_pid = _daemon_at_the_kill_point(cfg, folder, info_file, exp, can_cfg, row, procs,
                                                            listeners, startup_s, say)
        else:
            daemon = _hold_at_the_kill_point(cfg, folder, info_file, can_cfg, row, procs, listeners, startup_s,
                                             hold_volts)
        listener = listeners[0]
        setup_failed = False
        kill_ns = time.time_ns()
        os.kill(daemon.pid, signal.SIGKILL)
        killed_ns = time.time_ns()
        row["kill_call_ms"] = (killed_ns - kill_ns) / 1e6
        say(f"sigkill: {daemon.name} killed")
        mpc = setup.platform.actuator.metres_per_count
        deadline = time.monotonic() + 10.0 * listen_after_s
        end = time.monotonic() + listen_after_s
        while time.monotonic() < deadline:
            w = analyse(listener.recent(kill_ns - WINDOW_NS), can_cfg, kill_ns, mpc)
            if time.monotonic() >= end and all(t is not None for t in w.kill_to_emcy_ms):
                break
            time.sleep(0.05)
        listener.stop()
        daemon.proc.wait(10)
        row["daemon_exit"] = "SIGKILL" if daemon.proc.returncode == -signal.SIGKILL else daemon.proc.returncode
        statuswords = [listener.sdo_statusword(leg, sdo_timeout_s) for leg in range(6)]
        wire = analyse(listener.recent(kill_ns - WINDOW_NS), can_cfg, kill_ns, mpc,
                       killed_ns + round(STAMP_SLACK_MS * 1e6))
        judge(row, wire, statuswords, failures, consumer_ms, bound_ms, can_cfg.drive_heartbeat_s * 1000.0,
               late_limit_ms)
        if controller == "daemon":
            # the service process notices that the real-time process is gone, finishes the run folder, exits
            gone = time.monotonic() + max(30.0, startup_s / 2)
            while service_pid and pid_alive(service_pid) and time.monotonic() < gone:
                time.sleep(0.1)
            row["service_exited"] = not (service_pid and pid_alive(service_pid))
            if not row["service_exited"]:
                failures.append("the service process did not exit after the daemon died")
            check_run_folder(row, folder / "runs", failures)
        else:
            row["telemetry"] = "n/a (bare controller: no telemetry)"
    except (DrillSetupError, client.Unreachable, OSError) as exc:
        failures.append(f"{'before' if setup_failed else 'after'} the kill: {exc}")
    finally:
        for lis in listeners:
            lis.close()
        for p in reversed(procs):  # the controller (SIGTERM if the drill never killed it), then the simulator
            if p is sim and service_pid and pid_alive(service_pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(service_pid, signal.SIGTERM)
            p.stop()
    row["bounds"] = {"off_after_kill_ms": bound_ms, "target_ms": TARGET_MS,
                     "last_heartbeat_to_off_ms": [consumer_ms, consumer_ms + REACTION_SLACK_MS]}
    return _finish(row, drill, failures, t0, setup_failed=setup_failed)


def _check_enabled(listener: WireListener, can_cfg: CanConfig) -> None:
    """Right before the kill, from the wire: every drive's last TPDO says Operation enabled."""
    now = time.time_ns()
    w = analyse(listener.recent(now - 2_000_000_000), can_cfg, now, 1.0)
    if any(s != State402.OPERATION_ENABLED.name for s in w.state_at_kill):
        raise DrillSetupError(f"the drives left Operation enabled before the kill: {w.state_at_kill}"
                              + (f" (EMCY {', '.join(w.emcy_before_kill)})" if w.emcy_before_kill else ""))


def _daemon_at_the_kill_point(cfg: Path, folder: Path, info_file: Path, exp: Path, can_cfg: CanConfig,
                              row: dict[str, Any], procs: list[ChildProcess], listeners: list[WireListener],
                              startup_s: float, say: Callable[[str], None]) -> tuple[ChildProcess, int | None]:
    """`rtcontrol daemon --sim-info` against the simulator: reset, arm, start the move; returns once it has run
    KILL_AT_RUN_S, with the listener open since LISTEN_BEFORE_S before."""
    sock = str(folder / "control.sock")
    daemon = ChildProcess("rtcontrol daemon", [sys.executable, "-m", "rtcontrol.cli", "daemon", "--config", str(cfg),
                                        "--sim-info", str(info_file), "--socket", sock, "--runs",
                                        str(folder / "runs")], folder / "daemon.log")
    procs.append(daemon)
    say("sigkill: starting the daemon")

    def status() -> dict:
        try:
            return client.request(sock, {"cmd": "status"}, timeout_s=10.0)
        except client.Unreachable:
            return {}

    wait_for("daemon ready", lambda: bool(os.path.exists(sock) and status().get("ready")), startup_s, procs, 0.2)
    st = status()
    service_pid = st.get("service_pid")
    row["daemon_pid"], row["service_pid"] = daemon.pid, service_pid

    def command(req: dict, want: str) -> None:
        r = client.request(sock, req, timeout_s=max(30.0, startup_s / 4))
        if not r.get("ok") or r.get("state") != want:
            raise DrillSetupError(f"{req['cmd']}: {r} (daemon log: {daemon.tail(1500)})")

    if st.get("state") in ("ESTOP", "FAULT"):
        command({"cmd": "reset"}, "DISABLED")
    command({"cmd": "arm"}, "HOLD")
    command({"cmd": "start", "experiment": str(exp.resolve())}, "RUNNING")

    def run_time() -> float:
        return status().get("experiment", {}).get("run_time_s") or 0.0

    wait_for("the move under way", lambda: run_time() >= KILL_AT_RUN_S - LISTEN_BEFORE_S - 0.05, startup_s, procs, 0.02)
    listeners.append(WireListener(can_cfg))
    wait_for("the move at the kill point", lambda: run_time() >= KILL_AT_RUN_S, startup_s, procs, 0.01)
    st = status()
    if st.get("state") != "RUNNING":
        raise DrillSetupError(f"not RUNNING at the kill point: {st.get('state')} {st.get('fault')}")
    _check_enabled(listeners[0], can_cfg)
    row["state_at_kill"] = st["state"]
    row["run_time_at_kill_s"] = st["experiment"]["run_time_s"]
    row["cycle_at_kill"] = st["cycle"]
    row["missed_deadlines"] = st["timing"]["missed_total"]
    return daemon, service_pid


def _hold_at_the_kill_point(cfg: Path, folder: Path, info_file: Path, can_cfg: CanConfig, row: dict[str, Any],
                            procs: list[ChildProcess], listeners: list[WireListener], startup_s: float,
                            volts: float) -> ChildProcess:
    ready = folder / "hold-ready.json"
    cmd = [sys.executable, "-m", "rtcontrol.lab.drills.hold", "hold", "--config", str(cfg), "--sim-info",
           str(info_file), "--rate-hz", str(row["rate_hz"]), "--volts", str(volts), "--ready", str(ready),
           "--startup-s", str(startup_s)]
    # a controller's RT loop, below the drives
    hold = ChildProcess("bare controller", cmd, folder / "hold.log", fifo_priority=DAEMON_FIFO_PRIORITY)
    procs.append(hold)
    row["controller_sched_fifo"] = hold.fifo
    wait_for("the drives enabled by the bare controller", ready.exists, startup_s, procs, 0.1)
    # A slow VM stalls the controller process past the consumer timeout now and then: the drives fault
    # and the bare controller re-enables them. Kill at an instant the wire shows them settled enabled,
    # heard by a listener that has kept up with the wire (in a slow VM a starved thread lags behind it:
    # each try opens a fresh one, so no backlog builds up before the kill).
    deadline = time.monotonic() + startup_s
    while True:
        if not hold.alive():
            raise DrillSetupError(f"the bare controller exited ({hold.proc.returncode}): {hold.tail()}")
        listener = WireListener(can_cfg)
        listeners.append(listener)
        time.sleep(HOLD_LISTEN_S)
        catch_up = time.monotonic() + 2.0
        while not listener.caught_up() and time.monotonic() < catch_up:
            time.sleep(0.01)
        now = time.time_ns()
        if listener.caught_up() and settled_enabled(listener.recent(now - 300_000_000), can_cfg, now):
            break
        problem = wire_summary(listener)
        listeners.remove(listener)
        listener.close()
        if time.monotonic() > deadline:
            raise DrillSetupError(f"the drives never settled in Operation enabled; {problem}; "
                                  + "; ".join(f"{p.name} {'alive' if p.alive() else 'exited'}: {p.tail(600)}"
                                              for p in procs))
        time.sleep(0.5)
    row["state_at_kill"] = f"drives enabled, {volts:g} V on every leg"
    row["daemon_pid"] = hold.pid
    return hold


def _finish(row: dict[str, Any], drill: Drill, failures: list[str], t0: float, *, setup_failed: bool) -> dict:
    row.setdefault("telemetry", "n/a")
    row.setdefault("final_state", "?")
    row.setdefault("fault_kind", "?")
    row.update(name=drill.name, what=drill.what, category=drill.category, expected=drill.expected_text,
               wall_s=round(time.monotonic() - t0, 2), failures=failures, setup_failed=setup_failed,
               passed=not failures)
    return {k: _json_list(json_value(v)) for k, v in row.items()}


def _json_list(v: object) -> object:
    if isinstance(v, list):
        return [round(x, 3) if isinstance(x, float) else x for x in v]
    return v
