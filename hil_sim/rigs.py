"""Rigs for tests and benches: the controller's CAN driver and the emulated drives in one process.

`LockstepRig` steps them deterministically on a simulated clock; nothing in a run or the simulator
process uses it.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

from drivers.canopen402.bus import open_bus
from drivers.canopen402.config import CanConfig, load_can_config
from drivers.canopen402.driver import LegDrives, LegFeedback
from hil_sim.drive_emulator import DriveEmulator, FirstOrderLegs
from rtcontrol.core.clock import SteppedClock
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import Platform

CONFIG = CONFIG_DIR  # the checkout's config/, or the packaged defaults when installed
RIG_START_NS = 1000 * 1_000_000_000  # the rigs' clocks start at 1000 s
_rig_ids = itertools.count()


class LockstepRig:
    """Driver and emulated drives on their own in-process buses (`inproc` unless told), stepped deterministically.

    One `step(volts)`: clock += period, send_sync -> emulator.poll -> collect -> write -> emulator.poll.
    The clock is a SteppedClock: the emulator reads its seconds, the driver its ns.
    """

    def __init__(self, cfg: CanConfig, platform: Platform, period_s: float = 0.001, *,
                 lengths: Sequence[float] | None = None, interface: str = "inproc") -> None:
        # channel names unique per rig, so the rigs of one process never share a bus
        self.cfg = cfg.with_interface(interface, f"{interface}-rig{next(_rig_ids)}-")
        self.period_s = period_s
        self.period_ns = round(period_s * 1e9)
        self.clock = SteppedClock(RIG_START_NS)
        self.plant = FirstOrderLegs.from_platform(platform, lengths)
        self.emulator = DriveEmulator.from_config(
            self.cfg, self.plant, platform, period_s, clock=self.clock.seconds,
            buses=[open_bus(b) for b in self.cfg.buses],
        )  # fmt: skip
        self.drives = LegDrives.from_config(self.cfg, platform, period_s, clock_ns=self.clock.ns)

    def bring_up(self, enable: bool = True) -> None:
        """Start-up over SDO needs the emulator answering while the driver blocks: serve it from a thread."""
        self.emulator.start_thread()
        try:
            self.drives.start(enable=enable)
        finally:
            self.emulator.stop_thread()

    def step(self, volts: Sequence[float] | None = None) -> LegFeedback:
        self.clock.advance(self.period_ns)
        d = self.drives
        d.send_sync()
        self.emulator.poll()
        fb = d.collect(None)
        d.write(volts if volts is not None else d._zeros)
        self.emulator.poll()
        return fb

    def close(self) -> None:
        self.drives.close()
        self.emulator.close()


def rig_on(interface: str, cfg: CanConfig | None = None, platform: Platform | None = None,
           period_s: float = 0.001) -> LockstepRig:
    """A LockstepRig on `interface` (e.g. python-can `virtual`), of config/ unless given a config and platform."""
    cfg = cfg if cfg is not None else load_can_config(CONFIG / "devices.yaml")
    platform = platform if platform is not None else Platform.from_yaml(CONFIG / "platform.yaml")
    return LockstepRig(cfg, platform, period_s, interface=interface)
