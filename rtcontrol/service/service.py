"""The daemon's service process (not real-time): control socket, sd_notify, run folders.

Forked from the real-time process before any thread exists. It never touches the devices: it
reads the status block and the telemetry ring, and sends commands down the command pipe.

    control socket   Unix stream socket, JSON lines (docs/service.md): validated requests,
                     SO_PEERCRED decides who may command motion (root, the daemon's own user,
                     or members of service.yaml `motion_group`); `status` and `estop` are open to
                     anyone who can connect (the socket's mode/group decide that). An e-stop is
                     never refused.
    sd_notify        READY=1 once the loop reports the devices up; STATUS= on every state change;
                     WATCHDOG=1 every WATCHDOG_USEC/2, only while the loop's heartbeat advances.
    run folders      one per `start`: config/, telemetry.csv (rows of that run, drained from the
                     ring every tick and flushed), can.log (socketcan buses only: rtcontrol.service.canlog,
                     threads of this process on sockets of their own), summary.json + plot.png when
                     the run ends, on SIGTERM, or when the real-time process died (then from the rows
                     it left).
"""

from __future__ import annotations

import contextlib
import dataclasses
import faulthandler
import json
import logging
import os
import pwd
import selectors
import shutil
import signal
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.core import logs
from rtcontrol.core.errors import ConfigError, RtControlError
from rtcontrol.runs.folder import run_folder
from rtcontrol.runtime import ipc
from rtcontrol.runtime.telemetry import FIELDS, TelemetryRing, format_row
from rtcontrol.service import canlog
from rtcontrol.service.config import DEFAULT_RUNS, DEFAULT_SOCKET, ServiceConfig  # noqa: F401
from rtcontrol.service.sdnotify import Notifier, WatchdogGate, watchdog_usec

MOTION_COMMANDS = frozenset({"arm", "start", "stop", "reset", "disarm"})
# Request schema: command -> {field: type}. Every request may also carry "id" (str or int), echoed.
SCHEMA: dict[str, dict[str, type]] = {
    "status": {},
    "arm": {},
    "start": {"experiment": str},
    "stop": {},
    "estop": {},
    "reset": {},
    "disarm": {},
}
_PEERCRED = struct.Struct("3i")
_TICK_S = 0.02


class RequestError(RtControlError):
    """A request that is refused as such: `code` names why (invalid, unauthorized, refused, failed, config)."""

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)


# --- requests -----------------------------------------------------------------------------------
def parse_request(line: bytes) -> dict[str, Any]:
    """One JSON line -> a validated request dict; RequestError("invalid") for anything else."""
    try:
        req = json.loads(line)
    except (UnicodeDecodeError, ValueError) as exc:
        raise RequestError("invalid", f"not a JSON line: {exc}") from None
    if not isinstance(req, dict):
        raise RequestError("invalid", "a request is a JSON object like {\"cmd\": \"status\"}")
    cmd = req.get("cmd")
    if not isinstance(cmd, str):
        raise RequestError("invalid", "missing or non-string \"cmd\"")
    if cmd not in SCHEMA:
        raise RequestError("invalid", f"unknown command {cmd!r} (known: {', '.join(sorted(SCHEMA))})")
    fields = SCHEMA[cmd]
    if "id" in req and (isinstance(req["id"], bool) or not isinstance(req["id"], str | int)):
        raise RequestError("invalid", "\"id\" must be a string or an integer")
    for key in req:
        if key not in fields and key not in ("cmd", "id"):
            raise RequestError("invalid", f"{cmd}: unknown field {key!r}")
    for key, kind in fields.items():
        if key not in req:
            raise RequestError("invalid", f"{cmd}: missing field {key!r}")
        if not isinstance(req[key], kind) or isinstance(req[key], bool):
            raise RequestError("invalid", f"{cmd}: field {key!r} must be a {kind.__name__}")
    return req


@dataclass(frozen=True)
class Peer:
    pid: int
    uid: int
    gid: int


def peer_credentials(conn: socket.socket) -> Peer:
    pid, uid, gid = _PEERCRED.unpack(conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size))
    return Peer(pid, uid, gid)


