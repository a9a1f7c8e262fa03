"""The control socket's commands: authorised and checked against the loop's state, sent down the command
pipe, and answered once the loop's status block shows their effect (or they time out)."""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtcontrol.control.supervisor import State
from rtcontrol.core.errors import ConfigError
from rtcontrol.runs.folder import mark_incomplete, run_folder, write_resolved_config
from rtcontrol.runtime import ipc
from rtcontrol.service import canlog
from rtcontrol.service.loader import BackgroundLoad, Loaded, LoadError
from rtcontrol.service.peers import Peer, may_command
from rtcontrol.service.protocol import MOTION_COMMANDS, RequestError, fail, kind_name, ok, parse_request
from rtcontrol.service.recorder import RunFolders
from rtcontrol.service.server import Client

Reply = Callable[[Client, dict, dict], None]
OpenCanLog = Callable[[Path], tuple[canlog.CanRecorder | None, str | None]]


@dataclass
class LoopView:
    """The real-time loop as the service last read it: its status block, and whether its process is gone."""

    snap: ipc.Snapshot
    rt_died: bool = False

    @property
    def stopped(self) -> bool:
        """The loop takes no more commands: its process died, or it has published that it is exiting."""
        return self.rt_died or int(self.snap["exiting"]) >= 2

    @property
    def state(self) -> State:
        return State(int(self.snap["state"]))


@dataclass
class Pending:
    """A command sent to the loop, answered once its effect shows in the status block (or times out)."""

    client: Client
    req: dict[str, Any]
    seq: int
    deadline: float
    judge: Callable[[ipc.Snapshot], dict | None]  # a reply once decided, None to keep waiting
    abandon: Callable[[], None] | None = None  # called if it times out or the daemon exits with it pending


