"""Emulated CiA 402 leg drives on a python-can bus, plus a first-order leg model for their tests.

canopen's LocalNode supplies the object dictionary (from config/leg_drive.eds) and the SDO server;
everything canopen leaves to the application (protocols.md §3) is done here: NMT slave, the CiA 402
state machine, SYNC-driven TPDOs, RPDO latching at the next SYNC, heartbeat producer and consumer,
EMCY and an amplifier-power input (the e-stop circuit cuts it).

`DriveEmulator.poll()` handles every pending frame without blocking, so a lockstep harness calls it
right after the controller's SYNC in the same thread; `start_thread()` runs it free.
`use_frames()` (hil-sim serve, wall clock; buses of hil_sim.wire) moves the cyclic traffic off
can.Message: SYNCs and RPDOs are read as 16-byte frames and dispatched from the frame itself, TPDOs
are packed in place into one preallocated frame per drive; every other frame (NMT, SDO, heartbeats,
EMCY, anything unknown) still goes through the Message handlers, so both paths answer alike.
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
from canopen.sdo import SdoAbortedError

from drivers.canopen402 import codecs as cc
from drivers.canopen402 import rawframes as rf
from drivers.canopen402.bus import open_bus
from drivers.canopen402.statemachine import (
    STATUSWORD_BITS,
    SW_REMOTE,
    SW_VOLTAGE_ENABLED,
    State402,
    next_state,
)

# The states the cyclic path compares against, as module constants: an enum member's attribute read costs
# ~150 ns on Python 3.11 (a global ~15), and the embedded simulator's step makes dozens of them per cycle.
_OPERATION_ENABLED = State402.OPERATION_ENABLED
_QUICK_STOP_ACTIVE = State402.QUICK_STOP_ACTIVE
_FAULT = State402.FAULT
EMCY_PARAMETER = 0x6320  # CiA 402 "parameter error": PDO configuration the drive cannot run
QUICK_STOP_STANDSTILL_M_PER_S = 1e-3  # below this a quick stop counts as complete
# Without a SYNC-timed TPDO carrying the statusword (event-driven or SDO-only masters), the least time
# Quick stop active lasts, so a master polling or waiting for the state change sees it.
QUICK_STOP_MIN_DWELL_S = 0.05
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
        self.error_code = 0  # 0x603F: the newest active error (0 when none)
        self.error_register = 0  # 0x1001: OR of the active errors' bits
        self._errors: dict[int, int] = {}  # active error code -> its 0x1001 bits, in order of onset
        self._injected: int | None = None
        self.heartbeat_silenced = False  # test hook: stop producing heartbeats
        self._hb_period = 0.0
        self._next_hb = 0.0
        self._watch_node = 0
        self._watch_timeout = 0.0
        self._last_ctrl_hb: float | None = None
        self.controller_heartbeat_lost = False
        self._qs_option = 2  # 0x605A, read from the OD below
        self._qs_since = 0.0  # clock time Quick stop active was entered
        self._qs_reported = False  # a TPDO has shown Quick stop active
        self._speed = 0.0  # |leg velocity| at the last sample, m/s
        # PDO set-up taken at NMT start (_configure_pdos). The project's cyclic layout keeps its
        # precompiled structs (fast); any other valid mapping goes through the object dictionary.
        self._tpdo_cob = -1  # -1: TPDO1 disabled
        self._rpdo_cob = -1
        self._tpdo_every = 1
        self._tpdo_type = 1
        self._tpdo_fast = True
        self._rpdo_fast = True
        self._rpdo_sync = True
        self._tpdo_map: tuple[tuple[int, int], ...] = ()
        self._rpdo_map: tuple[tuple[int, int, int], ...] = ()  # (index, sub, bytes)
        self._rpdo_len = cc.RPDO1_DLC
        self._rpdo_raw: bytes | None = None  # a synchronous generic RPDO waiting for the SYNC
        self._tpdo_event = False  # transmission type 254/255: sent on change and by the event timer
        self._tpdo_timer_s = 0.0
        self._tpdo_inhibit_s = 0.0
        self._tpdo_last = b""
        self._tpdo_next_timer = math.inf
        self._tpdo_last_sent = -math.inf
        self._sw_sync = True  # the statusword goes out in a synchronous TPDO
        self._rpdo_len_error = False
        self.counts = 0
        self.velocity_counts_per_s = 0
        self._tpdo_msg = can.Message(arbitration_id=0, data=bytearray(cc.TPDO1_DLC), is_extended_id=False)
        self._tpdo_frame = rf.frame(0, bytes(cc.TPDO1_DLC))  # the same TPDO as a raw frame (use_frames)
        self.send_frame: Callable[[bytearray], None] | None = None  # the bus's raw send (use_frames)
        self._qs_option = self._value(0x605A)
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
                self._clear_error(EMCY_PARAMETER)
                self._tpdo_last = b""  # an event-driven TPDO goes out once on entering OPERATIONAL
            else:
                self._raise_error(EMCY_PARAMETER, problem)
        elif command == cc.NMT_STOP:
            self.nmt_state = cc.NMT_STATE_STOPPED
        elif command == cc.NMT_PRE_OPERATIONAL:
            self.nmt_state = cc.NMT_STATE_PRE_OPERATIONAL
        elif command in (cc.NMT_RESET_NODE, cc.NMT_RESET_COMMUNICATION):
            if command == cc.NMT_RESET_NODE:
                self.node.data_store.clear()
                self.state = State402.SWITCH_ON_DISABLED
                self.mode = 0
                self._errors.clear()
                self._injected = None
                self._update_error_register()
                self._qs_option = self._value(0x605A)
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

    def _map_entries(self, mapping: int, count: int | None = None) -> list[int]:
        n = self._value(mapping, 0) if count is None else count
        return [self._value(mapping, k) for k in range(1, n + 1)]

    def _check_entry(self, entry: int, receive: bool) -> int:
        """Bytes of one mapping entry; SdoAbortedError 0x06040041 if the object cannot be mapped."""
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        od = self.node.object_dictionary
        obj = od.get(index)
        if obj is not None and not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj.get(sub) if sub in obj else None
        elif obj is not None and sub != 0:
            obj = None
        if (
            obj is None
            or not obj.pdo_mappable
            or bits != len(obj)
            or bits % 8
            or not (obj.writable if receive else obj.readable)
        ):
            raise SdoAbortedError(0x06040041)  # object cannot be mapped to the PDO
        return bits // 8

    def _check_mapping(self, entries: Sequence[int], receive: bool) -> int:
        """Total bytes of a mapping; aborts as CiA 301 says (0x06040041 / 0x06040042 over 8 bytes)."""
        size = sum(self._check_entry(e, receive) for e in entries)
        if size > 8:
            raise SdoAbortedError(0x06040042)  # number and length of mapped objects exceed the PDO
        return size

    def _configure_pdos(self) -> bytes | None:
        """Take the PDO configuration on NMT start: any valid mapping runs, as do disabled PDOs."""
        try:
            rpdo_map = self._map_entries(0x1600)
            tpdo_map = self._map_entries(0x1A00)
            self._check_mapping(rpdo_map, receive=True)
            self._check_mapping(tpdo_map, receive=False)
        except (SdoAbortedError, KeyError):
            return b"MAP"
        rpdo_cob, tpdo_cob = self._value(0x1400, 1), self._value(0x1800, 1)
        rpdo_type, tpdo_type = self._value(0x1400, 2), self._value(0x1800, 2)
        tpdo_on, rpdo_on = not tpdo_cob & 0x80000000, not rpdo_cob & 0x80000000
        # Synchronous (0..240) and event-driven (254, 255) PDOs run; RTR-only (252, 253) and the
        # reserved types do not: a parameter error, as a drive without them reports it.
        if rpdo_on and not (rpdo_type <= 240 or rpdo_type >= 254):
            return b"RPDO1"
        if tpdo_on and not (tpdo_type <= 240 or tpdo_type >= 254):
            return b"TPDO1"
        self._rpdo_cob = rpdo_cob & 0x7FF if rpdo_on else -1
        self._rpdo_fast = tuple(rpdo_map) == cc.RPDO1_MAPPING and rpdo_type <= 240
        self._rpdo_sync = rpdo_type <= 240
        self._rpdo_map = tuple((e >> 16, (e >> 8) & 0xFF, (e & 0xFF) // 8) for e in rpdo_map)
        self._rpdo_len = sum(n for _, _, n in self._rpdo_map)
        self._tpdo_cob = tpdo_cob & 0x7FF if tpdo_on else -1
        self._tpdo_type = tpdo_type
        self._tpdo_every = max(1, tpdo_type) if tpdo_type <= 240 else 1
        self._tpdo_fast = tuple(tpdo_map) == cc.TPDO1_MAPPING and 1 <= tpdo_type <= 240
        self._tpdo_map = tuple((e >> 16, (e >> 8) & 0xFF) for e in tpdo_map)
        self._tpdo_event = tpdo_on and tpdo_type >= 254
        self._tpdo_timer_s = self._value(0x1800, 5) / 1000.0 if self._tpdo_event else 0.0
        self._tpdo_inhibit_s = self._value(0x1800, 3) * 1e-4 if self._tpdo_event else 0.0
        self._tpdo_next_timer = math.inf
        self._sw_sync = tpdo_on and tpdo_type <= 240 and (0x6041, 0) in self._tpdo_map
        self._tpdo_msg.arbitration_id = max(0, self._tpdo_cob)
        rf.HEAD.pack_into(self._tpdo_frame, 0, max(0, self._tpdo_cob), cc.TPDO1_DLC)
        return None

    # --- errors (0x1001, 0x603F, EMCY) --------------------------------------------------------
    def _update_error_register(self) -> None:
        bits = 0
        for b in self._errors.values():
            bits |= b
        self.error_register = bits
        self.error_code = next(reversed(self._errors)) if self._errors else 0

    def _raise_error(self, code: int, extra: bytes = b"") -> None:
        """An error occurs: 0x1001 and 0x603F follow it, then the EMCY (CiA 301 §7.2.7)."""
        self._errors.pop(code, None)
        self._errors[code] = cc.error_register_for(code)
        self._update_error_register()
        self._emcy(code, extra)

    def _clear_error(self, code: int) -> None:
        """The error's cause is gone; when no error is left, EMCY 0x0000 'error reset' says so."""
        if self._errors.pop(code, None) is None:
            return
        self._update_error_register()
        if not self._errors:
            self._emcy(0x0000)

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
        elif index == 0x605A:
            if not 0 <= value <= 8:  # CiA 402 codes; this drive has no manufacturer-specific ones
                raise SdoAbortedError(0x06090031 if value > 8 else 0x06090032)
            self._qs_option = value
        elif index in (0x1600, 0x1A00):
            receive = index == 0x1600
            if subindex == 0:
                if value > max(self.node.object_dictionary[index].subindices):
                    raise SdoAbortedError(0x06040042)
                self._check_mapping(self._map_entries(index, value), receive)
            elif value:
                self._check_entry(value, receive)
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
        if self.state == _FAULT:
            if rising_reset and self._cause_cleared():
                self.state = State402.SWITCH_ON_DISABLED
                self._injected = None
                self._clear_fault()
            return
        if cw & 0x80:
            return  # fault reset outside Fault: no transition
        old = self.state
        new = next_state(old, cw, powered=self.powered)
        if old == _QUICK_STOP_ACTIVE and new == _OPERATION_ENABLED and self._qs_option < 5:
            new = old  # transition 16 exists for option codes 5-8 only (CiA 402)
        if new == _QUICK_STOP_ACTIVE and old != new:
            self._qs_since = self.clock()
            self._qs_reported = False
        self.state = new

    def _clear_fault(self) -> None:
        for code in [c for c in self._errors if c not in (EMCY_PARAMETER, cc.EMCY_PDO_LENGTH)]:
            self._errors.pop(code)
        self._update_error_register()
        if not self._errors:
            self._emcy(0x0000)

    def _cause_cleared(self) -> bool:
        return self.powered and not self.controller_heartbeat_lost

    def fault(self, code: int) -> None:
        """Enter Fault (amplifier off) and send EMCY, once per distinct code."""
        if self.state == _FAULT and self.error_code == code:
            return
        self.state = _FAULT
        self._raise_error(code)

    def inject_fault(self, code: int) -> None:
        self._injected = code
        self.fault(code)

    def set_power(self, on: bool) -> None:
        self.powered = on
        if not on and self.state in (State402.SWITCHED_ON, _OPERATION_ENABLED, _QUICK_STOP_ACTIVE):
            self.fault(cc.EMCY_UNDERVOLTAGE)

    @property
    def amplifier_enabled(self) -> bool:
        if not self.powered:
            return False
        if self.state == _QUICK_STOP_ACTIVE:
            return self._qs_option != 0  # 0: disable drive function, the motor coasts
        return self.state == _OPERATION_ENABLED

    @property
    def voltage(self) -> float:
        """Armature voltage the amplifier applies (quick stop: 0 V, i.e. dynamic braking)."""
        if self.state == _OPERATION_ENABLED and self.mode == cc.MODE_VOLTAGE and self.powered:
            return self.command_mV / 1000.0
        return 0.0

    def _quick_stop_done(self) -> None:
        """Options 0-4: Switch on disabled once stopped (transition 12); 5-8 stay (CiA 402 0x605A)."""
        if self._qs_option <= 4:
            self.state = State402.SWITCH_ON_DISABLED

    # --- cyclic ---------------------------------------------------------------------------------
    def on_rpdo(self, data: bytes | bytearray) -> None:
        if self.nmt_state != cc.NMT_STATE_OPERATIONAL:
            return
        if len(data) != self._rpdo_len:
            self.counters.rpdo_malformed += 1
            if not self._rpdo_len_error:  # one EMCY per streak of bad frames
                self._rpdo_len_error = True
                self._raise_error(cc.EMCY_PDO_LENGTH, bytes([len(data)]))
            return
        if self._rpdo_len_error:
            self._rpdo_len_error = False
            self._clear_error(cc.EMCY_PDO_LENGTH)
        self.counters.rpdos += 1
        if self._rpdo_fast:
            self._pending = cc.RPDO1.unpack(data)
        elif self._rpdo_sync:
            self._rpdo_raw = bytes(data)
        else:
            self._write_mapped(data)  # event-driven RPDO: applied on reception

    def _write_mapped(self, data: bytes | bytearray) -> None:
        """Apply a generic RPDO through the object dictionary (the SDO write hooks act on it)."""
        offset = 0
        for index, sub, n in self._rpdo_map:
            with contextlib.suppress(SdoAbortedError):
                self.node.set_data(index, sub, bytes(data[offset : offset + n]))
            offset += n

    def _pack_mapped(self) -> bytes:
        return b"".join(self.node.get_data(index, sub) for index, sub in self._tpdo_map)

    def _send_tpdo(self, data: bytes | bytearray) -> None:
        self._send(self._tpdo_cob, bytes(data))
        self.counters.tpdos_sent += 1
        if self.state == _QUICK_STOP_ACTIVE and (0x6041, 0) in self._tpdo_map:
            self._qs_reported = True

    def sample(self, length: float, velocity: float, metres_per_count: float, length_min: float) -> None:
        self.counts = round((length - length_min) / metres_per_count)
        self.velocity_counts_per_s = round(velocity / metres_per_count)
        self._speed = abs(velocity)

    def _velocity_raw(self) -> int:
        raw = round(self.velocity_counts_per_s / cc.VELOCITY_UNIT_COUNTS_PER_S)
        return min(cc.INT16_MAX, max(cc.INT16_MIN, raw))

    def on_sync(self, velocity: float) -> None:
        """Answer with TPDO1, then latch the command received since the previous SYNC."""
        if self.nmt_state != cc.NMT_STATE_OPERATIONAL:
            return
        self.counters.syncs += 1
        if self._tpdo_cob >= 0 and self._tpdo_type <= 240:
            if self._tpdo_fast:
                if self.counters.syncs % self._tpdo_every == 0:
                    send = self.send_frame
                    if send is not None:  # the cyclic frame path: packed in place, one send
                        cc.TPDO1.pack_into(self._tpdo_frame, 8, self.statusword, self.counts, self._velocity_raw())
                        send(self._tpdo_frame)
                    else:
                        cc.TPDO1.pack_into(self._tpdo_msg.data, 0, self.statusword, self.counts,
                                           self._velocity_raw())
                        self._send_msg(self._tpdo_msg)
                    self.counters.tpdos_sent += 1
                    if self.state == _QUICK_STOP_ACTIVE:
                        self._qs_reported = True
            else:
                data = self._pack_mapped()
                if self._tpdo_type == 0:  # synchronous acyclic: at a SYNC, when a value changed
                    if data != self._tpdo_last:
                        self._tpdo_last = data
                        self._send_tpdo(data)
                elif self.counters.syncs % self._tpdo_every == 0:
                    self._send_tpdo(data)
        if self._pending is not None:
            cw, mv = self._pending
            self._pending = None
            self.command_mV = mv
            self.apply_controlword(cw)
        elif self._rpdo_raw is not None:
            raw, self._rpdo_raw = self._rpdo_raw, None
            self._write_mapped(raw)
        # Leave Quick stop active only once a TPDO has shown it (the latch above may have just entered it).
        if (
            self._sw_sync
            and self._qs_reported
            and self.state == _QUICK_STOP_ACTIVE
            and abs(velocity) < QUICK_STOP_STANDSTILL_M_PER_S
        ):
            self._quick_stop_done()

    def on_heartbeat(self, producer: int, now: float) -> None:
        if producer == self._watch_node and self._watch_timeout > 0:
            self._last_ctrl_hb = now
            self.controller_heartbeat_lost = False

    def tick(self, now: float) -> None:
        """Time-driven services: heartbeat producer, the 0x1016 consumer, event-driven TPDOs."""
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
        if (
            not self._sw_sync
            and self.state == _QUICK_STOP_ACTIVE
            and self._speed < QUICK_STOP_STANDSTILL_M_PER_S
            and now - self._qs_since >= QUICK_STOP_MIN_DWELL_S
        ):
            # No SYNC-timed statusword to wait for: stay long enough for a poll or an event TPDO to see it.
            self._quick_stop_done()
        if self._tpdo_event and self.nmt_state == cc.NMT_STATE_OPERATIONAL:
            self._event_tpdo(now)

    def _event_tpdo(self, now: float) -> None:
        """Transmission type 254/255: on a change of a mapped value (not within the inhibit time), and
        every event-timer period."""
        if now - self._tpdo_last_sent < self._tpdo_inhibit_s:
            return
        data = self._pack_mapped()
        if data != self._tpdo_last or now >= self._tpdo_next_timer:
            self._tpdo_last = data
            self._tpdo_last_sent = now
            self._tpdo_next_timer = now + self._tpdo_timer_s if self._tpdo_timer_s > 0 else math.inf
            self._send_tpdo(data)

    def next_due(self) -> float:
        """The clock time at which tick() next has work: its heartbeat, or the 0x1016 consumer's timeout."""
        due = self._next_hb if self._hb_period > 0 else math.inf
        if self._last_ctrl_hb is not None and not self.controller_heartbeat_lost:
            due = min(due, self._last_ctrl_hb + self._watch_timeout)
        if self._tpdo_event and self.nmt_state == cc.NMT_STATE_OPERATIONAL:
            due = min(due, self._tpdo_next_timer)
        if not self._sw_sync and self.state == _QUICK_STOP_ACTIVE:
            due = min(due, self._qs_since + QUICK_STOP_MIN_DWELL_S)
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
        # The plant's legs (a platform has six); a test may emulate fewer drives than legs.
        self._n_legs = max(len(plant.leg_lengths()), max(self.by_leg, default=-1) + 1)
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
        # answer_first: while this says so the plant waits (hil_sim.wire holds TPDOs for their bit time:
        # they are sent before the plant steps, not after it)
        self.defer_advance: Callable[[], bool] | None = None
        # answer_first: each SYNC's handling (the F/T record of the cycle's first, its drives' TPDOs queued), ns
        self.answer_log: list[int] | None = None
        # Sees every frame on the buses in bus order (the controller's and, with receive_own_messages
        # on the buses, the drives' own echoed back): the simulator's CAN log, with no extra receiver.
        self.tap: Callable[[int, can.Message], None] | None = None
        self.unknown_frames = 0
        self._frames = False  # use_frames: the cyclic frames raw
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
            for d in self.drives if legs is None else [self.by_leg[leg] for leg in legs]:
                d.set_power(on)
            self._apply_outputs()

    def inject_fault(self, leg: int, code: int = cc.EMCY_OVERCURRENT) -> None:
        with self._lock:
            self.by_leg[leg].inject_fault(code)
            self._apply_outputs()

    # --- frame handling -----------------------------------------------------------------------
    def poll(self) -> int:
        """Handle every pending frame on every bus (non-blocking); returns how many."""
        with self._lock:
            handled = self._read(range(len(self.buses)))
            now = self.clock()
            for d in self.drives:
                d.tick(now)
            advanced = self.steps < self._due and (self.defer_advance is None or not self.defer_advance())
            while advanced and self.steps < self._due:  # answer_first: the plant runs on to the next SYNC
                self._apply_outputs()
                self.plant.advance(self.period_s)
                self.steps += 1
                self._sample()
            if advanced and self.on_advanced is not None:
                self.on_advanced()
            self._apply_outputs()
        return handled

    def poll_frames(self, buses: Sequence[int]) -> int:
        """Only the frames waiting on these buses: no timers, no plant step (a caller waiting for a TPDO's
        release answers a SYNC meanwhile; poll() does the rest, and applies the drives' outputs to the
        plant before it steps it)."""
        with self._lock:
            return self._read(buses)

    def advance_due(self) -> bool:
        """answer_first: the plant may run on to the next SYNC now (poll() would step it)."""
        return self.steps < self._due and (self.defer_advance is None or not self.defer_advance())

    def _read(self, buses: Sequence[int]) -> int:
        handled = 0
        for b in buses:
            bus = self.buses[b]
            if self._frames and self.tap is None:  # the CAN log taps Messages: it keeps that path
                handled += self._poll_frames(b, bus)
                continue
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
        return handled

    def use_frames(self) -> None:
        """Move the cyclic frames onto the buses' raw path (hil_sim.wire.FrameBus / TimedBus): see the module doc."""
        for bus in self.buses:
            if not callable(getattr(bus, "recv_frame", None)) or not callable(getattr(bus, "send_frame", None)):
                raise TypeError(f"use_frames needs buses with recv_frame/send_frame (hil_sim.wire), not {bus!r}")
        for d in self.drives:
            d.send_frame = self.buses[self._bus_index(d)].send_frame
        self._frames = True

    def _bus_index(self, drive: EmulatedDrive) -> int:
        return next(b for b, ds in enumerate(self._by_bus) if drive in ds)

    def _poll_frames(self, b: int, bus) -> int:  # noqa: ANN001 - a hil_sim.wire.FrameBus
        """Every waiting frame on bus b, read raw: SYNC and RPDOs from the frame, the rest as Messages."""
        handled = 0
        buf, recv, view = bus.frame, bus.recv_frame, memoryview(bus.frame)
        sdo, by_bus = self._sdo[b], self._by_bus[b]
        while recv():
            handled += 1
            cid, n = rf.HEAD.unpack_from(buf, 0)
            if cid == cc.COB_SYNC:  # flagged ids (EFF, RTR, error) never equal a table's id
                self._on_sync(b)
                continue
            if cid != cc.COB_NMT and cid not in sdo and not cc.COB_HEARTBEAT < cid <= cc.COB_HEARTBEAT + 127:
                for d in by_bus:  # _rpdo_target, inlined
                    if d._rpdo_cob == cid and d.nmt_state == cc.NMT_STATE_OPERATIONAL:
                        d.on_rpdo(view[8 : 8 + min(n, 8)])
                        break
                else:
                    self.unknown_frames += 1
                continue
            self._dispatch(b, rf.to_message(buf, bus.stamp if bus.stamp is not None else time.time()))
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
            if d.nmt_state == cc.NMT_STATE_STOPPED:
                return  # CiA 301: a stopped node answers NMT (and produces heartbeats) only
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
            log = self.answer_log
            t0 = time.perf_counter_ns() if log is not None else 0
            cycle = max(self._sync_counts)
            if self._answered < cycle:
                self._answered = cycle
                if self.on_step is not None:  # this SYNC's F/T sample, before the TPDOs
                    self.on_step()
            velocities = self.plant.leg_velocities()
            for d in self._by_bus[b]:
                d.on_sync(velocities[d.leg])
            self._due = min(self._sync_counts)  # once every bus's drives have answered and latched
            if log is not None:
                log.append(time.perf_counter_ns() - t0)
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
        volts = [0.0] * self._n_legs
        plant = self.plant
        set_enabled = plant.set_amplifier_enabled  # looked up per call: a drill's observer wraps it
        for d in self.drives:
            leg = d.leg
            volts[leg] = d.voltage
            set_enabled(leg, d.amplifier_enabled)
        plant.set_voltages(volts)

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