def may_command(peer: Peer, motion_gid: int | None, own_uid: int | None = None) -> bool:
    """Root, the daemon's own user, or a member (primary or supplementary) of the motion group."""
    own = os.getuid() if own_uid is None else own_uid
    if peer.uid == 0 or peer.uid == own:
        return True
    if motion_gid is None:
        return False
    if peer.gid == motion_gid:
        return True
    try:
        pw = pwd.getpwuid(peer.uid)
        return motion_gid in os.getgrouplist(pw.pw_name, pw.pw_gid)
    except KeyError:
        return False


# --- the service process ------------------------------------------------------------------------
@dataclass
class ServiceContext:
    setup: Any  # rtcontrol.runs.run.Setup
    config: ServiceConfig
    status: ipc.StatusBlock
    ring: TelemetryRing
    conn: Any  # multiprocessing Connection (write end)
    events: ipc.EventPipe
    rt_pid: int
    sim: bool
    environment: Path
    config_dir: Path


@dataclass
class Pending:
    """A command sent to the loop, answered once its effect shows in the status block (or times out)."""

    client: Client
    req: dict[str, Any]
    seq: int
    deadline: float
    judge: Callable[[ipc.Snapshot], dict | None]  # a reply once decided, None to keep waiting
    abandon: Callable[[], None] | None = None  # called if it times out or the daemon exits with it pending


@dataclass
class Client:
    sock: socket.socket
    peer: Peer
    buf: bytearray = field(default_factory=bytearray)
    out: bytearray = field(default_factory=bytearray)
    closing: bool = False


class RunRecorder:
    """One run folder: rows of the run appended to telemetry.csv as they are drained; can.log beside it.

    `can_log` (an rtcontrol.service.canlog.CanRecorder, already started, or None) records the CAN buses
    until `finish_can_log()`; `can_log_reason` says why there is none (summary.json `can_log`).
    """

    TAIL_S = 0.25  # rows kept after the run leaves RUNNING/STOPPING (the stop shows in the record)

    def __init__(self, folder: Path, experiment: Any, token: int, t0_cycle: int, finished_before: int,
                 rate_hz: float, can_log: canlog.CanRecorder | None = None, can_log_reason: str | None = None,
                 can_log_skipped: dict[str, str] | None = None) -> None:
        self.can_log = can_log
        self.can_log_reason = can_log_reason
        self.can_log_skipped = dict(can_log_skipped or {})
        self.folder = folder
        self.experiment = experiment
        self.token = token
        self.t0 = t0_cycle
        self.finished_before = finished_before
        self.end: int | None = None
        self.tail = int(self.TAIL_S * rate_hz)
        self.last_cycle = -1
        self.rows = 0
        self.csv = (folder / "telemetry.csv").open("w", buffering=1 << 16)
        self.csv.write(",".join(FIELDS) + "\n")

    def feed(self, rows: list[tuple[float, ...]]) -> None:
        lines = []
        for r in rows:
            c = int(r[0])
            if c < self.t0 or (self.end is not None and c > self.end + self.tail) or c <= self.last_cycle:
                continue
            lines.append(format_row(r))
            self.last_cycle = c
        if lines:
            self.csv.write("\n".join(lines) + "\n")
            self.csv.flush()
            self.rows += len(lines)

    @property
    def complete(self) -> bool:
        return self.end is not None and self.last_cycle >= self.end + self.tail

    def close(self) -> None:
        if not self.csv.closed:
            self.csv.flush()
            os.fsync(self.csv.fileno())
            self.csv.close()

    def finish_can_log(self) -> dict[str, Any]:
        """Stop the CAN recording (idempotent); summary.json's `can_log` entry."""
        if self.can_log is None:
            return {"file": None, "reason": self.can_log_reason or "not recorded"}
        entry = self.can_log.stop()
        if self.can_log_skipped:
            entry["not_recorded"] = dict(self.can_log_skipped)
        return entry


