"""The real daemon-SIGKILL drill: `hil-sim serve` and `rtcontrol daemon` as two processes, the daemon killed.

    hil-sim serve --config CFG --experiment EXP --info sim.json        (wall clock: the drives keep real time)
    rtcontrol daemon --config CFG --sim-info sim.json --socket S --runs R  (the devices at sim.json's addresses)
    reset, arm, start a free-space move (through the control socket, as an operator would)
    ... RUNNING, the legs moving: os.kill(daemon, SIGKILL)

An independent python-can listener on every CAN channel (opened shortly before the kill) measures,
from the frames' kernel receive timestamps and the instant of the kill (both CLOCK_REALTIME):

* kill -> the last frame the controller put on any bus (SYNC, RPDO, its heartbeat, NMT): ~0 or
  negative, the process is gone;
* kill -> each drive's EMCY 0x8130 (heartbeat consumer, 0x1016): the drive's fault reaction, its
  amplifier off in the same step; "all drives disabled" is the last of the six;
* the last controller heartbeat -> each EMCY: the consumer's own timeout, not luck;
* afterwards the listener asks every drive for its statusword (SDO upload of 0x6041): Fault, not
  Operation enabled; the drives' own heartbeats (NMT state) are reported as seen after the kill.

Before the kill it checks, from the same wire, that the drives were in Operation enabled and that
the legs were moving (TPDO statusword and velocity); afterwards that the daemon died of SIGKILL,
that its service process noticed and finished the run folder by itself (summary.json
`daemon_died`, telemetry.csv rows without a gap up to the cycle it last reported).

Cross-process CAN: SocketCAN vcan0..2 when the kernel has them (a lab PC, the VM of tests/vcan);
elsewhere python-can's `udp_multicast` interface (loopback multicast; needs msgpack), one group and
one UDP port per bus, chosen at random per drill so concurrent runs on one host do not hear each
other (a udp_multicast socket receives every group joined on its port, hence distinct ports).

The bound: every drive disabled <= TARGET_MS (issue 9: 100 ms) after the kill. The last controller
heartbeat precedes the kill by 0..controller_heartbeat_ms, so kill -> disabled is the consumer timeout
minus that, plus the drive's reaction; a death right after a heartbeat is the worst case, so the
configuration meets the target by design only if drive_consumer_timeout_ms + REACTION_SLACK_MS <=
TARGET_MS (checked: a failure otherwise), and each drive must fault between its consumer timeout
and that plus REACTION_SLACK_MS after the last heartbeat on the wire (the consumer, promptly).
How late the simulator process ran is measured on the wire (gaps in the drives' heartbeats, its
answer to the controller's last SYNC) and added to both; beyond LATE_LIMIT_MS the drill fails
(it would measure the simulator, not the drives) unless the caller allows it (the emulated VM).

Where the daemon's loop cannot run (the VM: Python ~15x slower, and the shipped gains need >= 200
Hz), `python -m rtcontrol.lab.drill_process hold` is the controller process killed instead: the same
drivers, the e-stop chain reset, the drives enabled, SYNC + RPDO + heartbeat at a low rate.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import random
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import yaml

from drivers.canopen402 import codecs as cc
from drivers.canopen402.bus import open_bus
from drivers.canopen402.config import CanConfig, load_can_config
from drivers.canopen402.statemachine import State402, decode_state
from rtcontrol.core.paths import ROOT
from rtcontrol.runs.sim.process import VCAN_CHANNELS, fifo_permitted, fifo_preexec, vcan_missing

REPO = ROOT
SIM_POLL_MS = 5.0  # hil-sim serve's longest select() timeout (wall clock: shorter, to the drives' next timer)
LATE_LIMIT_MS = 50.0  # a simulator process further behind the wire than this makes the drill meaningless: fail
REACTION_SLACK_MS = 10.0  # the drive's reaction beyond its consumer timeout (the emulated one: wake-up + scheduling;
# a longer stall of the simulator process is measured, added)
# A controller frame stamped this long after os.kill returned: the process lived on. Between time_ns() and
# os.kill the runner can be preempted while the daemon runs on (measured 0.6 ms), and a loaded host's
# loopback delivers (stamps) a frame late (measured 2.8 ms after os.kill returned); a live controller
# would go on sending every cycle for the whole listening window.
STAMP_SLACK_MS = 10.0
TARGET_MS = 100.0  # issue 9: daemon SIGKILL -> drives disabled <= 100 ms (the drill's bound)
KILL_AT_RUN_S = 0.3  # kill this long into the move (the first waypoint ramps over 1 s: every leg moving)
MOVING_MM_PER_S = 0.5  # "the legs were moving": some leg faster than this in the last TPDOs before the kill
LISTEN_BEFORE_S = 0.25  # the listener opens this long before the kill
LISTEN_AFTER_S = 0.6  # and records this long after it (at least; until every drive reacted + margin)
WINDOW_NS = 2_000_000_000  # the frames analysed: from this long before the kill
PROCESS_RATE_HZ = 250.0  # default control rate of the two-process drill (the daemon must hold it beside hil-sim)
FREE_MOVE = "free-space-precision.yaml"
# The simulator process stands in for the drives' own hardware, whose timing does not depend on how
# loaded the controller PC is: it runs SCHED_FIFO when permitted (it sleeps in select() between
# frames, never spins). Without it, on a loaded host, the controller's TPDO wait starves it.
SIM_FIFO_PRIORITY = 20
# The daemon's loop (and the bare controller) run SCHED_FIFO too, below the simulator, as on the lab PC
# (there: 80, pinned): on this loaded shared host a SCHED_OTHER daemon stalled 70+ ms at times, past
# the drives' consumer timeout less a heartbeat period, and the drives faulted before the kill.
DAEMON_FIFO_PRIORITY = SIM_FIFO_PRIORITY - 10
# The controller's own detections (feedback/TPDO/F/T timeouts, overruns, drive and e-stop board
# heartbeats) are widened in the drill's copy to ride out a host stall this long: on a loaded shared
# host they otherwise trip before the kill. They are the other drills' subject. (A stall longer than the
# drives' consumer timeout minus the controller heartbeat period faults the drives themselves.)
HOST_STALL_MS = 100
HOST_STALL_S = HOST_STALL_MS / 1000.0
FT_CUTOFF_FRACTION = 0.4  # at low drill rates the F/T low-pass cutoff is capped at this fraction of the rate
HOLD_VOLTS = 0.3  # the bare controller's armature voltage on every leg (the legs move at a few mm/s)
HOLD_LISTEN_S = 0.5  # with the bare controller: listen at least this long before the kill


# --- the cross-process channel ---------------------------------------------------------------------
def vcan_available() -> bool:
    return vcan_missing(VCAN_CHANNELS) is None


def udp_multicast_available() -> bool:
    try:
        import msgpack  # noqa: F401 - python-can's udp_multicast packs frames with it
    except ImportError:
        return False
    return True


def cross_process_interface(prefer: str = "auto") -> str | None:
    """'socketcan' (vcan0..2 present), 'udp_multicast' (msgpack installed), or None; `prefer` forces one."""
    if prefer == "socketcan":
        return "socketcan" if vcan_available() else None
    if prefer == "udp_multicast":
        return "udp_multicast" if udp_multicast_available() else None
    if prefer != "auto":
        # not localcan (drivers/canbus_local.py): its frames are stamped when a receiver reads them, so
        # the listener would time its own scheduling, not the wire (SocketCAN and udp_multicast: the kernel)
        raise ValueError(f"unknown CAN interface {prefer!r} (auto, socketcan, udp_multicast)")
    if vcan_available():
        return "socketcan"
    return "udp_multicast" if udp_multicast_available() else None


def _free_udp_ports(n: int, rng: random.Random) -> list[int]:
    """n consecutive UDP ports nobody has bound (a bind without SO_REUSEADDR fails on a bound port)."""
    for _ in range(200):
        base = rng.randrange(20000, 60000 - n)
        ok = True
        for p in range(base, base + n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(("", p))
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise
                ok = False
            finally:
                s.close()
            if not ok:
                break
        if ok:
            return list(range(base, base + n))
    raise RuntimeError("no free UDP ports for the udp_multicast buses")


# --- configuration copies --------------------------------------------------------------------------
def make_configs(base: Path, dst: Path, rate_hz: float, interface: str, realtime: bool = False,
                 seed: int | None = None, physics_rate_hz: float | None = None) -> Path:
    """`dst/config`: the config folder at `rate_hz` on the cross-process `interface`.

    The copy keeps the drives' timing (heartbeats, the 0x1016 consumer timeout); it changes the rate
    (the F/T bias keeps its duration; the F/T low-pass stays below Nyquist), the CAN channels
    (udp_multicast: a random group and port per bus), widens the controller's own detections to
    ride out a HOST_STALL_MS stall and, unless `realtime`, lowers the real-time host settings (SCHED_FIFO
    DAEMON_FIFO_PRIORITY, below the simulator's; no CPU pin or cpu_dma_latency: the daemon shares the
    host with the simulator process).
    `physics_rate_hz`: the plant's sub-step rate (and its mass-matrix refresh at most a quarter of
    it), for a simulator that cannot otherwise keep real time (the emulated VM).
    """
    from rtcontrol.lab.drill import config_for_rate

    tmp = config_for_rate(rate_hz, base)
    cfg = dst / "config"
    try:
        if cfg.exists():
            shutil.rmtree(cfg)
        shutil.copytree(tmp, cfg)
    finally:
        shutil.rmtree(tmp.parent, ignore_errors=True)
    stall_periods = max(1, math.ceil(HOST_STALL_S * rate_hz))
    ctl = cfg / "controller.yaml"
    text = ctl.read_text()
    edits = [("feedback_timeout_periods", str(stall_periods)), ("overruns_in_a_row", str(10 * stall_periods))]
    if not realtime:
        edits += [("sched_fifo_priority", str(DAEMON_FIFO_PRIORITY)), ("cpu", "null"), ("dma_latency", "false")]
    for key, value in edits:
        text, n = re.subn(rf"(?m)^(\s+){key}:\s*\S+", rf"\g<1>{key}: {value}", text)
        if n != 1:
            raise ValueError(f"{ctl}: no {key} line to replace")
    ctl.write_text(text)
    if physics_rate_hz is not None:
        plat = cfg / "platform.yaml"
        text = plat.read_text()
        refresh = float(re.search(r"(?m)^\s+mass_matrix_refresh_hz:\s*([0-9.e+]+)", text).group(1))
        for key, value in (("physics_rate_hz", physics_rate_hz), ("mass_matrix_refresh_hz",
                                                                  min(refresh, physics_rate_hz / 4))):
            text, n = re.subn(rf"(?m)^(\s+){key}:\s*\S+", rf"\g<1>{key}: {value:g}", text)
            if n != 1:
                raise ValueError(f"{plat}: no simulation.{key} line to replace")
        plat.write_text(text)
    dev_file = cfg / "devices.yaml"
    dev = yaml.safe_load(dev_file.read_text())
    # the controller's own detections (tested by the other drills) ride out a host stall; the drives'
    # consumer timeout, the thing measured here, stays as configured
    dev["can"]["tpdo_missing_limit"] = stall_periods
    dev["can"]["drive_heartbeat_timeout_ms"] = max(int(dev["can"]["drive_heartbeat_timeout_ms"]), HOST_STALL_MS)
    if "timeout_periods" in dev.get("ft_sensor", {}):
        dev["ft_sensor"]["timeout_periods"] = max(int(dev["ft_sensor"]["timeout_periods"]), stall_periods)
    if "estop" in dev:
        dev["estop"]["heartbeat_timeout_ms"] = max(int(dev["estop"]["heartbeat_timeout_ms"]), HOST_STALL_MS)
    filt = dev.get("ft_sensor", {}).get("filter", {})
    if filt.get("cutoff_hz") and float(filt["cutoff_hz"]) >= FT_CUTOFF_FRACTION * rate_hz:
        # the F/T low-pass must stay below Nyquist at a low drill rate (the free-space move ignores force)
        filt["cutoff_hz"] = round(FT_CUTOFF_FRACTION * rate_hz, 3)
    buses = dev["can"]["buses"]
    if interface == "udp_multicast":
        rng = random.Random(seed)
        ports = _free_udp_ports(len(buses), rng)
        a, b = rng.randrange(1, 255), rng.randrange(1, 255)
        for i, name in enumerate(buses):
            buses[name] = {"interface": "udp_multicast", "channel": f"239.{a}.{b}.{i + 1}",
                           "options": {"port": ports[i]}}
    elif interface == "socketcan":
        for i, name in enumerate(buses):
            buses[name] = {"interface": "socketcan", "channel": VCAN_CHANNELS[i]}
    else:
        raise ValueError(f"not a cross-process CAN interface: {interface!r}")
    dev_file.write_text("# drill copy (rtcontrol/lab/drill_process.py)\n" + yaml.safe_dump(dev, sort_keys=False))
    return cfg


# --- the independent listener ----------------------------------------------------------------------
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


def _enlarge_receive_buffer(bus: Any) -> None:  # noqa: ANN401 - a python-can bus
    """Room for a burst while the listener thread waits for the GIL (best effort)."""
    sock = getattr(bus, "socket", None) or getattr(getattr(bus, "_multicast", None), "_socket", None)
    if isinstance(sock, socket.socket):
        try:  # beyond net.core.rmem_max when permitted (root): a starved thread must not lose frames
            sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 1 << 22)
        except OSError:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)


# --- processes -------------------------------------------------------------------------------------
class _Proc:
    def __init__(self, name: str, cmd: list[str], log: Path, fifo_priority: int = 0) -> None:
        self.name = name
        self.log_path = log
        self._log = log.open("w")
        self.fifo = fifo_permitted(fifo_priority)
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                     preexec_fn=fifo_preexec(fifo_priority) if self.fifo else None)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n: int = 2000) -> str:
        with contextlib.suppress(OSError):
            self._log.flush()
            return self.log_path.read_text()[-n:]
        return ""

    def stop(self, timeout_s: float = 30.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode


def _wait(what: str, cond: Callable[[], bool], timeout_s: float, procs: list[_Proc], poll_s: float = 0.05) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        for p in procs:
            if not p.alive():
                raise DrillSetupError(f"{p.name} exited ({p.proc.returncode}) while waiting for {what}:\n{p.tail()}")
        if time.monotonic() > deadline:
            tails = "".join(f"\n--- {p.name}:\n{p.tail(800)}" for p in procs)
            raise DrillSetupError(f"no {what} within {timeout_s:g} s{tails}")
        time.sleep(poll_s)


class DrillSetupError(RuntimeError):
    """The drill could not bring the two processes to the kill (the fault was never injected)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie still answers kill(0): it has exited
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    return False


