"""The cross-process CAN channel of the two-process SIGKILL drill: SocketCAN vcan, localcan or udp_multicast.

SocketCAN vcan0..2 when the kernel has them (a lab PC, the VM of tests/vcan); elsewhere `localcan`
(drivers/canbus_local.py: Unix datagram sockets, one system call per frame, and the kernel's stamp of
each frame's send, as vcan's, so the wire listener times the wire and not its own reads), on channels
named per drill; or, asked for, python-can's `udp_multicast` interface (loopback multicast; needs
msgpack; 25-40 us a frame, too slow for 1 kHz), one group and one UDP port per bus, chosen at random
per drill so concurrent runs on one host do not hear each other (a udp_multicast socket receives every
group joined on its port, hence distinct ports).
"""

from __future__ import annotations

import errno
import random
import socket

from rtcontrol.runs.sim.process import VCAN_CHANNELS, vcan_missing


def vcan_available() -> bool:
    return vcan_missing(VCAN_CHANNELS) is None


def localcan_available() -> bool:
    return hasattr(socket, "AF_UNIX")


def udp_multicast_available() -> bool:
    try:
        import msgpack  # noqa: F401 - optional: python-can's udp_multicast packs frames with it
    except ImportError:
        return False
    return True


def cross_process_interface(prefer: str = "auto") -> str | None:
    """'socketcan' (vcan0..2 present), 'localcan', 'udp_multicast' (msgpack installed), or None; `prefer`
    forces one."""
    if prefer == "socketcan":
        return "socketcan" if vcan_available() else None
    if prefer == "localcan":
        return "localcan" if localcan_available() else None
    if prefer == "udp_multicast":
        return "udp_multicast" if udp_multicast_available() else None
    if prefer != "auto":
        raise ValueError(f"unknown CAN interface {prefer!r} (auto, socketcan, localcan, udp_multicast)")
    if vcan_available():
        return "socketcan"
    if localcan_available():  # its frames carry their send stamps (SO_TIMESTAMPNS), as vcan's
        return "localcan"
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
