"""Worst-case CAN bus load of the cyclic drive traffic, and the cycle's time budget on the bus.

check-config refuses an overloaded bus, and a TPDO deadline (`can.tpdo_deadline_fraction`) outside the
cycle's budget (docs/timing.md "The cycle's budget on the bus"): after the SYNC the drives' TPDOs take
their wire time; collect() waits for them until the deadline; the cycle's work after the TPDOs
(F/T read, e-stop poll, supervisor and law, RPDO write: COMPUTE_AFTER_TPDOS_S) and then the RPDOs' own
wire time must end before the next period's SYNC.

Classic CAN frame lengths in bits, including the 3-bit interframe space (protocols.md §2.5):
11-bit ID: 47 + 8 n, of which 34 + 8 n bits are subject to stuffing; 29-bit ID: 67 + 8 n, of which
54 + 8 n. Worst-case stuffing adds floor((stuffed - 1) / 4) bits (Tindell/Davis).
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.canopen402.codecs import HEARTBEAT_DLC, RPDO1_DLC, TPDO1_DLC
from rtcontrol.core.errors import ConfigError

CIA_MAX_LOAD = 0.70  # CiA's recommended maximum bus load
# The cycle's work between the last TPDO and the RPDOs on the wire: F/T read, e-stop poll, update, RPDO
# write (qualify's cycle split on this project's 2-vCPU VMs, 2026-12-17: p50 26 + 8 + 15 + 37 = 86 us)
COMPUTE_AFTER_TPDOS_S = 100e-6


def frame_bits(dlc: int, *, extended: bool = False, worst_case: bool = True) -> int:
    """Bits one data frame with `dlc` bytes occupies on the bus, interframe space included."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC must be 0..8, got {dlc}")
    fixed, stuffed = (67, 54) if extended else (47, 34)
    bits = fixed + 8 * dlc
    if worst_case:
        bits += (stuffed + 8 * dlc - 1) // 4
    return bits


@dataclass(frozen=True)
class BusLoad:
    name: str
    drives: int
    bits_per_s: float
    bitrate: int

    @property
    def fraction(self) -> float:
        return self.bits_per_s / self.bitrate


def cyclic_load(
    name: str,
    drives: int,
    *,
    rate_hz: float,
    bitrate: int,
    drive_heartbeat_s: float,
    controller_heartbeat_s: float,
    rpdo_dlc: int = RPDO1_DLC,
    tpdo_dlc: int = TPDO1_DLC,
    worst_case: bool = True,
) -> BusLoad:
    """Load of one bus: SYNC + per drive RPDO and TPDO each cycle + all heartbeats on it.

    SDO (start-up only) and EMCY (sporadic) traffic is not part of the steady-state budget.
    """
    sync = frame_bits(0, worst_case=worst_case)
    hb = frame_bits(HEARTBEAT_DLC, worst_case=worst_case)
    pdo_pair = frame_bits(rpdo_dlc, worst_case=worst_case) + frame_bits(tpdo_dlc, worst_case=worst_case)
    per_cycle = sync + drives * pdo_pair
    bits = per_cycle * rate_hz
    if drive_heartbeat_s > 0:
        bits += drives * hb / drive_heartbeat_s
    if controller_heartbeat_s > 0:
        bits += hb / controller_heartbeat_s
    return BusLoad(name, drives, bits, bitrate)


def sync_to_last_tpdo_s(drives: int, bitrate: float, *, tpdo_dlc: int = TPDO1_DLC, worst_case: bool = True) -> float:
    """Wire time from the start of a SYNC to the end of the last of `drives` TPDOs answering it, the
    TPDOs back to back: what a controller waits for its feedback on this bus at the least."""
    return (frame_bits(0, worst_case=worst_case) + drives * frame_bits(tpdo_dlc, worst_case=worst_case)) / bitrate


def rpdo_wire_s(drives: int, bitrate: float, *, rpdo_dlc: int = RPDO1_DLC, worst_case: bool = True) -> float:
    """Wire time of `drives` RPDOs back to back: what the cycle's commands take on this bus."""
    return drives * frame_bits(rpdo_dlc, worst_case=worst_case) / bitrate


@dataclass(frozen=True)
class CycleBudget:
    """One period on the busiest bus: SYNC + TPDOs, the TPDO deadline, the work after it, the RPDOs."""

    period_s: float
    tpdo_deadline_s: float  # from the cycle's start: tpdo_deadline_fraction x period
    sync_to_last_tpdo_s: float  # worst bus
    rpdo_wire_s: float  # worst bus
    compute_after_s: float = COMPUTE_AFTER_TPDOS_S

    @property
    def latest_deadline_s(self) -> float:
        """The latest TPDO deadline after which the work and the RPDOs still end before the next SYNC."""
        return self.period_s - self.compute_after_s - self.rpdo_wire_s

    @property
    def rpdos_end_s(self) -> float:
        """When the RPDOs end on the wire if the TPDOs come at the deadline (<= period_s when it fits)."""
        return self.tpdo_deadline_s + self.compute_after_s + self.rpdo_wire_s


def cycle_budget(buses: list[tuple[int, float]], period_s: float, deadline_fraction: float) -> CycleBudget:
    """The budget of a period over `buses` = [(drives, bitrate), ...]: each bus's worst case, the worst bus."""
    if not buses:
        raise ValueError("no bus")
    return CycleBudget(
        period_s=period_s,
        tpdo_deadline_s=deadline_fraction * period_s,
        sync_to_last_tpdo_s=max(sync_to_last_tpdo_s(n, rate) for n, rate in buses),
        rpdo_wire_s=max(rpdo_wire_s(n, rate) for n, rate in buses),
    )


def check_cycle_budget(budget: CycleBudget, file: str, fraction: float) -> None:
    """Raise ConfigError (key can.tpdo_deadline_fraction) when the TPDO deadline cannot work at this rate:
    before the TPDOs can have come over the wire, or so late that the cycle's work and the RPDOs after it
    run into the next period's SYNC."""
    us = 1e6
    if budget.tpdo_deadline_s < budget.sync_to_last_tpdo_s:
        raise ConfigError(
            file, "can.tpdo_deadline_fraction",
            f"{fraction:g} of the {budget.period_s * us:.0f} us period is {budget.tpdo_deadline_s * us:.0f} us, "
            f"before the TPDOs can have come: SYNC -> last TPDO is {budget.sync_to_last_tpdo_s * us:.0f} us "
            "on the wire", fraction)
    if budget.rpdos_end_s > budget.period_s + 1e-12:  # at the boundary it fits (float rounding aside)
        raise ConfigError(
            file, "can.tpdo_deadline_fraction",
            f"{fraction:g} of the {budget.period_s * us:.0f} us period leaves no time for the cycle: TPDO deadline "
            f"{budget.tpdo_deadline_s * us:.0f} us + compute {budget.compute_after_s * us:.0f} us + RPDOs "
            f"{budget.rpdo_wire_s * us:.0f} us on the wire = {budget.rpdos_end_s * us:.0f} us; at most "
            f"{budget.latest_deadline_s / budget.period_s:.2f} fits", fraction)


def check_loads(loads: list[BusLoad], file: str, limit: float = CIA_MAX_LOAD) -> None:
    """Raise ConfigError naming the first bus whose worst-case load exceeds `limit`."""
    for load in loads:
        if load.fraction > limit:
            raise ConfigError(
                file,
                f"can.buses.{load.name}",
                f"worst-case bus load {load.fraction:.1%} with {load.drives} drives exceeds {limit:.0%}; "
                "spread the drives over more buses or lower the rate",
            )
