"""Controller side of the six leg drives: CANopen start-up with `canopen`, then a lean cyclic path.

Start-up (`start`, blocking, before the loop runs) uses canopen's NMT master and SDO client over a
canopen.Network on each bus: pre-operational, map the PDOs, set the mode, heartbeats, walk the CiA 402
state machine to Operation enabled, NMT start. Then canopen's notifier thread is stopped and the
cycle reads and writes frames itself: no thread steals the GIL from the real-time loop.

The cycle's frames never become python-can Messages: each bus's raw endpoint
(drivers.canopen402.rawframes; on SocketCAN the bus's own CAN_RAW socket) reads every frame with
one `recv_into` into a preallocated 16-byte struct can_frame and dispatches on `unpack_from`;
SYNC, heartbeat and the RPDOs are preallocated frames, the RPDOs packed in place, each one `send`.

Per cycle (the control loop's contract, libfranka style):

    drives.send_sync()                    # SYNC on every bus (+ the controller heartbeat when due)
    fb = drives.collect(drives.deadline())  # TPDOs of this SYNC, until all are in or the deadline
    ...compute...
    drives.write(volts)                   # RPDOs: controlword + target voltage, applied at next SYNC

`quick_stop()`, `disable()`, `enable()`, `fault_reset()` change what the next RPDO says (quick stop
and disable also re-send at once if this cycle's RPDOs already went out). Nothing in the cycle
raises on a bus error: send failures (ENOBUFS, "Transmit buffer full") are counted, and every
fault the supervisor must act on becomes a `DriveEvent` (see `drain_events`).
"""

from __future__ import annotations

import os
import select
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.canopen402 import codecs as cc
from drivers.canopen402 import rawframes as rf
from drivers.canopen402.bus import open_buses
from drivers.canopen402.config import CanConfig
from drivers.canopen402.statemachine import (
    CW_DISABLE_VOLTAGE,
    CW_FAULT_RESET,
    State402,
    Target,
    controlword_towards,
    decode_state,
)
from rtcontrol.core.errors import DriverError

# The compiled cyclic path (drivers/canopen402/_cyclic.c, built by setup.py when a compiler is there): the
# same system calls and results as the Python code below, without Python's per-call and per-frame work.
# Absent, or RTCONTROL_CAN_PURE_PYTHON=1 (tests, A/B benches), the Python path runs.
try:
    from drivers.canopen402 import _cyclic as _compiled
except ImportError:  # pragma: no cover - exercised by the fallback tests through RTCONTROL_CAN_PURE_PYTHON
    _compiled = None
if sys.byteorder != "little":  # pragma: no cover - the C reads the TPDO fields in host order
    _compiled = None

SdoError = (SdoAbortedError, SdoCommunicationError)
_TPDO, _EMCY, _HB, _SDO = 1, 2, 3, 4
_STATES = tuple(decode_state(v) for v in range(128))  # sw & 0x7F -> state, without a call
_CW = tuple(tuple(controlword_towards(t, s) for s in State402) for t in Target)
_FAULTY = (State402.FAULT, State402.FAULT_REACTION_ACTIVE)

# Hot-path names, bound once. The cycle touches these dozens of times; a module global is one dict
# lookup, while State402.X / Target.X is a global plus an enum attribute lookup (~0.3 us each on 3.11)
# and cc.X a global plus a module attribute lookup. With the inlining below this is a quarter of the
# driver's own cycle cost (`can_cycle_driver_only_us` in drivers/canopen402/bench.py).
_OPERATION_ENABLED = State402.OPERATION_ENABLED
_FAULT = State402.FAULT
_FAULT_REACTION_ACTIVE = State402.FAULT_REACTION_ACTIVE
_ENABLED = Target.ENABLED
_unpack_tpdo = cc.TPDO1.unpack_from  # at offset 8 of a raw frame
_pack_rpdo = cc.RPDO1.pack_into
_unpack_head = rf.HEAD.unpack_from  # can_id (with the EFF/RTR/ERR flags: never in a table), len
if sys.byteorder == "little":  # can_id is in host order, the TPDO's payload little-endian: one call reads both
    _unpack_frame = struct.Struct("<IB3x" + cc.TPDO1.format.lstrip("<")).unpack_from
else:  # pragma: no cover - no big-endian CI host
    def _unpack_frame(buf: bytearray, offset: int = 0) -> tuple[int, ...]:
        return (*_unpack_head(buf, 0), *_unpack_tpdo(buf, 8))
_FRAME_SIZE = rf.FRAME_SIZE
_DONTWAIT = rf.MSG_DONTWAIT
_pc = time.perf_counter_ns
_INT16_MAX, _INT16_MIN = cc.INT16_MAX, cc.INT16_MIN
_TPDO_DLC, _HB_DLC, _EMCY_DLC = cc.TPDO1_DLC, cc.HEARTBEAT_DLC, cc.EMCY_DLC
_BUS_ERRORS = (can.CanError, OSError)  # what a full transmit queue / ENOBUFS raises from bus.send


MAX_FRAMES_PER_DRAIN = 256  # per _drain call: a flooded bus leaves the rest queued, the cycle goes on


