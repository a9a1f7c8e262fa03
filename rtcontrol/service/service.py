"""The daemon's service process (not real-time): control socket, sd_notify, run folders.

Forked from the real-time process before any thread exists. It never touches the devices: it
reads the status block and the telemetry ring, and sends commands down the command pipe.
`Service` ticks every 20 ms and composes the parts, each in its own module:

    server.py     the control socket (Unix stream, JSON lines, docs/service.md): bind, accept with the
                  peer's SO_PEERCRED (peers.py), framing, replies
    protocol.py   request validation and the replies' shapes
    commands.py   who may command motion (root, the daemon's own user, or members of service.yaml
                  `motion_group`; `status` and `estop` are open to anyone who can connect: the socket's
                  mode/group decide that; an e-stop is never refused), the state each command needs, and
                  its answer once the loop's status block shows the effect
    recorder.py   one run folder per `start`: config/, telemetry.csv (rows of that run, drained from the
                  ring every tick and flushed), can.log (socketcan buses only: canlog.py, threads of this
                  process on sockets of their own), summary.json + plot.png when the run ends, on SIGTERM,
                  or when the real-time process died (then from the rows it left)
    sdnotify.py   READY=1 once the loop reports the devices up; STATUS= on every state change;
                  WATCHDOG=1 every WATCHDOG_USEC/2, only while the loop's heartbeat advances
    config.py     service.yaml
    live.py       --live: a read-only Foxglove WebSocket server fed from the status block by a thread
"""

from __future__ import annotations

import contextlib
import faulthandler
import logging
import os
import signal
import stat
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtcontrol.control.supervisor import State
from rtcontrol.core import logs
from rtcontrol.core.errors import ConfigError
from rtcontrol.core.procs import pid_alive
from rtcontrol.runs.folder import INCOMPLETE, incomplete_owner
from rtcontrol.runs.run import summarize_interrupted
from rtcontrol.runtime import ipc
from rtcontrol.runtime.telemetry import TelemetryRing
from rtcontrol.service import canlog, live
from rtcontrol.service.commands import Commands, LoopView
from rtcontrol.service.config import ServiceConfig
from rtcontrol.service.protocol import kind_name
from rtcontrol.service.recorder import RunFolders, can_log_line, can_log_plan, open_can_log
from rtcontrol.service.sdnotify import Notifier, WatchdogGate, watchdog_usec
from rtcontrol.service.server import SocketServer

_TICK_S = 0.02


@dataclass
class ServiceContext:
    setup: Any  # rtcontrol.runs.setup.Setup
    config: ServiceConfig
    status: ipc.StatusBlock
    ring: TelemetryRing
    conn: Any  # multiprocessing Connection (write end)
    events: ipc.EventPipe
    rt_pid: int
    sim: bool
    environment: Path
    config_dir: Path
    live: tuple[str, int] | None = None  # --live HOST:PORT


