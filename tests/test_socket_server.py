"""The control socket's server and client under hostile local load, in-process (no daemon, no loop):
floods of connections, descriptor exhaustion, idle and slow readers, and what is at the socket path.

Behaviour only: no assertion on speed; every wait is a bounded loop of polls.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import threading
import time
from pathlib import Path

import pytest

from rtcontrol.core.errors import ConfigError, RtControlError
from rtcontrol.service import client
from rtcontrol.service.config import ServiceConfig
from rtcontrol.service.server import Client, SocketServer


class Harness:
    """A SocketServer whose service answers every line: `estop` and `status` get a reply of `reply_bytes`."""

    def __init__(self, path: Path, reply_bytes: int = 100, **cfg: object) -> None:
        self.cfg = ServiceConfig(socket=str(path), socket_mode=0o666, **cfg)  # type: ignore[arg-type]
        self.lines: list[tuple[int, bytes]] = []
        self.dropped: list[Client] = []
        self.server = SocketServer(self.cfg, on_drop=self.dropped.append)
        self.server.bind()
        self.pad = "x" * reply_bytes

    def on_line(self, c: Client, line: bytes) -> None:
        self.lines.append((c.peer.uid, line))
        req = json.loads(line)
        self.server.reply(c, req, {"ok": True, "pad": self.pad})

    def poll(self, times: int = 1, timeout_s: float = 0.01) -> None:
        for _ in range(times):
            self.server.poll(timeout_s, self.on_line)

    def until(self, pred, what: str, timeout_s: float = 30.0) -> None:  # noqa: ANN001
        deadline = time.monotonic() + timeout_s
        while not pred():
            assert time.monotonic() < deadline, f"timed out: {what}"
            self.poll()

    def close(self) -> None:
        self.server.drop_all()
        self.server.close()


@pytest.fixture
def sock_path(tmp_path: Path) -> Path:
    return tmp_path / "c.sock"


def _connect(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(path))
    return s


def _reply(h: Harness, s: socket.socket) -> bytes:
    """The first reply line on `s`, polling the server meanwhile."""
    s.setblocking(False)
    buf = b""

    def got() -> bool:
        nonlocal buf
        with contextlib.suppress(BlockingIOError):
            buf += s.recv(65536)
        return b"\n" in buf

    h.until(got, "a reply")
    return buf.split(b"\n", 1)[0]


def _estops(h: Harness) -> int:
    return sum(1 for _, line in h.lines if b'"estop"' in line)


def test_pending_connections_are_accepted_in_batches_not_one_per_wake_up(sock_path: Path) -> None:
    h = Harness(sock_path, max_connections=512, max_connections_per_user=512)
    try:
        socks = [_connect(sock_path) for _ in range(300)]  # more than the old backlog of 16
        h.poll()
        assert len(h.server.clients) == 256  # a batch per wake-up: then the lines and the tick run
        h.poll()
        assert len(h.server.clients) == 300
        for s in socks:
            s.close()
    finally:
        h.close()


def test_a_flood_over_the_limits_still_lets_an_estop_through(sock_path: Path) -> None:
    h = Harness(sock_path, max_connections=8, max_connections_per_user=4)
    try:
        idle = [_connect(sock_path) for _ in range(200)]  # the same user: far over both limits
        h.poll(3)
        assert sum(1 for c in h.server.clients.values() if not c.overflow) == 4  # per-user limit
        assert len(h.server.clients) <= 4 + 64  # the over-limit ones are bounded too
        e = _connect(sock_path)
        e.sendall(b'{"cmd": "estop", "id": 1}\n')
        other = _connect(sock_path)
        other.sendall(b'{"cmd": "status"}\n')
        h.until(lambda: _estops(h) == 1, "the estop over the limit")
        assert json.loads(e.recv(65536))["id"] == 1
        busy = json.loads(_reply(h, other))
        assert busy["ok"] is False and busy["code"] == "busy" and "estop" in busy["error"]
        assert not any(b"status" in line for _, line in h.lines)  # only an e-stop is served over the limit
        for s in (*idle, e, other):
            s.close()
    finally:
        h.close()


def test_idle_connections_are_closed(sock_path: Path) -> None:
    h = Harness(sock_path, idle_timeout_s=0.5)
    try:
        s = _connect(sock_path)
        h.poll()
        assert len(h.server.clients) == 1
        h.until(lambda: not h.server.clients, "the idle connection closed")
        s.settimeout(30)
        assert s.recv(10) == b""  # closed by the server
        s.close()
    finally:
        h.close()


def test_running_out_of_descriptors_does_not_stop_the_server(sock_path: Path, monkeypatch) -> None:  # noqa: ANN001
    h = Harness(sock_path)
    try:
        real = h.server.server
        assert real is not None and h.server.spare_fd is not None

        class Exhausted:
            """accept() fails with EMFILE `fails` times, as when the process has no descriptor left."""

            def __init__(self, fails: int) -> None:
                self.fails = fails

            def accept(self) -> tuple[socket.socket, object]:
                if self.fails > 0:
                    self.fails -= 1
                    raise OSError(errno.EMFILE, os.strerror(errno.EMFILE))
                return real.accept()

            def __getattr__(self, name: str) -> object:
                return getattr(real, name)

        h.server.server = Exhausted(1)  # type: ignore[assignment]
        e = _connect(sock_path)
        e.sendall(b'{"cmd": "estop"}\n')
        h.until(lambda: _estops(h) == 1, "the estop taken with the spare descriptor")
        assert h.server.counters["accept_EMFILE"] == 1
        h.until(lambda: h.server.spare_fd is not None, "the spare descriptor taken back")
        h.server.server = Exhausted(10**9)  # type: ignore[assignment]  # nothing helps: back off, keep serving
        s = _connect(sock_path)
        for _ in range(5):
            h.poll()
        assert h.server.accept_paused_until > 0  # backing off, not spinning or dying
        h.server.server = real
        s.sendall(b'{"cmd": "status"}\n')
        h.until(lambda: any(b"status" in line for _, line in h.lines), "accepting again after the back-off")
        s.close()
        e.close()
    finally:
        h.close()


def test_a_slow_reader_is_dropped_and_does_not_hold_up_an_estop(sock_path: Path) -> None:
    h = Harness(sock_path, reply_bytes=4000, max_reply_backlog_bytes=1 << 16)
    try:
        slow = _connect(sock_path)
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.setblocking(False)
        sent = 0
        flood = b'{"cmd": "status"}\n' * 2000
        deadline = time.monotonic() + 30
        while sent < len(flood) and slow.fileno() >= 0 and time.monotonic() < deadline:
            try:
                sent += slow.send(flood[sent:])
            except BlockingIOError:
                pass
            except OSError:
                break
            h.poll()
            if any(c is not None for c in h.dropped):
                break
        h.until(lambda: h.server.counters["slow_reader"] == 1, "the slow reader dropped")
        assert all(len(c.out) <= (1 << 16) for c in h.server.clients.values())
        e = _connect(sock_path)
        e.sendall(b'{"cmd": "estop"}\n')
        h.until(lambda: _estops(h) == 1, "the estop")
        slow.close()
        e.close()
    finally:
        h.close()


def test_an_estop_is_handled_before_other_connections_pipelines(sock_path: Path) -> None:
    h = Harness(sock_path, reply_bytes=10)
    try:
        busy = [_connect(sock_path) for _ in range(4)]
        h.poll()
        for s in busy:
            s.sendall(b'{"cmd": "status"}\n' * 200)
        e = _connect(sock_path)
        e.sendall(b'{"cmd": "estop"}\n')
        time.sleep(0.2)  # everything is queued before the next wake-up (the order below is the server's)
        h.poll()
        first = [line for _, line in h.lines]
        assert b'"estop"' in first[0], first[:3]
        for s in (*busy, e):
            s.close()
    finally:
        h.close()


def test_bind_never_removes_what_is_not_a_socket(tmp_path: Path) -> None:
    precious = tmp_path / "precious.txt"
    precious.write_text("keep me")
    with pytest.raises(RtControlError, match="not a socket"):
        SocketServer(ServiceConfig(socket=str(precious)), on_drop=lambda c: None).bind()
    assert precious.read_text() == "keep me"
    link = tmp_path / "link.sock"
    link.symlink_to(precious)
    with pytest.raises(RtControlError, match="symbolic link"):
        SocketServer(ServiceConfig(socket=str(link)), on_drop=lambda c: None).bind()
    assert link.is_symlink() and precious.read_text() == "keep me"
    # a stale socket (its daemon was killed) is replaced
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()
    srv = SocketServer(ServiceConfig(socket=str(stale)), on_drop=lambda c: None)
    srv.bind()
    srv.close()
    assert not stale.exists()


@pytest.mark.parametrize("text, match", [
    ('socket: ""\n', "non-empty"),
    ("socket: relative.sock\n", "absolute"),
    ("socket: /run/rtcontrol/\n", "folder"),
    (f"socket: /{'x' * 120}.sock\n", "longer"),
    ("socket: 5\n", "string"),
    ('runs_dir: ""\n', "non-empty"),
    ("max_connections: 0\n", "max_connections"),
    ("idle_timeout_s: 0\n", "idle_timeout_s"),
])
def test_nonsense_socket_settings_are_refused(tmp_path: Path, text: str, match: str) -> None:
    (tmp_path / "service.yaml").write_text(text)
    with pytest.raises(ConfigError, match=match):
        ServiceConfig.load(tmp_path)


def test_override_paths_are_checked() -> None:
    with pytest.raises(ConfigError, match="--socket"):
        ServiceConfig().override("", None)
    with pytest.raises(ConfigError, match="--runs"):
        ServiceConfig().override(None, "a\0b")


def test_the_client_retries_a_full_backlog(tmp_path: Path) -> None:
    """A listener that does not accept yet, its backlog full (a flood): the client waits its turn, no traceback."""
    path = tmp_path / "full.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(path))
    srv.listen(0)
    fillers = []
    for _ in range(64):  # fill the backlog: a non-blocking connect now fails with EAGAIN
        f = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        f.setblocking(False)
        try:
            f.connect(str(path))
        except BlockingIOError:
            f.close()
            break
        fillers.append(f)
    else:
        pytest.fail("the backlog never filled")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(5)
    with pytest.raises(BlockingIOError):  # what the old client let through as a traceback
        probe.connect(str(path))
    probe.close()

    def serve() -> None:
        time.sleep(0.5)
        for f in fillers:
            f.close()
        while True:
            conn, _ = srv.accept()
            data = conn.recv(4096)
            if b"estop" in data:
                conn.sendall(b'{"ok": true, "state": "ESTOP"}\n')
                conn.close()
                return
            conn.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    assert client.request(str(path), {"cmd": "estop"}, timeout_s=30) == {"ok": True, "state": "ESTOP"}
    t.join(30)
    srv.close()


def test_the_client_gives_up_on_a_stale_socket_quickly(tmp_path: Path) -> None:
    path = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(path))
    s.close()
    with pytest.raises(client.Unreachable, match="refused"):
        client.request(str(path), {"cmd": "status"}, timeout_s=30)
