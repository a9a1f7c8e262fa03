"""`hil-sim serve`: the whole simulator as its own process, on the real cross-process wires.

Plant + emulated drives on the configured CAN channels (SocketCAN `vcan0..2` in HIL), the Net F/T
emulator on loopback UDP/HTTP, the e-stop board and haptic bridge on ptys. It writes the addresses
the controller needs (F/T port, pty paths, CAN channels) as JSON to `--info` (and prints them), so
`rtcontrol run --sim-info FILE` or the daemon's config can point at it.

Lockstep (`--lockstep`): simulated time advances exactly one period per SYNC; on each SYNC the
plant steps, the F/T sample of that step is published, then the drives answer (the controller
waits for both, so a two-process run equals the in-process one). Wall-clock: the same, on the
monotonic clock, with SYNCs arriving at the controller's rate; the buses are serial wires at
their configured bitrate (hil_sim.wire: each TPDO is released when it would have finished on the
real bus, and the plant steps once the cycle's TPDOs are out), unless `--no-wire-time`.

Wall clock, the cyclic frames go raw (hil_sim.wire.FrameBus/TimedBus, DriveEmulator.use_frames), the
held TPDOs are released first (_serve_wire), and the process stands in for the drives' hardware
(hil_sim.rt_host: cpu_dma_latency, `--fifo`, `--cpus`; the collector frozen after start-up, the
compiled plant loaded before the first SYNC).

`--stats FILE` writes where each SYNC's round trip went in this process, as JSON, on exit:
answer_us (each SYNC's handling, from its dispatch to its drives' TPDOs queued: the F/T record of
the cycle's first SYNC, the state machines, encode), sync_read_late_us (a SYNC's read after its send
stamp: this process's wake-up and whatever it was doing), release_late_us (a TPDO's send, the
syscall included, after its modelled end on the wire), plant_us (the plant's period and the F/T
sample of it, after the TPDOs), host (what rt_host applied) and the modelled SYNC -> last TPDO wire
time per bus. Recorded only with --stats (the lists grow with the run).
"""

from __future__ import annotations

import copy
import gc
import json
import os
import select
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.wiring import DeviceConfig
from hil_sim.frame_time import frame_bits
from hil_sim.rt_host import SimulatorHost
from hil_sim.simulator import Simulator
from hil_sim.wire import FrameBus, TimedBus, next_release
from rtcontrol.core.clock import MonotonicClock, SteppedClock
from rtcontrol.core.config import load_yaml

PR_SET_TIMERSLACK = 29
RELEASE_SPIN_S = 60e-6  # wake this long before a TPDO's modelled end and wait it out (the release on time)


