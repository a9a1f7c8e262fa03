"""The device wiring of config/devices.yaml, parsed once, and the drivers opened from it.

`DeviceConfig` holds every driver's typed config; a simulator run replaces the addresses (CAN
channels, the F/T host/ports, the e-stop and haptic ptys) with `dataclasses.replace`, so the
same drivers talk to the emulators on the same wire protocols.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivers.canopen402.config import CanConfig, parse_can_section
from drivers.estop import EStopConfig
from drivers.haptic import HapticConfig
from drivers.netft.config import NetFTConfig
from rtcontrol.config import load_yaml


@dataclass(frozen=True)
class DeviceConfig:
    can: CanConfig
    ft: NetFTConfig
    estop: EStopConfig | None  # None: no e-stop board (only allowed with the simulator's software chain)
    haptic: HapticConfig | None
    file: str

    @classmethod
    def from_yaml(cls, path: str | Path) -> DeviceConfig:
        s = load_yaml(path)
        s.reject_unknown({"can", "ft_sensor", "estop", "haptic"})
        return cls(
            can=parse_can_section(s.section("can"), Path(s.file).parent),
            ft=NetFTConfig.from_section(s.section("ft_sensor")),
            estop=EStopConfig.from_section(s.section("estop")) if "estop" in s else None,
            haptic=HapticConfig.from_section(s.section("haptic")) if "haptic" in s else None,
            file=s.file,
        )
