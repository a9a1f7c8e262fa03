"""The control socket itself: bind it safely, accept with the peer's credentials, frame JSON lines, send replies.

Non-blocking, on one selector: `poll()` accepts and reads for at most one tick and hands every complete
line to the service; a line longer than service.yaml `max_request_bytes` is answered here, and a
connection whose partial line grows beyond it is answered and closed.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from rtcontrol.core.errors import RtControlError
from rtcontrol.service.config import ServiceConfig
from rtcontrol.service.peers import Peer, peer_credentials


@dataclass
class Client:
    sock: socket.socket
    peer: Peer
    buf: bytearray = field(default_factory=bytearray)
    out: bytearray = field(default_factory=bytearray)
    closing: bool = False


class SocketServer:
    """The listening socket and its connections. `on_drop(client)` is called for every connection that goes."""

    def __init__(self, cfg: ServiceConfig, on_drop: Callable[[Client], None]) -> None:
        self.cfg = cfg
        self.on_drop = on_drop
        self.sel = selectors.DefaultSelector()
        self.server: socket.socket | None = None
        self.clients: dict[int, Client] = {}

    def bind(self) -> None:
        path = Path(self.cfg.socket)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() or path.is_symlink():
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(path))
                raise RtControlError(f"{path}: another daemon is serving this socket")
            except (ConnectionRefusedError, FileNotFoundError):
                path.unlink(missing_ok=True)  # a stale socket from a killed daemon
            finally:
                probe.close()
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o177)  # never world-accessible between bind and chmod
        try:
            srv.bind(str(path))
        finally:
            os.umask(old)
        gid = self.cfg.gid("socket_group")
        if gid is not None:
            os.chown(path, -1, gid)
        os.chmod(path, self.cfg.socket_mode)
        srv.listen(16)
        srv.setblocking(False)
        self.sel.register(srv, selectors.EVENT_READ, None)
        self.server = srv

    def poll(self, timeout_s: float, on_line: Callable[[Client, bytes], None]) -> None:
        """Wait up to timeout_s; accept new connections, read, and call on_line for each request line."""
        for key, _ in self.sel.select(timeout_s):
            if key.data is None:
                self._accept()
            else:
                self._read(key.data, on_line)

    def _accept(self) -> None:
        assert self.server is not None
        try:
            conn, _ = self.server.accept()
        except BlockingIOError:
            return
        conn.setblocking(False)
        try:
            peer = peer_credentials(conn)
        except OSError:
            conn.close()
            return
        c = Client(conn, peer)
        self.clients[conn.fileno()] = c
        self.sel.register(conn, selectors.EVENT_READ, c)

    def _read(self, c: Client, on_line: Callable[[Client, bytes], None]) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self.drop(c)
            return
        c.buf += data
        limit = self.cfg.max_request_bytes
        while not c.closing:
            nl = c.buf.find(b"\n")
            if nl < 0:
                if len(c.buf) > limit:
                    self.reply(c, {}, {"ok": False, "code": "invalid",
                                       "error": f"request longer than {limit} bytes"})
                    c.buf.clear()
                    c.closing = True
                break
            line = bytes(c.buf[:nl])
            del c.buf[: nl + 1]
            if len(line) > limit:
                self.reply(c, {}, {"ok": False, "code": "invalid", "error": f"request longer than {limit} bytes"})
                continue
            if line.strip():
                on_line(c, line)

    def reply(self, c: Client, req: dict, reply: dict) -> None:
        """Send `reply` to `req` (its "id" and "cmd" echoed) as one JSON line."""
        if "id" in req:
            reply["id"] = req["id"]
        if "cmd" in req and "cmd" not in reply:
            reply["cmd"] = req["cmd"]
        c.out += (json.dumps(reply, sort_keys=True, default=str) + "\n").encode()
        self._flush(c)

    def _flush(self, c: Client) -> None:
        try:
            while c.out:
                n = c.sock.send(c.out)
                del c.out[:n]
        except BlockingIOError:
            return
        except OSError:
            c.out.clear()
            self.drop(c)
            return
        if c.closing and not c.out:
            self.drop(c)

    def drop(self, c: Client) -> None:
        if self.clients.pop(c.sock.fileno(), None) is not None:
            with contextlib.suppress(Exception):
                self.sel.unregister(c.sock)
            c.sock.close()
        self.on_drop(c)

    def drop_all(self) -> None:
        for c in list(self.clients.values()):
            self.drop(c)

    def close(self) -> None:
        """Stop listening and remove the socket file."""
        if self.server is not None:
            self.sel.unregister(self.server)
            self.server.close()
            self.server = None
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.cfg.socket)