def write_summary(rec: RunRecorder, setup: Any, snap: ipc.Snapshot, rt_died: bool, plot: bool = True) -> dict:
    """summary.json (+ plot.png) from the run's telemetry.csv and the last status the loop left."""
    import numpy as np

    from rtcontrol.runs import metrics
    from rtcontrol.runs.folder import clean_json as _clean
    from rtcontrol.runs.plot import load_csv, plot_run

    exp = rec.experiment
    can_entry = rec.finish_can_log()  # first: the frames up to the end of the run, not the plot's time
    summary: dict[str, Any] = {"name": exp.name, "experiment": str(exp.file)}
    cols = load_csv(rec.folder / "telemetry.csv") if rec.rows else {}
    if rec.rows and cols and cols["t_s"].size:
        running = cols["state"] == int(State.RUNNING)
        sel = {k: v[running] for k, v in cols.items()} if running.any() else dict(cols)
        if sel["t_s"].size:
            sel["t_s"] = sel["t_s"] - sel["t_s"][0]
        summary.update(metrics.summarize(sel, setup.law.force_law.contact_threshold))
        summary["timing"]["mode"] = "wallclock"
        summary["timing"]["deadline_misses"] = int(np.max(cols["missed_total"]) - np.min(cols["missed_total"]))
    events = [{"kind": FaultKind(k).name if k in FaultKind._value2member_map_ else str(k), "cycle": c,
               "value": v, "limit": lim, "index": i} for k, c, v, lim, i in snap.events if c >= rec.t0]
    final = State(int(snap["state"])).name
    summary["safety"] = {
        "final_state": final,
        "events": events,
        "completed": bool(int(snap["finished_runs"]) > rec.finished_before and rec.end is not None),
        "daemon_died": rt_died,
    }
    summary["reference"] = {"force_N": exp.force_N}
    summary["rows"] = rec.rows
    summary["can_log"] = can_entry
    summary["cycles"] = [rec.t0, rec.last_cycle]
    (rec.folder / "summary.json").write_text(json.dumps(_clean(summary), indent=2, sort_keys=True))
    if plot and rec.rows > 1:
        obj = exp.environment.get("object", {}) if isinstance(exp.environment, dict) else {}
        try:
            plot_run(cols, rec.folder / "plot.png", exp.name, float(setup.platform.home[2]),
                     obj.get("z_mm") if isinstance(obj, dict) else None)
        except Exception:  # noqa: BLE001 - a plot failure must not lose the summary
            logging.getLogger("rtcontrol.service").exception("plot of %s failed", rec.folder)
    return summary


