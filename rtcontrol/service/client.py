"""Client of the daemon's control socket: one JSON-line request, one JSON-line reply.

Exit codes (the CLI's, which scripts can rely on):
    0  the request succeeded (for `status`: the daemon answered)
    1  refused or failed (wrong state, unauthorised, the loop did not confirm, an e-stop latched...)
    2  usage or configuration error (bad arguments, an experiment file that does not validate)
    3  the daemon is not reachable (no socket, connection refused, no reply in time)
"""

from __future__ import annotations

import errno
import json
import os
import socket
import stat
import time
from typing import Any

from rtcontrol.core.errors import RtControlError

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_UNREACHABLE = 0, 1, 2, 3
DEFAULT_TIMEOUT_S = 15.0
CONNECT_RETRY_S = 10.0  # at most this long (and never past the timeout) retrying a full backlog
REFUSED_RETRY_S = 0.5
_BACKOFF_S = (0.001, 0.002, 0.005, 0.01, 0.02)  # short: a flood competes for the freed backlog slots


class Unreachable(RtControlError):
    """The daemon's socket could not be reached, or it did not answer in time."""


def request(socket_path: str, req: dict[str, Any], timeout_s: float = DEFAULT_TIMEOUT_S) -> dict[str, Any]:
    """Send one request, return the daemon's reply (a dict with "ok"). Raises Unreachable."""
    line = (json.dumps(req) + "\n").encode()
    return json.loads(raw_request(socket_path, line, timeout_s))


def raw_request(socket_path: str, line: bytes, timeout_s: float = DEFAULT_TIMEOUT_S) -> bytes:
    """Send raw bytes (tests send malformed lines), return the first reply line."""
    sock = _connect(socket_path, timeout_s)
    try:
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


def _connect(socket_path: str, timeout_s: float) -> socket.socket:
    """A connected socket. A full listen backlog (EAGAIN, or ECONNREFUSED while the socket file is there and
    a daemon is serving it: a flood of other connections) is retried with a short, growing, bounded backoff,
    so that `rtcontrol estop` gets in as soon as the daemon accepts again. (Linux answers a full AF_UNIX
    backlog with EAGAIN; ECONNREFUSED is mostly a stale socket, so that is retried only briefly.)"""
    t0 = time.monotonic()
    deadline = t0 + min(timeout_s, CONNECT_RETRY_S)
    refused_deadline = t0 + min(timeout_s, REFUSED_RETRY_S)
    attempt = 0
    while True:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout_s)
        try:
            sock.connect(socket_path)
            return sock
        except (BlockingIOError, ConnectionRefusedError, InterruptedError) as exc:
            sock.close()
            busy = exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR)
            if not busy and not _is_socket(socket_path):
                raise Unreachable(f"cannot reach the daemon at {socket_path}: {exc.strerror}") from None
            if time.monotonic() >= (deadline if busy else refused_deadline):
                why = "the daemon's connection queue stayed full" if busy else exc.strerror
                raise Unreachable(f"cannot reach the daemon at {socket_path}: {why}") from None
        except TimeoutError:
            sock.close()
            raise Unreachable(f"cannot reach the daemon at {socket_path}: no connection within {timeout_s:g} s") \
                from None
        except (FileNotFoundError, PermissionError, OSError) as exc:
            sock.close()
            raise Unreachable(f"cannot reach the daemon at {socket_path}: {exc.strerror or exc}") from None
        time.sleep(_BACKOFF_S[min(attempt, len(_BACKOFF_S) - 1)])
        attempt += 1


def _is_socket(path: str) -> bool:
    try:
        return stat.S_ISSOCK(os.stat(path).st_mode)
    except OSError:
        return False


def exit_code(reply: dict[str, Any]) -> int:
    if reply.get("ok"):
        return EXIT_OK
    return EXIT_USAGE if reply.get("code") in ("invalid", "config") else EXIT_REFUSED
