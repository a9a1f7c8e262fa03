"""`hil-sim serve`: the whole simulator as its own process, on the real cross-process wires.

Plant + emulated drives on the configured CAN channels (SocketCAN `vcan0..2` in HIL), the Net F/T
emulator on loopback UDP/HTTP, the e-stop board and haptic bridge on ptys. It writes the addresses
the controller needs (F/T port, pty paths, CAN channels) as JSON to `--info` (and prints them), so
`rtcontrol run --sim-info FILE` or the daemon's config can point at it.

Lockstep (`--lockstep`): simulated time advances exactly one period per SYNC; on each SYNC the
plant steps, the F/T sample of that step is published, then the drives answer (the controller
waits for both, so a two-process run equals the in-process one). Wall-clock: the same, on the
monotonic clock, with SYNCs arriving at the controller's rate.
"""

from __future__ import annotations

import json
import select
import signal
import sys
import time
from pathlib import Path
from typing import Any

from drivers.wiring import DeviceConfig
from hil_sim.simulator import Simulator
from rtcontrol.core.clock import MonotonicClock, SteppedClock
from rtcontrol.core.config import load_yaml


class SimulatorProcess:
    def __init__(self, config_dir: Path, experiment: Path | None, lockstep: bool) -> None:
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
        self.sim = Simulator(config_dir / "platform.yaml", self.devices, env, self.period_s, clock=self.clock,
                             can_interface=interface, environment_file=env_file,
                             haptic="haptic" in env)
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
        while self.running and (t_end is None or time.monotonic() < t_end):
            if spin:
                pass  # the drives are always awake: no wake-up latency between a SYNC and its TPDOs
            elif fds:  # wall clock: no later than the drives' next timer (heartbeat, 0x1016 consumer)
                select.select(fds, [], [], 0.005 if self.lockstep else sim.drives.idle_s(0.005))
            else:
                time.sleep(0.0005)
            sim.service()


def main(args: Any) -> int:
    proc = SimulatorProcess(Path(args.config), Path(args.experiment) if args.experiment else None, args.lockstep)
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
    return 0
