"""`rtcontrol check-config`: load and validate everything the daemon reads, report every problem."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from drivers.canopen402.config import load_can_config
from rtcontrol.control.control_law import ControlLaw
from rtcontrol.core.config import load_yaml
from rtcontrol.core.errors import RtControlError
from rtcontrol.lab.tuning.config import TuningConfig
from rtcontrol.model.platform import Platform
from rtcontrol.runs.setup import Setup
from rtcontrol.service.service_checks import extra_checks


def checks(config_dir: Path) -> list[tuple[str, Callable[[], str]]]:
    """(name, check) pairs; a check returns a one-line summary or raises RtControlError."""

    def platform() -> str:
        p = Platform.from_yaml(config_dir / "platform.yaml")
        legs = p.inverse(p.home)
        lo, hi = p.legs.length_min, p.legs.length_max
        if not all(lo < v < hi for v in legs):
            raise RtControlError(f"{config_dir / 'platform.yaml'}: home pose puts a leg outside its stroke")
        return f"home legs {legs[0] * 1000:.1f} mm, stroke {lo * 1000:.0f}-{hi * 1000:.0f} mm"

    def controller() -> str:
        p = Platform.from_yaml(config_dir / "platform.yaml")
        law = ControlLaw.from_yaml(p, config_dir / "controller.yaml")
        return f"{1 / law.dt:.0f} Hz, impedance wn {law.impedance.natural_frequency:.0f} rad/s"

    def can() -> str:
        rate = load_yaml(config_dir / "controller.yaml").number("rate_hz", gt=0)
        loads = load_can_config(config_dir / "devices.yaml").check_bus_load(rate)
        return "worst-case bus load " + ", ".join(f"{b.name} {b.fraction:.0%}" for b in loads)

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
