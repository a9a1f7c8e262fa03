"""Client of the daemon's control socket: one JSON-line request, one JSON-line reply.

Exit codes (the CLI's, which scripts can rely on):
    0  the request succeeded (for `status`: the daemon answered)
    1  refused or failed (wrong state, unauthorised, the loop did not confirm, an e-stop latched...)
    2  usage or configuration error (bad arguments, an experiment file that does not validate)
    3  the daemon is not reachable (no socket, connection refused, no reply in time)
"""

from __future__ import annotations

import json
import socket
from typing import Any

from rtcontrol.core.errors import RtControlError

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_UNREACHABLE = 0, 1, 2, 3
DEFAULT_TIMEOUT_S = 15.0


class Unreachable(RtControlError):
    """The daemon's socket could not be reached, or it did not answer in time."""


def request(socket_path: str, req: dict[str, Any], timeout_s: float = DEFAULT_TIMEOUT_S) -> dict[str, Any]:
    """Send one request, return the daemon's reply (a dict with "ok"). Raises Unreachable."""
    line = (json.dumps(req) + "\n").encode()
    return json.loads(raw_request(socket_path, line, timeout_s))


def raw_request(socket_path: str, line: bytes, timeout_s: float = DEFAULT_TIMEOUT_S) -> bytes:
    """Send raw bytes (tests send malformed lines), return the first reply line."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(socket_path)
        except (FileNotFoundError, ConnectionRefusedError, PermissionError) as exc:
            raise Unreachable(f"cannot reach the daemon at {socket_path}: {exc.strerror}") from None
        try:
            sock.sendall(line)
            buf = b""
            while b"\n" not in buf:
                chunk = sock.recv(65536)
                if not chunk:
                    raise Unreachable(f"{socket_path}: the daemon closed the connection without a reply")
                buf += chunk
        except TimeoutError:
            raise Unreachable(f"{socket_path}: no reply within {timeout_s:g} s") from None
        except OSError as exc:
            raise Unreachable(f"{socket_path}: {exc}") from None
        return buf.split(b"\n", 1)[0]
    finally:
        sock.close()


def exit_code(reply: dict[str, Any]) -> int:
    if reply.get("ok"):
        return EXIT_OK
    return EXIT_USAGE if reply.get("code") in ("invalid", "config") else EXIT_REFUSED
