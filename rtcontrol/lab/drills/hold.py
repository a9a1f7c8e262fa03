"""A bare controller process for the two-process SIGKILL drill, where the daemon's loop cannot run.

    python -m rtcontrol.lab.drills.hold hold --config CFG --sim-info sim.json --rate-hz HZ --volts V --ready F

The controller's CAN side alone: the same drivers, the e-stop chain reset, the six drives enabled,
then SYNC + RPDO (constant volts) + heartbeat at a low rate until killed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from drivers.canopen402.driver import LegDrives
from drivers.estop import EStopBoard
from drivers.wiring import DeviceConfig
from rtcontrol.core.clock import MonotonicClock
from rtcontrol.model.platform import Platform
from rtcontrol.runtime.timer import PeriodicTimer

CANOPEN_SDO_TIMEOUT_S = 0.3  # canopen's own default answer timeout


def hold_drives(config: Path, sim_info: dict[str, object], rate_hz: float, volts: float, ready: Path,
                startup_s: float) -> int:
    """The controller's CAN side alone: reset the e-stop chain, enable the six drives, then cycle SYNC +
    RPDO (`volts` on every leg) + heartbeat on wall-clock deadlines until killed. Writes `ready` (JSON)
    once every drive has reported Operation enabled for 0.2 s.

    For the drill where `rtcontrol daemon` cannot run its law (which needs >= 200 Hz with the shipped
    gains): a software-emulated VM runs Python ~15x slower. What the drill measures, the drives' own
    reaction to the controller's death, does not depend on which process dies.
    """
    devices = DeviceConfig.from_yaml(config / "devices.yaml").with_addresses(sim_info)
    platform = Platform.from_yaml(config / "platform.yaml")
    period_ns = round(1e9 / rate_hz)
    clock = MonotonicClock()
    drives = LegDrives.from_config(devices.can, platform, 1.0 / rate_hz, clock_ns=clock.ns)
    # SDO answers cross the process boundary; in a slow VM canopen's 0.3 s default is too short
    drives.start(enable=False, timeout_s=startup_s,
                 sdo_timeout_s=max(CANOPEN_SDO_TIMEOUT_S, min(10.0, startup_s / 10)))
    estop = EStopBoard(devices.estop) if devices.estop is not None else None
    zeros, command = [0.0] * 6, [volts] * 6
    enabled_since = None
    written = False
    last_reset = 0
    timer = PeriodicTimer(period_ns, clock)  # late: whole periods skipped, never a burst to catch up
    t_end = clock.ns() + round(startup_s * 1e9)
    cycle = 0
    while True:
        timer.wait()
        cycle += 1
        drives.send_sync()
        drives.wait_for_feedback(0.5 * period_ns / 1e9)  # in select(), not spinning: the VM has two CPUs
        fb = drives.collect(None)
        now = clock.ns()
        power = True
        if estop is not None:
            estop.poll(now)
            if estop.pressed and estop.healthy and not estop.button_pressed:
                estop.reset(now)
            power = estop.amplifier_power
        if power and not fb.all_enabled:
            if fb.any_fault and now - last_reset > 500_000_000:  # e.g. a VM stall > the consumer timeout
                drives.fault_reset()
                last_reset = now
            else:
                drives.enable()
        drives.write(command if fb.all_enabled else zeros)
        for e in drives.drain_events():
            print(f"hold: cycle {cycle}: {e}", file=sys.stderr, flush=True)
        if fb.all_enabled:
            enabled_since = now if enabled_since is None else enabled_since
            if not written and now - enabled_since > 200_000_000:
                ready.write_text(json.dumps({"cycle": cycle, "pid": os.getpid()}))
                written = True
        else:
            enabled_since = None
        if not written and now > t_end:
            print(f"hold: drives not enabled after {startup_s:g} s (states {fb.state})", file=sys.stderr)
            return 1
        timer.finish()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtcontrol.lab.drills.hold",
                                description="helpers of the two-process SIGKILL drill")
    sub = p.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("hold", help="a bare controller: enable the drives and cycle until killed")
    h.add_argument("--config", required=True, help="config folder (devices, platform)")
    h.add_argument("--sim-info", required=True, help="hil-sim serve --info JSON")
    h.add_argument("--rate-hz", type=float, required=True)
    h.add_argument("--volts", type=float, default=0.0, help="armature voltage on every leg once enabled")
    h.add_argument("--ready", required=True, help="written once the drives are enabled")
    h.add_argument("--startup-s", type=float, default=120.0)
    args = p.parse_args(argv)
    return hold_drives(Path(args.config), json.loads(Path(args.sim_info).read_text()), args.rate_hz, args.volts,
                       Path(args.ready), args.startup_s)


if __name__ == "__main__":
    sys.exit(main())
