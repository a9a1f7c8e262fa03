"""Worst-case CAN bus load of the cyclic drive traffic, so check-config can refuse an overloaded bus.

Classic CAN frame lengths in bits, including the 3-bit interframe space (protocols.md §2.5):
11-bit ID: 47 + 8 n, of which 34 + 8 n bits are subject to stuffing; 29-bit ID: 67 + 8 n, of which
54 + 8 n. Worst-case stuffing adds floor((stuffed - 1) / 4) bits (Tindell/Davis).
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.canopen402.codecs import HEARTBEAT_DLC, RPDO1_DLC, TPDO1_DLC
from rtcontrol.core.errors import ConfigError

CIA_MAX_LOAD = 0.70  # CiA's recommended maximum bus load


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
