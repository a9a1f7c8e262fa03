"""The wire around the kill: an independent listener on every CAN channel, and what its frames show.

The listener records every frame with its kernel receive timestamp (CLOCK_REALTIME) from a thread;
`analyse` turns the frames around the kill into times from it (the controller's last frame and
heartbeat, each drive's EMCY, the drives' state and the legs' speed at the kill, how late the
simulator process ran).
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can

from drivers.canopen402 import codecs as cc
from drivers.canopen402.bus import open_bus
from drivers.canopen402.config import CanConfig
from drivers.canopen402.statemachine import State402, decode_state

# The listener thread's SCHED_FIFO priority: above the daemon's (configs.DAEMON_FIFO_PRIORITY, 10), below the
# simulator process's (configs.SIM_FIFO_PRIORITY, 20). It sleeps in select() between frames.
LISTENER_FIFO_PRIORITY = 15


@dataclass
class Frame:
    t_ns: int  # kernel receive time, CLOCK_REALTIME ns
    bus: int
    cob: int
    data: bytes


class WireListener:
    """Every frame on every configured bus, with its kernel timestamp, recorded by a thread."""

    def __init__(self, can_cfg: CanConfig) -> None:
        self.cfg = can_cfg
        self.buses = [open_bus(b) for b in can_cfg.buses]
        for bus in self.buses:
            _enlarge_receive_buffer(bus)
        self.frames: list[Frame] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="drill-listener", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        _listener_priority()
        fds = {bus.fileno(): i for i, bus in enumerate(self.buses)}
        try:
            while not self._stop.is_set():
                ready, _, _ = select.select(list(fds), [], [], 0.01)
                for fd in ready:
                    i = fds[fd]
                    bus = self.buses[i]
                    while (msg := bus.recv(0.0)) is not None:
                        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                            continue
                        f = Frame(round(msg.timestamp * 1e9), i, msg.arbitration_id, bytes(msg.data))
                        with self._lock:
                            self.frames.append(f)
        except (OSError, ValueError, can.CanError):  # the buses shut down under a thread that ran late (slow VM)
            if not self._stop.is_set():
                raise

    def snapshot(self) -> list[Frame]:
        with self._lock:
            return list(self.frames)

    def caught_up(self, within_ns: int = 50_000_000) -> bool:
        """The last frame heard is this recent (a busy bus: the thread keeps up with the wire)."""
        with self._lock:
            return bool(self.frames) and self.frames[-1].t_ns >= time.time_ns() - within_ns

    def recent(self, since_ns: int, margin_ns: int = 1_000_000_000) -> list[Frame]:
        """The frames received since about `since_ns` (receive order is time order per bus: a margin)."""
        with self._lock:
            frames = self.frames
            i = len(frames)
            while i > 0 and frames[i - 1].t_ns >= since_ns - margin_ns:
                i -= 1
            return frames[i:]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def sdo_statusword(self, leg: int, timeout_s: float) -> int | None:
        """SDO upload of 0x6041 from the drive of `leg` (after stop(): this thread reads the bus itself)."""
        d = next(d for d in self.cfg.drives if d.leg == leg)
        bus = self.buses[self.cfg.bus_index(d.bus)]
        request = bytes([0x40, 0x41, 0x60, 0x00, 0, 0, 0, 0])
        bus.send(can.Message(arbitration_id=cc.COB_SDO_RX + d.node_id, data=request, is_extended_id=False))
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = bus.recv(min(left, 0.05))
            if msg is None or msg.arbitration_id != cc.COB_SDO_TX + d.node_id or len(msg.data) < 6:
                continue
            data = bytes(msg.data)
            if data[1:4] == request[1:4] and data[0] & 0xE0 == 0x40:  # expedited upload response
                return data[4] | data[5] << 8
        return None

    def close(self) -> None:
        self.stop()
        for bus in self.buses:
            with contextlib.suppress(Exception):
                bus.shutdown()


def _listener_priority() -> None:
    """This thread at SCHED_FIFO LISTENER_FIFO_PRIORITY where permitted (best effort).

    A localcan socket queues net.unix.max_dgram_qlen frames (10 by default): a listener that a loaded
    host keeps off the CPU for a few ms at 1 kHz loses frames, and a run of lost heartbeats reads as the
    simulator process stalling ("ran N ms behind the wire"). Measured at load 5-6 on the shared 2-core
    host: 2 runs of 3 failed so, with the drives' and the controller's heartbeat gaps both 50-195 ms.
    """
    with contextlib.suppress(OSError, AttributeError):  # not permitted, or not Linux: as before
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(LISTENER_FIFO_PRIORITY))


def _enlarge_receive_buffer(bus: Any) -> None:  # noqa: ANN401 - a python-can bus
    """Room for a burst while the listener thread waits for the GIL (best effort)."""
    sock = getattr(bus, "socket", None) or getattr(getattr(bus, "_multicast", None), "_socket", None)
    if isinstance(sock, socket.socket):
        try:  # beyond net.core.rmem_max when permitted (root): a starved thread must not lose frames
            sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 1 << 22)
        except OSError:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)


@dataclass
class Wire:
    """What the listener saw, relative to the kill (ms; None = not seen)."""

    kill_to_last_controller_frame_ms: float | None = None
    last_controller_frame: str = ""
    kill_to_last_heartbeat_ms: float | None = None  # the controller's 0x77F; negative = before the kill
    controller_heartbeat_max_gap_ms: float | None = None  # between its heartbeats before the kill (vs the consumer)
    kill_to_emcy_ms: list[float | None] = field(default_factory=lambda: [None] * 6)
    emcy_codes: list[int | None] = field(default_factory=lambda: [None] * 6)
    state_at_kill: list[str] = field(default_factory=lambda: ["?"] * 6)
    leg_speed_at_kill_mm_per_s: float | None = None
    drive_heartbeats_after: list[int] = field(default_factory=lambda: [0] * 6)
    drive_nmt_after: list[int | None] = field(default_factory=lambda: [None] * 6)
    drive_heartbeat_max_gap_ms: float | None = None  # between a drive's heartbeats around the kill, until it faulted
    sim_lag_ms: float | None = None  # the controller's last SYNC -> the drives' answer to it
    frames_after_kill_from_controller: int = 0
    emcy_before_kill: list[str] = field(default_factory=list)  # within the listener's window


def analyse(frames: list[Frame], can_cfg: CanConfig, kill_ns: int, metres_per_count: float,
            alive_after_ns: int | None = None) -> Wire:
    """The wire around the kill: times from `kill_ns` (just before os.kill); a controller frame stamped
    after `alive_after_ns` (default kill_ns) means the process lived on."""
    w = Wire()
    alive_until = kill_ns if alive_after_ns is None else alive_after_ns
    nodes = {d.node_id: d.leg for d in can_cfg.drives}
    ctrl_hb = cc.COB_HEARTBEAT + can_cfg.controller_node_id
    rpdos = {cc.COB_RPDO1 + n for n in nodes}
    last_ctrl: Frame | None = None
    last_hb: Frame | None = None
    ctrl_hb_gap_ns = 0  # per bus: each drive's consumer hears its own bus
    last_hb_on: dict[int, int] = {}
    last_tpdo: dict[int, Frame] = {}
    hb_times: list[list[int]] = [[] for _ in range(6)]  # the drives' heartbeats: the last before the kill, all after
    last_sync: dict[int, int] = {}
    last_answer: dict[int, int] = {}  # per bus: the last TPDO (the answer to the last SYNC, however late)
    for f in sorted(frames, key=lambda f: f.t_ns):
        cob = f.cob
        if cob == cc.COB_SYNC or cob == cc.COB_NMT or cob in rpdos or cob == ctrl_hb:
            last_ctrl = f
            if cob == ctrl_hb:
                if f.bus in last_hb_on and f.t_ns <= kill_ns:
                    ctrl_hb_gap_ns = max(ctrl_hb_gap_ns, f.t_ns - last_hb_on[f.bus])
                last_hb_on[f.bus] = f.t_ns
                last_hb = f
            elif cob == cc.COB_SYNC:
                last_sync[f.bus] = f.t_ns
            if f.t_ns > alive_until:
                w.frames_after_kill_from_controller += 1
        elif cc.COB_TPDO1 < cob <= cc.COB_TPDO1 + 127 and cob - cc.COB_TPDO1 in nodes:
            last_answer[f.bus] = f.t_ns
            if f.t_ns <= kill_ns:
                last_tpdo[nodes[cob - cc.COB_TPDO1]] = f
        elif cc.COB_EMCY < cob <= cc.COB_EMCY + 127 and cob - cc.COB_EMCY in nodes:
            leg = nodes[cob - cc.COB_EMCY]
            code = cc.decode_emcy(f.data).code if len(f.data) >= 3 else None
            if f.t_ns <= kill_ns:
                w.emcy_before_kill.append(f"leg {leg + 1}: 0x{code or 0:04X} at {(f.t_ns - kill_ns) / 1e6:.1f} ms")
            elif w.kill_to_emcy_ms[leg] is None and code == cc.EMCY_HEARTBEAT:
                w.kill_to_emcy_ms[leg] = (f.t_ns - kill_ns) / 1e6
                w.emcy_codes[leg] = code
            elif w.emcy_codes[leg] is None:
                w.emcy_codes[leg] = code
        elif cc.COB_HEARTBEAT < cob <= cc.COB_HEARTBEAT + 127 and cob - cc.COB_HEARTBEAT in nodes and f.data:
            leg = nodes[cob - cc.COB_HEARTBEAT]
            if f.t_ns <= kill_ns:
                hb_times[leg] = [f.t_ns]
                continue
            w.drive_heartbeats_after[leg] += 1
            w.drive_nmt_after[leg] = f.data[0]
            hb_times[leg].append(f.t_ns)
    if last_ctrl is not None:
        w.kill_to_last_controller_frame_ms = (last_ctrl.t_ns - kill_ns) / 1e6
        w.last_controller_frame = f"0x{last_ctrl.cob:03X}"
    if last_hb is not None:
        w.kill_to_last_heartbeat_ms = (last_hb.t_ns - kill_ns) / 1e6
    if ctrl_hb_gap_ns:
        w.controller_heartbeat_max_gap_ms = ctrl_hb_gap_ns / 1e6
    # the simulator process's own ticks, seen on the wire: its heartbeat producer runs in the same
    # poll as the 0x1016 consumer, so a long gap up to the fault is a stall of that process
    gaps = []
    for leg in range(6):
        off = w.kill_to_emcy_ms[leg]
        ts = [t for t in hb_times[leg] if off is None or t <= kill_ns + round(off * 1e6) + 20_000_000]
        gaps += [(b - a) / 1e6 for a, b in zip(ts, ts[1:], strict=False)]
    w.drive_heartbeat_max_gap_ms = max(gaps) if gaps else None
    # and how far it lagged behind the wire: it answers the controller's last SYNC this late (a
    # simulator slower than real time works through a backlog, and its drives see the controller's
    # last heartbeat only then: their consumer counts from there)
    lags = [(last_answer[b] - t) / 1e6 for b, t in last_sync.items() if last_answer.get(b, 0) > t]
    w.sim_lag_ms = max(lags) if lags else None
    speeds = []
    for leg, f in last_tpdo.items():
        sw, _, vel = cc.TPDO1.unpack(f.data[: cc.TPDO1.size])
        w.state_at_kill[leg] = decode_state(sw).name
        speeds.append(abs(vel) * cc.VELOCITY_UNIT_COUNTS_PER_S * metres_per_count * 1000.0)
    if speeds:
        w.leg_speed_at_kill_mm_per_s = max(speeds)
    return w


def settled_enabled(frames: list[Frame], can_cfg: CanConfig, now_ns: int, settled_s: float = 0.3) -> bool:
    """Every drive sent TPDOs in the last `settled_s`, each of them saying Operation enabled."""
    nodes = {d.node_id: d.leg for d in can_cfg.drives}
    since = now_ns - round(settled_s * 1e9)
    seen: dict[int, bool] = {}
    for f in frames:
        node = f.cob - cc.COB_TPDO1
        if f.t_ns >= since and node in nodes and cc.COB_TPDO1 < f.cob <= cc.COB_TPDO1 + 127:
            ok = decode_state(cc.TPDO1.unpack(f.data[: cc.TPDO1.size])[0]) is State402.OPERATION_ENABLED
            seen[nodes[node]] = seen.get(nodes[node], True) and ok
    return len(seen) == len(nodes) and all(seen.values())


def wire_summary(listener: WireListener, seconds: float = 2.0) -> str:
    """What the listener heard lately, by COB-ID (a diagnostic for a drill that could not start)."""
    now = time.time_ns()
    frames = [f for f in listener.recent(now - round(seconds * 1e9)) if f.t_ns >= now - seconds * 1e9]
    counts: dict[str, int] = {}
    for f in frames:
        key = f"bus{f.bus}:0x{f.cob:03X}"
        counts[key] = counts.get(key, 0) + 1
    last = listener.frames[-1].t_ns if listener.frames else None
    return (f"the listener ({'alive' if listener._thread.is_alive() else 'DEAD'}, {len(listener.frames)} frames, "  # noqa: SLF001
            f"last {None if last is None else round((now - last) / 1e6)} ms ago) heard in {seconds:g} s: "
            + (", ".join(f"{k} x{v}" for k, v in sorted(counts.items())) or "nothing"))
