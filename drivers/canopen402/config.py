"""The `can:` section of config/devices.yaml: buses, which leg's drive sits where, and timing."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.canopen402.busload import (
    CIA_MAX_LOAD,
    BusLoad,
    CycleBudget,
    check_cycle_budget,
    check_loads,
    cycle_budget,
    cyclic_load,
)
from rtcontrol.core.config import Section, load_yaml

N_LEGS = 6
# drives' 0x1016 consumer timeout >= this many controller heartbeat periods (CiA 301 practice: ~3x)
CONSUMER_MIN_HEARTBEATS = 3
# Ceilings on the numbers that time the safety reactions: beyond them a dead controller or a silent
# drive goes unnoticed for too long (docs/config-validation.md).
HEARTBEAT_MAX_MS = 100.0  # controller's and drives' heartbeat producer periods
# 0x1016 consumer timeout and the driver's drive-heartbeat timeout: longer leaves a dead controller's
# drives powered for seconds (the shipped 80 ms meets issue 9's 100 ms; a loaded test host uses 1.5 s)
TIMEOUT_MAX_MS = 2000.0
TPDO_MISSING_MAX = 1000  # periods; rtcontrol's Setup also bounds it in time at the control rate
# 0x605A values the drives implement (CiA 402 1-4: stop by ramp/limit then Switch on disabled, 5-8 the
# same but stay in Quick stop active). 0 (coast: drive function off at once, no braking) and the
# manufacturer-specific negatives are refused.
QUICK_STOP_OPTIONS = (1, 2, 3, 4, 5, 6, 7, 8)


@dataclass(frozen=True)
class BusConfig:
    name: str
    interface: str  # any python-can interface: socketcan, virtual, pcan, ...
    channel: str
    bitrate: int
    options: dict[str, Any] = field(default_factory=dict)  # extra python-can Bus keyword arguments


@dataclass(frozen=True)
class DriveConfig:
    leg: int  # 0..5 (config files say 1..6, the paper's numbering)
    bus: str
    node_id: int


@dataclass(frozen=True)
class CanConfig:
    buses: tuple[BusConfig, ...]
    drives: tuple[DriveConfig, ...]  # sorted by leg
    eds_path: Path
    controller_node_id: int = 127
    controller_heartbeat_s: float = 0.010
    drive_heartbeat_s: float = 0.010
    drive_heartbeat_timeout_s: float = 0.050  # the driver declares a drive's heartbeat lost after this
    drive_consumer_timeout_s: float = 0.080  # drives' 0x1016: controller heartbeat lost -> fault (devices.yaml)
    tpdo_deadline_fraction: float = 0.65  # collect() waits at most this fraction of the period (cycle_budget)
    tpdo_wait: str = "block"  # how collect() waits: "block" in select() on the buses' sockets, or "spin"
    tpdo_missing_limit: int = 3  # consecutive missing TPDOs before a TPDO_MISSING event
    quick_stop_option: int = 2  # 0x605A: 2 = stop, then Switch on disabled
    max_bus_load: float = CIA_MAX_LOAD
    file: str = "<memory>"

    def bus_index(self, name: str) -> int:
        return [b.name for b in self.buses].index(name)

    def bus_loads(self, rate_hz: float) -> list[BusLoad]:
        return [
            cyclic_load(
                b.name,
                sum(1 for d in self.drives if d.bus == b.name),
                rate_hz=rate_hz,
                bitrate=b.bitrate,
                drive_heartbeat_s=self.drive_heartbeat_s,
                controller_heartbeat_s=self.controller_heartbeat_s,
            )
            for b in self.buses
        ]

    def cycle_budget(self, rate_hz: float) -> CycleBudget:
        """One period on the busiest bus: SYNC + TPDOs, the TPDO deadline, the work after it, the RPDOs."""
        buses = [(sum(1 for d in self.drives if d.bus == b.name), float(b.bitrate)) for b in self.buses]
        return cycle_budget(buses, 1.0 / rate_hz, self.tpdo_deadline_fraction)

    def check_bus_load(self, rate_hz: float) -> list[BusLoad]:
        """The per-bus loads; raises ConfigError if one exceeds max_bus_load, or if the TPDO deadline does
        not fit the cycle at this rate (busload.check_cycle_budget)."""
        loads = self.bus_loads(rate_hz)
        check_loads(loads, self.file, self.max_bus_load)
        check_cycle_budget(self.cycle_budget(rate_hz), self.file, self.tpdo_deadline_fraction)
        return loads

    def with_interface(self, interface: str, channel_prefix: str | None = None) -> CanConfig:
        """The same layout on another python-can interface, e.g. `virtual` for one process."""
        buses = tuple(
            dataclasses.replace(
                b,
                interface=interface,
                channel=b.channel if channel_prefix is None else f"{channel_prefix}{i}",
                options={},
            )
            for i, b in enumerate(self.buses)
        )
        return dataclasses.replace(self, buses=buses)


TPDO_WAITS = ("block", "spin")
_KEYS = {
    "bitrate", "controller_node_id", "controller_heartbeat_ms", "drive_heartbeat_ms",
    "drive_heartbeat_timeout_ms", "drive_consumer_timeout_ms", "tpdo_deadline_fraction", "tpdo_wait",
    "tpdo_missing_limit", "quick_stop_option", "eds", "max_bus_load", "buses", "drives",
}  # fmt: skip


def parse_can_section(s: Section, base_dir: Path) -> CanConfig:
    """Validate the `can:` mapping; `base_dir` resolves the EDS path."""
    s.reject_unknown(_KEYS)
    bitrate = s.integer("bitrate", 1_000_000, ge=10_000, le=1_000_000)
    ctrl = s.integer("controller_node_id", 127, ge=1, le=127)

    bus_sec = s.section("buses")
    if not bus_sec.data:
        raise s.error("buses", "needs at least one bus")
    buses = []
    for name in bus_sec:
        b = bus_sec.section(str(name))
        b.reject_unknown({"interface", "channel", "bitrate", "options"})
        opts = b.section("options", {})
        buses.append(
            BusConfig(
                name=str(name),
                interface=b.string("interface"),
                channel=str(b.raw("channel")),
                bitrate=b.integer("bitrate", bitrate, ge=10_000, le=1_000_000),
                options=dict(opts.data),
            )
        )
    names = {b.name for b in buses}

    raw_drives = s.raw("drives")
    if not isinstance(raw_drives, list):
        raise s.error("drives", "must be a list of {leg, bus, node_id}", raw_drives)
    drives: list[DriveConfig] = []
    seen_nodes: set[tuple[str, int]] = set()
    for i, item in enumerate(raw_drives):
        if not isinstance(item, dict):
            raise s.error(f"drives[{i}]", "must be a mapping {leg, bus, node_id}", item)
        d = Section(item, s.file, s.key(f"drives[{i}]"))
        d.reject_unknown({"leg", "bus", "node_id"})
        leg = d.integer("leg", ge=1, le=N_LEGS)
        bus = d.string("bus", choices=tuple(sorted(names)))
        node = d.integer("node_id", ge=1, le=127)
        if node == ctrl:
            raise d.error("node_id", "is the controller's own node id", node)
        if (bus, node) in seen_nodes:
            raise d.error("node_id", f"is used twice on bus {bus}", node)
        if any(x.leg == leg - 1 for x in drives):
            raise d.error("leg", "appears twice", leg)
        seen_nodes.add((bus, node))
        drives.append(DriveConfig(leg - 1, bus, node))
    if len(drives) != N_LEGS:
        raise s.error("drives", f"must name all {N_LEGS} legs", sorted(d.leg + 1 for d in drives))

    ctrl_hb_ms = s.number("controller_heartbeat_ms", 10, gt=0, le=HEARTBEAT_MAX_MS)
    consumer_ms = s.number("drive_consumer_timeout_ms", 80, gt=0, le=TIMEOUT_MAX_MS)
    if consumer_ms < CONSUMER_MIN_HEARTBEATS * ctrl_hb_ms:  # a late heartbeat must not fault the drives
        raise s.error("drive_consumer_timeout_ms",
                      f"must be at least {CONSUMER_MIN_HEARTBEATS}x controller_heartbeat_ms", consumer_ms)
    ctrl_hb, consumer = ctrl_hb_ms / 1000, consumer_ms / 1000
    drive_hb = s.number("drive_heartbeat_ms", 10, gt=0, le=HEARTBEAT_MAX_MS) / 1000
    drive_to = s.number("drive_heartbeat_timeout_ms", 50, gt=0, le=TIMEOUT_MAX_MS) / 1000
    if drive_to <= drive_hb:
        raise s.error("drive_heartbeat_timeout_ms", "must exceed drive_heartbeat_ms", drive_to * 1000)
    qs = s.integer("quick_stop_option", 2)
    if qs not in QUICK_STOP_OPTIONS:
        raise s.error("quick_stop_option", "must be a CiA 402 option code the drives implement: 1-4 (then Switch "
                      "on disabled) or 5-8 (stay in Quick stop active); 0 (coast, no braking) is refused", qs)
    eds = base_dir / s.string("eds", "leg_drive.eds")
    if not eds.is_file():
        raise s.error("eds", "file not found", str(eds))
    return CanConfig(
        buses=tuple(buses),
        drives=tuple(sorted(drives, key=lambda d: d.leg)),
        eds_path=eds,
        controller_node_id=ctrl,
        controller_heartbeat_s=ctrl_hb,
        drive_heartbeat_s=drive_hb,
        drive_heartbeat_timeout_s=drive_to,
        drive_consumer_timeout_s=consumer,
        tpdo_deadline_fraction=s.number("tpdo_deadline_fraction", 0.65, gt=0, lt=1),
        tpdo_wait=s.string("tpdo_wait", "block", choices=TPDO_WAITS),
        tpdo_missing_limit=s.integer("tpdo_missing_limit", 3, ge=1, le=TPDO_MISSING_MAX),
        quick_stop_option=qs,
        max_bus_load=s.number("max_bus_load", CIA_MAX_LOAD, gt=0, le=1),
        file=s.file,
    )


def load_can_config(devices_yaml: str | Path) -> CanConfig:
    """Read the `can:` section of config/devices.yaml."""
    path = Path(devices_yaml)
    root = load_yaml(path)
    return parse_can_section(root.section("can"), path.parent)
