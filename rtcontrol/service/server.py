"""The control socket itself: bind it safely, accept with the peer's credentials, frame JSON lines, send replies.

Non-blocking, on one selector, and built so that an `estop` gets through whatever other local users do
(docs/service.md, "Socket: limits"):

- every wake-up accepts all pending connections (a large backlog queues the rest in the kernel);
- connections are limited per peer uid and in total; one over a limit is still accepted, but it is
  served only an `estop` line (anything else is answered `busy` and closed), and only for a short grace;
- idle connections (nothing asked, nothing pending) are closed after service.yaml `idle_timeout_s`;
- accept() running out of descriptors (EMFILE/ENFILE) never ends the service: a spare descriptor is
  given up to take the connection (so an e-stop still gets in), the longest-idle connection of the
  busiest user is closed to make room, and accepting backs off briefly if nothing helps;
- a reader that leaves more than `max_reply_backlog_bytes` of replies unread is dropped (memory stays
  bounded); the lines of each wake-up are handled with a bounded number per connection, connections
  holding an `estop` line first.

`poll()` hands every complete line to the service; a line longer than `max_request_bytes` is answered
here, and a connection whose partial line grows beyond it is answered and closed.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import resource
import selectors
import socket
import stat
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from rtcontrol.core.errors import RtControlError
from rtcontrol.service.config import ServiceConfig
from rtcontrol.service.peers import Peer, peer_credentials

BACKLOG = 4096  # the kernel caps it at net.core.somaxconn; a flood waits there, not in our memory
ACCEPTS_PER_WAKE = 256  # then the lines and the tick (an e-stop's confirmation) run
LINES_PER_WAKE = 8  # per connection: one client's pipeline cannot hold the others (and an e-stop) back
OVERFLOW_GRACE_S = 2.0  # an over-limit connection has this long to send its `estop`
MAX_OVERFLOW = 64  # over-limit connections at once (each is short-lived: one e-stop line)
FD_RESERVE = 64  # descriptors kept for the run folders, can.log sockets, logging
ACCEPT_BACKOFF_S = 0.05
_READ_PAUSE_BYTES = 1 << 16  # stop reading a connection whose unhandled lines exceed this
_FD_ERRORS = (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM)


@dataclass(eq=False)
class Client:
    sock: socket.socket
    peer: Peer
    buf: bytearray = field(default_factory=bytearray)
    out: bytearray = field(default_factory=bytearray)
    closing: bool = False
    overflow: bool = False  # accepted over a limit: an `estop` line only, within OVERFLOW_GRACE_S
    served: bool = False  # an overflow connection whose e-stop was taken
    last_active: float = field(default_factory=time.monotonic)
    writing: bool = False  # registered for EVENT_WRITE (replies waiting for the peer to read)


def is_estop_line(line: bytes) -> bool:
    """Whether a request line is an `estop` (the one request served on any connection, at any load)."""
    if b"estop" not in line:
        return False
    try:
        req = json.loads(line)
    except (UnicodeDecodeError, ValueError):
        return False
    return isinstance(req, dict) and req.get("cmd") == "estop"


class SocketServer:
    """The listening socket and its connections. `on_drop(client)` is called for every connection that goes;
    `waiting(client)` says whether a command of that connection still waits for the loop (never idle)."""

    def __init__(self, cfg: ServiceConfig, on_drop: Callable[[Client], None],
                 waiting: Callable[[Client], bool] | None = None, log: logging.Logger | None = None) -> None:
        self.cfg = cfg
        self.on_drop = on_drop
        self.waiting = waiting or (lambda c: False)
        self.log = log or logging.getLogger("rtcontrol.service")
        self.sel = selectors.DefaultSelector()
        self.server: socket.socket | None = None
        self.clients: dict[int, Client] = {}
        self.per_uid: Counter[int] = Counter()
        self.overflow: dict[int, Client] = {}  # over-limit connections by fd, oldest first (insertion order)
        self.backlogged: set[Client] = set()
        self.spare_fd: int | None = None
        self.accept_paused_until = 0.0
        self.next_sweep = 0.0
        self.max_total = cfg.max_connections
        self.counters: Counter[str] = Counter()  # refused/dropped, for the log and the tests

    # --- listening --------------------------------------------------------------------------
    def bind(self) -> None:
        """Listen at service.yaml `socket`. A stale socket is replaced; anything else there is refused."""
        path = Path(self.cfg.socket)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            st = None
        if st is not None:
            if not stat.S_ISSOCK(st.st_mode):
                kind = "a symbolic link" if stat.S_ISLNK(st.st_mode) else "a folder" if stat.S_ISDIR(
                    st.st_mode) else "a file that is not a socket"
                raise RtControlError(f"{path}: {kind} is in the way of the control socket; not touching it "
                                     "(remove it, or give another --socket / service.yaml socket)")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(path))
                raise RtControlError(f"{path}: another daemon is serving this socket")
            except (ConnectionRefusedError, FileNotFoundError):
                path.unlink(missing_ok=True)  # a stale socket from a killed daemon
            except BlockingIOError:  # its backlog is full: someone is serving it
                raise RtControlError(f"{path}: another daemon is serving this socket") from None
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
        srv.listen(BACKLOG)
        srv.setblocking(False)
        self.sel.register(srv, selectors.EVENT_READ, None)
        self.server = srv
        self._fit_descriptor_budget()
        self._take_spare()

    def _fit_descriptor_budget(self) -> None:
        """Raise the soft RLIMIT_NOFILE towards the hard one, and keep the connection limit below it."""
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        want = self.cfg.max_connections + MAX_OVERFLOW + FD_RESERVE
        if soft != resource.RLIM_INFINITY and soft < want:
            new = want if hard == resource.RLIM_INFINITY else min(want, hard)
            with contextlib.suppress(ValueError, OSError):
                resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
                soft = new
        if soft != resource.RLIM_INFINITY and soft < want:
            self.max_total = max(4, soft - MAX_OVERFLOW - FD_RESERVE)
            self.log.warning("control socket: %d descriptors allowed (RLIMIT_NOFILE): at most %d connections, "
                             "not %d", soft, self.max_total, self.cfg.max_connections)

    def _take_spare(self) -> None:
        if self.spare_fd is None:
            with contextlib.suppress(OSError):
                self.spare_fd = os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC)

    # --- one wake-up ------------------------------------------------------------------------
    def poll(self, timeout_s: float, on_line: Callable[[Client, bytes], None]) -> None:
        """Wait up to timeout_s; accept new connections, read, and call on_line for each request line."""
        now = time.monotonic()
        if self.server is not None and self.accept_paused_until and now >= self.accept_paused_until:
            self.accept_paused_until = 0.0
            with contextlib.suppress(KeyError, ValueError):
                self.sel.register(self.server, selectors.EVENT_READ, None)
        for key, mask in self.sel.select(0.0 if self.backlogged else timeout_s):
            if key.data is None:
                self._accept_all()
                continue
            c: Client = key.data
            if mask & selectors.EVENT_WRITE:
                self._flush(c)
            if mask & selectors.EVENT_READ and c.sock.fileno() in self.clients:
                self._read(c)
        self._handle_lines(on_line)
        now = time.monotonic()
        if now >= self.next_sweep:
            self.next_sweep = now + 0.25
            self._sweep(now)

    def _accept_all(self) -> None:
        assert self.server is not None
        for _ in range(ACCEPTS_PER_WAKE):
            try:
                conn, _ = self.server.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.ECONNABORTED, errno.EPROTO):
                    continue
                if exc.errno in _FD_ERRORS:
                    conn = self._accept_without_descriptors(exc)
                    if conn is None:
                        return
                else:
                    self.log.warning("control socket: accept failed (%s); backing off", exc)
                    self._pause_accepting()
                    return
            if self._admit(conn):
                return  # an e-stop came in: handle it now, accept the rest at the next wake-up

    def _accept_without_descriptors(self, exc: OSError) -> socket.socket | None:
        """accept() ran out of descriptors: make room, or give up the spare one to take this connection."""
        self.counters["accept_" + errno.errorcode.get(exc.errno or 0, "error")] += 1
        if self.counters["fd_warned"] == 0:
            self.counters["fd_warned"] += 1
            self.log.warning("control socket: out of descriptors (%s, %d connections): closing idle ones",
                             exc.strerror, len(self.clients))
        self._evict_one(time.monotonic())
        if self.spare_fd is not None:
            os.close(self.spare_fd)
            self.spare_fd = None
        assert self.server is not None
        try:
            conn, _ = self.server.accept()
            return conn
        except OSError:
            self._pause_accepting()
            return None

    def _pause_accepting(self) -> None:
        """Stop watching the listening socket for a moment (it would wake us at once, again and again)."""
        if self.server is not None and not self.accept_paused_until:
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(self.server)
            self.accept_paused_until = time.monotonic() + ACCEPT_BACKOFF_S

    def _admit(self, conn: socket.socket) -> bool:
        """Take one accepted connection; True if it brought an e-stop line (handle it before accepting more)."""
        conn.setblocking(False)
        try:
            peer = peer_credentials(conn)
            first = conn.recv(65536)  # the client usually sent its line before we accepted
        except BlockingIOError:
            first = None
        except OSError:
            conn.close()
            return False
        if first == b"":  # gone already (a flood of connect-and-close): no registration, no bookkeeping
            conn.close()
            return False
        overflow = (len(self.clients) - len(self.overflow) >= self.max_total
                    or self.per_uid[peer.uid] >= self.cfg.max_connections_per_user)
        if overflow and len(self.overflow) >= MAX_OVERFLOW and not self._evict_overflow():
            self.counters["refused"] += 1
            _send_busy(conn, "too many connections waiting; try again")
            conn.close()
            return False
        c = Client(conn, peer, overflow=overflow)
        self.clients[conn.fileno()] = c
        if not overflow:
            self.per_uid[peer.uid] += 1
        else:
            self.overflow[conn.fileno()] = c
            self.counters["overflow"] += 1
        self.sel.register(conn, selectors.EVENT_READ, c)
        if first:
            c.buf += first
            self.backlogged.add(c)
        self._take_spare()
        return bool(first) and b"estop" in first

    def _evict_overflow(self) -> bool:
        """Close the oldest over-limit connection that has sent nothing yet and waits for nothing; False if none.

        One that holds a line is kept: it may be the e-stop, handled once this wake-up's accepts are done."""
        for c in self.overflow.values():  # oldest first: usually the first one goes
            if not c.served and b"\n" not in c.buf and not self.waiting(c):
                self.drop(c)
                return True
        return False

    def _evict_one(self, now: float) -> None:
        """Close the longest-idle connection of the user holding the most (descriptors ran out)."""
        if not self.per_uid:
            self._evict_overflow()
            return
        uid = self.per_uid.most_common(1)[0][0]
        idle = [c for c in self.clients.values() if c.peer.uid == uid and not self.waiting(c) and not c.out]
        if idle:
            self.counters["evicted"] += 1
            self.drop(min(idle, key=lambda c: c.last_active))

    # --- reading and lines ------------------------------------------------------------------
    def _read(self, c: Client) -> None:
        if len(c.buf) > _READ_PAUSE_BYTES:
            self.backlogged.add(c)  # handle what it sent before reading more
            return
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self.drop(c)
            return
        c.last_active = time.monotonic()
        c.buf += data
        self.backlogged.add(c)

    def _handle_lines(self, on_line: Callable[[Client, bytes], None]) -> None:
        # connections holding an e-stop first: it never waits behind another connection's requests
        order = sorted(self.backlogged, key=lambda c: b"estop" not in c.buf)
        self.backlogged = set()
        for c in order:
            if c.sock.fileno() in self.clients and not c.closing:
                self._lines(c, on_line)

    def _lines(self, c: Client, on_line: Callable[[Client, bytes], None]) -> None:
        limit = self.cfg.max_request_bytes
        for _ in range(LINES_PER_WAKE):
            if c.closing or c.sock.fileno() not in self.clients:
                return
            nl = c.buf.find(b"\n")
            if nl < 0:
                if len(c.buf) > limit:
                    self.reply(c, {}, {"ok": False, "code": "invalid", "error": f"request longer than {limit} bytes"})
                    c.buf.clear()
                    c.closing = True
                    self._flush(c)
                return
            line = bytes(c.buf[:nl])
            del c.buf[: nl + 1]
            if len(line) > limit:
                self.reply(c, {}, {"ok": False, "code": "invalid", "error": f"request longer than {limit} bytes"})
                continue
            if not line.strip():
                continue
            if c.overflow:
                if c.served or not is_estop_line(line):
                    self.counters["busy"] += 1
                    c.buf.clear()
                    self.reply(c, {}, {"ok": False, "code": "busy", "error": "too many connections (per user "
                                       f"{self.cfg.max_connections_per_user}, in total {self.max_total}): "
                                       "only an estop is served on this one"})
                    c.closing = True
                    self._flush(c)
                    return
                c.served = True
            on_line(c, line)
        if b"\n" in c.buf:
            self.backlogged.add(c)  # more next wake-up (poll does not sleep while some are left)

    # --- replies ----------------------------------------------------------------------------
    def reply(self, c: Client, req: dict, reply: dict) -> None:
        """Send `reply` to `req` (its "id" and "cmd" echoed) as one JSON line."""
        if c.sock.fileno() not in self.clients:
            return
        if "id" in req:
            reply["id"] = req["id"]
        if "cmd" in req and "cmd" not in reply:
            reply["cmd"] = req["cmd"]
        c.out += (json.dumps(reply, sort_keys=True, default=str) + "\n").encode()
        c.last_active = time.monotonic()
        if len(c.out) > self.cfg.max_reply_backlog_bytes:
            self.counters["slow_reader"] += 1
            self.log.warning("control socket: uid %d (pid %d) leaves %d bytes of replies unread: dropped",
                             c.peer.uid, c.peer.pid, len(c.out))
            c.out.clear()
            self.drop(c)
            return
        self._flush(c)

    def _flush(self, c: Client) -> None:
        if c.sock.fileno() not in self.clients:
            return
        try:
            while c.out:
                n = c.sock.send(c.out)
                del c.out[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            c.out.clear()
            self.drop(c)
            return
        if c.out and not c.writing:  # the peer reads slowly: finish when it does, not at its next request
            c.writing = True
            self.sel.modify(c.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, c)
        elif not c.out and c.writing:
            c.writing = False
            self.sel.modify(c.sock, selectors.EVENT_READ, c)
        if c.closing and not c.out:
            self.drop(c)

    # --- going ------------------------------------------------------------------------------
    def _sweep(self, now: float) -> None:
        """Close idle connections, and over-limit ones whose grace ran out; take the spare descriptor back."""
        for c in list(self.clients.values()):
            if self.waiting(c) or (c.out and not c.overflow):
                continue
            limit = OVERFLOW_GRACE_S if c.overflow else self.cfg.idle_timeout_s
            if now - c.last_active > limit:
                self.counters["idle_closed"] += 1
                self.drop(c)
        self._take_spare()

    def drop(self, c: Client) -> None:
        fd = c.sock.fileno()
        if fd >= 0 and self.clients.get(fd) is c:
            del self.clients[fd]
            if c.overflow:
                self.overflow.pop(fd, None)
            else:
                self.per_uid[c.peer.uid] -= 1
                if self.per_uid[c.peer.uid] <= 0:
                    del self.per_uid[c.peer.uid]
            with contextlib.suppress(Exception):
                self.sel.unregister(c.sock)
            c.sock.close()
            self.backlogged.discard(c)
            self.on_drop(c)

    def drop_all(self) -> None:
        for c in list(self.clients.values()):
            self._flush(c)
            self.drop(c)

    def close(self) -> None:
        """Stop listening and remove the socket file (only if it is still ours)."""
        if self.server is not None:
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(self.server)
            self.server.close()
            self.server = None
            with contextlib.suppress(OSError):
                if stat.S_ISSOCK(os.lstat(self.cfg.socket).st_mode):
                    os.unlink(self.cfg.socket)
        if self.spare_fd is not None:
            os.close(self.spare_fd)
            self.spare_fd = None


def _send_busy(conn: socket.socket, why: str) -> None:
    with contextlib.suppress(OSError):
        conn.send((json.dumps({"ok": False, "code": "busy", "error": why}) + "\n").encode())