class Service:
    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        self.cfg = ctx.config
        self.log = logs.setup("rtcontrol.service")
        self.motion_gid = self.cfg.gid("motion_group")
        self.notifier = Notifier()
        self.watchdog = WatchdogGate(watchdog_usec() / 2e6)  # ping at half the WatchdogSec
        self.sel = selectors.DefaultSelector()
        self.server: socket.socket | None = None
        self.clients: dict[int, Client] = {}
        self.pending: list[Pending] = []
        self.seq = 0
        self.ring_seen = 0
        rate = float(1.0 / ctx.setup.law.dt)
        self.rate = rate
        self.backlog: deque[tuple[float, ...]] = deque(maxlen=int(rate * 2))
        self.recorder: RunRecorder | None = None
        self.last_run: Path | None = None
        self.finishers: list[threading.Thread] = []
        self.ready_sent = False
        self.last_status_line = ""
        self.terminating = False
        self.rt_died = False
        self.snap: ipc.Snapshot = ctx.status.read()
        self.started = time.time()
        self.can_buses, self.can_skipped = can_log_plan(ctx.setup.devices.can.buses, ctx.sim)

    # --- socket ---------------------------------------------------------------------------------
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

    def _read(self, c: Client) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(c)
            return
        c.buf += data
        limit = self.cfg.max_request_bytes
        while not c.closing:
            nl = c.buf.find(b"\n")
            if nl < 0:
                if len(c.buf) > limit:
                    self._reply(c, {}, {"ok": False, "code": "invalid",
                                        "error": f"request longer than {limit} bytes"})
                    c.buf.clear()
                    c.closing = True
                break
            line = bytes(c.buf[:nl])
            del c.buf[: nl + 1]
            if len(line) > limit:
                self._reply(c, {}, {"ok": False, "code": "invalid", "error": f"request longer than {limit} bytes"})
                continue
            if line.strip():
                self._handle(c, line)

    def _reply(self, c: Client, req: dict, reply: dict) -> None:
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
            self._drop(c)
            return
        if c.closing and not c.out:
            self._drop(c)

    def _drop(self, c: Client) -> None:
        if self.clients.pop(c.sock.fileno(), None) is not None:
            with contextlib.suppress(Exception):
                self.sel.unregister(c.sock)
            c.sock.close()
        self.pending = [p for p in self.pending if p.client is not c]

    # --- requests -------------------------------------------------------------------------------
    def _handle(self, c: Client, line: bytes) -> None:
        req: dict[str, Any] = {}
        try:
            req = parse_request(line)
            cmd = req["cmd"]
            if cmd in MOTION_COMMANDS and not may_command(c.peer, self.motion_gid):
                raise RequestError("unauthorized", f"{cmd}: uid {c.peer.uid} may read status and e-stop, not "
                                   f"command motion (root or group {self.cfg.motion_group or '(none)'} only)")
            if cmd == "status":
                self._reply(c, req, self.status_reply(c.peer))
                return
            if self.rt_died or int(self.snap["exiting"]) >= 2:
                raise RequestError("failed", "the real-time loop is not running")
            getattr(self, f"_cmd_{cmd}")(c, req)
        except RequestError as exc:
            if req.get("cmd") in MOTION_COMMANDS or exc.code != "invalid":
                self.log.warning("refused %s from uid %d: %s", req.get("cmd", "?"), c.peer.uid, exc)
            self._reply(c, req, {"ok": False, "code": exc.code, "error": str(exc)})
        except ConfigError as exc:
            self._reply(c, req, {"ok": False, "code": "config", "error": str(exc)})

    def _send(self, c: Client, req: dict, name: str, arg: object, wait_s: float,
              judge: Callable[[ipc.Snapshot], dict | None], abandon: Callable[[], None] | None = None) -> None:
        self.seq += 1
        self.ctx.conn.send((self.seq, name, arg))
        self.log.info("%s from uid %d (pid %d)", name, c.peer.uid, c.peer.pid)
        self.pending.append(Pending(c, req, self.seq, time.monotonic() + wait_s, judge, abandon))

    def _state(self) -> State:
        return State(int(self.snap["state"]))

    def _need(self, cmd: str, states: tuple[State, ...], hint: str) -> None:
        state = self._state()
        if state not in states:
            raise RequestError("refused", f"{cmd} needs {'/'.join(s.name for s in states)}, the loop is "
                               f"{state.name}{': ' + hint if hint else ''}")

    def _cmd_estop(self, c: Client, req: dict) -> None:
        def judge(s: ipc.Snapshot) -> dict | None:
            return _ok(s) if State(int(s["state"])) is State.ESTOP else _fail(s, "the loop did not latch ESTOP")

        self._send(c, req, "estop", None, 2.0, judge)

    def _cmd_arm(self, c: Client, req: dict) -> None:
        self._need("arm", (State.DISABLED,), "reset a latched fault/e-stop first" if self._state() in
                   (State.FAULT, State.ESTOP) else "")
        if int(self.snap["estop_pressed"]):
            raise RequestError("refused", "arm: the e-stop chain is open (release the button, then reset)")

        def judge(s: ipc.Snapshot) -> dict | None:
            st = State(int(s["state"]))
            if st is State.HOLD:
                return _ok(s)
            return None if st is State.ENABLING else _fail(s, f"arm failed: the loop is {st.name}")

        self._send(c, req, "arm", None, self.ctx.setup.limits.enable_timeout_s + 2.0, judge)

    def _cmd_disarm(self, c: Client, req: dict) -> None:
        self._need("disarm", (State.HOLD, State.ENABLING), "stop the experiment first"
                   if self._state() in (State.RUNNING, State.STOPPING) else "")
        self._send(c, req, "disarm", None, 2.0, lambda s: _ok(s) if State(int(s["state"])) is State.DISABLED
                   else _fail(s, "disarm failed"))

    def _cmd_reset(self, c: Client, req: dict) -> None:
        self._need("reset", (State.FAULT, State.ESTOP), "nothing is latched")
        t_ack: list[float] = []

        def judge(s: ipc.Snapshot) -> dict | None:
            st = State(int(s["state"]))
            if st is not State.DISABLED:
                return _fail(s, f"reset refused: the cause has not cleared (state {st.name}, e-stop reason "
                             f"{int(s['estop_reason'])})")
            if not int(s["estop_pressed"]):
                return _ok(s)
            t_ack.append(time.monotonic())  # the board is closing its relay: wait a little for it
            return _ok(s, note="e-stop relay still open") if t_ack[-1] - t_ack[0] > 1.0 else None

        self._send(c, req, "reset", None, 3.0, judge)

    def _cmd_stop(self, c: Client, req: dict) -> None:
        self._need("stop", (State.RUNNING, State.STOPPING), "nothing is running")

        def judge(s: ipc.Snapshot) -> dict | None:
            st = State(int(s["state"]))
            if st in (State.RUNNING, State.STOPPING):
                return None
            reply = _ok(s) if st is State.HOLD else _fail(s, f"stopped into {st.name}")
            reply["run"] = str(self.last_run) if self.last_run else None
            return reply

        self._send(c, req, "stop", None, 10.0, judge)

    def _cmd_start(self, c: Client, req: dict) -> None:
        from rtcontrol.control.experiment import Experiment
        from rtcontrol.runs.folder import write_resolved_config as _write_resolved_config
        from rtcontrol.runs.setup import check_environment

        path = Path(req["experiment"])
        if not path.is_absolute():
            raise RequestError("invalid", "start: the experiment path must be absolute (the CLI resolves it)")
        self._need("start", (State.HOLD,), "arm first" if self._state() is State.DISABLED else "")
        if int(self.snap["exiting"]):
            raise RequestError("refused", "start: the daemon is shutting down")
        setup = self.ctx.setup
        exp = Experiment.from_yaml(path)
        for named, used, what in ((exp.platform_file, setup.platform_file, "platform"),
                                  (exp.controller_file, setup.controller_file, "controller")):
            if named is not None and Path(named).resolve() != Path(used).resolve():
                raise RequestError("config", f"start: {path} names {what} {named}, the daemon runs {used} "
                                   "(restart the daemon with that configuration)")
        check_environment(exp, setup.law)
        warning = None
        if self.ctx.sim and exp.environment != setup.experiment.environment:
            warning = (f"the simulator's objects come from the daemon's --sim-environment "
                       f"({setup.experiment.file}), not from {path}")
        if self.recorder is not None:
            self._finish_run()
        folder = run_folder(Path(self.cfg.runs_dir), exp.name)
        shutil.copyfile(path, folder / "config" / "experiment.yaml")
        with contextlib.suppress(Exception):
            _write_resolved_config(folder, dataclasses.replace(setup, experiment=exp), setup.devices)
        finished_before = int(self.snap["finished_runs"])
        can_rec, can_reason = self._open_can_log(folder)

        def drop_can_log() -> None:
            if can_rec is not None:
                can_rec.stop()

        def judge(s: ipc.Snapshot) -> dict | None:
            if int(s["run_token"]) == seq:
                self.recorder = RunRecorder(folder, exp, seq, int(s["run_t0_cycle"]), finished_before, self.rate,
                                            can_rec, can_reason, self.can_skipped)
                self.recorder.feed([r for r in self.backlog if int(r[0]) >= self.recorder.t0])
                self.last_run = folder
                self.log.info("run %s started at cycle %d: %s", exp.name, self.recorder.t0, folder)
                reply = _ok(s)
                reply["run"] = str(folder)
                if warning:
                    reply["warning"] = warning
                return reply
            drop_can_log()
            shutil.rmtree(folder, ignore_errors=True)
            return _fail(s, f"start refused by the loop (state {State(int(s['state'])).name})")

        try:
            self._send(c, req, "start", exp, 2.0, judge, abandon=drop_can_log)
        except BaseException:
            drop_can_log()
            raise
        seq = self.seq

    def _open_can_log(self, folder: Path) -> tuple[canlog.CanRecorder | None, str | None]:
        """A recorder of the run's CAN traffic into folder/can.log, started; or None and why not."""
        if not self.can_buses:
            return None, _skipped_reason(self.can_skipped)
        try:
            return canlog.CanRecorder.open(folder / "can.log", self.can_buses).start(), None
        except Exception as exc:  # noqa: BLE001 - a run without can.log beats a refused start
            self.log.warning("can.log: not recorded for %s: %s", folder.name, exc)
            return None, f"could not open the buses: {exc}"

    def status_reply(self, peer: Peer | None = None) -> dict:
        s = self.snap
        st = State(int(s["state"]))
        kind = int(s["active_kind"])
        fault = None
        if kind:
            fault = {"kind": _kind_name(kind), "cycle": int(s["active_cycle"]), "value": s["active_value"],
                     "limit": s["active_limit"], "index": int(s["active_index"])}
        rec = self.recorder
        running = st in (State.RUNNING, State.STOPPING)
        reply = {
            "ok": True,
            "cmd": "status",
            "state": st.name,
            "ready": bool(int(s["ready"])),
            "cycle": int(s["cycle"]),
            "t_s": int(s["cycle"]) / self.rate,
            "rate_hz": self.rate,
            "pid": int(s["pid"]),
            "service_pid": os.getpid(),
            "sim": self.ctx.sim,
            "exiting": bool(int(s["exiting"])) or self.rt_died,
            "loop_alive": not self.rt_died and int(s["exiting"]) < 2,
            "experiment": {
                "name": s.experiment if (running or rec is not None) else None,
                "running": running,
                "run_time_s": s["run_time_s"] if running else None,
                "run": str(rec.folder) if rec is not None else (str(self.last_run) if self.last_run else None),
                "finished_runs": int(s["finished_runs"]),
            },
            "fault": fault,
            "faults": [{"kind": _kind_name(k), "cycle": c, "value": v, "limit": lim, "index": i}
                       for k, c, v, lim, i in s.events],
            "faults_total": int(s["events_total"]),
            "timing": {
                "wakeup_latency_us": s["wakeup_latency_us"], "wakeup_max_us": s["wakeup_max_us"],
                "compute_us": s["compute_us"], "compute_max_us": s["compute_max_us"],
                "missed_total": int(s["missed_total"]), "overruns_in_a_row": int(s["overruns_in_a_row"]),
            },
            "devices": {
                "drive_missing": int(s["drive_missing"]), "ft_age_periods": int(s["ft_age_periods"]),
                "estop_reason": int(s["estop_reason"]), "estop_pressed": bool(int(s["estop_pressed"])),
            },
            "pose": [s[k] for k in ("meas_x", "meas_y", "meas_z", "meas_roll", "meas_pitch", "meas_yaw")],
            "force_N": s["force_N"],
        }
        if peer is not None:
            reply["you"] = {"uid": peer.uid, "may_command": may_command(peer, self.motion_gid)}
        return reply

    # --- periodic work --------------------------------------------------------------------------
    def tick(self) -> None:
        for text in self.ctx.events.receive():
            self.log.log(logs.NOTICE, "loop: %s", text)
        with contextlib.suppress(TimeoutError):
            self.snap = self.ctx.status.read()
        s = self.snap
        if os.getppid() != self.ctx.rt_pid and not self.rt_died:
            self.rt_died = True
            self.log.error("the real-time process died: finishing the run folder and exiting")
        self._drain()
        rec = self.recorder
        if rec is not None:
            if rec.end is None and int(s["run_token"]) == rec.token and int(s["run_end_cycle"]) >= rec.t0:
                rec.end = int(s["run_end_cycle"])
            if rec.complete or self.rt_died or int(s["exiting"]) >= 2:
                self._finish_run(background=not (self.rt_died or int(s["exiting"]) >= 2))
        now = time.monotonic()
        for p in list(self.pending):
            reply = p.judge(s) if int(s["cmd_ack"]) >= p.seq else None
            if reply is None and now > p.deadline:
                reply = _fail(s, "the loop did not confirm the command in time", code="timeout")
                if p.abandon is not None:
                    p.abandon()
            if reply is not None:
                self.pending.remove(p)
                self._reply(p.client, p.req, reply)
        self._notify(s, now)

    def _drain(self) -> None:
        rows, self.ring_seen, lost = self.ctx.ring.read_since(self.ring_seen)
        if lost:
            self.log.warning("telemetry: %d records lost (the service fell behind)", lost)
        if rows:
            self.backlog.extend(rows)
            if self.recorder is not None:
                self.recorder.feed(rows)

    def _finish_run(self, background: bool = True) -> None:
        rec, self.recorder = self.recorder, None
        if rec is None:
            return
        rec.close()
        snap, died = self.snap, self.rt_died
        self.log.info("run %s: %d rows in %s", rec.experiment.name, rec.rows, rec.folder)
        if background:
            t = threading.Thread(target=write_summary, args=(rec, self.ctx.setup, snap, died), daemon=True)
            t.start()
            self.finishers.append(t)
        else:
            write_summary(rec, self.ctx.setup, snap, died)

    def _notify(self, s: ipc.Snapshot, now: float) -> None:
        n = self.notifier
        if not n.enabled:
            return
        st = State(int(s["state"]))
        kind = int(s["active_kind"])
        line = st.name + (f" ({_kind_name(kind)})" if kind else "") + (", running " + s.experiment
                                                                         if st is State.RUNNING else "")
        if not self.ready_sent and int(s["ready"]):
            self.ready_sent = True
            n.ready(line)
            self.last_status_line = line
        elif line != self.last_status_line:
            self.last_status_line = line
            n.status(line)
        healthy = not self.rt_died and int(s["exiting"]) < 2
        if self.watchdog.due(now, int(s["heartbeat"]), healthy):
            n.watchdog()

    # --- main loop ------------------------------------------------------------------------------
    def run(self) -> int:
        self.bind()
        self.log.info("control socket %s (mode %04o), runs in %s", self.cfg.socket, self.cfg.socket_mode,
                      self.cfg.runs_dir)
        self.log.info("%s", can_log_line(self.can_buses, self.can_skipped))
        while True:
            for key, _ in self.sel.select(_TICK_S):
                if key.data is None:
                    self._accept()
                else:
                    self._read(key.data)
            self.tick()
            if self.terminating and not self.notifier_stopping_sent:
                self.notifier.stopping()
                self.notifier_stopping_sent = True
            if self.rt_died or int(self.snap["exiting"]) >= 2:
                break
        self._drain()
        self._finish_run(background=False)
        for t in self.finishers:
            t.join(timeout=60)
        for p in self.pending:
            if p.abandon is not None:
                p.abandon()
            self._reply(p.client, p.req, _fail(self.snap, "the daemon is shutting down", code="failed"))
        for c in list(self.clients.values()):
            self._drop(c)
        self.close()
        return 1 if self.rt_died else 0

    notifier_stopping_sent = False

    def close(self) -> None:
        if self.server is not None:
            self.sel.unregister(self.server)
            self.server.close()
            self.server = None
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.cfg.socket)
        self.notifier.close()