# --- the drill -------------------------------------------------------------------------------------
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


def telemetry_gaps(path: Path) -> tuple[str, int, int]:
    """('ok' or the first problem, first cycle, last cycle) of a run folder's telemetry.csv."""
    from rtcontrol.runtime.telemetry import FIELDS

    if not path.exists():
        return "no telemetry.csv", -1, -1
    lines = path.read_text().splitlines()
    if not lines or tuple(lines[0].split(",")) != FIELDS:
        return "header does not match telemetry.FIELDS", -1, -1
    ci = FIELDS.index("cycle")
    cycles = [int(float(x.split(",")[ci])) for x in lines[1:] if x]
    if not cycles:
        return "no rows", -1, -1
    for a, b in zip(cycles, cycles[1:], strict=False):
        if b != a + 1:
            return f"gap: cycle {b} after {a}", cycles[0], cycles[-1]
    return "ok", cycles[0], cycles[-1]


def run_process_drill(drill: Any, config_dir: Path, folder: Path, *, rate_hz: float = PROCESS_RATE_HZ,  # noqa: ANN401
                      interface: str = "auto", realtime: bool = False, startup_s: float = 120.0,
                      listen_after_s: float = LISTEN_AFTER_S, sdo_timeout_s: float = 2.0,
                      controller: str = "daemon", hold_volts: float = HOLD_VOLTS,
                      physics_rate_hz: float | None = None, late_limit_ms: float = LATE_LIMIT_MS,
                      progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The daemon-SIGKILL drill across processes; returns its report row (see rtcontrol.lab.drill.run_drill).

    `controller`: "daemon" (`rtcontrol daemon` RUNNING the free-space move, killed) or "hold" (the bare
    controller of `hold_drives`: drives enabled at `hold_volts`, killed; for the emulated VM).
    `late_limit_ms`: fail when the simulator process ran later than this behind the wire (the
    emulated VM, whose vCPUs the loaded host preempts for 100+ ms, passes inf: lateness measured
    and added to the bound, the figure then says how much of it is the VM).
    """
    from rtcontrol.runs.setup import Setup
    from rtcontrol.service import client

    t0 = time.monotonic()
    folder.mkdir(parents=True, exist_ok=True)
    failures: list[str] = []
    row: dict[str, Any] = {"reset": "n/a (a restarted daemon comes up DISABLED; service tests)",
                           "controller": controller}
    say = progress or (lambda m: None)
    if controller not in ("daemon", "hold"):
        raise ValueError(f"controller must be daemon or hold, not {controller!r}")
    iface = cross_process_interface(interface)
    if iface is None:
        failures.append(f"no cross-process CAN channel ({interface}): neither vcan0..2 nor udp_multicast (msgpack)")
        return _finish(row, drill, failures, t0, setup_failed=True)
    cfg = make_configs(config_dir, folder, rate_hz, iface, realtime, physics_rate_hz=physics_rate_hz)
    if physics_rate_hz is not None:
        row["sim_physics_rate_hz"] = physics_rate_hz
    setup = Setup.load(cfg / "experiments" / FREE_MOVE, cfg)
    can_cfg = load_can_config(cfg / "devices.yaml")
    consumer_ms = can_cfg.drive_consumer_timeout_s * 1000.0
    bound_ms = getattr(getattr(drill, "bounds", None), "off_after_kill_ms", None) or TARGET_MS
    row.update(mode=f"wallclock, two processes over {iface}", rate_hz=1.0 / setup.law.dt, interface=iface,
               channels=[f"{b.channel}" + (f":{b.options['port']}" if "port" in b.options else "")
                         for b in can_cfg.buses])
    exp = folder / "free-space-sigkill.yaml"  # the move must still be running at the kill
    exp.write_text(re.sub(r"(?m)^duration_s:\s*\S+", "duration_s: 60.0",
                          (cfg / "experiments" / FREE_MOVE).read_text()))
    info_file = folder / "sim.json"
    for stale in (info_file, folder / "hold-ready.json", folder / "control.sock"):  # a reused folder
        stale.unlink(missing_ok=True)
    procs: list[_Proc] = []
    listeners: list[WireListener] = []  # closed at the end whatever happened
    sim = None
    service_pid = None
    kill_ns = None
    setup_failed = True
    try:
        sim = _Proc("hil-sim serve", [sys.executable, "-m", "hil_sim.cli", "serve", "--config", str(cfg),
                                      "--experiment", str(exp), "--info", str(info_file),
                                      "--max-seconds", str(startup_s * 3 + 120)], folder / "hil-sim.log",
                    fifo_priority=SIM_FIFO_PRIORITY)
        procs.append(sim)
        row["sim_sched_fifo"] = sim.fifo
        say("sigkill: starting hil-sim serve")
        _wait("hil-sim serve's addresses", info_file.exists, startup_s, procs)
        time.sleep(0.2)  # written in one go; the serving loop is entered right after
        if controller == "daemon":
            daemon, service_pid = _daemon_at_the_kill_point(cfg, folder, info_file, exp, can_cfg, row, procs,
                                                            listeners, startup_s, say)
        else:
            daemon = _hold_at_the_kill_point(cfg, folder, info_file, can_cfg, row, procs, listeners, startup_s,
                                             hold_volts)
        listener = listeners[0]
        setup_failed = False
        kill_ns = time.time_ns()
        os.kill(daemon.pid, signal.SIGKILL)
        killed_ns = time.time_ns()
        row["kill_call_ms"] = (killed_ns - kill_ns) / 1e6
        say(f"sigkill: {daemon.name} killed")
        mpc = setup.platform.actuator.metres_per_count
        deadline = time.monotonic() + 10.0 * listen_after_s
        end = time.monotonic() + listen_after_s
        while time.monotonic() < deadline:
            w = analyse(listener.recent(kill_ns - WINDOW_NS), can_cfg, kill_ns, mpc)
            if time.monotonic() >= end and all(t is not None for t in w.kill_to_emcy_ms):
                break
            time.sleep(0.05)
        listener.stop()
        daemon.proc.wait(10)
        row["daemon_exit"] = "SIGKILL" if daemon.proc.returncode == -signal.SIGKILL else daemon.proc.returncode
        statuswords = [listener.sdo_statusword(leg, sdo_timeout_s) for leg in range(6)]
        wire = analyse(listener.recent(kill_ns - WINDOW_NS), can_cfg, kill_ns, mpc,
                       killed_ns + round(STAMP_SLACK_MS * 1e6))
        _judge(row, wire, statuswords, failures, consumer_ms, bound_ms, can_cfg.drive_heartbeat_s * 1000.0,
               late_limit_ms)
        if controller == "daemon":
            # the service process notices that the real-time process is gone, finishes the run folder, exits
            gone = time.monotonic() + max(30.0, startup_s / 2)
            while service_pid and _pid_alive(service_pid) and time.monotonic() < gone:
                time.sleep(0.1)
            row["service_exited"] = not (service_pid and _pid_alive(service_pid))
            if not row["service_exited"]:
                failures.append("the service process did not exit after the daemon died")
            _check_run_folder(row, folder / "runs", failures)
        else:
            row["telemetry"] = "n/a (bare controller: no telemetry)"
    except (DrillSetupError, client.Unreachable, OSError) as exc:
        failures.append(f"{'before' if setup_failed else 'after'} the kill: {exc}")
    finally:
        for lis in listeners:
            lis.close()
        for p in reversed(procs):  # the controller (SIGTERM if the drill never killed it), then the simulator
            if p is sim and service_pid and _pid_alive(service_pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(service_pid, signal.SIGTERM)
            p.stop()
    row["bounds"] = {"off_after_kill_ms": bound_ms, "target_ms": TARGET_MS,
                     "last_heartbeat_to_off_ms": [consumer_ms, consumer_ms + REACTION_SLACK_MS]}
    return _finish(row, drill, failures, t0, setup_failed=setup_failed)


def _settled_enabled(frames: list[Frame], can_cfg: CanConfig, now_ns: int, settled_s: float = 0.3) -> bool:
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


def _wire_summary(listener: WireListener, seconds: float = 2.0) -> str:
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


def _check_enabled(listener: WireListener, can_cfg: CanConfig) -> None:
    """Right before the kill, from the wire: every drive's last TPDO says Operation enabled."""
    now = time.time_ns()
    w = analyse(listener.recent(now - 2_000_000_000), can_cfg, now, 1.0)
    if any(s != State402.OPERATION_ENABLED.name for s in w.state_at_kill):
        raise DrillSetupError(f"the drives left Operation enabled before the kill: {w.state_at_kill}"
                              + (f" (EMCY {', '.join(w.emcy_before_kill)})" if w.emcy_before_kill else ""))


def _daemon_at_the_kill_point(cfg: Path, folder: Path, info_file: Path, exp: Path, can_cfg: CanConfig,
                              row: dict[str, Any], procs: list[_Proc], listeners: list[WireListener],
                              startup_s: float, say: Callable[[str], None]) -> tuple[_Proc, int | None]:
    """`rtcontrol daemon --sim-info` against the simulator: reset, arm, start the move; returns once it has run
    KILL_AT_RUN_S, with the listener open since LISTEN_BEFORE_S before."""
    from rtcontrol.service import client

    sock = str(folder / "control.sock")
    daemon = _Proc("rtcontrol daemon", [sys.executable, "-m", "rtcontrol.cli", "daemon", "--config", str(cfg),
                                        "--sim-info", str(info_file), "--socket", sock, "--runs",
                                        str(folder / "runs")], folder / "daemon.log")
    procs.append(daemon)
    say("sigkill: starting the daemon")

    def status() -> dict:
        try:
            return client.request(sock, {"cmd": "status"}, timeout_s=10.0)
        except client.Unreachable:
            return {}

    _wait("daemon ready", lambda: bool(os.path.exists(sock) and status().get("ready")), startup_s, procs, 0.2)
    st = status()
    service_pid = st.get("service_pid")
    row["daemon_pid"], row["service_pid"] = daemon.pid, service_pid

    def command(req: dict, want: str) -> None:
        r = client.request(sock, req, timeout_s=max(30.0, startup_s / 4))
        if not r.get("ok") or r.get("state") != want:
            raise DrillSetupError(f"{req['cmd']}: {r} (daemon log: {daemon.tail(1500)})")

    if st.get("state") in ("ESTOP", "FAULT"):
        command({"cmd": "reset"}, "DISABLED")
    command({"cmd": "arm"}, "HOLD")
    command({"cmd": "start", "experiment": str(exp.resolve())}, "RUNNING")

    def run_time() -> float:
        return status().get("experiment", {}).get("run_time_s") or 0.0

    _wait("the move under way", lambda: run_time() >= KILL_AT_RUN_S - LISTEN_BEFORE_S - 0.05, startup_s, procs, 0.02)
    listeners.append(WireListener(can_cfg))
    _wait("the move at the kill point", lambda: run_time() >= KILL_AT_RUN_S, startup_s, procs, 0.01)
    st = status()
    if st.get("state") != "RUNNING":
        raise DrillSetupError(f"not RUNNING at the kill point: {st.get('state')} {st.get('fault')}")
    _check_enabled(listeners[0], can_cfg)
    row["state_at_kill"] = st["state"]
    row["run_time_at_kill_s"] = st["experiment"]["run_time_s"]
    row["cycle_at_kill"] = st["cycle"]
    row["missed_deadlines"] = st["timing"]["missed_total"]
    return daemon, service_pid


def _hold_at_the_kill_point(cfg: Path, folder: Path, info_file: Path, can_cfg: CanConfig, row: dict[str, Any],
                            procs: list[_Proc], listeners: list[WireListener], startup_s: float,
                            volts: float) -> _Proc:
    ready = folder / "hold-ready.json"
    hold = _Proc("bare controller", [sys.executable, "-m", "rtcontrol.lab.drill_process", "hold", "--config", str(cfg),
                                     "--sim-info", str(info_file), "--rate-hz", str(row["rate_hz"]), "--volts",
                                     str(volts), "--ready", str(ready), "--startup-s", str(startup_s)],
                 folder / "hold.log", fifo_priority=DAEMON_FIFO_PRIORITY)  # a controller's RT loop, below the drives
    procs.append(hold)
    row["controller_sched_fifo"] = hold.fifo
    _wait("the drives enabled by the bare controller", ready.exists, startup_s, procs, 0.1)
    # A slow VM stalls the controller process past the consumer timeout now and then: the drives fault
    # and the bare controller re-enables them. Kill at an instant the wire shows them settled enabled,
    # heard by a listener that has kept up with the wire (in a slow VM a starved thread lags behind it:
    # each try opens a fresh one, so no backlog builds up before the kill).
    deadline = time.monotonic() + startup_s
    while True:
        if not hold.alive():
            raise DrillSetupError(f"the bare controller exited ({hold.proc.returncode}): {hold.tail()}")
        listener = WireListener(can_cfg)
        listeners.append(listener)
        time.sleep(HOLD_LISTEN_S)
        catch_up = time.monotonic() + 2.0
        while not listener.caught_up() and time.monotonic() < catch_up:
            time.sleep(0.01)
        now = time.time_ns()
        if listener.caught_up() and _settled_enabled(listener.recent(now - 300_000_000), can_cfg, now):
            break
        problem = _wire_summary(listener)
        listeners.remove(listener)
        listener.close()
        if time.monotonic() > deadline:
            raise DrillSetupError(f"the drives never settled in Operation enabled; {problem}; "
                                  + "; ".join(f"{p.name} {'alive' if p.alive() else 'exited'}: {p.tail(600)}"
                                              for p in procs))
        time.sleep(0.5)
    row["state_at_kill"] = f"drives enabled, {volts:g} V on every leg"
    row["daemon_pid"] = hold.pid
    return hold


def _judge(row: dict[str, Any], w: Wire, statuswords: list[int | None], failures: list[str], consumer_ms: float,
           bound_ms: float, heartbeat_ms: float = 10.0, late_limit_ms: float = LATE_LIMIT_MS) -> None:
    offs = w.kill_to_emcy_ms
    if consumer_ms + REACTION_SLACK_MS > bound_ms:  # a death right after a heartbeat would miss the bound
        failures.append(f"the configuration misses the bound by design: drive_consumer_timeout_ms {consumer_ms:g} + "
                        f"{REACTION_SLACK_MS:g} ms reaction > {bound_ms:g} ms after the kill")
    # how late the simulator process ran its ticks (a loaded host stalls it; the emulated drives cannot
    # react before they run): added to the bound, as the in-process model does with its late ticks
    gap = w.drive_heartbeat_max_gap_ms
    stall = 0.0 if gap is None else max(0.0, gap - heartbeat_ms - SIM_POLL_MS)
    lag = w.sim_lag_ms
    row["sim_stall_ms"] = stall
    row["sim_lag_ms"] = lag
    row["drive_heartbeat_max_gap_ms"] = gap
    late = max(stall, 0.0 if lag is None else max(0.0, lag - SIM_POLL_MS))
    row["sim_late_ms"] = late
    bound_ms += late
    row.update(
        kill_to_last_controller_frame_ms=w.kill_to_last_controller_frame_ms,
        last_controller_frame=w.last_controller_frame,
        controller_frames_after_kill=w.frames_after_kill_from_controller,
        kill_to_emcy_ms=offs,
        drive_states_at_kill=w.state_at_kill,
        emcy_before_kill=w.emcy_before_kill,
        leg_speed_at_kill_mm_per_s=w.leg_speed_at_kill_mm_per_s,
        drive_heartbeats_after_kill=w.drive_heartbeats_after,
        drive_nmt_after_kill=[None if s is None else f"0x{s:02X}" for s in w.drive_nmt_after],
        statusword_after=[None if s is None else f"0x{s:04X}" for s in statuswords],
        drive_states_after=[None if s is None else decode_state(s).name for s in statuswords],
    )
    hb = w.kill_to_last_heartbeat_ms
    row["last_heartbeat_to_kill_ms"] = None if hb is None else -hb
    row["controller_heartbeat_max_gap_ms"] = w.controller_heartbeat_max_gap_ms
    row["consumer_timeout_ms"] = consumer_ms
    seen = [t for t in offs if t is not None]
    row["kill_to_off_ms"] = max(seen) if len(seen) == 6 else None
    row["last_heartbeat_to_off_ms"] = (row["kill_to_off_ms"] - hb) if hb is not None and len(seen) == 6 else None
    row["meets_target_100ms"] = row["kill_to_off_ms"] is not None and row["kill_to_off_ms"] <= TARGET_MS
    faulted = all(s is not None and decode_state(s) is State402.FAULT for s in statuswords)
    codes = sorted({c for c in w.emcy_codes if c is not None})
    row["final_state"] = "DRIVES_FAULT" if faulted else "DRIVES_" + "/".join(
        sorted({"?" if s is None else decode_state(s).name for s in statuswords}))
    row["fault_kind"] = "/".join(f"EMCY_{c:04X}" for c in codes) or "NONE"
    if any(s != State402.OPERATION_ENABLED.name for s in w.state_at_kill):
        failures.append(f"drives not all in Operation enabled before the kill (last TPDOs: {w.state_at_kill})")
    if w.leg_speed_at_kill_mm_per_s is None or w.leg_speed_at_kill_mm_per_s < MOVING_MM_PER_S:
        failures.append(f"the legs were not moving at the kill ({w.leg_speed_at_kill_mm_per_s} mm/s)")
    if w.kill_to_last_controller_frame_ms is None:
        failures.append("the listener saw no controller frame before the kill")
    elif w.frames_after_kill_from_controller:
        failures.append(f"{w.frames_after_kill_from_controller} controller frames after the kill (the daemon lives?)")
    missing = [i + 1 for i, t in enumerate(offs) if t is None]
    if missing:
        failures.append(f"no EMCY 0x{cc.EMCY_HEARTBEAT:04X} from legs {missing} after the kill")
    elif row["kill_to_off_ms"] > bound_ms:
        failures.append(f"kill -> all drives disabled {row['kill_to_off_ms']:.1f} ms > {bound_ms:.1f} ms "
                        f"(target {bound_ms - late:g} + the simulator late {late:.1f})")
    if late > late_limit_ms:
        failures.append(f"the simulator process ran {late:.0f} ms behind the wire (> {late_limit_ms:g} ms): "
                        "the drill measured its lag, not the drives' reaction")
    if row["last_heartbeat_to_off_ms"] is not None and min(seen) - hb < consumer_ms - 1.0:
        failures.append(f"a drive faulted {min(seen) - hb:.1f} ms after the last controller heartbeat, "
                        f"before its {consumer_ms:g} ms consumer timeout: not the consumer")
    reaction_ms = consumer_ms + REACTION_SLACK_MS + late
    # (not where any simulator lateness is allowed, the emulated VM: its measured lateness falls short there)
    hb_to_off = row["last_heartbeat_to_off_ms"]
    if math.isfinite(late_limit_ms) and hb_to_off is not None and hb_to_off > reaction_ms:
        failures.append(f"the last drive faulted {hb_to_off:.1f} ms after the last controller "
                        f"heartbeat > {reaction_ms:.1f} ms (consumer {consumer_ms:g} + {REACTION_SLACK_MS:g} + "
                        f"the simulator late {late:.1f}): the consumer reacted late")
    if not faulted:
        failures.append(f"drives not all in Fault after the kill (statusword by SDO: {row['statusword_after']})")
    if codes and codes != [cc.EMCY_HEARTBEAT]:
        failures.append(f"EMCY codes {[f'0x{c:04X}' for c in codes]}, expected only 0x{cc.EMCY_HEARTBEAT:04X}")


def _check_run_folder(row: dict[str, Any], runs: Path, failures: list[str]) -> None:
    import json

    folders = sorted(p for p in runs.glob("*") if p.is_dir()) if runs.exists() else []
    if not folders:
        failures.append("the service left no run folder")
        row["telemetry"] = "no run folder"
        return
    run = folders[-1]
    row["run_folder"] = str(run)
    summary_file = run / "summary.json"
    deadline = time.monotonic() + 30.0
    while not summary_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    if summary_file.exists():
        s = json.loads(summary_file.read_text())
        row["run_summary"] = {"daemon_died": s.get("safety", {}).get("daemon_died"),
                              "final_state": s.get("safety", {}).get("final_state"), "rows": s.get("rows")}
        if s.get("safety", {}).get("daemon_died") is not True:
            failures.append("summary.json does not record daemon_died")
    else:
        failures.append("the service wrote no summary.json after the daemon died")
    verdict, first, last = telemetry_gaps(run / "telemetry.csv")
    row["cycles"] = [first, last]
    if verdict == "ok" and row.get("cycle_at_kill") is not None and last < row["cycle_at_kill"]:
        verdict = f"telemetry ends at cycle {last}, the daemon reported cycle {row['cycle_at_kill']} before the kill"
    row["telemetry"] = verdict
    if verdict != "ok":
        failures.append("telemetry: " + verdict)


def _finish(row: dict[str, Any], drill: Any, failures: list[str], t0: float, *, setup_failed: bool) -> dict:  # noqa: ANN401
    from rtcontrol.lab.drill import _json_value

    row.setdefault("telemetry", "n/a")
    row.setdefault("final_state", "?")
    row.setdefault("fault_kind", "?")
    row.update(name=drill.name, what=drill.what, category=drill.category, expected=drill.expected_text,
               wall_s=round(time.monotonic() - t0, 2), failures=failures, setup_failed=setup_failed,
               passed=not failures)
    return {k: _json_list(_json_value(v)) for k, v in row.items()}


def _json_list(v: object) -> object:
    if isinstance(v, list):
        return [round(x, 3) if isinstance(x, float) else x for x in v]
    return v


# --- a bare controller process (where the daemon's loop cannot run: the emulated VM) ----------------
def hold_drives(config: Path, sim_info: dict, rate_hz: float, volts: float, ready: Path, startup_s: float) -> int:
    """The controller's CAN side alone: reset the e-stop chain, enable the six drives, then cycle SYNC +
    RPDO (`volts` on every leg) + heartbeat on wall-clock deadlines until killed. Writes `ready` (JSON)
    once every drive has reported Operation enabled for 0.2 s.

    For the drill where `rtcontrol daemon` cannot run its law (which needs >= 200 Hz with the shipped
    gains): a software-emulated VM runs Python ~15x slower. What the drill measures, the drives' own
    reaction to the controller's death, does not depend on which process dies.
    """
    import json

    import canopen.sdo.client

    from drivers.canopen402.driver import LegDrives
    from drivers.estop import EStopBoard
    from drivers.wiring import DeviceConfig
    from rtcontrol.model.platform import Platform
    from rtcontrol.runtime import rt

    # SDO answers cross the process boundary; in a slow VM canopen's 0.3 s default is too short
    canopen.sdo.client.SdoClient.RESPONSE_TIMEOUT = max(canopen.sdo.client.SdoClient.RESPONSE_TIMEOUT,
                                                        min(10.0, startup_s / 10))
    devices = DeviceConfig.from_yaml(config / "devices.yaml").with_addresses(sim_info)
    platform = Platform.from_yaml(config / "platform.yaml")
    period_ns = round(1e9 / rate_hz)
    drives = LegDrives.from_config(devices.can, platform, 1.0 / rate_hz, clock_ns=rt.now_ns)
    drives.start(enable=False, timeout_s=startup_s)
    estop = EStopBoard(devices.estop) if devices.estop is not None else None
    zeros, command = [0.0] * 6, [volts] * 6
    enabled_since = None
    written = False
    last_reset = 0
    deadline = rt.now_ns()
    t_end = deadline + round(startup_s * 1e9)
    cycle = 0
    while True:
        deadline += period_ns
        now = rt.now_ns()
        if now > deadline:  # late: skip whole periods, never catch up in a burst
            deadline += (now - deadline) // period_ns * period_ns + period_ns
        rt.sleep_until(deadline)
        cycle += 1
        drives.send_sync()
        drives.wait_for_feedback(0.5 * period_ns / 1e9)  # in select(), not spinning: the VM has two CPUs
        fb = drives.collect(None)
        now = rt.now_ns()
        power = True
        if estop is not None:
            estop.poll(now)
            if estop.pressed and estop.healthy and not estop.button_pressed:
                estop.reset(now)
            power = estop.amplifier_power
        if power and not fb.all_enabled:
            if fb.any_fault and now - last_reset > 500_000_000:  # e.g. a VM stall > the consumer timeout
                drives.fault_reset()
                last_reset = now
            else:
                drives.enable()
        drives.write(command if fb.all_enabled else zeros)
        for e in drives.drain_events():
            print(f"hold: cycle {cycle}: {e}", file=sys.stderr, flush=True)
        if fb.all_enabled:
            enabled_since = now if enabled_since is None else enabled_since
            if not written and now - enabled_since > 200_000_000:
                ready.write_text(json.dumps({"cycle": cycle, "pid": os.getpid()}))
                written = True
        else:
            enabled_since = None
        if not written and now > t_end:
            print(f"hold: drives not enabled after {startup_s:g} s (states {fb.state})", file=sys.stderr)
            return 1


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m rtcontrol.lab.drill_process",
                                description="helpers of the two-process SIGKILL drill")
    sub = p.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("hold", help="a bare controller: enable the drives and cycle until killed")
    h.add_argument("--config", required=True, help="config folder (devices, platform)")
    h.add_argument("--sim-info", required=True, help="hil-sim serve --info JSON")
    h.add_argument("--rate-hz", type=float, required=True)
    h.add_argument("--volts", type=float, default=0.0, help="armature voltage on every leg once enabled")
    h.add_argument("--ready", required=True, help="written once the drives are enabled")
    h.add_argument("--startup-s", type=float, default=120.0)
    args = p.parse_args(argv)
    return hold_drives(Path(args.config), json.loads(Path(args.sim_info).read_text()), args.rate_hz, args.volts,
                       Path(args.ready), args.startup_s)


if __name__ == "__main__":
    sys.exit(main())
