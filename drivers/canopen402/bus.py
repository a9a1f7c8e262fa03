"""Open the python-can buses named in the `can:` config (any interface: socketcan, virtual, inproc, ...)."""

from __future__ import annotations

import can

from drivers.canbus_inproc import InprocBus
from drivers.canbus_local import LocalCanBus
from drivers.canopen402.config import BusConfig, CanConfig
from rtcontrol.core.errors import DriverError


class CanBusOpenError(DriverError):
    """python-can could not open a configured bus (missing interface, no such device...)."""


def open_bus(cfg: BusConfig, *, receive_own_messages: bool = False) -> can.BusABC:
    kwargs = dict(cfg.options)
    if cfg.interface not in ("socketcan", "virtual", "inproc", "localcan"):
        kwargs.setdefault("bitrate", cfg.bitrate)  # socketcan's bitrate is set with `ip link`
    try:
        if cfg.interface == "inproc":  # drivers.canbus_inproc: same-process bus, no entry point needed
            return InprocBus(cfg.channel, receive_own_messages=receive_own_messages, **kwargs)
        if cfg.interface == "localcan":  # drivers.canbus_local: across processes on one host, without AF_CAN
            return LocalCanBus(cfg.channel, receive_own_messages=receive_own_messages, **kwargs)
        return can.Bus(
            interface=cfg.interface, channel=cfg.channel, receive_own_messages=receive_own_messages, **kwargs
        )
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise CanBusOpenError(f"CAN bus {cfg.name}: cannot open {cfg.interface}:{cfg.channel}: {exc}") from exc


def open_buses(cfg: CanConfig) -> list[can.BusABC]:
    """One bus per configured channel, in config order; closes what it opened if one fails."""
    opened: list[can.BusABC] = []
    try:
        for b in cfg.buses:
            opened.append(open_bus(b))
    except CanBusOpenError:
        for bus in opened:
            bus.shutdown()
        raise
    return opened
