"""What the loop uses of each device: the read/write seam, as typed Protocols (no driver imported here).

    LegDrivesPort    send_sync -> collect (DriveFeedback) ... write(volts); state targets; events
    ForceSensorPort  read -> FtReading (force along base z, the six axes raw and filtered, age, fault)
    EStopPort        poll -> reason_bits (ESTOP_* below), pressed, reset
    HapticPort       step -> the operator's pose offset (mm, degrees) with force feedback out

The drivers in drivers/ satisfy these structurally, and so does anything else that behaves like
them (the embedded simulator's wrapper in rtcontrol.runs.sim.devices). The device factory
(rtcontrol.runs.devices) opens them and hands the loop a `Devices`; the only device-specific
vocabulary the loop needs, the drive event kinds, comes with it as a mapping to the supervisor's
FaultKind (looked up only when a drive reports something).

Everything read per cycle is a plain attribute of a preallocated object (the drivers refill the
same feedback and sample objects every cycle): the seam adds no allocation to the cycle.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from rtcontrol.control.supervisor import FaultKind

# The e-stop reason bits the loop acts on (EStopPort.reason_bits; drivers.estop.EStopReason has the
# same values, checked by the device factory). Any other set bit is a lost or broken link.
ESTOP_BUTTON = 0x01  # a station's button is pressed
ESTOP_RELAY_OPEN = 0x10  # the board's relay is open: no amplifier power (not a latch of its own)

# FtReading.fault / ForceSensorPort.fault values (drivers.netft.driver.FtFault, checked likewise)
FT_OK = 0
FT_TIMEOUT = 1  # no new record for the sensor's timeout (clears when records resume)
FT_STATUS = 2  # the sensor reported a non-zero status word (latched until reset_fault())


class Named(Protocol):
    """A drive's CiA 402 state as the loop reads it: by name (OPERATION_ENABLED, QUICK_STOP_ACTIVE, ...)."""

    @property
    def name(self) -> str: ...


class DriveFeedback(Protocol):
    """One cycle's feedback of the six legs (the driver refills the same object every collect())."""

    @property
    def length_m(self) -> Sequence[float]: ...
    @property
    def velocity_m_per_s(self) -> Sequence[float]: ...
    @property
    def fresh(self) -> Sequence[bool]: ...  # this cycle's TPDO came before the deadline, per leg
    @property
    def state(self) -> Sequence[Named]: ...
    @property
    def all_fresh(self) -> bool: ...
    @property
    def all_enabled(self) -> bool: ...
    @property
    def sync_to_last_tpdo_ns(self) -> int: ...  # wall time SYNC out -> last TPDO read, -1 if one did not come


class DriveEvent(Protocol):
    """Something a drive reported once (a fault onset, an EMCY, lost feedback...)."""

    @property
    def leg(self) -> int: ...  # 0..5, -1 for a bus-wide event
    @property
    def kind(self) -> Hashable: ...  # the driver's own kind: Devices.drive_faults maps it
    @property
    def code(self) -> int: ...
    @property
    def limit(self) -> int: ...  # the configured limit it is about (missed TPDOs in a row), 0 if none


class LegDrivesPort(Protocol):
    """The six leg drives: SYNC, feedback, voltages, and the CiA 402 state targets."""

    @property
    def collect_deadline_ns(self) -> int: ...  # wall clock: how long after the cycle's start collect() waits

    def send_sync(self) -> None: ...
    def collect(self, deadline_ns: int | None = None) -> DriveFeedback: ...
    def write(self, volts: Sequence[float]) -> None: ...
    def drain_events(self) -> Sequence[DriveEvent]: ...
    def quick_stop(self) -> None: ...
    def disable(self) -> None: ...
    def enable(self) -> None: ...
    def fault_reset(self) -> None: ...
    def close(self) -> None: ...


class FtReading(Protocol):
    """The newest F/T sample (the driver refills the same object every read())."""

    @property
    def fz_base(self) -> float: ...  # force along the base z axis (N), the tool pushed down is negative
    @property
    def sensor(self) -> Sequence[float]: ...  # sensor frame, calibrated and biased, unfiltered (N, N m)
    @property
    def wrench(self) -> Sequence[float]: ...  # plate frame, gravity-compensated, filtered (N, N m)
    @property
    def age(self) -> int: ...  # control periods since the last new record
    @property
    def fault(self) -> int: ...  # FT_OK, FT_TIMEOUT or FT_STATUS
    @property
    def status(self) -> int: ...  # the sensor's status word


class ForceSensorPort(Protocol):
    @property
    def fault(self) -> int: ...
    @property
    def biasing(self) -> bool: ...  # the software bias is still taking its samples

    def read(self, orientation: Sequence[float] | None = None) -> FtReading: ...
    def reset_fault(self) -> bool: ...
    def close(self) -> None: ...


class EStopPort(Protocol):
    @property
    def pressed(self) -> bool: ...
    @property
    def reason_bits(self) -> int: ...  # ESTOP_* bits; 0: the chain is closed and the board alive

    def poll(self, now_ns: int) -> bool: ...
    def reset(self, now_ns: int) -> bool: ...
    def close(self) -> None: ...


class HapticPort(Protocol):
    def step(self, now_ns: int, dt: float, fx: float = 0.0, fy: float = 0.0, fz: float = 0.0) -> Sequence[float]: ...
    def close(self) -> None: ...


class ForeignTime:
    """Wall time a device implementation spent this cycle on work that is not the controller's.

    The embedded simulator's step runs inside the drives' send_sync/write (rtcontrol.runs.sim.devices)
    and writes its ns here; the loop leaves them out of compute_us. Real devices leave it at 0.
    """

    __slots__ = ("ns",)

    def __init__(self) -> None:
        self.ns = 0


@dataclass
class Devices:
    """The devices one loop talks to (rtcontrol.runs.devices opens them)."""

    drives: LegDrivesPort
    ft: ForceSensorPort
    estop: EStopPort | None = None
    haptic: HapticPort | None = None
    # the drives' event kinds -> the supervisor's; a kind not in it trips as a DRIVE_FAULT
    drive_faults: Mapping[Hashable, FaultKind] = field(default_factory=dict)
    foreign: ForeignTime = field(default_factory=ForeignTime)


class _Nothing:
    """Before the first read: no leg fresh, nothing enabled, no force, no board."""

    length_m = velocity_m_per_s = (0.0,) * 6
    fresh = (False,) * 6
    state: tuple[Named, ...] = ()
    all_fresh = all_enabled = False
    sync_to_last_tpdo_ns = -1
    fz_base = 0.0
    sensor = wrench = (0.0,) * 6
    age = fault = status = 0


@dataclass(slots=True, eq=False)
class MeasuredState:
    """One cycle's measurements, as the read step leaves them for the update (libfranka's RobotState).

    One object per loop, refilled in place every cycle. `drives` and `ft` are the drivers' own
    preallocated feedback and sample objects (valid until the next read): nothing is copied or
    allocated, and the update reads their fields as the drivers left them.
    """

    cycle: int = 0
    now_ns: int = 0  # the loop's clock at the start of the cycle
    drives: DriveFeedback = _Nothing()  # leg lengths, velocities, fresh flags, CiA 402 states
    ft: FtReading = _Nothing()  # the newest F/T sample: age, fault, status
    force: float = 0.0  # contact force along base z (N), positive when pressing
    estop_bits: int = 0  # ESTOP_* bits after the operator's commands of this cycle (0: no board)
