"""The cross-process CAN channel of the two-process SIGKILL drill: SocketCAN vcan or udp_multicast.

SocketCAN vcan0..2 when the kernel has them (a lab PC, the VM of tests/vcan); elsewhere python-can's
`udp_multicast` interface (loopback multicast; needs msgpack), one group and one UDP port per bus,
chosen at random per drill so concurrent runs on one host do not hear each other (a udp_multicast
socket receives every group joined on its port, hence distinct ports).
"""

from __future__ import annotations

import errno
import random
import socket

from rtcontrol.runs.sim.process import VCAN_CHANNELS, vcan_missing


def vcan_available() -> bool:
    return vcan_missing(VCAN_CHANNELS) is None


def udp_multicast_available() -> bool:
    try:
        import msgpack  # noqa: F401 - optional: python-can's udp_multicast packs frames with it
    except ImportError:
        return False
    return True


def cross_process_interface(prefer: str = "auto") -> str | None:
    """'socketcan' (vcan0..2 present), 'udp_multicast' (msgpack installed), or None; `prefer` forces one."""
    if prefer == "socketcan":
        return "socketcan" if vcan_available() else None
    if prefer == "udp_multicast":
        return "udp_multicast" if udp_multicast_available() else None
    if prefer != "auto":
        # not localcan (drivers/canbus_local.py): its frames are stamped when a receiver reads them, so
        # the listener would time its own scheduling, not the wire (SocketCAN and udp_multicast: the kernel)
        raise ValueError(f"unknown CAN interface {prefer!r} (auto, socketcan, udp_multicast)")
    if vcan_available():
        return "socketcan"
    return "udp_multicast" if udp_multicast_available() else None


def free_udp_ports(n: int, rng: random.Random) -> list[int]:
    """n consecutive UDP ports nobody has bound (a bind without SO_REUSEADDR fails on a bound port)."""
    for _ in range(200):
        base = rng.randrange(20000, 60000 - n)
        ok = True
        for p in range(base, base + n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(("", p))
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise
                ok = False
            finally:
                s.close()
            if not ok:
                break
        if ok:
            return list(range(base, base + n))
    raise RuntimeError("no free UDP ports for the udp_multicast buses")