def can_log_plan(buses: Any, sim: bool) -> tuple[list[Any], dict[str, str]]:  # noqa: ANN401
    """The CAN buses (BusConfig) the service records to each run's can.log, and {name: why not} for the others."""
    if sim:
        why = ("--sim: the embedded simulator's CAN buses are inproc, inside the real-time process; no other "
               "process can see them (`rtcontrol run --sim` writes can.log)")
        return [], {b.name: why for b in buses}
    skipped = {b.name: why for b in buses if (why := canlog.not_recordable(b.interface)) is not None}
    return [b for b in buses if b.name not in skipped], skipped


def _skipped_reason(skipped: dict[str, str]) -> str:
    reasons = set(skipped.values())
    if len(reasons) == 1:
        return reasons.pop()
    return "; ".join(f"{name}: {why}" for name, why in skipped.items()) or "no CAN bus configured"


def can_log_line(buses: list[Any], skipped: dict[str, str]) -> str:
    """The daemon's one log line about can.log."""
    if not buses:
        return f"can.log: not recorded in the run folders: {_skipped_reason(skipped)}"
    line = "can.log: recording " + ", ".join(f"{b.name} ({b.interface} {b.channel})" for b in buses)
    if skipped:
        line += "; not " + ", ".join(skipped) + ": " + _skipped_reason(skipped)
    return line


def _kind_name(kind: int) -> str:
    return FaultKind(kind).name if kind in FaultKind._value2member_map_ else str(kind)


def _ok(s: ipc.Snapshot, note: str | None = None) -> dict:
    reply: dict[str, Any] = {"ok": True, "state": State(int(s["state"])).name}
    if note:
        reply["note"] = note
    return reply


def _fail(s: ipc.Snapshot, message: str, code: str = "failed") -> dict:
    reply: dict[str, Any] = {"ok": False, "code": code, "error": message, "state": State(int(s["state"])).name}
    kind = int(s["active_kind"])
    if kind:
        reply["fault"] = _kind_name(kind)
    return reply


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