def _rx_fileno(ep: rf.RawEndpoint) -> int | None:
    """The endpoint's receiving socket, if it is one (MessageEndpoint is not)."""
    fileno = getattr(ep.rx, "fileno", None)
    if fileno is None:
        return None
    try:
        fd = fileno()
    except OSError:
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def _fileno(bus: can.BusABC) -> int | None:
    """The bus's socket to wait on, or None (python-can's BusABC.fileno raises when there is none)."""
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


class DriveStartError(DriverError):
    """Start-up (NMT/SDO configuration/enable) of a drive failed; names the leg, node and step."""


class DriveEventKind(Enum):
    """What a drive reports to the loop (one event per onset, not per cycle).

    The drive's own vocabulary; the loop's device factory maps it to the supervisor's DriveEventKind.
    """

    DRIVE_FAULT = "drive_fault"  # statusword reports Fault / Fault reaction active
    EMCY = "emcy"  # an emergency frame (code in the event)
    TPDO_MISSING = "tpdo_missing"  # tpdo_missing_limit consecutive cycles without this drive's TPDO
    HEARTBEAT_LOST = "heartbeat_lost"  # drive heartbeat silent for drive_heartbeat_timeout
    NMT_NOT_OPERATIONAL = "nmt_not_operational"  # drive heartbeat reports another NMT state (reset?)
    LEFT_ENABLED = "left_enabled"  # the drive dropped out of Operation enabled without being told
    TX_ERROR = "tx_error"  # bus.send failed (transmit queue full / ENOBUFS); code = bus index


@dataclass(frozen=True, slots=True)
class DriveEvent:
    cycle: int
    leg: int  # 0..5, or -1 for a bus-wide event
    kind: DriveEventKind
    code: int = 0  # EMCY code, statusword, NMT state or bus index, by kind
    limit: int = 0  # the configured limit the event is about (TPDO_MISSING: tpdo_missing_limit), else 0


@dataclass(frozen=True, slots=True)
class EmcyRecord:
    cycle: int
    leg: int
    code: int
    register: int
    data: bytes

    @property
    def description(self) -> str:
        return cc.describe_emcy(self.code)


class LegFeedback:
    """One cycle's drive feedback; the same preallocated object is refilled by every collect()."""

    __slots__ = (
        "cycle", "statusword", "counts", "length_m", "velocity_m_per_s", "state", "fresh",
        "consecutive_missing", "heartbeat_lost", "all_fresh", "all_enabled", "any_fault", "tx_errors",
        "sync_to_last_tpdo_ns",
    )  # fmt: skip

    def __init__(self, n: int, length0: float) -> None:
        self.cycle = 0
        self.statusword = [0] * n
        self.counts = [0] * n
        self.length_m = [length0] * n  # joint-to-joint leg length: length_min + counts * m/count
        self.velocity_m_per_s = [0.0] * n
        self.state = [State402.UNKNOWN] * n
        self.fresh = [False] * n  # this cycle's TPDO arrived before the deadline
        self.consecutive_missing = [0] * n
        self.heartbeat_lost = [False] * n
        self.all_fresh = False
        self.all_enabled = False
        self.any_fault = False
        self.tx_errors = 0
        # wall time (perf_counter) from this cycle's SYNC send to the read of its last TPDO; -1 until all came
        self.sync_to_last_tpdo_ns = -1


@dataclass(frozen=True)
class DriveHealth:
    """A snapshot for the supervisor / status socket (allocates; not for every cycle)."""

    cycle: int
    state: tuple[State402, ...]
    target: tuple[Target, ...]
    nmt_state: tuple[int, ...]  # last heartbeat's NMT state per leg (-1: none seen)
    heartbeat_lost: tuple[bool, ...]
    tpdo_received: tuple[int, ...]
    tpdo_missing: tuple[int, ...]
    tpdo_late: tuple[int, ...]
    tpdo_duplicate: tuple[int, ...]
    malformed: tuple[int, ...]  # per leg: a known COB-ID with the wrong DLC
    unknown_frames: tuple[int, ...]  # per bus: COB-IDs nobody here owns, remote/error/extended frames
    tx_errors: tuple[int, ...]  # per bus
    nan_commands: int
    emcy_log: tuple[EmcyRecord, ...]
    rx_errors: tuple[int, ...] = ()  # per bus: reads that failed (interface down...); the cycle goes on


