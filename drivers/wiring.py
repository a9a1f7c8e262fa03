"""The device wiring of config/devices.yaml, parsed once, and the drivers opened from it.

`DeviceConfig` holds every driver's typed config; a simulator run replaces the addresses (CAN
channels, the F/T host/ports, the e-stop and haptic ptys) with `dataclasses.replace`, so the
same drivers talk to the emulators on the same wire protocols.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from drivers.canopen402.config import CanConfig, parse_can_section
from drivers.estop import EStopConfig
from drivers.haptic import HapticConfig
from drivers.netft.config import NetFTConfig
from rtcontrol.core.config import load_yaml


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

    def with_addresses(self, info: dict) -> DeviceConfig:
        """The same devices at a simulator process's addresses (`hil-sim serve --info FILE`)."""
        can = self.can
        if info.get("can"):
            by_name = {b["name"]: b for b in info["can"]}
            can = dataclasses.replace(can, buses=tuple(
                dataclasses.replace(b, interface=by_name[b.name]["interface"], channel=by_name[b.name]["channel"],
                                    options=dict(by_name[b.name].get("options", b.options)))
                if b.name in by_name else b for b in can.buses))
        ft = self.ft
        if info.get("ft_sensor"):
            f = info["ft_sensor"]
            ft = dataclasses.replace(ft, host=f["host"], port=int(f["port"]), url=f.get("url") or ft.url)
        estop = dataclasses.replace(self.estop, port=info["estop"]) if self.estop and info.get("estop") else self.estop
        haptic = (dataclasses.replace(self.haptic, port=info["haptic"]) if self.haptic and info.get("haptic")
                  else self.haptic)
        return dataclasses.replace(self, can=can, ft=ft, estop=estop, haptic=haptic)
