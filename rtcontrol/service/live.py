"""The live view: a Foxglove WebSocket server in the service process (`rtcontrol daemon --live HOST:PORT`).

A thread of the service process (never the real-time one) reads the status block at PUBLISH_HZ on
absolute deadlines and logs what it holds to foxglove-sdk channels; the SDK's server runs in threads
of its own and sends each message to the clients subscribed to its channel. A channel nobody
subscribes to costs one `has_sinks()` call per frame. The server is read-only: it advertises no
services, parameters or client publishing, so a viewer can watch but never command.

    /platform/pose        foxglove.PoseInFrame (frame "base"): the measured pose (FK)
    /platform/reference   foxglove.PoseInFrame (frame "base"): this cycle's pose reference
    /tf                   foxglove.FrameTransforms: base -> platform, base -> platform_reference
    /platform/wrench      JSON: contact force and its reference (N), the F/T wrench (plate frame, N, N m)
    /platform/legs        JSON: the six leg lengths (m)
    /platform/state       JSON: state, the latched fault and the last faults by name, experiment, devices
    /platform/timing      JSON: wake-up latency, compute time, missed periods
    /platform/log         foxglove.Log: state changes and new faults, for Foxglove's Log panel

Times: log time and the messages' timestamps are the wall clock at publication; every JSON message
also carries the loop's `cycle` and `t_s` (cycle / rate) to line up with the status socket (for the
wrench and the legs, the cycle of the status block's live part they come from; `force_N` is the newest).

foxglove-sdk is an optional dependency (`pip install rtcontrol[live]`): imported only when the server
starts, in the service process after the fork (its runtime starts threads, which must not exist in
the real-time process when it forks, and the daemon without --live never loads it).
"""

from __future__ import annotations

import contextlib
import importlib.util
import ipaddress
import logging
import socket
import threading
import time
from typing import Any

from rtcontrol.control.supervisor import State
from rtcontrol.core.errors import RtControlError
from rtcontrol.core.linalg import quaternion_rpy as quaternion
from rtcontrol.runtime import ipc
from rtcontrol.service.protocol import kind_name

PUBLISH_HZ = 100.0  # twice the 50 Hz a viewer needs: a late frame of a loaded host still leaves >= 50 Hz
DEFAULT_HOST = "127.0.0.1"
INSTALL_HINT = "pip install rtcontrol[live]"

_NUM = {"type": "number"}
_INT = {"type": "integer"}


def _schema(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props}


WRENCH_SCHEMA = _schema("rtcontrol.Wrench", {
    "cycle": _INT, "t_s": _NUM, "force_N": _NUM, "force_ref_N": _NUM, "fx_N": _NUM, "fy_N": _NUM, "fz_N": _NUM,
    "tx_Nm": _NUM, "ty_Nm": _NUM, "tz_Nm": _NUM})
LEGS_SCHEMA = _schema("rtcontrol.Legs", {"cycle": _INT, "t_s": _NUM,
                                         "length_m": {"type": "array", "items": _NUM}})
STATE_SCHEMA = _schema("rtcontrol.State", {
    "cycle": _INT, "t_s": _NUM, "state": {"type": "string"}, "ready": {"type": "boolean"},
    "exiting": {"type": "boolean"}, "experiment": {"type": ["string", "null"]}, "running": {"type": "boolean"},
    "run_time_s": {"type": ["number", "null"]}, "fault": {"type": ["object", "null"]},
    "faults": {"type": "array", "items": {"type": "string"}}, "faults_total": _INT,
    "estop_pressed": {"type": "boolean"}, "estop_reason": _INT, "drive_missing": _INT, "ft_age_periods": _INT})
TIMING_SCHEMA = _schema("rtcontrol.Timing", {
    "cycle": _INT, "t_s": _NUM, "wakeup_latency_us": _NUM, "wakeup_max_us": _NUM, "compute_us": _NUM,
    "compute_max_us": _NUM, "missed_total": _INT, "overruns_in_a_row": _INT})


