"""A tiny sd_notify(3) client: datagrams to $NOTIFY_SOCKET (a path, or '@name' for the abstract namespace).

Messages are newline-separated KEY=VALUE assignments (READY=1, STATUS=..., WATCHDOG=1, STOPPING=1).
Outside systemd ($NOTIFY_SOCKET unset) every call is a no-op that returns False.

The watchdog interval comes from $WATCHDOG_USEC. systemd also sets $WATCHDOG_PID to the main PID;
the pings here come from the daemon's service process (a child of the main PID), which is why the
unit sets NotifyAccess=all, and why `watchdog_usec()` does not insist that WATCHDOG_PID is us.
"""

from __future__ import annotations

import os
import socket


def _address(value: str) -> str | bytes:
    if value.startswith("@"):
        return b"\0" + value[1:].encode()  # abstract namespace
    return value


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        self.address = _address(addr) if addr else None
        self.sock: socket.socket | None = None
        self.failures = 0
        if self.address is not None:
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self.sock.setblocking(False)  # a full receiver queue drops a message, never stalls the service

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    def notify(self, *assignments: str) -> bool:
        """Send one datagram with the given KEY=VALUE lines; False when disabled or refused."""
        if self.sock is None:
            return False
        try:
            self.sock.sendto("\n".join(assignments).encode(), self.address)  # type: ignore[arg-type]
            return True
        except OSError:
            self.failures += 1
            return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def watchdog_usec(environ: dict[str, str] | None = None) -> int:
    """$WATCHDOG_USEC as an int (0: no watchdog configured or malformed)."""
    env = os.environ if environ is None else environ
    try:
        value = int(env.get("WATCHDOG_USEC", "0"))
    except ValueError:
        return 0
    return value if value > 0 else 0


class WatchdogGate:
    """Decides when to send WATCHDOG=1: every `interval_s`, and only if the loop's heartbeat moved since
    the last ping and the loop is healthy. A stalled or crashed loop therefore stops the pings, and
    systemd (WatchdogSec) kills and restarts the service."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self.last_ping = -1e18
        self.last_heartbeat: int | None = None

    def due(self, now_s: float, heartbeat: int, healthy: bool) -> bool:
        if self.interval_s <= 0 or now_s - self.last_ping < self.interval_s:
            return False
        if not healthy or heartbeat == self.last_heartbeat:
            return False
        self.last_ping = now_s
        self.last_heartbeat = heartbeat
        return True
