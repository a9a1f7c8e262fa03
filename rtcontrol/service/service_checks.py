"""check-config's checks for what only the daemon reads: the devices of devices.yaml and service.yaml."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from drivers.wiring import DeviceConfig
from rtcontrol.service.config import ServiceConfig


def extra_checks(config_dir: Path) -> list[tuple[str, Callable[[], str]]]:
    """(name, check) pairs like rtcontrol.lab.check_config.checks; a check raises RtControlError on a problem."""

    def devices() -> str:
        d = DeviceConfig.from_yaml(config_dir / "devices.yaml")
        parts = [f"F/T {d.ft.host}:{d.ft.port}", f"e-stop {d.estop.port if d.estop else 'none'}",
                 f"haptic {d.haptic.port if d.haptic else 'none'}"]
        return ", ".join(parts)

    def service() -> str:
        return ServiceConfig.load(config_dir).check_runtime()

    return [("devices.yaml devices", devices), ("service.yaml", service)]
