"""`rtcontrol check-config`: load and validate everything the daemon reads, report every problem."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from drivers.canopen402.busload import CycleBudget, sync_to_last_tpdo_s
from drivers.wiring import DeviceConfig
from rtcontrol.core.config import load_yaml
from rtcontrol.core.errors import RtControlError
from rtcontrol.lab.tuning.config import TuningConfig
from rtcontrol.model.platform import Platform
from rtcontrol.runs import validate
from rtcontrol.runs.setup import Setup, check_simulation
from rtcontrol.service.service_checks import extra_checks


def cycle_line(b: CycleBudget) -> str:
    """The cycle's budget on the busiest bus, as check-config prints it (docs/timing.md)."""
    us = 1e6
    return (f"cycle {b.period_s * us:.0f} us: SYNC -> last TPDO {b.sync_to_last_tpdo_s * us:.0f} us, TPDO deadline "
            f"{b.tpdo_deadline_s * us:.0f} us, + compute {b.compute_after_s * us:.0f} us + RPDOs "
            f"{b.rpdo_wire_s * us:.0f} us on the wire = {b.rpdos_end_s * us:.0f} us "
            f"({(b.period_s - b.rpdos_end_s) * us:.0f} us to spare)")


def checks(config_dir: Path) -> list[tuple[str, Callable[[], str]]]:
    """(name, check) pairs; a check returns a one-line summary or raises RtControlError.

    The configuration checks are rtcontrol.runs.validate's, the ones every Setup (run, daemon) runs, one
    file per line; each experiment then goes through Setup.load itself.
    """
    pf, cf, df = config_dir / "platform.yaml", config_dir / "controller.yaml", config_dir / "devices.yaml"

    def platform() -> str:
        p = Platform.from_yaml(pf)
        check_simulation(pf)
        return validate.check_platform(p, pf)

    def controller() -> str:
        c = validate.check_controller(Platform.from_yaml(pf), load_yaml(cf))
        return f"{1 / c.law.dt:.0f} Hz, impedance wn {c.law.impedance.natural_frequency:.0f} rad/s"

    def can() -> str:
        c = validate.check_controller(Platform.from_yaml(pf), load_yaml(cf))
        devices = DeviceConfig.from_yaml(df)
        loads = validate.check_devices(devices, c)
        # the SYNC -> last TPDO wire time per bus: what `hil-sim serve` models and `qualify` measures
        wire = ", ".join(f"{b.name} {sync_to_last_tpdo_s(b.drives, b.bitrate) * 1e6:.0f} us" for b in loads)
        return "worst-case bus load " + ", ".join(f"{b.name} {b.fraction:.0%}" for b in loads) + (
            f"; SYNC -> last TPDO on the wire {wire}; " + cycle_line(devices.can.cycle_budget(1 / c.law.dt)))

    def tuning() -> str:
        t = TuningConfig.from_yaml(config_dir / "tuning.yaml")
        return f"{len(t.servo_params)} servo + {len(t.force_params)} force gains, {len(t.scenarios)} scenarios"

    # extra_checks: the daemon's devices and service.yaml
    checks = [("platform.yaml", platform), ("controller.yaml", controller), ("devices.yaml can", can),
              *extra_checks(config_dir)]
    if (config_dir / "tuning.yaml").exists():
        checks.append(("tuning.yaml", tuning))
    return checks


def main(config_dir: Path, experiments: Sequence[str] = ()) -> int:
    failures = 0
    for name, check in checks(config_dir):
        try:
            print(f"ok    {name}: {check()}")
        except RtControlError as exc:
            failures += 1
            print(f"FAIL  {name}: {exc}", file=sys.stdout)
    paths = list(experiments) or sorted(str(p) for p in (config_dir / "experiments").glob("*.yaml"))
    for path in paths:
        try:
            s = Setup.load(path, config_dir)  # the experiment's schema, its files, eq 19 for its objects
            print(f"ok    {path}: {s.experiment.name}, {s.experiment.duration_s:g} s")
        except RtControlError as exc:
            failures += 1
            print(f"FAIL  {path}: {exc}")
    return 1 if failures else 0
