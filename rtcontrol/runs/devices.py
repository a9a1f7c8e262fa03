"""The one device factory: the drivers of devices.yaml opened, started and closed in one place.

`open_devices` brings up the leg drives (SDO configuration, disabled), the F/T sensor (streaming,
software bias), the e-stop board and, when asked, the haptic bridge; `OpenDevices.loop_devices()`
is what the control loop takes (rtcontrol.runtime.devices.Devices), with the drives' event kinds
mapped to the supervisor's. A session against the simulator, the daemon and the drills all open
their devices here.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers.canopen402.driver import DriveEventKind, LegDrives
from drivers.estop import EStopBoard, EStopReason
from drivers.haptic import HapticBridge
from drivers.netft.driver import FtFault, NetFTSensor
from drivers.wiring import DeviceConfig
from rtcontrol.control.supervisor import FaultKind
from rtcontrol.runtime import devices as seam

if TYPE_CHECKING:
    from rtcontrol.model.platform import Platform

# what each drive event means to the supervisor (the loop looks an event's kind up here)
DRIVE_FAULTS: dict[DriveEventKind, FaultKind] = {
    DriveEventKind.DRIVE_FAULT: FaultKind.DRIVE_FAULT,
    DriveEventKind.EMCY: FaultKind.DRIVE_FAULT,
    DriveEventKind.TPDO_MISSING: FaultKind.DRIVE_FEEDBACK_TIMEOUT,
    DriveEventKind.HEARTBEAT_LOST: FaultKind.DRIVE_HEARTBEAT_LOST,
    DriveEventKind.NMT_NOT_OPERATIONAL: FaultKind.DRIVE_HEARTBEAT_LOST,
    DriveEventKind.LEFT_ENABLED: FaultKind.DRIVE_DISABLED,
    DriveEventKind.TX_ERROR: FaultKind.CAN_TX_FAILED,
}
assert set(DRIVE_FAULTS) == set(DriveEventKind), "a drive event kind without a supervisor fault"
# the loop's plain bits and codes (rtcontrol.runtime.devices) are the drivers' values
assert (int(EStopReason.BUTTON), int(EStopReason.BOARD_RELAY_OPEN)) == (seam.ESTOP_BUTTON, seam.ESTOP_RELAY_OPEN)
assert (int(FtFault.NONE), int(FtFault.TIMEOUT), int(FtFault.STATUS)) == (seam.FT_OK, seam.FT_TIMEOUT, seam.FT_STATUS)


@dataclass
class OpenDevices:
    """The opened drivers; `close()` closes every one (also after a failed start-up)."""

    drives: LegDrives
    ft: NetFTSensor | None = None
    estop: EStopBoard | None = None
    haptic: HapticBridge | None = None

    def loop_devices(self, drives: seam.LegDrivesPort | None = None, foreign: seam.ForeignTime | None = None,
                     ft: seam.ForceSensorPort | None = None) -> seam.Devices:
        """The loop's view. `drives`: a wrapper around self.drives (the embedded simulator's), `foreign`
        the time record it writes; `ft`: a stand-in for a process that opened no F/T sensor."""
        sensor = ft if ft is not None else self.ft
        if sensor is None:
            raise ValueError("the loop needs an F/T sensor: open_devices(..., ft=True) or loop_devices(ft=...)")
        return seam.Devices(drives if drives is not None else self.drives, sensor, self.estop, self.haptic,
                            drive_faults=DRIVE_FAULTS, foreign=foreign if foreign is not None else seam.ForeignTime())

    def close(self) -> None:
        for part in (self.drives, self.ft, self.estop, self.haptic):
            if part is not None:
                part.close()


def open_devices(
    platform: Platform,
    device_config: DeviceConfig,
    clock_ns: Callable[[], int],
    *,
    period_s: float,
    start: bool = True,
    ft: bool = True,
    haptic: bool = False,
    start_timeout_s: float = 2.0,
    sdo_timeout_s: float | None = None,
    while_starting: contextlib.AbstractContextManager[object] | None = None,
) -> OpenDevices:
    """Open (and with `start`, bring up) the devices of `device_config` for a loop of period `period_s`.

    Drives: configured over SDO and left disabled (the loop enables them on arm). F/T: streaming,
    the software bias begun at the home orientation. `ft=False`: no F/T sensor (a bare drives process);
    `haptic`: open the bridge when devices.yaml has one. `while_starting`: held around the drives' and
    the sensor's start-up (the embedded simulator answers their SDO and start requests from threads).
    On any failure what was opened is closed again.
    """
    opened = OpenDevices(LegDrives.from_config(device_config.can, platform, period_s, clock_ns=clock_ns))
    try:
        with while_starting if while_starting is not None else contextlib.nullcontext():
            if start:
                opened.drives.start(enable=False, timeout_s=start_timeout_s, sdo_timeout_s=sdo_timeout_s)
            if ft:
                opened.ft = NetFTSensor(device_config.ft, platform.ft_sensor, rate_hz=1.0 / period_s,
                                        gravity=platform.moving_mass.gravity)
                if start:
                    opened.ft.start(orientation=tuple(platform.home[3:]))
        if device_config.estop is not None:
            opened.estop = EStopBoard(device_config.estop)
        if haptic and device_config.haptic is not None:
            opened.haptic = HapticBridge(device_config.haptic)
            if start:
                opened.haptic.open()
    except BaseException:
        opened.close()
        raise
    return opened
