"""Emulated CiA 402 leg drives on a python-can bus, plus a first-order leg model for their tests.

canopen's LocalNode supplies the object dictionary (from config/leg_drive.eds) and the SDO server;
everything canopen leaves to the application (protocols.md §3) is done here: NMT slave, the CiA 402
state machine, SYNC-driven TPDOs, RPDO latching at the next SYNC, heartbeat producer and consumer,
EMCY and an amplifier-power input (the e-stop circuit cuts it).

`DriveEmulator.poll()` handles every pending frame without blocking, so a lockstep harness calls it
right after the controller's SYNC in the same thread; `start_thread()` runs it free.
Lockstep per SYNC k (hil_sim.interfaces): advance the plant one period with the voltages latched at
SYNC k-1, sample and send the TPDOs, latch the RPDO commands received since SYNC k-1.
Time (heartbeats) comes from an injectable clock in seconds.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can
import canopen

from drivers.canopen402 import codecs as cc
from drivers.canopen402.bus import open_bus
from drivers.canopen402.statemachine import (
    STATUSWORD_BITS,
    SW_REMOTE,
    SW_VOLTAGE_ENABLED,
    State402,
    next_state,
)

EMCY_PARAMETER = 0x6320  # CiA 402 "parameter error": PDO configuration the drive cannot run
QUICK_STOP_STANDSTILL_M_PER_S = 1e-3  # below this a quick stop counts as complete
TIMER_MARGIN_S = 1e-4  # idle_s() wakes this long after a timer is due (tick() fires strictly after it)


class FirstOrderLegs:
    """Six legs as first-order velocity lags: tau dv/dt = K u - v, dl/dt = v, stops at the end stops.

    Implements hil_sim.interfaces.LegPlant; good enough for drive tests until hil_sim.plant lands.
    """

    def __init__(
        self,
        *,
        gain_m_per_s_per_V: float,
        tau_s: float,
        length_min: float,
        length_max: float,
        supply_V: float,
        lengths: Sequence[float] | None = None,
    ) -> None:
        self.gain = gain_m_per_s_per_V
        self.tau = tau_s
        self.length_min = length_min
        self.length_max = length_max
        self.supply = supply_V
        mid = 0.5 * (length_min + length_max)
        self._l = list(lengths) if lengths is not None else [mid] * 6
        self._v = [0.0] * 6
        self._u = [0.0] * 6
        self._enabled = [False] * 6

    @classmethod
    def from_platform(cls, platform, lengths: Sequence[float] | None = None) -> FirstOrderLegs:  # noqa: ANN001
        """Gain and time constant of the DC motor + ball screw of config/platform.yaml."""
        a, m = platform.actuator, platform.actuator.motor
        gain = a.pitch / (2 * math.pi * m.Kb)  # no-load speed per volt
        tau = m.J * m.R / (m.Kt * m.Kb)  # mechanical time constant
        return cls(
            gain_m_per_s_per_V=gain,
            tau_s=tau,
            length_min=platform.legs.length_min,
            length_max=platform.legs.length_max,
            supply_V=a.supply_V,
            lengths=lengths,
        )

    def set_voltages(self, volts: Sequence[float]) -> None:
        s = self.supply
        self._u = [min(s, max(-s, float(v))) for v in volts]

    def set_amplifier_enabled(self, leg: int, enabled: bool) -> None:
        self._enabled[leg] = enabled

    def advance(self, dt: float) -> None:
        a = math.exp(-dt / self.tau)
        for i in range(6):
            # A disabled amplifier leaves the motor open: the leg coasts down with the same lag.
            target = self.gain * self._u[i] if self._enabled[i] else 0.0
            v0 = self._v[i]
            v1 = target + (v0 - target) * a
            length = self._l[i] + 0.5 * (v0 + v1) * dt
            if length <= self.length_min or length >= self.length_max:
                length = min(self.length_max, max(self.length_min, length))
                v1 = 0.0
            self._l[i] = length
            self._v[i] = v1

    def leg_lengths(self) -> Sequence[float]:
        return list(self._l)

    def leg_velocities(self) -> Sequence[float]:
        return list(self._v)


@dataclass
class DriveCounters:
    syncs: int = 0
    tpdos_sent: int = 0
    rpdos: int = 0
    rpdo_malformed: int = 0
    sdo_requests: int = 0
    emcy_sent: list[int] = field(default_factory=list)


class EmulatedDrive:
    """One leg's drive node: OD + SDO server (canopen LocalNode), NMT, CiA 402 FSA, heartbeats, EMCY."""

    def __init__(self, leg: int, node_id: int, od_path: Path, network: canopen.Network, clock: Callable[[], float]):
        self.leg = leg
        self.node_id = node_id
        self.clock = clock
        self.node = canopen.LocalNode(node_id, canopen.import_od(str(od_path), node_id))
        # Only the SDO server of LocalNode is used; its NMT slave would start a heartbeat thread.
        self.node.sdo.network = network
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_write_callback(self._on_sdo_write)
        self.node.add_read_callback(self._on_sdo_read)
        self.network = network
        self.bus = network.bus
        self.counters = DriveCounters()

        self.nmt_state = cc.NMT_STATE_BOOTUP
        self.state = State402.SWITCH_ON_DISABLED
        self.powered = True
        self.mode = 0
        self.controlword = 0
        self.command_mV = 0
        self._pending: tuple[int, int] | None = None
        self.error_code = 0
        self.error_register = 0
        self._injected: int | None = None
        self.heartbeat_silenced = False  # test hook: stop producing heartbeats
        self._hb_period = 0.0
        self._next_hb = 0.0
        self._watch_node = 0
        self._watch_timeout = 0.0
        self._last_ctrl_hb: float | None = None
        self.controller_heartbeat_lost = False
        self._tpdo_cob = 0
        self._rpdo_cob = 0
        self._tpdo_every = 1
        self._rpdo_len_error = False
        self.counts = 0
        self.velocity_counts_per_s = 0
        self._tpdo_msg = can.Message(arbitration_id=0, data=bytearray(cc.TPDO1_DLC), is_extended_id=False)
        self.reset_communication()

    # --- NMT ------------------------------------------------------------------------------------
    def reset_communication(self) -> None:
        """Boot-up: send the boot-up heartbeat and enter PRE-OPERATIONAL."""
        self.nmt_state = cc.NMT_STATE_BOOTUP
        self._send(cc.COB_HEARTBEAT + self.node_id, bytes([cc.NMT_STATE_BOOTUP]))
        self.nmt_state = cc.NMT_STATE_PRE_OPERATIONAL
        self._load_heartbeat_config()

    def on_nmt(self, command: int) -> None:
        if command == cc.NMT_START:
            problem = self._configure_pdos()
            if problem is None:
                self.nmt_state = cc.NMT_STATE_OPERATIONAL
            else:
                self._emcy(EMCY_PARAMETER, problem)
        elif command == cc.NMT_STOP:
            self.nmt_state = cc.NMT_STATE_STOPPED
        elif command == cc.NMT_PRE_OPERATIONAL:
            self.nmt_state = cc.NMT_STATE_PRE_OPERATIONAL
        elif command in (cc.NMT_RESET_NODE, cc.NMT_RESET_COMMUNICATION):
            if command == cc.NMT_RESET_NODE:
                self.node.data_store.clear()
                self.state = State402.SWITCH_ON_DISABLED
                self.mode = 0
            else:
                for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
                    del self.node.data_store[index]
            self._last_ctrl_hb = None
            self.reset_communication()

    def _value(self, index: int, sub: int = 0) -> int:
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        return obj.decode_raw(self.node.get_data(index, sub))

    def _configure_pdos(self) -> bytes | None:
        """Check the PDO configuration on NMT start; the emulator runs only the cyclic layout."""
        rpdo_map = tuple(self._value(0x1600, k) for k in range(1, self._value(0x1600, 0) + 1))
        tpdo_map = tuple(self._value(0x1A00, k) for k in range(1, self._value(0x1A00, 0) + 1))
        rpdo_cob, tpdo_cob = self._value(0x1400, 1), self._value(0x1800, 1)
        tpdo_type = self._value(0x1800, 2)
        if rpdo_map != cc.RPDO1_MAPPING or rpdo_cob & 0x80000000:
            return b"RPDO1"
        if tpdo_map != cc.TPDO1_MAPPING or tpdo_cob & 0x80000000 or not 1 <= tpdo_type <= 240:
            return b"TPDO1"
        self._rpdo_cob = rpdo_cob & 0x7FF
        self._tpdo_cob = tpdo_cob & 0x7FF
        self._tpdo_every = tpdo_type
        self._tpdo_msg.arbitration_id = self._tpdo_cob
        return None

    # --- SDO hooks ------------------------------------------------------------------------------
    def _on_sdo_read(self, index: int, subindex: int, od: object) -> int | None:
        live = {
            0x6041: self.statusword,
            0x6061: self.mode,
            0x6064: self.counts,
            0x6069: self.velocity_counts_per_s,
            0x606C: self.velocity_counts_per_s,
            cc.OBJ_VELOCITY_ACTUAL_16: self._velocity_raw(),
            0x603F: self.error_code,
            0x1001: self.error_register,
        }
        return live.get(index)

    def _on_sdo_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        value = od.decode_raw(data)  # type: ignore[attr-defined]
        if index == 0x6040:
            self.apply_controlword(value)
        elif index == 0x6060:
            self.mode = value
        elif index == cc.OBJ_TARGET_VOLTAGE:
            self.command_mV = value
        elif index == 0x1017:
            self._hb_period = value / 1000.0
            self._next_hb = self.clock()
        elif index == 0x1016 and subindex == 1:
            self._watch_node = (value >> 16) & 0xFF
            self._watch_timeout = (value & 0xFFFF) / 1000.0
            self._last_ctrl_hb = None

    def _load_heartbeat_config(self) -> None:
        self._hb_period = self._value(0x1017) / 1000.0
        self._next_hb = self.clock()
        hb = self._value(0x1016, 1)
        self._watch_node = (hb >> 16) & 0xFF
        self._watch_timeout = (hb & 0xFFFF) / 1000.0

    # --- CiA 402 --------------------------------------------------------------------------------
    @property
    def statusword(self) -> int:
        sw = STATUSWORD_BITS[self.state] | SW_REMOTE
        if self.powered:
            sw |= SW_VOLTAGE_ENABLED
        return sw

    def apply_controlword(self, cw: int) -> None:
        rising_reset = cw & 0x80 and not self.controlword & 0x80
        self.controlword = cw
        if self.state == State402.FAULT:
            if rising_reset and self._cause_cleared():
                self.state = State402.SWITCH_ON_DISABLED
                self.error_code = 0
                self.error_register = 0
                self._injected = None
                self._emcy(0x0000)
            return
        if cw & 0x80:
            return  # fault reset outside Fault: no transition
        self.state = next_state(self.state, cw, powered=self.powered)

    def _cause_cleared(self) -> bool:
        return self.powered and not self.controller_heartbeat_lost

    def fault(self, code: int) -> None:
        """Enter Fault (amplifier off) and send EMCY, once per distinct code."""
        if self.state == State402.FAULT and self.error_code == code:
            return
        self.state = State402.FAULT
        self.error_code = code
        self.error_register = cc.error_register_for(code)
        self._emcy(code)

    def inject_fault(self, code: int) -> None:
        self._injected = code
        self.fault(code)

    def set_power(self, on: bool) -> None:
        self.powered = on
        if not on and self.state in (State402.SWITCHED_ON, State402.OPERATION_ENABLED, State402.QUICK_STOP_ACTIVE):
            self.fault(cc.EMCY_UNDERVOLTAGE)

    @property
    def amplifier_enabled(self) -> bool:
        return self.powered and self.state in (State402.OPERATION_ENABLED, State402.QUICK_STOP_ACTIVE)

    @property
    def voltage(self) -> float:
        """Armature voltage the amplifier applies (quick stop: 0 V, i.e. dynamic braking)."""
        if self.state == State402.OPERATION_ENABLED and self.mode == cc.MODE_VOLTAGE and self.powered:
            return self.command_mV / 1000.0
        return 0.0

    # --- cyclic ---------------------------------------------------------------------------------
    def on_rpdo(self, data: bytes | bytearray) -> None:
        if self.nmt_state != cc.NMT_STATE_OPERATIONAL:
            return
        if len(data) != cc.RPDO1_DLC:
            self.counters.rpdo_malformed += 1
            if not self._rpdo_len_error:  # one EMCY per streak of bad frames
                self._rpdo_len_error = True
                self._emcy(cc.EMCY_PDO_LENGTH, bytes([len(data)]))
            return
        self._rpdo_len_error = False
        self.counters.rpdos += 1
        self._pending = cc.RPDO1.unpack(data)

    def sample(self, length: float, velocity: float, metres_per_count: float, length_min: float) -> None:
        self.counts = round((length - length_min) / metres_per_count)
        self.velocity_counts_per_s = round(velocity / metres_per_count)

    def _velocity_raw(self) -> int:
        raw = round(self.velocity_counts_per_s / cc.VELOCITY_UNIT_COUNTS_PER_S)
        return min(cc.INT16_MAX, max(cc.INT16_MIN, raw))

    def on_sync(self, velocity: float) -> None:
        """Answer with TPDO1, then latch the command received since the previous SYNC."""
        if self.nmt_state != cc.NMT_STATE_OPERATIONAL:
            return
        self.counters.syncs += 1
        if self.counters.syncs % self._tpdo_every == 0:
            cc.TPDO1.pack_into(self._tpdo_msg.data, 0, self.statusword, self.counts, self._velocity_raw())
            self._send_msg(self._tpdo_msg)
            self.counters.tpdos_sent += 1
        if self._pending is not None:
            cw, mv = self._pending
            self._pending = None
            self.command_mV = mv
            self.apply_controlword(cw)
        if self.state == State402.QUICK_STOP_ACTIVE and abs(velocity) < QUICK_STOP_STANDSTILL_M_PER_S:
            option = self._value(0x605A)
            if option not in (5, 6, 7, 8):  # 5-8: stay in Quick stop active
                self.state = State402.SWITCH_ON_DISABLED

    def on_heartbeat(self, producer: int, now: float) -> None:
        if producer == self._watch_node and self._watch_timeout > 0:
            self._last_ctrl_hb = now
            self.controller_heartbeat_lost = False

    def tick(self, now: float) -> None:
        """Time-driven services: heartbeat producer and the 0x1016 consumer."""
        if self._hb_period > 0 and now >= self._next_hb:
            self._next_hb = max(self._next_hb + self._hb_period, now)
            if not self.heartbeat_silenced:
                self._send(cc.COB_HEARTBEAT + self.node_id, bytes([self.nmt_state]))
        if (
            self._last_ctrl_hb is not None
            and not self.controller_heartbeat_lost
            and now - self._last_ctrl_hb > self._watch_timeout
        ):
            self.controller_heartbeat_lost = True
            self.fault(cc.EMCY_HEARTBEAT)

    def next_due(self) -> float:
        """The clock time at which tick() next has work: its heartbeat, or the 0x1016 consumer's timeout."""
        due = self._next_hb if self._hb_period > 0 else math.inf
        if self._last_ctrl_hb is not None and not self.controller_heartbeat_lost:
            due = min(due, self._last_ctrl_hb + self._watch_timeout)
        return due

    # --- frames out -----------------------------------------------------------------------------
    def _emcy(self, code: int, extra: bytes = b"") -> None:
        self.counters.emcy_sent.append(code)
        if self.nmt_state in (cc.NMT_STATE_OPERATIONAL, cc.NMT_STATE_PRE_OPERATIONAL):
            self._send(cc.COB_EMCY + self.node_id, cc.encode_emcy(code, self.error_register, extra))

    def _send(self, cob: int, data: bytes) -> None:
        self._send_msg(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def _send_msg(self, msg: can.Message) -> None:
        # A real drive drops a frame it cannot queue; the controller counts it missing.
        with contextlib.suppress(can.CanError):
            self.bus.send(msg, timeout=0.0)


class DriveEmulator:
    """All leg drives, on one python-can bus per configured channel, driving one LegPlant."""

    def __init__(
        self,
        buses: Sequence[can.BusABC],
        drives: Sequence[tuple[int, int, int]],
        eds_path: str | Path,
        plant,  # noqa: ANN001 - hil_sim.interfaces.LegPlant
        *,
        metres_per_count: float,
        length_min: float,
        period_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """`drives`: (leg 0..5, bus index, node id)."""
        self.buses = list(buses)
        self.plant = plant
        self.metres_per_count = metres_per_count
        self.length_min = length_min
        self.period_s = period_s
        self.clock = clock
        self.networks = [canopen.Network(bus) for bus in self.buses]  # never connected: no notifier
        self.drives: list[EmulatedDrive] = []
        self._by_bus: list[list[EmulatedDrive]] = [[] for _ in self.buses]
        self._sdo: list[dict[int, EmulatedDrive]] = [{} for _ in self.buses]
        self._rpdo: list[dict[int, EmulatedDrive]] = [{} for _ in self.buses]
        for leg, b, node in sorted(drives):
            d = EmulatedDrive(leg, node, Path(eds_path), self.networks[b], clock)
            self.drives.append(d)
            self._by_bus[b].append(d)
            self._sdo[b][cc.COB_SDO_RX + node] = d
        self.by_leg = {d.leg: d for d in self.drives}
        self._sync_counts = [0] * len(self.buses)
        self.steps = 0
        # Wall clock across processes (hil-sim serve): answer a SYNC at once with the sample taken at
        # it, and advance the plant to the next SYNC afterwards (poll's end), as a drive samples at
        # SYNC while the physics runs on. The same arithmetic as lockstep's step-then-answer, moved
        # off the controller's SYNC -> TPDO round trip.
        self.answer_first = False
        self._answered = 0
        self._due = 0
        self.on_step: Callable[[], None] | None = None  # called after each plant step, before the TPDOs
        self.on_advanced: Callable[[], None] | None = None  # answer_first: after the plant ran on to the next SYNC
        # Sees every frame on the buses in bus order (the controller's and, with receive_own_messages
        # on the buses, the drives' own echoed back): the simulator's CAN log, with no extra receiver.
        self.tap: Callable[[int, can.Message], None] | None = None
        self.unknown_frames = 0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._sample()

    @classmethod
    def from_config(cls, cfg, plant, platform, period_s: float, **kwargs) -> DriveEmulator:  # noqa: ANN001
        """Emulator for a drivers.canopen402.config.CanConfig; opens its own buses unless given."""
        buses = kwargs.pop("buses", None) or [open_bus(b) for b in cfg.buses]
        drives = [(d.leg, cfg.bus_index(d.bus), d.node_id) for d in cfg.drives]
        return cls(
            buses,
            drives,
            cfg.eds_path,
            plant,
            metres_per_count=platform.actuator.metres_per_count,
            length_min=platform.legs.length_min,
            period_s=period_s,
            **kwargs,
        )

    # --- inputs a test or the simulator drives ------------------------------------------------
    def set_amplifier_power(self, on: bool, legs: Sequence[int] | None = None) -> None:
        """The e-stop circuit's contactor: cut (or restore) amplifier power."""
        with self._lock:
            for leg in range(6) if legs is None else legs:
                self.by_leg[leg].set_power(on)
            self._apply_outputs()

    def inject_fault(self, leg: int, code: int = cc.EMCY_OVERCURRENT) -> None:
        with self._lock:
            self.by_leg[leg].inject_fault(code)
            self._apply_outputs()

    # --- frame handling -----------------------------------------------------------------------
    def poll(self) -> int:
        """Handle every pending frame on every bus (non-blocking); returns how many."""
        handled = 0
        with self._lock:
            for b, bus in enumerate(self.buses):
                while True:
                    msg = bus.recv(0.0)
                    if msg is None:
                        break
                    if self.tap is not None:
                        self.tap(b, msg)
                        if not msg.is_rx:  # our own frame, echoed for the tap
                            continue
                    handled += 1
                    self._dispatch(b, msg)
            now = self.clock()
            for d in self.drives:
                d.tick(now)
            advanced = self.steps < self._due
            while self.steps < self._due:  # answer_first: the plant runs on to the next SYNC
                self._apply_outputs()
                self.plant.advance(self.period_s)
                self.steps += 1
                self._sample()
            if advanced and self.on_advanced is not None:
                self.on_advanced()
            self._apply_outputs()
        return handled

    def idle_s(self, longest_s: float) -> float:
        """How long a free-running caller may wait for frames before a drive's timer is due (<= longest_s).

        Wall clock: poll() then runs the heartbeat producers and the 0x1016 consumers on time instead
        of at the caller's next timeout (tick() fires once the clock is strictly past the due time).
        """
        due = min(d.next_due() for d in self.drives)
        return min(longest_s, max(0.0, due - self.clock() + TIMER_MARGIN_S))

    def _dispatch(self, b: int, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.unknown_frames += 1
            return
        cid = msg.arbitration_id
        data = msg.data
        if cid == cc.COB_SYNC:
            self._on_sync(b)
        elif cid == cc.COB_NMT:
            if len(data) != cc.NMT_DLC:
                self.unknown_frames += 1
                return
            cmd, target = data[0], data[1]
            for d in self._by_bus[b]:
                if target in (0, d.node_id):
                    d.on_nmt(cmd)
        elif cid in self._sdo[b]:
            d = self._sdo[b][cid]
            d.counters.sdo_requests += 1
            if len(data) == 8:
                d.node.sdo.on_request(cid, data, msg.timestamp)
        elif cc.COB_HEARTBEAT < cid <= cc.COB_HEARTBEAT + 127 and len(data) >= 1:
            now = self.clock()
            for d in self._by_bus[b]:
                d.on_heartbeat(cid - cc.COB_HEARTBEAT, now)
        else:
            d = self._rpdo_target(b, cid)
            if d is None:
                self.unknown_frames += 1
            else:
                d.on_rpdo(data)

    def _rpdo_target(self, b: int, cid: int) -> EmulatedDrive | None:
        for d in self._by_bus[b]:
            if d.nmt_state == cc.NMT_STATE_OPERATIONAL and d._rpdo_cob == cid:
                return d
        return None

    def _on_sync(self, b: int) -> None:
        self._sync_counts[b] += 1
        if self.answer_first:
            cycle = max(self._sync_counts)
            if self._answered < cycle:
                self._answered = cycle
                if self.on_step is not None:  # this SYNC's F/T sample, before the TPDOs
                    self.on_step()
            velocities = self.plant.leg_velocities()
            for d in self._by_bus[b]:
                d.on_sync(velocities[d.leg])
            self._due = min(self._sync_counts)  # once every bus's drives have answered and latched
            return
        # Several buses each carry a SYNC per cycle: the plant advances once per cycle, on the first.
        while self.steps < max(self._sync_counts):
            self._apply_outputs()
            self.plant.advance(self.period_s)
            self.steps += 1
            self._sample()
            if self.on_step is not None:  # e.g. the simulator process publishes this step's F/T sample
                self.on_step()
        velocities = self.plant.leg_velocities()
        for d in self._by_bus[b]:
            d.on_sync(velocities[d.leg])

    def _sample(self) -> None:
        lengths = self.plant.leg_lengths()
        velocities = self.plant.leg_velocities()
        for d in self.drives:
            d.sample(lengths[d.leg], velocities[d.leg], self.metres_per_count, self.length_min)

    def _apply_outputs(self) -> None:
        volts = [0.0] * 6
        for d in self.drives:
            volts[d.leg] = d.voltage
            self.plant.set_amplifier_enabled(d.leg, d.amplifier_enabled)
        self.plant.set_voltages(volts)

    # --- free-running ---------------------------------------------------------------------------
    def start_thread(self, idle_s: float = 0.0002) -> None:
        """Serve the buses from a background thread (SDO at start-up, or a free-running simulator)."""
        if self._thread is not None:
            return
        self._stop.clear()

        def run() -> None:
            while not self._stop.is_set():
                if self.poll() == 0:
                    time.sleep(idle_s)

        self._thread = threading.Thread(target=run, name="drive-emulator", daemon=True)
        self._thread.start()

    def stop_thread(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=5.0)
            self._thread = None

    def close(self) -> None:
        self.stop_thread()
        for bus in self.buses:
            bus.shutdown()
