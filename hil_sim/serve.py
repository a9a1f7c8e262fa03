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

`--stats FILE` writes where each SYNC's round trip went in this process, as JSON, on exit:
answer_us (from reading the SYNC to every drive's TPDO queued: decode, state machine, encode),
release_late_us (a TPDO's send after its modelled end on the wire: this process's wake-up),
plant_us (the plant's period and the F/T sample of it, after the TPDOs), and the modelled
SYNC -> last TPDO wire time per bus.
"""

from __future__ import annotations

import json
import select
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.wiring import DeviceConfig
from hil_sim.frame_time import frame_bits
from hil_sim.simulator import Simulator
from hil_sim.wire import TimedBus, next_release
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


class SimulatorProcess:
    def __init__(self, config_dir: Path, experiment: Path | None, lockstep: bool, wire_time: bool = True,
                 exact_stuffing: bool = False) -> None:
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

        def wrap(bus: Any, cfg: Any) -> TimedBus:  # noqa: ANN401 - a python-can bus
            return TimedBus(bus, cfg.bitrate, exact_stuffing=exact_stuffing)

        self.sim = Simulator(config_dir / "platform.yaml", self.devices, env, self.period_s, clock=self.clock,
                             can_interface=interface, environment_file=env_file,
                             haptic="haptic" in env, wrap_bus=wrap if self.wire_time else None)
        self.wires = [b for b in self.sim.drives.buses if isinstance(b, TimedBus)]
        self.stats_answer_ns: list[int] = []
        self.stats_plant_ns: list[int] = []
        self.lockstep = lockstep
        self.busy_poll = False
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
                w.record_lateness = True
            sim.drives.defer_advance = lambda: any(w.pending for w in wires)  # the TPDOs first, then the plant
        drives = sim.drives
        answer, plant = self.stats_answer_ns, self.stats_plant_ns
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
            syncs, steps = drives._answered, drives.steps
            t0 = clock()
            sim.service()
            t1 = clock()
            if drives._answered != syncs:
                answer.append(t1 - t0)
            elif drives.steps != steps:
                plant.append(t1 - t0)
            for w in wires:
                w.release()

    def stats(self) -> dict:
        """Where the SYNC round trips went in this process (see the module doc)."""

        def pct(values: list[float]) -> dict:
            if not values:
                return {"n": 0}
            a = np.asarray(values)
            return {"n": len(values), "p50": round(float(np.percentile(a, 50)), 1),
                    "p99": round(float(np.percentile(a, 99)), 1), "max": round(float(a.max()), 1)}

        late = [t * 1e6 for w in self.wires for t in w.late_s]
        can_cfg = self.devices.can
        wire = {}
        for b in can_cfg.buses:
            n = sum(1 for d in can_cfg.drives if d.bus == b.name)
            wire[b.name] = round((frame_bits(0) + n * frame_bits(8)) / b.bitrate * 1e6, 1)
        return {
            "wire_time": self.wire_time,
            "answer_us": pct([t / 1000 for t in self.stats_answer_ns]),
            "release_late_us": pct(late),
            "plant_us": pct([t / 1000 for t in self.stats_plant_ns]),
            "plant_compiled": bool(getattr(self.sim.plant, "compiled", False)),
            "modelled_sync_to_last_tpdo_us": wire,
        }


def main(args: Any) -> int:
    proc = SimulatorProcess(Path(args.config), Path(args.experiment) if args.experiment else None, args.lockstep,
                            wire_time=not getattr(args, "no_wire_time", False),
                            exact_stuffing=bool(getattr(args, "exact_stuffing", False)))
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
    print("hil-sim: serving (SIGTERM to stop)", file=sys.stderr, flush=True)
    try:
        proc.serve(args.max_seconds)
    finally:
        proc.sim.close()
        if getattr(args, "stats", None):
            Path(args.stats).write_text(json.dumps(proc.stats(), sort_keys=True))
    return 0