class Service:
    """The service process: the socket server, the commands, the run folders and sd_notify, one tick at a time."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        self.cfg = ctx.config
        self.log = logs.setup("rtcontrol.service")
        motion_gid = self.cfg.gid("motion_group")
        self.notifier = Notifier()
        self.watchdog = WatchdogGate(watchdog_usec() / 2e6)  # ping at half the WatchdogSec
        self.server = SocketServer(self.cfg, on_drop=lambda c: self.commands.forget(c),
                                   waiting=lambda c: self.commands.waiting(c), log=self.log)
        self.ring_seen = 0
        self.rate = float(1.0 / ctx.setup.law.dt)
        self.runs = RunFolders(ctx.setup, self.rate, self.log)
        self.ready_sent = False
        self.last_status_line = ""
        self.terminating = False
        self.notifier_stopping_sent = False
        self.loop = LoopView(ctx.status.read())
        self.can_buses, self.can_skipped = can_log_plan(ctx.setup.devices.can.buses, ctx.sim)
        self.live: live.LiveServer | None = None
        self.commands = Commands(ctx, self.loop, self.runs, self.server.reply, self.log, motion_gid, self.rate,
                                 self._open_can_log, self.can_skipped)

    def _open_can_log(self, folder: Path) -> tuple[canlog.CanRecorder | None, str | None]:
        """A recorder of the run's CAN traffic into folder/can.log, started; or None and why not."""
        return open_can_log(folder, self.can_buses, self.can_skipped, self.log)

    # --- periodic work --------------------------------------------------------------------------
    def tick(self) -> None:
        for text in self.ctx.events.receive():
            self.log.log(logs.NOTICE, "loop: %s", text)
        with contextlib.suppress(TimeoutError):
            self.loop.snap = self.ctx.status.read()
        s = self.loop.snap
        if os.getppid() != self.ctx.rt_pid and not self.loop.rt_died:
            self.loop.rt_died = True
            self.log.error("the real-time process died: finishing the run folder and exiting")
        self._drain()
        rec = self.runs.recorder
        if rec is not None and rec.io_error and not rec.stop_sent and not self.loop.stopped:
            rec.stop_sent = True  # the folder cannot take the run: a controlled stop, the daemon stays up
            self.commands.stop_for(f"run folder {rec.folder}: {rec.io_error}")
        self.runs.update(s, self.loop.rt_died)
        now = time.monotonic()
        self.commands.settle(s, now)
        self._notify(s, now)

    def _drain(self) -> None:
        rows, self.ring_seen, lost = self.ctx.ring.read_since(self.ring_seen)
        if lost:
            self.log.warning("telemetry: %d records lost (the service fell behind)", lost)
        if rows:
            self.runs.feed(rows)

    def _notify(self, s: ipc.Snapshot, now: float) -> None:
        n = self.notifier
        if not n.enabled:
            return
        st = State(int(s["state"]))
        kind = int(s["active_kind"])
        line = st.name + (f" ({kind_name(kind)})" if kind else "") + (", running " + s.experiment
                                                                        if st is State.RUNNING else "")
        if not self.ready_sent and int(s["ready"]):
            self.ready_sent = True
            n.ready(line)
            self.last_status_line = line
        elif line != self.last_status_line:
            self.last_status_line = line
            n.status(line)
        healthy = not self.loop.rt_died and int(s["exiting"]) < 2
        if self.watchdog.due(now, int(s["heartbeat"]), healthy):
            n.watchdog()

    # --- main loop ------------------------------------------------------------------------------
    def run(self) -> int:
        self.server.bind()
        self.log.info("control socket %s (mode %04o), runs in %s", self.cfg.socket, self.cfg.socket_mode,
                      self.cfg.runs_dir)
        self.log.info("%s", can_log_line(self.can_buses, self.can_skipped))
        self._start_live()
        threading.Thread(target=summarize_left_incomplete, args=(Path(self.cfg.runs_dir), self.log),
                         name="summarize-incomplete", daemon=True).start()
        while True:
            self.server.poll(_TICK_S, self.commands.handle)
            self.tick()
            if self.terminating and not self.notifier_stopping_sent:
                self.notifier.stopping()
                self.notifier_stopping_sent = True
            if self.loop.stopped:
                break
        self._drain()
        self.runs.finish(self.loop.snap, self.loop.rt_died, background=False)
        self.runs.join(timeout_s=60)
        self.commands.abandon_all()
        self.server.drop_all()
        self.close()
        return 1 if self.loop.rt_died else 0

    def _start_live(self) -> None:
        """--live: the Foxglove server and its publishing thread. A failure is logged, never fatal: the
        control socket (and its e-stop) matters more than the view."""
        if self.ctx.live is None:
            return
        host, port = self.ctx.live
        server = live.LiveServer(self.ctx.status, self.rate, host, port, self.log)
        try:
            server.start()
        except Exception as exc:  # noqa: BLE001 - see the docstring
            self.log.error("live view on %s:%d not started: %s", host, port, exc)
            return
        self.live = server
        self.commands.live_url = server.url
        self.log.info("live view for Foxglove at %s (read-only)%s", server.url, "" if live.is_loopback(host) else
                      ": reachable from the network, anyone who can connect can watch")

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None
        self.server.close()
        self.notifier.close()


def summarize_left_incomplete(runs_dir: Path, log: logging.Logger) -> None:
    """At start-up: the run folders a killed daemon left marked `incomplete` get their summary from their
    telemetry (as `rtcontrol summarize` writes it), unless the process that marked one is still alive."""
    for marker in sorted(runs_dir.glob(f"*/{INCOMPLETE}")):
        folder = marker.parent
        owner = incomplete_owner(folder)
        if owner is not None and owner != os.getpid() and pid_alive(owner):
            continue  # someone is recording it (rtcontrol run --sim --out into this folder)
        try:
            summarize_interrupted(folder)
            log.warning("run %s was interrupted (its recorder was killed): summarized from its telemetry", folder)
        except Exception as exc:  # noqa: BLE001 - a broken old folder must not stop the daemon
            log.warning("run %s is marked incomplete and could not be summarized: %s", folder, exc)


def preflight(cfg: ServiceConfig) -> None:
    """Before the fork (the daemon exits 2 with the reason): the socket path is free or a socket, and the
    runs folder exists (created if need be) and takes a file."""
    path = Path(cfg.socket)
    with contextlib.suppress(FileNotFoundError):
        st = os.lstat(path)
        if not stat.S_ISSOCK(st.st_mode):
            raise ConfigError(cfg.file, "socket", "something that is not a socket is at this path; the daemon will "
                              "not remove it (remove it yourself, or give another --socket)", str(path))
    runs = Path(cfg.runs_dir)
    try:
        runs.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".rtcontrol-write-test-", dir=runs)
        try:
            os.write(fd, b"x")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise ConfigError(cfg.file, "runs_dir", f"the runs folder is not writable ({exc.strerror or exc})",
                          str(runs)) from None


def _leave_the_loop_alone(rt_cpu: int | None) -> None:
    """The service process runs SCHED_OTHER and off the loop's CPU (best effort; unit files may pin both)."""
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if rt_cpu is not None:
        others = set(range(os.cpu_count() or 1)) - {rt_cpu}
        with contextlib.suppress(OSError):
            if others:
                os.sched_setaffinity(0, others)


def serve(ctx: ServiceContext) -> int:
    """The service process body (after the fork)."""
    _leave_the_loop_alone(ctx.setup.timing.cpu)
    faulthandler.register(signal.SIGUSR1)  # `kill -USR1` dumps the service's stacks to the journal
    svc = Service(ctx)

    def on_term(signum: int, frame: object) -> None:
        svc.terminating = True
        with contextlib.suppress(ProcessLookupError):
            os.kill(ctx.rt_pid, signal.SIGTERM)  # the loop stops the run; we finish the folder after it

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C reaches the loop, which leads the shutdown
    return svc.run()