class LegDrives:
    """The six CiA 402 leg drives on one or more CAN buses."""

    def __init__(
        self,
        buses: Sequence[can.BusABC],
        cfg: CanConfig,
        *,
        metres_per_count: float,
        length_min: float,
        period_s: float,
        clock_ns: Callable[[], int] = time.perf_counter_ns,
    ) -> None:
        if len(buses) != len(cfg.buses):
            raise ValueError(f"{len(cfg.buses)} buses configured, {len(buses)} given")
        self.cfg = cfg
        self.buses = list(buses)
        self.period_s = period_s
        self.clock_ns = clock_ns
        self.mpc = metres_per_count
        self.length_min = length_min
        self._vscale = metres_per_count * cc.VELOCITY_UNIT_COUNTS_PER_S
        self._deadline_ns = int(cfg.tpdo_deadline_fraction * period_s * 1e9)
        self._hb_timeout_ns = int(cfg.drive_heartbeat_timeout_s * 1e9)
        self._hb_period_ns = round(cfg.controller_heartbeat_s * 1e9)
        n = self.n = len(cfg.drives)
        self.node_ids = [d.node_id for d in cfg.drives]
        self._bus_of = [cfg.bus_index(d.bus) for d in cfg.drives]
        self._tables: list[dict[int, int]] = [{} for _ in self.buses]
        for leg, d in enumerate(cfg.drives):
            t = self._tables[self._bus_of[leg]]
            t[cc.COB_TPDO1 + d.node_id] = _TPDO << 3 | leg
            t[cc.COB_EMCY + d.node_id] = _EMCY << 3 | leg
            t[cc.COB_HEARTBEAT + d.node_id] = _HB << 3 | leg
            t[cc.COB_SDO_TX + d.node_id] = _SDO << 3 | leg
        # the cycle's own lookup: per bus, TPDO COB-ID -> leg, and how many TPDOs each SYNC brings on it
        self._tpdo_leg: list[dict[int, int]] = [{} for _ in self.buses]
        for leg, d in enumerate(cfg.drives):
            self._tpdo_leg[self._bus_of[leg]][cc.COB_TPDO1 + d.node_id] = leg
        self._bus_tpdos = [len(t) for t in self._tpdo_leg]
        self._owed = [0] * len(self.buses)  # per bus: this SYNC's TPDOs not yet in
        self._no_legs = [False] * n
        self._zero_counts = [0] * n
        self._consec_any = False  # some consecutive_missing count may be non-zero
        # The cycle's frames, preallocated (the kernel copies them at send: one of each serves every bus)
        self._sync_frame = rf.frame(cc.COB_SYNC)
        self._hb_frame = rf.frame(cc.COB_HEARTBEAT + cfg.controller_node_id, bytes([cc.NMT_STATE_OPERATIONAL]))
        self._rpdo_frames = [rf.frame(cc.COB_RPDO1 + d.node_id, bytes(cc.RPDO1_DLC)) for d in cfg.drives]
        self._rxbuf = bytearray(_FRAME_SIZE)
        # each bus's raw frame path (on inproc this moves the channel onto sockets: do it before start-up)
        self.endpoints: list[rf.RawEndpoint] = [rf.raw_endpoint(b) for b in self.buses]
        self._rx = [ep.rx.recv_into for ep in self.endpoints]
        # one poll(0) over every bus's socket tells _drain which to read (None: some bus has no fd)
        rx_fds = [_rx_fileno(ep) for ep in self.endpoints]
        self._fd_bus = {fd: b for b, fd in enumerate(rx_fds) if fd is not None}
        self._poll = None
        if None not in rx_fds and len(self._fd_bus) == len(rx_fds):
            poller = select.poll()
            for fd in self._fd_bus:
                poller.register(fd, select.POLLIN)
            self._poll = poller.poll
        self._sync_ns = 0
        self._zeros = [0.0] * n
        # collect() sleeps in select() on the buses' sockets until the TPDOs or the deadline, when every
        # bus has one (socketcan, localcan) and the config does not ask for spinning: a spinning CPU
        # slows its neighbours on a VM (docs/timing.md) and burns the core the drives' answer waits on.
        fds = [_fileno(b) for b in self.buses]
        self._wait_fds = fds if cfg.tpdo_wait == "block" and None not in fds else None
        self.fb = LegFeedback(n, length_min)
        self.events: deque[DriveEvent] = deque(maxlen=1024)
        self.emcy_log: deque[EmcyRecord] = deque(maxlen=64)
        self._reset_cycle_state()
        self.started = False

    @classmethod
    def from_config(
        cls, cfg: CanConfig, platform, period_s: float, buses: Sequence[can.BusABC] | None = None, **kw  # noqa: ANN001
    ) -> LegDrives:
        """Driver for a CanConfig and a rtcontrol.model.platform.Platform; opens the buses unless given."""
        return cls(
            buses if buses is not None else open_buses(cfg),
            cfg,
            metres_per_count=platform.actuator.metres_per_count,
            length_min=platform.legs.length_min,
            period_s=period_s,
            **kw,
        )

    def _reset_cycle_state(self) -> None:
        n = self.n
        self.cycle = 0
        self._target = [Target.DISABLED] * n
        self._reset_pending = [False] * n
        self._last_cw = [CW_DISABLE_VOLTAGE] * n
        self._pending = 0
        self._wrote = False
        self._hb_due = True
        self._last_own_hb_ns = 0
        self._hb_ns = [0] * n
        self._nmt = [-1] * n
        self._received = [0] * n
        self._missing = [0] * n
        self._late = [0] * n
        self._dup = [0] * n
        self._malformed = [0] * n
        self._unknown = [0] * len(self.buses)
        self._tx_errors = [0] * len(self.buses)
        self._rx_errors = [0] * len(self.buses)
        self._tx_fault = [False] * len(self.buses)
        self._nan = 0
        self._c_ctx = self._compiled_ctx()

    # --- the compiled path's set-up (once; the lists it writes are these very objects) ----------------
    def _compiled_ctx(self) -> tuple | None:
        """The C reader's context, or None: no extension, pure Python asked for, or a bus without a socket."""
        if _compiled is None or self._poll is None or os.environ.get("RTCONTROL_CAN_PURE_PYTHON") == "1":
            return None
        fb = self.fb
        self._c_tx, self._c_guards = self._compiled_tx()
        return (tuple(self._fd_bus), tuple(self._tpdo_leg), self._rxbuf, fb.statusword, fb.counts, fb.length_m,
                fb.velocity_m_per_s, fb.state, fb.fresh, self._received, self._late, self._dup, self._owed,
                self._rx_errors, _STATES, float(self.length_min), float(self.mpc), float(self._vscale), _TPDO_DLC,
                MAX_FRAMES_PER_DRAIN, self._dispatch, self._on_state_change)

    def _compiled_tx(self) -> tuple[tuple[int, ...] | None, tuple]:
        """Each bus's sending fd when every endpoint's send is one socket send (else None), and the
        (endpoint, send) pairs whose send an inproc channel may rebind (checked before each use)."""
        fds: list[int] = []
        guards = []
        self._c_eps = list(self.endpoints)
        for ep in self.endpoints:
            if isinstance(ep, rf.SocketcanEndpoint):
                fds.append(ep.rx.fileno())  # type: ignore[attr-defined]
                continue
            send = ep.send
            owner = getattr(send, "__self__", None)
            if not isinstance(owner, socket.socket) or getattr(send, "__name__", "") != "send":
                return None, ()
            fds.append(owner.fileno())
            guards.append((ep, send))
        # write's state, these very lists (_reset_cycle_state and start() replace them: this is rebuilt after)
        self._c_write = (self._target, self._reset_pending, self._last_cw, self.fb.state, _CW, _ENABLED,
                         tuple(self._rpdo_frames), tuple(fds[self._bus_of[i]] for i in range(self.n)),
                         CW_FAULT_RESET, CW_DISABLE_VOLTAGE)
        self._c_sync = tuple(self._sync_frame for _ in fds)
        return tuple(fds), tuple(guards)

    def _c_sends(self) -> tuple[int, ...] | None:
        """The sending fds if still valid (an inproc channel rebinds its endpoints' send when receivers change;
        a test or a drill may swap an endpoint)."""
        if self.endpoints != self._c_eps:
            self._c_tx, self._c_guards = self._compiled_tx()
            return self._c_tx
        for ep, send in self._c_guards:
            if ep.send is not send:
                self._c_tx, self._c_guards = self._compiled_tx()
                return self._c_tx
        return self._c_tx

    # --- start-up (blocking; never inside the cycle) --------------------------------------------
    def start(self, *, enable: bool = True, timeout_s: float = 2.0, sdo_timeout_s: float | None = None) -> None:
        """NMT + SDO configuration of every drive, optionally walk to Operation enabled, NMT start.

        `sdo_timeout_s`: how long each SDO answer may take (canopen's default, 0.3 s, when None); a
        simulator in a slow VM needs seconds. Set on these nodes' clients only, never on canopen's class.
        """
        cfg = self.cfg
        networks: list[canopen.Network] = []
        nodes: list[canopen.RemoteNode] = []
        try:
            for bus in self.buses:
                net = canopen.Network(bus)
                net.NOTIFIER_CYCLE = 0.02  # so stopping the notifier below takes milliseconds
                networks.append(net)
            od_cache: dict[int, canopen.ObjectDictionary] = {}
            for leg, d in enumerate(cfg.drives):
                od = od_cache.setdefault(d.node_id, canopen.import_od(str(cfg.eds_path), d.node_id))
                node = canopen.RemoteNode(d.node_id, od)
                if sdo_timeout_s is not None:
                    node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
                networks[self._bus_of[leg]].add_node(node)
                nodes.append(node)
            for net in networks:
                net.connect()
            for net in networks:
                net.nmt.send_command(cc.NMT_PRE_OPERATIONAL)
            for leg, node in enumerate(nodes):
                self._configure(leg, node)
            if enable:
                for leg, node in enumerate(nodes):
                    self._enable_over_sdo(leg, node, timeout_s)
            for net in networks:
                net.nmt.send_command(cc.NMT_START)
        except (*SdoError, can.CanError, OSError) as exc:
            raise DriveStartError(f"CAN drive start-up failed: {exc}") from exc
        finally:
            for net in networks:
                if net.notifier is not None:
                    net.notifier.stop(net.NOTIFIER_SHUTDOWN_TIMEOUT)
                    net.notifier = None
        self._reset_cycle_state()
        self._target = [Target.ENABLED if enable else Target.DISABLED] * self.n
        self._last_cw = [_CW[Target.ENABLED][State402.OPERATION_ENABLED] if enable else CW_DISABLE_VOLTAGE] * self.n
        self._c_ctx = self._compiled_ctx()  # the compiled path writes these new lists
        self.started = True

    def _where(self, leg: int) -> str:
        return f"leg {leg + 1} (node {self.node_ids[leg]} on {self.cfg.drives[leg].bus})"

    def _configure(self, leg: int, node: canopen.RemoteNode) -> None:
        cfg, sdo, nid = self.cfg, node.sdo, node.id
        step = "controlword"
        try:
            sdo[0x6040].raw = CW_DISABLE_VOLTAGE
            step = "target voltage"
            sdo[cc.OBJ_TARGET_VOLTAGE].raw = 0
            step = "mode of operation"
            sdo[0x6060].raw = cc.MODE_VOLTAGE
            step = "quick stop option"
            sdo[0x605A].raw = cfg.quick_stop_option
            step = "RPDO1 mapping"
            self._map_pdo(sdo, 0x1400, 0x1600, cc.COB_RPDO1 + nid, cc.RPDO1_MAPPING, 0)
            step = "TPDO1 mapping"
            self._map_pdo(sdo, 0x1800, 0x1A00, cc.COB_TPDO1 + nid, cc.TPDO1_MAPPING, 0x40000000)
            step = "communication cycle period"
            sdo[0x1006].raw = round(self.period_s * 1e6)
            step = "heartbeat producer"
            sdo[0x1017].raw = round(cfg.drive_heartbeat_s * 1000)
            step = "heartbeat consumer"
            sdo[0x1016][1].raw = (cfg.controller_node_id << 16) | round(cfg.drive_consumer_timeout_s * 1000)
            step = "mode of operation display"
            shown = sdo[0x6061].raw
        except SdoError as exc:
            raise DriveStartError(f"{self._where(leg)}: SDO {step}: {exc}") from exc
        if shown != cc.MODE_VOLTAGE:
            raise DriveStartError(f"{self._where(leg)}: mode display 0x6061 is {shown}, not voltage mode -1")

    @staticmethod
    def _map_pdo(sdo, comm: int, mapping: int, cob: int, entries: tuple[int, ...], flags: int) -> None:  # noqa: ANN001
        """CiA 301 PDO re-mapping: invalidate, clear, map, count, synchronous every SYNC, validate."""
        sdo[comm][1].raw = cob | 0x80000000 | flags
        sdo[mapping][0].raw = 0
        for k, entry in enumerate(entries, 1):
            sdo[mapping][k].raw = entry
        sdo[mapping][0].raw = len(entries)
        sdo[comm][2].raw = 1  # transmission type 1: synchronous, every SYNC
        sdo[comm][1].raw = cob | flags

    def _enable_over_sdo(self, leg: int, node: canopen.RemoteNode, timeout_s: float) -> None:
        sdo = node.sdo
        deadline = time.monotonic() + timeout_s
        try:
            state = decode_state(sdo[0x6041].raw)
            if state in _FAULTY:
                sdo[0x6040].raw = CW_DISABLE_VOLTAGE
                sdo[0x6040].raw = CW_FAULT_RESET
            while True:
                state = decode_state(sdo[0x6041].raw)
                if state == State402.OPERATION_ENABLED:
                    return
                if state in _FAULTY or time.monotonic() > deadline:
                    raise DriveStartError(f"{self._where(leg)}: cannot reach Operation enabled, stuck in {state.name}")
                sdo[0x6040].raw = controlword_towards(Target.ENABLED, state)
        except SdoError as exc:
            raise DriveStartError(f"{self._where(leg)}: SDO enabling: {exc}") from exc

    # --- the cycle ------------------------------------------------------------------------------
    @property
    def collect_deadline_ns(self) -> int:
        """How long after a cycle's start collect() may wait for the TPDOs: tpdo_deadline_fraction of the period."""
        return self._deadline_ns

    def deadline(self) -> int:
        """clock_ns() value until which collect() waits: tpdo_deadline_fraction of the period from now."""
        return self.clock_ns() + self._deadline_ns

    def send_sync(self) -> None:
        """Start a cycle: anything still queued is from the previous SYNC (late); SYNC; our heartbeat."""
        self._drain(True)
        self.cycle += 1
        self.fb.fresh[:] = self._no_legs
        self._pending = self.n
        self._owed[:] = self._bus_tpdos
        self._wrote = False
        # _send inlined here and in write (same code): saves a method call on each of the ~9 frames a
        # cycle sends; only the rare error path goes through a call (_tx_failed).
        self.fb.sync_to_last_tpdo_ns = -1
        eps, tx_fault, sync = self.endpoints, self._tx_fault, self._sync_frame
        tx = None if self._c_ctx is None else self._c_sends()
        if tx is not None:
            self._sync_ns = _pc()
            failed = _compiled.send_each(tx, self._c_sync)  # type: ignore[union-attr]
            if failed or True in tx_fault:
                for b in range(len(eps)):
                    if failed >> b & 1:
                        self._tx_failed(b)
                    elif tx_fault[b]:
                        tx_fault[b] = False
        else:
            self._send_sync_py(eps, tx_fault, sync)
        # Our heartbeat goes out with the SYNC when due. Timed by the clock, not by counting cycles,
        # so cycles the loop skips after a stall do not stretch it towards the drives' timeout.
        now = self.clock_ns()
        if self._hb_due or now - self._last_own_hb_ns >= self._hb_period_ns:
            self._hb_due = False
            self._last_own_hb_ns = now
            for b in range(len(eps)):
                self._send(b, self._hb_frame)  # not every cycle: the plain method will do

    def _send_sync_py(self, eps: list[rf.RawEndpoint], tx_fault: list[bool], sync: bytearray) -> None:
        self._sync_ns = _pc()
        for b in range(len(eps)):
            try:
                eps[b].send(sync)
            except _BUS_ERRORS:
                self._tx_failed(b)
            else:
                if tx_fault[b]:
                    tx_fault[b] = False

    def wait_for_feedback(self, timeout_s: float) -> bool:
        """Block (wall clock) until every drive's TPDO for this SYNC is in; True if they all came.

        For lockstep against a simulator in another process, where the answer takes real time but
        the cycle's own clock is simulated. Not for the real-time cycle (collect's deadline is).
        """
        end = time.monotonic() + timeout_s
        fds = [fd for fd in map(_fileno, self.buses) if fd is not None]
        self._drain(False)
        while self._pending:
            left = end - time.monotonic()
            if left <= 0:
                return False
            if fds:
                select.select(fds, [], [], min(left, 0.005))
            else:
                time.sleep(0.0002)
            self._drain(False)
        return True

    def collect(self, deadline_ns: int | None = None) -> LegFeedback:
        """Read frames until every drive's TPDO for this SYNC is in or `deadline_ns` passes.

        deadline_ns=None: drain once without waiting (lockstep: the emulator has already answered).
        """
        clock = self.clock_ns
        self._drain(False)
        if deadline_ns is not None and self._pending:
            fds = self._wait_fds
            if fds is None:
                while self._pending and clock() < deadline_ns:
                    self._drain(False)
            else:
                # Sleep until the first TPDO, then spin for the rest: the drives answer one SYNC back
                # to back, and every further wake-up would cost the host's latency again. A wake-up
                # for another frame (a heartbeat) sleeps again.
                while self._pending:
                    left = deadline_ns - clock()
                    if left <= 0 or not select.select(fds, (), (), left * 1e-9)[0]:
                        break
                    before = self._pending
                    self._drain(False)
                    if self._pending < before:
                        while self._pending and clock() < deadline_ns:
                            self._drain(False)
        now = clock()
        fb = self.fb
        cycle = fb.cycle = self.cycle
        fresh, consec, lost, hb, state = fb.fresh, fb.consecutive_missing, fb.heartbeat_lost, self._hb_ns, fb.state
        hb_timeout = self._hb_timeout_ns
        pending = self._pending
        oldest_hb = min(hb)
        if not pending and oldest_hb and now - oldest_hb <= hb_timeout:
            # the usual cycle: every TPDO in, every drive heard from within its timeout; the per-leg
            # loop below would only zero the missing counts and find nothing
            if self._consec_any:
                consec[:] = self._zero_counts
                self._consec_any = False
            fb.all_fresh = True
            n = self.n
            enabled = fb.all_enabled = state.count(_OPERATION_ENABLED) == n  # identity compares, in C
            fb.any_fault = not enabled and (_FAULT in state or _FAULT_REACTION_ACTIVE in state)
            return fb
        # Loop invariants as locals: each self.X in the six-leg loop is an attribute lookup per leg.
        limit = self.cfg.tpdo_missing_limit
        started = self.started
        enabled = True
        any_fault = False
        self._consec_any = True
        for i in range(self.n):
            if fresh[i]:
                consec[i] = 0
            elif started:
                self._missing[i] += 1
                consec[i] += 1
                if consec[i] == limit:
                    self.events.append(DriveEvent(cycle, i, DriveEventKind.TPDO_MISSING, consec[i], limit))
            if hb[i] and not lost[i] and now - hb[i] > hb_timeout:
                lost[i] = True
                self.events.append(DriveEvent(cycle, i, DriveEventKind.HEARTBEAT_LOST))
            st = state[i]
            if st is not _OPERATION_ENABLED:  # the usual case (all enabled) tests one identity only
                enabled = False
                if st is _FAULT or st is _FAULT_REACTION_ACTIVE:
                    any_fault = True
        fb.all_fresh = pending == 0
        fb.all_enabled = enabled
        fb.any_fault = any_fault
        return fb

    def write(self, volts: Sequence[float]) -> None:
        """Send every drive's RPDO: the controlword for its target and the armature voltage (V)."""
        states = self.fb.state
        target, reset, last = self._target, self._reset_pending, self._last_cw
        frames, bus_of, eps, tx_fault = self._rpdo_frames, self._bus_of, self.endpoints, self._tx_fault
        if self._c_ctx is not None and self._c_sends() is not None:
            failed, nan = _compiled.write(self._c_write, volts)  # type: ignore[union-attr]
            self._nan += nan
            if failed or True in tx_fault:
                for i in range(self.n):
                    b = bus_of[i]
                    if failed >> i & 1:
                        self._tx_failed(b)
                    elif tx_fault[b]:
                        tx_fault[b] = False
            self._wrote = True
            return
        for i in range(self.n):
            t = target[i]
            if reset[i]:
                if last[i] & CW_FAULT_RESET:
                    cw = CW_DISABLE_VOLTAGE  # give the drive a rising edge next time
                else:
                    cw = CW_FAULT_RESET
                    reset[i] = False
            else:
                cw = _CW[t][states[i]]
            mv = 0
            if t is _ENABLED:
                v = volts[i]
                if v != v or v - v != 0.0:  # NaN or +-inf from upstream (round() would raise): never on the wire
                    self._nan += 1
                else:
                    mv = round(v * 1000.0)
                    if mv > _INT16_MAX:
                        mv = _INT16_MAX
                    elif mv < _INT16_MIN:
                        mv = _INT16_MIN
            frame = frames[i]
            _pack_rpdo(frame, 8, cw, mv)  # in place, behind the frame's head
            last[i] = cw
            b = bus_of[i]
            try:  # _send inlined, as in send_sync
                eps[b].send(frame)
            except _BUS_ERRORS:
                self._tx_failed(b)
            else:
                if tx_fault[b]:
                    tx_fault[b] = False
        self._wrote = True

    def quick_stop(self, legs: Sequence[int] | None = None) -> None:
        """Quick stop (CiA 402 transition 11); in this cycle's RPDO, re-sent now if already written."""
        self._set_target(Target.QUICK_STOP, legs)
        if self._wrote:
            self.write(self._zeros)

    def disable(self, legs: Sequence[int] | None = None) -> None:
        """Disable voltage: amplifiers off (the drive coasts)."""
        self._set_target(Target.DISABLED, legs)
        if self._wrote:
            self.write(self._zeros)

    def enable(self, legs: Sequence[int] | None = None) -> None:
        """Walk (via the RPDO controlword, one transition per cycle) to and hold Operation enabled."""
        self._set_target(Target.ENABLED, legs)

    def fault_reset(self, legs: Sequence[int] | None = None) -> None:
        """A 0->1 edge on controlword bit 7; the drive then sits in Switch on disabled until enable()."""
        for i in range(self.n) if legs is None else legs:
            self._reset_pending[i] = True
            self._target[i] = Target.DISABLED
        self._hb_due = True  # a drive faulted by our lost heartbeat needs to see it before the reset edge

    def _set_target(self, target: Target, legs: Sequence[int] | None) -> None:
        for i in range(self.n) if legs is None else legs:
            self._target[i] = target

    # --- frames in/out --------------------------------------------------------------------------
    def _send(self, b: int, frame: bytearray) -> None:
        """Send without raising; send_sync and write inline this same code for their per-cycle frames."""
        try:
            self.endpoints[b].send(frame)
        except _BUS_ERRORS:
            self._tx_failed(b)
        else:
            if self._tx_fault[b]:
                self._tx_fault[b] = False  # the next failure is a new onset

    def _tx_failed(self, b: int) -> None:
        """Count a failed send on bus b; one TX_ERROR event per onset (until a send succeeds)."""
        self._tx_errors[b] += 1
        self.fb.tx_errors += 1
        if not self._tx_fault[b]:
            self._tx_fault[b] = True
            self.events.append(DriveEvent(self.cycle, -1, DriveEventKind.TX_ERROR, b))

    def _drain(self, late: bool) -> None:
        """Dispatch every queued frame; late=True: TPDOs still queued belong to the previous SYNC.

        With a poll object over every bus's socket (socketcan, localcan, inproc in socket mode) one
        poll(0) says which buses have a frame (an empty bus costs no failed recv: on this VM a recv
        that raises EAGAIN costs ~3x a poll), then _read reads them. Otherwise each bus is read until
        it has nothing. At most MAX_FRAMES_PER_DRAIN frames: a babbling node cannot hold the cycle.
        """
        poll = self._poll
        if poll is not None:
            ctx = self._c_ctx
            if ctx is not None:  # the same as _read below, compiled
                self._pending, last_ns = _compiled.read(ctx, late, self._pending)  # type: ignore[union-attr]
                if last_ns >= 0:
                    self.fb.sync_to_last_tpdo_ns = last_ns - self._sync_ns
                return
            events = poll(0)
            if events:
                self._read(poll, events, late)
            return
        buf, dispatch = self._rxbuf, self._dispatch
        for b, ep in enumerate(self.endpoints):
            recv_into = ep.rx.recv_into  # bound once per bus, not per frame
            for _ in range(MAX_FRAMES_PER_DRAIN):
                try:
                    n = recv_into(buf, _FRAME_SIZE, _DONTWAIT)
                except BlockingIOError:
                    break
                except OSError:
                    self._rx_errors[b] += 1
                    break
                dispatch(b, n, late)

    def _read(self, poll: Callable[[int], list[tuple[int, int]]], events: list[tuple[int, int]], late: bool) -> None:
        """Read the buses `events` found readable, then poll again, until a poll finds none.

        A readable bus that still owes TPDOs of this SYNC is read on without polling again (the drives
        answer one SYNC back to back: 2 polls + 6 recvs a cycle for 6 TPDOs on 3 buses, not 3 + 6); a
        recv that finds it empty after all (EAGAIN) ends that bus's turn. TPDOs are handled here (the
        same code as _dispatch's TPDO branch, without the call); every other frame goes to _dispatch.
        """
        buf, fd_bus, rx, owed, tpdo_leg = self._rxbuf, self._fd_bus, self._rx, self._owed, self._tpdo_leg
        fb = self.fb
        statusword, counts_of, length, velocity, state, fresh = (
            fb.statusword, fb.counts, fb.length_m, fb.velocity_m_per_s, fb.state, fb.fresh)
        received = self._received
        lmin, mpc, vscale = self.length_min, self.mpc, self._vscale
        left = MAX_FRAMES_PER_DRAIN
        while True:
            for fd, _ in events:
                b = fd_bus[fd]
                recv, legs = rx[b], tpdo_leg[b]
                while True:
                    try:
                        n = recv(buf, _FRAME_SIZE, _DONTWAIT)
                    except BlockingIOError:
                        break
                    except OSError:  # the interface went down...: counted; the missing TPDOs become the fault
                        self._rx_errors[b] += 1
                        left -= 1
                        break
                    left -= 1
                    cid, dlc, sw, counts, vel = _unpack_frame(buf, 0)
                    leg = legs.get(cid) if n == _FRAME_SIZE and dlc == _TPDO_DLC else None
                    if leg is None:
                        self._dispatch(b, n, late)
                    else:
                        statusword[leg] = sw
                        counts_of[leg] = counts
                        length[leg] = lmin + counts * mpc
                        velocity[leg] = vel * vscale
                        st = _STATES[sw & 0x7F]
                        if st is not state[leg]:
                            self._on_state_change(leg, state[leg], st, sw)
                        received[leg] += 1
                        if late:
                            self._late[leg] += 1
                        elif fresh[leg]:
                            self._dup[leg] += 1
                        else:
                            fresh[leg] = True
                            owed[b] -= 1
                            self._pending -= 1
                            if not self._pending:
                                fb.sync_to_last_tpdo_ns = _pc() - self._sync_ns
                    if late or owed[b] <= 0 or left <= 0:
                        break
                if left <= 0:
                    return
            events = poll(0)
            if not events:
                return

    def _dispatch(self, b: int, n: int, late: bool) -> None:
        """One datagram of bus b, in self._rxbuf (n bytes): a frame for a leg, or counted junk."""
        buf = self._rxbuf
        if n != _FRAME_SIZE:
            if not self.endpoints[b].datagram(buf, n):
                self._unknown[b] += 1
            return
        cid, dlc = _unpack_head(buf, 0)
        entry = self._tables[b].get(cid)
        if entry is None:  # extended, remote and error frames carry flags in cid: never in a table
            self._unknown[b] += 1
            return
        kind, leg = entry >> 3, entry & 7
        if kind == _TPDO:
            if dlc != _TPDO_DLC:
                self._malformed[leg] += 1
                return
            fb = self.fb
            sw, counts, vel = _unpack_tpdo(buf, 8)
            fb.statusword[leg] = sw
            fb.counts[leg] = counts
            fb.length_m[leg] = self.length_min + counts * self.mpc
            fb.velocity_m_per_s[leg] = vel * self._vscale
            st = _STATES[sw & 0x7F]
            if st is not fb.state[leg]:
                self._on_state_change(leg, fb.state[leg], st, sw)
            self._received[leg] += 1
            if late:
                self._late[leg] += 1
            elif fb.fresh[leg]:
                self._dup[leg] += 1
            else:
                fb.fresh[leg] = True
                self._pending -= 1
                if not self._pending:
                    fb.sync_to_last_tpdo_ns = _pc() - self._sync_ns
        elif kind == _HB:
            if dlc != _HB_DLC:
                self._malformed[leg] += 1
                return
            self._on_heartbeat(leg, buf[8] & 0x7F)
        elif kind == _EMCY:
            if dlc != _EMCY_DLC:
                self._malformed[leg] += 1
                return
            self._on_emcy(leg, bytes(buf[8:16]))
        # _SDO: a late SDO response after start-up; nothing waits for it.

    def _on_state_change(self, leg: int, old: State402, new: State402, sw: int) -> None:
        self.fb.state[leg] = new
        if new in _FAULTY:
            if old not in _FAULTY:
                self.events.append(DriveEvent(self.cycle, leg, DriveEventKind.DRIVE_FAULT, sw))
            self._target[leg] = Target.DISABLED  # a reset drive stays off until enable()
        elif old is State402.OPERATION_ENABLED and self._target[leg] is Target.ENABLED:
            self.events.append(DriveEvent(self.cycle, leg, DriveEventKind.LEFT_ENABLED, sw))
            self._target[leg] = Target.DISABLED

    def _on_heartbeat(self, leg: int, state: int) -> None:
        self._hb_ns[leg] = self.clock_ns()
        self.fb.heartbeat_lost[leg] = False
        if state != self._nmt[leg]:
            self._nmt[leg] = state
            if self.started and state != cc.NMT_STATE_OPERATIONAL:
                self.events.append(DriveEvent(self.cycle, leg, DriveEventKind.NMT_NOT_OPERATIONAL, state))

    def _on_emcy(self, leg: int, data: bytes) -> None:
        e = cc.decode_emcy(data)
        self.emcy_log.append(EmcyRecord(self.cycle, leg, e.code, e.register, e.data))
        if not e.is_reset:
            self.events.append(DriveEvent(self.cycle, leg, DriveEventKind.EMCY, e.code))

    # --- reporting ------------------------------------------------------------------------------
    def drain_events(self) -> list[DriveEvent]:
        """Events since the last call, oldest first (the supervisor polls this once per cycle)."""
        if not self.events:
            return []
        out = list(self.events)
        self.events.clear()
        return out

    def health(self) -> DriveHealth:
        return DriveHealth(
            cycle=self.cycle,
            state=tuple(self.fb.state),
            target=tuple(self._target),
            nmt_state=tuple(self._nmt),
            heartbeat_lost=tuple(self.fb.heartbeat_lost),
            tpdo_received=tuple(self._received),
            tpdo_missing=tuple(self._missing),
            tpdo_late=tuple(self._late),
            tpdo_duplicate=tuple(self._dup),
            malformed=tuple(self._malformed),
            unknown_frames=tuple(self._unknown),
            tx_errors=tuple(self._tx_errors),
            nan_commands=self._nan,
            emcy_log=tuple(self.emcy_log),
            rx_errors=tuple(self._rx_errors),
        )

    def close(self) -> None:
        for bus in self.buses:
            bus.shutdown()