def parse_address(text: str) -> tuple[str, int]:
    """`HOST:PORT`, `:PORT` or `PORT` (host 127.0.0.1); `[v6]:PORT` for IPv6. Raises RtControlError."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    host = host.strip("[]") or DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        raise RtControlError(f"--live {text!r}: expected HOST:PORT (e.g. 127.0.0.1:8765)") from None
    if not 0 <= number <= 65535:
        raise RtControlError(f"--live {text!r}: port out of range")
    return host, number


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def preflight(host: str, port: int) -> None:
    """Before the fork (the daemon exits 2 with the reason): foxglove-sdk is installed (found, not
    imported: see the module's docstring) and HOST:PORT can be bound now."""
    try:
        found = importlib.util.find_spec("foxglove") is not None
    except (ImportError, ValueError):  # ValueError: a module of that name without a spec (None) is loaded
        found = False
    if not found:
        raise RtControlError(f"--live needs foxglove-sdk, which is not installed: {INSTALL_HINT}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise RtControlError(f"--live {host}:{port}: {exc.strerror}") from None
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise RtControlError(f"--live {host}:{port}: cannot bind ({exc.strerror})") from None


class LiveServer:
    """The Foxglove server and its publishing thread. start() binds (raises on failure), stop() ends both."""

    def __init__(self, status: ipc.StatusBlock, rate_hz: float, host: str, port: int, log: logging.Logger,
                 publish_hz: float = PUBLISH_HZ) -> None:
        self.status = status
        self.rate = rate_hz
        self.host = host
        self.port = port
        self.log = log
        self.period = 1.0 / publish_hz
        self.frames = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._last_state: int | None = None
        self._last_events = 0

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def start(self) -> None:
        import foxglove  # optional, and only here: see the module's docstring
        from foxglove import channels, messages

        self._fg, self._msg = foxglove, messages
        # channels of our own, not the SDK's global context; kept: the channels go unadvertised once it is collected
        self._ctx = ctx = foxglove.Context()
        self._server = foxglove.start_server(name="rtcontrol", host=self.host, port=self.port, context=ctx)
        self.port = int(self._server.port)
        self._pose = channels.PoseInFrameChannel("/platform/pose", context=ctx)
        self._ref = channels.PoseInFrameChannel("/platform/reference", context=ctx)
        self._tf = channels.FrameTransformsChannel("/tf", context=ctx)
        self._logch = channels.LogChannel("/platform/log", context=ctx)
        self._wrench = foxglove.Channel("/platform/wrench", schema=WRENCH_SCHEMA, context=ctx)
        self._legs = foxglove.Channel("/platform/legs", schema=LEGS_SCHEMA, context=ctx)
        self._state = foxglove.Channel("/platform/state", schema=STATE_SCHEMA, context=ctx)
        self._timing = foxglove.Channel("/platform/timing", schema=TIMING_SCHEMA, context=ctx)
        self._channels = (self._pose, self._ref, self._tf, self._logch, self._wrench, self._legs, self._state,
                          self._timing)
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._server is not None:
            with contextlib.suppress(Exception):
                self._server.stop()
            self._server = None

    def _run(self) -> None:
        failed = False
        next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t += self.period
            now = time.monotonic()
            if next_t < now:
                next_t = now  # fell behind (the service was not scheduled): no burst to catch up
            if not any(ch.has_sinks() for ch in self._channels):
                continue  # nobody watches: not even the status block is read
            try:
                self.publish(self.status.read(), time.time_ns())
                self.frames += 1
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - the live view must never take the service down
                if not failed:
                    self.log.exception("live view: publishing failed (keeps trying)")
                failed = True

    def publish(self, s: ipc.Snapshot, now_ns: int) -> None:
        """One frame: every subscribed channel gets this snapshot (unsubscribed ones are skipped)."""
        m = self._msg
        sec, nsec = divmod(now_ns, 1_000_000_000)
        stamp = m.Timestamp(sec, nsec)
        cycle = int(s["cycle"])
        t_s = cycle / self.rate
        pose = [s[k] for k in ipc.POSE_FIELDS]
        ref = [s[k] for k in ipc.REFERENCE_FIELDS]
        if self._pose.has_sinks():
            self._pose.log(m.PoseInFrame(timestamp=stamp, frame_id="base", pose=_pose(m, pose)), log_time=now_ns)
        if self._ref.has_sinks():
            self._ref.log(m.PoseInFrame(timestamp=stamp, frame_id="base", pose=_pose(m, ref)), log_time=now_ns)
        if self._tf.has_sinks():
            self._tf.log(m.FrameTransforms(transforms=[_transform(m, stamp, "platform", pose),
                                                       _transform(m, stamp, "platform_reference", ref)]),
                         log_time=now_ns)
        live_cycle = int(s["live_cycle"])  # the references, legs and wrench are from this cycle (ipc.LIVE_FIELDS)
        live_t = live_cycle / self.rate
        if self._wrench.has_sinks():
            w = [s[k] for k in ipc.WRENCH_FIELDS]
            self._wrench.log({"cycle": live_cycle, "t_s": live_t, "force_N": s["force_N"],
                              "force_ref_N": s["force_ref_N"], "fx_N": w[0], "fy_N": w[1], "fz_N": w[2],
                              "tx_Nm": w[3], "ty_Nm": w[4], "tz_Nm": w[5]}, log_time=now_ns)
        if self._legs.has_sinks():
            self._legs.log({"cycle": live_cycle, "t_s": live_t, "length_m": [s[k] for k in ipc.LEG_FIELDS]},
                           log_time=now_ns)
        state = int(s["state"])
        if self._state.has_sinks():
            self._state.log(state_message(s, t_s), log_time=now_ns)
        if self._timing.has_sinks():
            self._timing.log({"cycle": cycle, "t_s": t_s, **{k: s[k] for k in (
                "wakeup_latency_us", "wakeup_max_us", "compute_us", "compute_max_us")},
                "missed_total": int(s["missed_total"]), "overruns_in_a_row": int(s["overruns_in_a_row"])},
                log_time=now_ns)
        self._log_changes(s, state, stamp, now_ns)

    def _log_changes(self, s: ipc.Snapshot, state: int, stamp: Any, now_ns: int) -> None:  # noqa: ANN401
        total = int(s["events_total"])
        lines = []
        if state != self._last_state:
            lines.append((1, f"state {State(state).name}"))  # INFO
        if total > self._last_events:
            new = s.events[-min(total - self._last_events, len(s.events)):] if s.events else ()
            lines += [(3, f"fault {kind_name(k)} at cycle {c}: {v:.6g} vs {lim:.6g}") for k, c, v, lim, _ in new]
        self._last_state, self._last_events = state, total
        if lines and self._logch.has_sinks():
            level = self._msg.LogLevel
            for lvl, text in lines:
                self._logch.log(self._msg.Log(timestamp=stamp, level=level.Warning if lvl == 3 else level.Info,
                                              message=text, name="rtcontrol"), log_time=now_ns)


def state_message(s: ipc.Snapshot, t_s: float) -> dict[str, Any]:
    """/platform/state: the state and faults by name (the status socket's names, docs/service.md)."""
    st = State(int(s["state"]))
    kind = int(s["active_kind"])
    running = st in (State.RUNNING, State.STOPPING)
    return {
        "cycle": int(s["cycle"]), "t_s": t_s, "state": st.name, "ready": bool(int(s["ready"])),
        "exiting": bool(int(s["exiting"])), "experiment": s.experiment or None, "running": running,
        "run_time_s": s["run_time_s"] if running else None,
        "fault": {"kind": kind_name(kind), "cycle": int(s["active_cycle"]), "value": s["active_value"],
                  "limit": s["active_limit"], "index": int(s["active_index"])} if kind else None,
        "faults": [kind_name(k) for k, *_ in s.events], "faults_total": int(s["events_total"]),
        "estop_pressed": bool(int(s["estop_pressed"])), "estop_reason": int(s["estop_reason"]),
        "drive_missing": int(s["drive_missing"]), "ft_age_periods": int(s["ft_age_periods"]),
    }


def _pose(m: Any, p: list) -> Any:  # noqa: ANN401 - foxglove.messages is imported lazily
    x, y, z, w = quaternion(p[3], p[4], p[5])
    return m.Pose(position=m.Vector3(x=p[0], y=p[1], z=p[2]), orientation=m.Quaternion(x=x, y=y, z=z, w=w))


def _transform(m: Any, stamp: Any, child: str, p: list) -> Any:  # noqa: ANN401
    x, y, z, w = quaternion(p[3], p[4], p[5])
    return m.FrameTransform(timestamp=stamp, parent_frame_id="base", child_frame_id=child,
                            translation=m.Vector3(x=p[0], y=p[1], z=p[2]),
                            rotation=m.Quaternion(x=x, y=y, z=z, w=w))