class Commands:
    """Requests in, commands to the loop out. `ctx` is the service's ServiceContext."""

    def __init__(self, ctx: Any, loop: LoopView, runs: RunFolders, reply: Reply, log: logging.Logger,  # noqa: ANN401
                 motion_gid: int | None, rate_hz: float, open_can_log: OpenCanLog,
                 can_skipped: dict[str, str]) -> None:
        self.ctx = ctx
        self.cfg = ctx.config
        self.loop = loop
        self.runs = runs
        self.reply = reply
        self.log = log
        self.motion_gid = motion_gid
        self.rate = rate_hz
        self.open_can_log = open_can_log
        self.can_skipped = can_skipped
        self.pending: list[Pending] = []
        self.seq = 0
        self.loading: tuple[Client, dict, BackgroundLoad] | None = None  # the `start` whose file is being read
        self.live_url: str | None = None  # the --live server's ws:// address once it serves

    # --- requests -------------------------------------------------------------------------------
    def handle(self, c: Client, line: bytes) -> None:
        """One request line from `c`: answered now (status, a refusal) or once the loop confirms it."""
        req: dict[str, Any] = {}
        try:
            req = parse_request(line)
            cmd = req["cmd"]
            if cmd in MOTION_COMMANDS and not may_command(c.peer, self.motion_gid):
                raise RequestError("unauthorized", f"{cmd}: uid {c.peer.uid} may read status and e-stop, not "
                                   f"command motion (root or group {self.cfg.motion_group or '(none)'} only)")
            if cmd == "status":
                self.reply(c, req, self.status_reply(c.peer))
                return
            if self.loop.stopped:
                raise RequestError("failed", "the real-time loop is not running")
            getattr(self, f"_cmd_{cmd}")(c, req)
        except RequestError as exc:
            if req.get("cmd") in MOTION_COMMANDS or exc.code != "invalid":
                self.log.warning("refused %s from uid %d: %s", req.get("cmd", "?"), c.peer.uid, exc)
            self.reply(c, req, {"ok": False, "code": exc.code, "error": str(exc)})
        except ConfigError as exc:
            self.reply(c, req, {"ok": False, "code": "config", "error": str(exc)})
        except LoadError as exc:
            self.reply(c, req, {"ok": False, "code": exc.code, "error": str(exc)})
        except OSError as exc:
            self.log.warning("%s from uid %d: %s", req.get("cmd", "?"), c.peer.uid, exc)
            self.reply(c, req, {"ok": False, "code": "io", "error": f"{req.get('cmd', '?')}: {exc}"})
        except Exception as exc:  # noqa: BLE001 - no request may take the service (and the e-stop path) down
            self.log.exception("%s from uid %d failed", req.get("cmd", "?"), c.peer.uid)
            self.reply(c, req, {"ok": False, "code": "failed", "error": f"internal error: {type(exc).__name__}"})

    def waiting(self, c: Client) -> bool:
        """Whether `c` still waits for an answer (its connection is not idle)."""
        return any(p.client is c for p in self.pending) or (self.loading is not None and self.loading[0] is c)

    def settle(self, s: ipc.Snapshot, now: float) -> None:
        """Answer the pending commands the loop has now confirmed, refused, or not confirmed in time."""
        self._settle_load()
        for p in list(self.pending):
            reply = p.judge(s) if int(s["cmd_ack"]) >= p.seq else None
            if reply is None and now > p.deadline:
                reply = fail(s, "the loop did not confirm the command in time", code="timeout")
                if p.abandon is not None:
                    p.abandon()
            if reply is not None:
                self.pending.remove(p)
                self.reply(p.client, p.req, reply)

    def abandon_all(self) -> None:
        """The daemon is exiting: every pending command fails."""
        if self.loading is not None:
            c, req, _ = self.loading
            self.loading = None
            self.reply(c, req, fail(self.loop.snap, "the daemon is shutting down", code="failed"))
        for p in self.pending:
            if p.abandon is not None:
                p.abandon()
            self.reply(p.client, p.req, fail(self.loop.snap, "the daemon is shutting down", code="failed"))

    def forget(self, c: Client) -> None:
        """`c` went away: nobody to answer."""
        self.pending = [p for p in self.pending if p.client is not c]

    def _send(self, c: Client, req: dict, name: str, arg: object, wait_s: float,
              judge: Callable[[ipc.Snapshot], dict | None], abandon: Callable[[], None] | None = None) -> None:
        self.seq += 1
        self.ctx.conn.send((self.seq, name, arg))
        self.log.info("%s from uid %d (pid %d)", name, c.peer.uid, c.peer.pid)
        self.pending.append(Pending(c, req, self.seq, time.monotonic() + wait_s, judge, abandon))

    def stop_for(self, why: str) -> None:
        """The service itself asks the loop for a controlled stop of the run (nobody waits for an answer)."""
        self.seq += 1
        self.ctx.conn.send((self.seq, "stop", None))
        self.log.error("stopping the run: %s", why)

    def _need(self, cmd: str, states: tuple[State, ...], hint: str) -> None:
        state = self.loop.state
        if state not in states:
            raise RequestError("refused", f"{cmd} needs {'/'.join(s.name for s in states)}, the loop is "
                               f"{state.name}{': ' + hint if hint else ''}")

    # --- the commands ---------------------------------------------------------------------------
    def _cmd_estop(self, c: Client, req: dict) -> None:
        def judge(s: ipc.Snapshot) -> dict | None:
            return ok(s) if State(int(s["state"])) is State.ESTOP else fail(s, "the loop did not latch ESTOP")

        self._send(c, req, "estop", None, 2.0, judge)

    def _cmd_arm(self, c: Client, req: dict) -> None:
        self._need("arm", (State.DISABLED,), "reset a latched fault/e-stop first" if self.loop.state in
                   (State.FAULT, State.ESTOP) else "")
        if int(self.loop.snap["estop_pressed"]):
            raise RequestError("refused", "arm: the e-stop chain is open (release the button, then reset)")

        def judge(s: ipc.Snapshot) -> dict | None:
            st = State(int(s["state"]))
            if st is State.HOLD:
                return ok(s)
            return None if st is State.ENABLING else fail(s, f"arm failed: the loop is {st.name}")

        self._send(c, req, "arm", None, self.ctx.setup.limits.enable_timeout_s + 2.0, judge)

    def _cmd_disarm(self, c: Client, req: dict) -> None:
        self._need("disarm", (State.HOLD, State.ENABLING), "stop the experiment first"
                   if self.loop.state in (State.RUNNING, State.STOPPING) else "")
        self._send(c, req, "disarm", None, 2.0, lambda s: ok(s) if State(int(s["state"])) is State.DISABLED
                   else fail(s, "disarm failed"))

    def _cmd_reset(self, c: Client, req: dict) -> None:
        self._need("reset", (State.FAULT, State.ESTOP), "nothing is latched")
        t_ack: list[float] = []

        def judge(s: ipc.Snapshot) -> dict | None:
            st = State(int(s["state"]))
            if st is not State.DISABLED:
                return fail(s, f"reset refused: the cause has not cleared (state {st.name}, e-stop reason "
                            f"{int(s['estop_reason'])})")
            if not int(s["estop_pressed"]):
                return ok(s)
            t_ack.append(time.monotonic())  # the board is closing its relay: wait a little for it
            return ok(s, note="e-stop relay still open") if t_ack[-1] - t_ack[0] > 1.0 else None

        self._send(c, req, "reset", None, 3.0, judge)

    def _cmd_stop(self, c: Client, req: dict) -> None:
        self._need("stop", (State.RUNNING, State.STOPPING), "nothing is running")
        rec = self.runs.recorder
        if rec is not None and rec.stop_reason is None and self.loop.state is State.RUNNING:
            rec.stop_reason = f"cut short by a `stop` from uid {c.peer.uid} (pid {c.peer.pid})"

        def judge(s: ipc.Snapshot) -> dict | None:
            st = State(int(s["state"]))
            if st in (State.RUNNING, State.STOPPING):
                return None
            reply = ok(s) if st is State.HOLD else fail(s, f"stopped into {st.name}")
            reply["run"] = str(self.runs.last_run) if self.runs.last_run else None
            return reply

        self._send(c, req, "stop", None, 10.0, judge)

    def _cmd_start(self, c: Client, req: dict) -> None:
        path = Path(req["experiment"])
        if "\0" in req["experiment"]:
            raise RequestError("invalid", "start: the experiment path contains a NUL character")
        if not path.is_absolute():
            raise RequestError("invalid", "start: the experiment path must be absolute (the CLI resolves it)")
        self._check_startable()
        if self.loading is not None:
            raise RequestError("refused", f"start: another experiment is being loaded ({self.loading[2].path})")
        # read and validated by a thread: a big or hostile file never holds up the e-stops served here
        self.loading = (c, req, BackgroundLoad(path, self.cfg.max_experiment_bytes, self.ctx.setup, self.ctx.sim))

    def _check_startable(self) -> None:
        self._need("start", (State.HOLD,), "arm first" if self.loop.state is State.DISABLED else "")
        if int(self.loop.snap["exiting"]):
            raise RequestError("refused", "start: the daemon is shutting down")

    def _settle_load(self) -> None:
        """The experiment of a `start` has been loaded: start it if the loop is still where it was."""
        if self.loading is None or not self.loading[2].done:
            return
        c, req, job = self.loading
        self.loading = None
        if c.sock.fileno() < 0:
            return  # the client went away while its experiment was loading: nothing to start
        try:
            loaded = job.result()
            if self.loop.stopped:
                raise RequestError("failed", "the real-time loop is not running")
            self._check_startable()  # an e-stop (or anything else) that came in meanwhile wins
            self._start_loaded(c, req, loaded)
        except LoadError as exc:
            self.log.warning("refused start of %s from uid %d: %s", job.path, c.peer.uid, exc)
            self.reply(c, req, {"ok": False, "code": exc.code, "error": str(exc)})
        except RequestError as exc:
            self.log.warning("refused start from uid %d: %s", c.peer.uid, exc)
            self.reply(c, req, {"ok": False, "code": exc.code, "error": str(exc)})
        except Exception as exc:  # noqa: BLE001 - never take the service down over one start
            self.log.exception("start from uid %d failed", c.peer.uid)
            self.reply(c, req, {"ok": False, "code": "failed", "error": f"internal error: {type(exc).__name__}"})

    def _start_loaded(self, c: Client, req: dict, loaded: Loaded) -> None:
        setup = self.ctx.setup
        exp = loaded.experiment
        if self.runs.recorder is not None:
            self.runs.finish(self.loop.snap, self.loop.rt_died)
        try:
            folder = run_folder(Path(self.cfg.runs_dir), exp.name)
        except OSError as exc:
            raise LoadError("io", f"start: cannot create a run folder in {self.cfg.runs_dir}: "
                            f"{exc.strerror or exc}") from None
        try:
            mark_incomplete(folder, "started: the run has not finished, or its recorder was killed")
            (folder / "config" / "experiment.yaml").write_bytes(loaded.data)
            try:
                write_resolved_config(folder, dataclasses.replace(setup, experiment=exp), setup.devices,
                                      experiment_bytes=loaded.data)
            except OSError:
                raise
            except Exception:  # noqa: BLE001 - a copy of the daemon's own config is not worth refusing the run
                self.log.exception("run folder %s: config/ not complete", folder)
        except OSError as exc:
            shutil.rmtree(folder, ignore_errors=True)
            raise LoadError("io", f"start: cannot write the run folder {folder}: {exc.strerror or exc}") from None
        finished_before = int(self.loop.snap["finished_runs"])
        can_rec, can_reason = self.open_can_log(folder)

        def drop_can_log() -> None:
            if can_rec is not None:
                can_rec.stop()

        def judge(s: ipc.Snapshot) -> dict | None:
            if int(s["run_token"]) == seq:
                self.runs.begin(folder, exp, seq, int(s["run_t0_cycle"]), finished_before, can_rec, can_reason,
                                self.can_skipped)
                reply = ok(s)
                reply["run"] = str(folder)
                if loaded.warning:
                    reply["warning"] = loaded.warning
                return reply
            drop_can_log()
            shutil.rmtree(folder, ignore_errors=True)
            return fail(s, f"start refused by the loop (state {State(int(s['state'])).name})")

        def abandon() -> None:
            drop_can_log()
            shutil.rmtree(folder, ignore_errors=True)

        try:
            self._send(c, req, "start", exp, 2.0, judge, abandon=abandon)
        except BaseException:
            drop_can_log()
            raise
        seq = self.seq

    # --- status ---------------------------------------------------------------------------------
    def status_reply(self, peer: Peer | None = None) -> dict:
        s = self.loop.snap
        st = State(int(s["state"]))
        kind = int(s["active_kind"])
        fault = None
        if kind:
            fault = {"kind": kind_name(kind), "cycle": int(s["active_cycle"]), "value": s["active_value"],
                     "limit": s["active_limit"], "index": int(s["active_index"])}
        rec = self.runs.recorder
        last_run = self.runs.last_run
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
            "exiting": bool(int(s["exiting"])) or self.loop.rt_died,
            "loop_alive": not self.loop.rt_died and int(s["exiting"]) < 2,
            "experiment": {
                "name": s.experiment if (running or rec is not None) else None,
                "running": running,
                "run_time_s": s["run_time_s"] if running else None,
                "run": str(rec.folder) if rec is not None else (str(last_run) if last_run else None),
                "finished_runs": int(s["finished_runs"]),
            },
            "fault": fault,
            "faults": [{"kind": kind_name(k), "cycle": c, "value": v, "limit": lim, "index": i}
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
            "pose": [s[k] for k in ipc.POSE_FIELDS],
            "force_N": s["force_N"],
            "reference": [s[k] for k in ipc.REFERENCE_FIELDS],
            "force_ref_N": s["force_ref_N"],
            "legs_m": [s[k] for k in ipc.LEG_FIELDS],
            "wrench": [s[k] for k in ipc.WRENCH_FIELDS],
            "live": self.live_url,
        }
        if peer is not None:
            reply["you"] = {"uid": peer.uid, "may_command": may_command(peer, self.motion_gid)}
        return reply