def _tight_timers() -> None:
    """Sleep no longer than asked (Linux's 50 us default timer slack would delay every TPDO release)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the default slack
        pass


def _warm_up(plant: Any, period_s: float) -> None:  # noqa: ANN401 - a hil_sim.plant.StewartPlant
    """Load the compiled plant (numba's cache) now, on a copy: the first SYNCs must not wait ~0.5 s for it."""
    if getattr(plant, "compiled", False):
        copy.deepcopy(plant).advance(period_s)


class SimulatorProcess:
    def __init__(self, config_dir: Path, experiment: Path | None, lockstep: bool, wire_time: bool = True,
                 exact_stuffing: bool = False, stats: bool = False) -> None:
        self.devices = DeviceConfig.from_yaml(config_dir / "devices.yaml")
        ctl = load_yaml(config_dir / "controller.yaml")
        self.period_s = 1.0 / ctl.number("rate_hz", gt=0)
        env: dict[str, Any] = {}
        env_file = "<none>"
        if experiment is not None:
            exp = load_yaml(experiment)
            env = dict(exp.raw("environment", {}) or {})
            env_file = exp.file
        self.clock = SteppedClock() if lockstep else MonotonicClock()
        interface = self.devices.can.buses[0].interface
        self.wire_time = wire_time and not lockstep  # lockstep: simulated time, no wall-clock wire

        def wrap(bus: Any, cfg: Any) -> FrameBus:  # noqa: ANN401 - a python-can bus
            if self.wire_time:
                return TimedBus(bus, cfg.bitrate, exact_stuffing=exact_stuffing)
            return FrameBus(bus)

        # wall clock: the cyclic frames raw (hil_sim.wire); lockstep keeps the Message path it always had
        self.sim = Simulator(config_dir / "platform.yaml", self.devices, env, self.period_s, clock=self.clock,
                             can_interface=interface, environment_file=env_file,
                             haptic="haptic" in env, wrap_bus=None if lockstep else wrap)
        if not lockstep:
            self.sim.drives.use_frames()
            _warm_up(self.sim.plant, self.period_s)
        self.wires = [b for b in self.sim.drives.buses if isinstance(b, TimedBus)]
        self.record_stats = stats  # --stats: keep every SYNC's figures (unbounded lists: not for a daemon's life)
        self.stats_answer_ns: list[int] = []
        self.stats_plant_ns: list[int] = []
        self.lockstep = lockstep
        self.busy_poll = False
        self.host_applied: list[str] = []  # hil_sim.rt_host: what main() set for wall clock
        self.running = True

    def addresses(self) -> dict:
        return self.sim.addresses()

    def serve(self, max_s: float | None = None) -> None:
        """Handle frames until SIGTERM/SIGINT (or max_s of wall time)."""
        sim = self.sim
        fds = [b.fileno() for b in sim.drives.buses if hasattr(b, "fileno")]
        t_end = None if max_s is None else time.monotonic() + max_s
        period_ns = round(self.period_s * 1e9)
        def on_step() -> None:
            if self.lockstep:
                self.clock.advance(period_ns)  # simulated time: one period per SYNC
            sim.publish_step()

        sim.drives.on_step = on_step
        if not self.lockstep:
            sim.serve_wall_clock()  # TPDOs at once, the plant steps after; boards on their own threads
        spin = self.busy_poll
        wires = self.wires
        if wires:
            _tight_timers()
            for w in wires:
                w.record_lateness = self.record_stats
            sim.drives.defer_advance = lambda: any(w.pending for w in wires)  # the TPDOs first, then the plant
        drives = sim.drives
        if not self.lockstep:  # what start-up left is permanent: a collection never walks it mid-cycle
            gc.collect()
            gc.freeze()
        if self.record_stats:
            drives.answer_log = self.stats_answer_ns
        plant = self.stats_plant_ns
        if wires and not spin:
            self._serve_wire(fds, t_end)
            return
        clock = time.monotonic_ns
        while self.running and (t_end is None or time.monotonic() < t_end):
            timeout = 0.005 if self.lockstep else drives.idle_s(0.005)
            due = next_release(wires) if wires else None
            if due is not None:  # wake a little early: a timed wake-up comes late by the host's latency
                timeout = min(timeout, max(0.0, due - time.monotonic() - RELEASE_SPIN_S))
            if spin:
                pass  # the drives are always awake: no wake-up latency between a SYNC and its TPDOs
            elif fds:  # wall clock: no later than the drives' next timer (heartbeat, 0x1016 consumer)
                select.select(fds, [], [], timeout)
            else:
                time.sleep(min(timeout, 0.0005))
            if due is not None and not select.select(fds, [], [], 0)[0]:
                while time.monotonic() < due:  # nothing to read: wait out the frame's last bits
                    pass
            for w in wires:
                w.release()
            steps = drives.steps
            t0 = clock()
            sim.service()
            if self.record_stats and drives.steps != steps:
                plant.append(clock() - t0)
            for w in wires:
                w.release()

    def _serve_wire(self, fds: list[int], t_end: float | None) -> None:
        """Wall clock on timed wires: every held TPDO released at its modelled end, the rest around it.

        Releases come first. Within RELEASE_SPIN_S of one the loop stays awake (a timed wake-up comes late
        by the host's latency) and only reads frames meanwhile (a SYNC's answer queues behind on the wire;
        an RPDO is latched): the drives' timers, the plant step and the boards wait until no release is
        near. Otherwise it sleeps in select() until a frame, a release's spin or a drive's timer.
        """
        sim, drives, wires = self.sim, self.sim.drives, self.wires
        bus_of = {fd: b for b, fd in enumerate(fds)}
        plant = self.stats_plant_ns
        mono, clock, sel = time.monotonic, time.monotonic_ns, select.select
        stats = self.record_stats
        while self.running and (t_end is None or mono() < t_end):
            now = mono()
            due = None
            for w in wires:
                if w.pending:
                    end = w.pending[0][0]
                    if end <= now:
                        w.release(now)
                        end = w.next_release()
                    if end is not None and (due is None or end < due):
                        due = end
            if due is not None and due - now < RELEASE_SPIN_S:
                ready = sel(fds, (), (), 0)[0]
                if ready:
                    drives.poll_frames([bus_of[fd] for fd in ready])
                continue
            idle = drives.idle_s(0.005)
            if drives.advance_due():
                idle = 0.0  # the TPDOs are out: the plant runs on to the next SYNC
            timeout = idle if due is None else min(idle, due - now - RELEASE_SPIN_S)
            ready = sel(fds, (), (), timeout)[0] if timeout > 0 else ()
            if not ready and mono() < now + idle:
                continue  # woken for a release: nothing else to do
            steps = drives.steps
            t0 = clock()
            sim.service()
            if stats and drives.steps != steps:
                plant.append(clock() - t0)

    def stats(self) -> dict:
        """Where the SYNC round trips went in this process (see the module doc)."""

        def pct(values: list[float]) -> dict:
            if not values:
                return {"n": 0}
            a = np.asarray(values)
            return {"n": len(values), "p50": round(float(np.percentile(a, 50)), 1),
                    "p99": round(float(np.percentile(a, 99)), 1), "max": round(float(a.max()), 1)}

        late = [t * 1e6 for w in self.wires for t in w.late_s]
        sync_read = [t * 1e6 for w in self.wires for t in w.sync_read_s]
        can_cfg = self.devices.can
        wire = {}
        for b in can_cfg.buses:
            n = sum(1 for d in can_cfg.drives if d.bus == b.name)
            wire[b.name] = round((frame_bits(0) + n * frame_bits(8)) / b.bitrate * 1e6, 1)
        return {
            "wire_time": self.wire_time,
            "answer_us": pct([t / 1000 for t in self.stats_answer_ns]),
            "release_late_us": pct(late),
            "sync_read_late_us": pct(sync_read),
            "plant_us": pct([t / 1000 for t in self.stats_plant_ns]),
            "plant_compiled": bool(getattr(self.sim.plant, "compiled", False)),
            "host": self.host_applied,
            "modelled_sync_to_last_tpdo_us": wire,
        }


PARENT_CHECK_S = 0.5


def watch_parent(parent_pid: int, interval_s: float = PARENT_CHECK_S) -> threading.Thread:
    """SIGTERM to this process once `parent_pid` is no longer its parent (killed, even by SIGKILL).

    The simulator is started in a session of its own (a Ctrl-C at the terminal is the parent's to
    handle), so nothing else stops it when its parent dies; left running at SCHED_FIFO it would hold
    a CPU. A thread that wakes twice a second, not a check in the cycle; PR_SET_PDEATHSIG is not
    used because it fires when the *thread* that started the child exits.
    """

    def run() -> None:
        while os.getppid() == parent_pid:
            time.sleep(interval_s)
        os.kill(os.getpid(), signal.SIGTERM)

    t = threading.Thread(target=run, name="parent-watch", daemon=True)
    t.start()
    return t


def main(args: Any) -> int:
    proc = SimulatorProcess(Path(args.config), Path(args.experiment) if args.experiment else None, args.lockstep,
                            wire_time=not getattr(args, "no_wire_time", False),
                            exact_stuffing=bool(getattr(args, "exact_stuffing", False)),
                            stats=bool(getattr(args, "stats", None)))
    proc.busy_poll = bool(getattr(args, "busy_poll", False))

    def stop(signum: int, frame: object) -> None:
        proc.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    info = proc.addresses()
    text = json.dumps(info, indent=2)
    if args.info:
        Path(args.info).write_text(text)
    print(text, flush=True)
    host = SimulatorHost()
    if not args.lockstep:  # the drives' stand-in: answer SYNCs as hardware would, whatever else the host runs
        host.apply(fifo_priority=getattr(args, "fifo", 0) or 0, cpus=getattr(args, "cpus", None))
        for warn in host.warnings:
            print(f"hil-sim: {warn}", file=sys.stderr, flush=True)
    proc.host_applied = host.applied
    if getattr(args, "parent_pid", None):  # after apply: the watcher shares the process's policy (no GIL inversion)
        watch_parent(args.parent_pid)
    print("hil-sim: serving (SIGTERM to stop)", file=sys.stderr, flush=True)
    try:
        proc.serve(args.max_seconds)
    finally:
        host.release()
        proc.sim.close()
        if getattr(args, "stats", None):
            Path(args.stats).write_text(json.dumps(proc.stats(), sort_keys=True))
    return 0
