"""service.yaml: the control socket (path, mode, group), who may command motion, the runs folder.

Read by the daemon and by the socket clients (`rtcontrol status --config DIR` looks at the socket the
daemon started with that folder serves), so it imports nothing of the loop.
"""

from __future__ import annotations

import dataclasses
import grp
from dataclasses import dataclass
from pathlib import Path

from rtcontrol.core.config import load_yaml
from rtcontrol.core.errors import ConfigError

DEFAULT_SOCKET = "/run/rtcontrol/control.sock"
DEFAULT_RUNS = "/var/lib/rtcontrol/runs"


@dataclass(frozen=True)
class ServiceConfig:
    """service.yaml, validated (docs/service.md); the defaults when the folder has none."""

    socket: str = DEFAULT_SOCKET
    socket_mode: int = 0o660
    socket_group: str | None = None  # group owning the socket: who may connect (None: the daemon's group)
    motion_group: str | None = None  # who may command motion besides root and the daemon's user
    runs_dir: str = DEFAULT_RUNS
    max_request_bytes: int = 4096
    max_connections: int = 256  # in total; beyond it only an `estop` line is served (docs/service.md)
    max_connections_per_user: int = 16  # per peer uid
    idle_timeout_s: float = 60.0  # a connection with nothing asked and nothing pending is closed after this
    max_reply_backlog_bytes: int = 1 << 18  # a reader that leaves more unread than this is dropped
    max_experiment_bytes: int = 1 << 20  # `start` refuses a larger experiment file
    file: str = "<defaults>"

    def __post_init__(self) -> None:
        check_socket_path(self.socket, self.file, "socket")
        check_folder_path(self.runs_dir, self.file, "runs_dir")

    @classmethod
    def load(cls, config_dir: Path) -> ServiceConfig:
        path = Path(config_dir) / "service.yaml"
        if not path.exists():
            return cls()
        s = load_yaml(path)
        s.reject_unknown({"socket", "socket_mode", "socket_group", "motion_group", "runs_dir", "max_request_bytes",
                          "max_connections", "max_connections_per_user", "idle_timeout_s",
                          "max_reply_backlog_bytes", "max_experiment_bytes"})
        mode = s.raw("socket_mode", 0o660)
        if isinstance(mode, str):
            try:
                mode = int(mode, 8)
            except ValueError:
                raise s.error("socket_mode", "must be an octal mode like \"0660\"", mode) from None
        if not isinstance(mode, int) or isinstance(mode, bool) or not 0 <= mode <= 0o777:
            raise s.error("socket_mode", "must be an octal mode like \"0660\"", mode)
        groups = {}
        for key in ("socket_group", "motion_group"):
            g = s.raw(key, None)
            if g is not None and (not isinstance(g, str) or not g):
                raise s.error(key, "must be a group name or null", g)
            groups[key] = g
        sock = s.string("socket", DEFAULT_SOCKET)
        check_socket_path(sock, s.file, "socket")
        if not sock.startswith("/"):
            raise s.error("socket", "must be an absolute path (the daemon and its clients agree on it)", sock)
        return cls(
            socket=sock,
            socket_mode=mode,
            runs_dir=s.string("runs_dir", DEFAULT_RUNS),
            max_request_bytes=s.integer("max_request_bytes", 4096, ge=256, le=1 << 20),
            max_connections=s.integer("max_connections", 256, ge=4, le=1 << 16),
            max_connections_per_user=s.integer("max_connections_per_user", 16, ge=1, le=1 << 16),
            idle_timeout_s=s.number("idle_timeout_s", 60.0, ge=0.5, le=24 * 3600),
            max_reply_backlog_bytes=s.integer("max_reply_backlog_bytes", 1 << 18, ge=1 << 14, le=1 << 28),
            max_experiment_bytes=s.integer("max_experiment_bytes", 1 << 20, ge=1 << 10, le=1 << 30),
            file=s.file,
            **groups,
        )

    def override(self, socket_path: str | None, runs_dir: str | None) -> ServiceConfig:
        """--socket / --runs in place of service.yaml's (checked the same way; None keeps the file's)."""
        if socket_path is not None:
            check_socket_path(socket_path, "command line", "--socket")
        if runs_dir is not None:
            check_folder_path(runs_dir, "command line", "--runs")
        return dataclasses.replace(self, socket=self.socket if socket_path is None else socket_path,
                                   runs_dir=self.runs_dir if runs_dir is None else runs_dir)

    def gid(self, key: str) -> int | None:
        name = getattr(self, key)
        if name is None:
            return None
        try:
            return grp.getgrnam(name).gr_gid
        except KeyError:
            raise ConfigError(self.file, key, "no such group on this host", name) from None

    def check_runtime(self) -> str:
        """Groups exist; returns a one-line summary (check-config)."""
        self.gid("socket_group")
        self.gid("motion_group")
        return (f"socket {self.socket} mode {self.socket_mode:04o} group {self.socket_group or '(daemon)'}, "
                f"motion {self.motion_group or 'root only'}, runs in {self.runs_dir}")


_SUN_PATH_MAX = 107  # sockaddr_un.sun_path holds 108 bytes with the terminating NUL


def check_socket_path(value: object, file: str, key: str) -> None:
    """A path a Unix socket can be bound at: a non-empty string, no NUL, not a folder, short enough."""
    check_folder_path(value, file, key)
    assert isinstance(value, str)
    if value.endswith("/") or Path(value).name in ("", ".", ".."):
        raise ConfigError(file, key, "must name a socket file, not a folder", value)
    if len(value.encode("utf-8", "surrogateescape")) > _SUN_PATH_MAX:
        raise ConfigError(file, key, f"longer than a Unix socket path may be ({_SUN_PATH_MAX} bytes)", value)


def check_folder_path(value: object, file: str, key: str) -> None:
    """A usable path: a non-empty string without NUL or newline (a log line and the kernel both need that)."""
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(file, key, "must be a non-empty path", value)
    if "\0" in value or "\n" in value:
        raise ConfigError(file, key, "must not contain NUL or newline characters", value)
