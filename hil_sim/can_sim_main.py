"""The emulated leg drives as a process of their own: `python -m hil_sim.can_sim_main [--lockstep]`.

Opens the `can:` buses of config/devices.yaml (socketcan vcan0..2 by default), serves the six
DriveEmulators on a FirstOrderLegs plant until SIGTERM/SIGINT (or --max-seconds), and prints one
`ready {...}` line once the buses are open and one `stats {...}` JSON line on exit, so a test in
another process can synchronise on it and check the drives' counters.

--lockstep: the drives' clock is the SYNC count (steps x period) instead of the wall clock, so their
heartbeat producer (0x1017) and controller-heartbeat consumer (0x1016) keep time with the
controller's cycles however slowly both processes run (a software-emulated VM runs ~15x slower).
Without it the drives keep wall-clock time, like real hardware.
"""

from __future__ import annotations

import argparse
import json
import select
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from drivers.canopen402.bus import CanBusOpenError
from drivers.canopen402.config import load_can_config
from hil_sim.drive_emulator import DriveEmulator, FirstOrderLegs
from rtcontrol.core.errors import ConfigError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import Platform

CONFIG = CONFIG_DIR  # the checkout's config/, or the packaged defaults when installed


class SyncCountClock:
    """Seconds of emulated time = plant steps (one per SYNC cycle) x period; 0 before the emulator exists."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.emulator = None

    def __call__(self) -> float:
        emu = self.emulator
        return 0.0 if emu is None else emu.steps * self.period_s


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hil_sim.can_sim_main", description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=CONFIG / "devices.yaml", help="devices.yaml with the can: section")
    p.add_argument("--platform", type=Path, default=CONFIG / "platform.yaml", help="platform.yaml")
    p.add_argument("--period", type=float, default=0.001, help="control period in s the plant advances per SYNC")
    p.add_argument("--lockstep", action="store_true", help="drive clocks count SYNCs instead of wall-clock time")
    p.add_argument("--interface", help="python-can interface overriding the config's (e.g. udp_multicast)")
    p.add_argument("--channel-prefix", help="with --interface: channels <prefix>0, <prefix>1, ...")
    p.add_argument("--max-seconds", type=float, default=3600.0, help="exit after this long (an orphan guard)")
    return p.parse_args(argv)


def _stats(emu) -> dict:  # noqa: ANN001 - hil_sim.drive_emulator.DriveEmulator
    return {
        "steps": emu.steps,
        "unknown_frames": emu.unknown_frames,
        "drives": [
            {
                "leg": d.leg,
                "node": d.node_id,
                "nmt_state": d.nmt_state,
                "state": d.state.name,
                "syncs": d.counters.syncs,
                "tpdos_sent": d.counters.tpdos_sent,
                "rpdos": d.counters.rpdos,
                "sdo_requests": d.counters.sdo_requests,
                "command_mV": d.command_mV,
            }
            for d in emu.drives
        ],
    }


def serve(emu, stop: threading.Event, deadline: float, idle_s: float) -> None:  # noqa: ANN001
    """Handle frames as they arrive: block in select() on the bus sockets, then poll() everything."""
    fds = []
    for bus in emu.buses:
        try:
            fds.append(bus.fileno())
        except (AttributeError, NotImplementedError, OSError):
            fds = []
            break
    while not stop.is_set() and time.monotonic() < deadline:
        if fds:
            select.select(fds, [], [], idle_s)
        elif emu.poll() == 0:
            time.sleep(idle_s)
            continue
        emu.poll()


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse(argv)
    try:
        cfg = load_can_config(args.config)
        if args.interface:
            cfg = cfg.with_interface(args.interface, args.channel_prefix)
        platform = Platform.from_yaml(args.platform)
        clock = SyncCountClock(args.period) if args.lockstep else time.monotonic
        emu = DriveEmulator.from_config(cfg, FirstOrderLegs.from_platform(platform), platform, args.period, clock=clock)
    except (ConfigError, CanBusOpenError, OSError) as exc:
        print(f"can_sim_main: cannot start: {exc}", file=sys.stderr, flush=True)
        return 2
    if isinstance(clock, SyncCountClock):
        clock.emulator = emu
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    channels = [f"{b.interface}:{b.channel}" for b in cfg.buses]
    print("ready " + json.dumps({"channels": channels, "lockstep": args.lockstep}), flush=True)
    try:
        # Lockstep wakes on frames only; free-running also needs the heartbeat producer's ticks.
        serve(emu, stop, time.monotonic() + args.max_seconds, 0.05 if args.lockstep else 0.001)
    finally:
        print("stats " + json.dumps(_stats(emu)), flush=True)
        emu.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
