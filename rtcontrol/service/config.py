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
    file: str = "<defaults>"

    @classmethod
    def load(cls, config_dir: Path) -> ServiceConfig:
        path = Path(config_dir) / "service.yaml"
        if not path.exists():
            return cls()
        s = load_yaml(path)
        s.reject_unknown({"socket", "socket_mode", "socket_group", "motion_group", "runs_dir", "max_request_bytes"})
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
        return cls(
            socket=s.string("socket", DEFAULT_SOCKET),
            socket_mode=mode,
            runs_dir=s.string("runs_dir", DEFAULT_RUNS),
            max_request_bytes=s.integer("max_request_bytes", 4096, ge=256, le=1 << 20),
            file=s.file,
            **groups,
        )

    def override(self, socket_path: str | None, runs_dir: str | None) -> ServiceConfig:
        return dataclasses.replace(self, socket=socket_path or self.socket, runs_dir=runs_dir or self.runs_dir)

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
