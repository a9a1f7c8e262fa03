"""A bare controller process for the two-process SIGKILL drill, where the daemon's law cannot run.

    python -m rtcontrol.lab.drills.hold hold --config CFG --sim-info sim.json --rate-hz HZ --volts V --ready F

The ordinary ControlLoop and supervisor with the drivers at sim.json's addresses, running HoldLaw
(constant volts on every leg) instead of the control law: the e-stop chain reset, the drives armed
and held, SYNC + RPDO + heartbeat on the loop's wall-clock deadlines until killed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from drivers.netft.driver import FtSample
from drivers.wiring import DeviceConfig
from rtcontrol.control.shaping import RateLimiter
from rtcontrol.control.supervisor import Limits, State, Supervisor
from rtcontrol.core.clock import MonotonicClock
from rtcontrol.core.config import load_yaml
from rtcontrol.lab.drills.hold_law import HoldLaw
from rtcontrol.model.platform import Platform
from rtcontrol.runs.devices import open_devices
from rtcontrol.runtime.loop import ControlLoop

CANOPEN_SDO_TIMEOUT_S = 0.3  # canopen's own default answer timeout
READY_AFTER_NS = 200_000_000  # `ready` once the drives have been held enabled this long
FAULT_RESET_EVERY_NS = 500_000_000  # after a drive fault (e.g. a VM stall > the consumer timeout), reset this often
RUN_CYCLES = 1 << 62  # run_wallclock's cycle budget: until killed


class _NoForceSensor:
    """The bare controller reads no F/T sensor (the move it holds ignores force): a sample of 0 N, never stale."""

    def __init__(self) -> None:
        self.sample = FtSample()
        self.fault = self.sample.fault

    def read(self, orientation: Sequence[float] | None = None) -> FtSample:
        return self.sample

    def wait(self, timeout_s: float) -> bool:
        return True

    def reset_fault(self) -> bool:
        return True

    biasing = False  # never taking bias samples

    def close(self) -> None:
        pass


def hold_drives(config: Path, sim_info: dict[str, object], rate_hz: float, volts: float, ready: Path,
                startup_s: float) -> int:
    """Reset the e-stop chain, arm, hold `volts` on every leg until killed; writes `ready` (JSON) once
    every drive has been Operation enabled (the supervisor in HOLD) for 0.2 s. After a fault (a drive
    faulted by a stall longer than its consumer timeout, a missed-deadline burst) it resets and arms again.
    Returns 1 if the drives were never held within `startup_s`.

    For the drill where `rtcontrol daemon` cannot run its law (which needs >= 200 Hz with the shipped
    gains): a software-emulated VM runs Python ~15x slower. What the drill measures, the drives' own
    reaction to the controller's death, does not depend on which process dies.
    """
    devices = DeviceConfig.from_yaml(config / "devices.yaml").with_addresses(sim_info)
    platform = Platform.from_yaml(config / "platform.yaml")
    ctl = load_yaml(config / "controller.yaml")
    dt = 1.0 / rate_hz
    clock = MonotonicClock()
    # SDO answers cross the process boundary; in a slow VM canopen's 0.3 s default is too short
    opened = open_devices(platform, devices, clock.ns, period_s=dt, ft=False, start_timeout_s=startup_s,
                          sdo_timeout_s=max(CANOPEN_SDO_TIMEOUT_S, min(10.0, startup_s / 10)))
    estop = opened.estop
    sup = Supervisor(Limits.from_sections(platform.legs, ctl.section("limits")))
    loop = ControlLoop(HoldLaw(platform, dt, volts), sup, opened.loop_devices(ft=_NoForceSensor()),
                       RateLimiter.from_section(ctl.section("shaping"), dt), lockstep=False, clock=clock)
    loop.wall_clock = clock
    loop.on_event = lambda text: print(f"hold: cycle {loop.cycle}: {text}", file=sys.stderr, flush=True)
    t_end = clock.ns() + round(startup_s * 1e9)
    held_since: int | None = None
    written = False
    last_reset = 0
    gave_up = False

    def after_cycle() -> bool:
        nonlocal held_since, written, last_reset, gave_up
        now = clock.ns()
        state = sup.state
        if state is State.ESTOP and estop is not None and estop.healthy and not estop.button_pressed:
            loop.command("reset")  # the start-up latch (no board heartbeat yet) or a dead link that is back
        elif state is State.FAULT and now - last_reset > FAULT_RESET_EVERY_NS:
            loop.command("reset")  # fault reset of the drives, then armed again below
            last_reset = now
        elif state is State.DISABLED:
            loop.command("arm")
        if state is State.HOLD:
            held_since = now if held_since is None else held_since
            if not written and now - held_since > READY_AFTER_NS:
                ready.write_text(json.dumps({"cycle": loop.cycle, "pid": os.getpid()}))
                written = True
        else:
            held_since = None
        if not written and now > t_end:
            print(f"hold: drives not enabled after {startup_s:g} s (state {state.name}, "
                  f"{sup.active.describe() if sup.active else 'no fault'})", file=sys.stderr)
            gave_up = True
        return gave_up

    try:
        loop.run_wallclock(RUN_CYCLES, until=after_cycle)
    finally:
        opened.close()
    return 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtcontrol.lab.drills.hold",
                                description="helpers of the two-process SIGKILL drill")
    sub = p.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("hold", help="a bare controller: enable the drives and cycle until killed")
    h.add_argument("--config", required=True, help="config folder (devices, platform, controller)")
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
