"""What the wire and the plant show during a drill, watched from outside the controller.

An independent listener on every CAN channel times the first cycle whose six RPDOs all carry the
quick-stop controlword and the controller's heartbeats; a hook on the plant's amplifier input times
the instant the last amplifier turns off (relay and drive state machine alike); the legs' speeds say
when the platform has stopped.

The listener: in wall clock, where the embedded simulator's buses are on the raw frame path
(hil_sim.frame_log.RecordingFrameBus), it is the drives' side of the wire, each controller frame seen
as a drive reads it (stamped then, on the simulator's clock: right after the controller's write, as the
simulator steps inline); a bus of its own on each channel would cost the 1 kHz cycle ~15 frame reads
and every sender a copy per frame. In lockstep (the Message path) it is a bus of its own per channel.
"""

from __future__ import annotations

import math
import socket
import struct
import time

from drivers.canopen402 import codecs as cc
from drivers.canopen402.bus import open_bus
from drivers.canopen402.rawframes import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG, FRAME, raw_endpoint
from drivers.canopen402.statemachine import CW_QUICK_STOP
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.sim.faults import Fault, Fired

STILL_M_PER_S = 1e-3  # "platform speed < 1 mm/s": every leg slower than this
_STAMP = struct.Struct("=d")  # inproc's datagram: the frame, then the sender's time.time() (drivers.canbus_inproc)
_FLAGS = CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG


class Observer:
    """Watches one session from outside the controller: the CAN wire, the amplifiers, the leg speeds."""

    def __init__(self, session: SimSession, lockstep: bool) -> None:
        self.session = session
        self.sim = session.simulator
        self.loop = session.loop
        self.lockstep = lockstep
        cfg = self.sim.can_config
        self.buses: list = []  # listen(): opened once the session is armed
        self._raw: list[socket.socket] = []  # their frame path's sockets (inproc); the others are read as Messages
        self._watched = False  # or the simulator's own buses (the raw frame path), watched as the drives read
        self._rxbuf = bytearray(FRAME.size + _STAMP.size)
        self.rpdo_cobs = {cc.COB_RPDO1 + d.node_id for d in cfg.drives}
        self.ctrl_hb_cob = cc.COB_HEARTBEAT + cfg.controller_node_id
        self._offset_ns = time.time_ns() - time.monotonic_ns()  # frame stamps are time.time() at send
        self.input: Fired | None = None
        self.input_cycle = -1
        self.qs_ns: int | None = None
        self.qs_cycle = -1
        self.off_ns: int | None = None
        self.off_cycle = -1  # the loop cycle in which the last amplifier turned off
        self.still_ns: int | None = None
        self.last_ctrl_hb_ns: int | None = None
        self.max_speed_after_qs = 0.0
        self.max_force_after = -math.inf
        self._below = [False] * 6
        self.z_at_input = math.nan
        self._cw: dict[int, int] = {}
        plant = self.sim.plant
        self._enabled = [self.sim.drives.by_leg[i].amplifier_enabled for i in range(6)]
        self._real_set_enabled = plant.set_amplifier_enabled
        plant.set_amplifier_enabled = self._set_enabled  # the drives' amplifier outputs, seen as they happen

    def listen(self) -> None:
        """Open the listener on every channel. After the session's start-up, not before: what the start-up
        put on the wire (SDO, ~hundreds of cycles of arming) is not the drill's, and reading that backlog
        as Messages in the first drill cycle took ~50 ms at 1 kHz (a REALTIME_STALL at cycle ~211)."""
        if self.buses or self._watched:
            return
        if self.sim.watch_frames(self._watch):
            self._watched = True
            return
        self.buses = [open_bus(b) for b in self.sim.can_config.buses]
        for bus in self.buses:
            rx = raw_endpoint(bus).rx if callable(getattr(bus, "raw_endpoint", None)) else None
            if isinstance(rx, socket.socket):
                self._raw.append(rx)

    def _watch(self, bus: int, buf: bytearray) -> None:
        """A controller frame as a drive reads it (RecordingFrameBus.watch)."""
        cid, dlc, data = FRAME.unpack_from(buf, 0)
        if cid in self.rpdo_cobs or cid == self.ctrl_hb_cob:  # flagged ids never equal these
            self._frame(cid, data[: min(dlc, 8)], self.sim.clock.ns())

    def _set_enabled(self, leg: int, enabled: bool) -> None:
        self._real_set_enabled(leg, enabled)
        was_on = any(self._enabled)
        self._enabled[leg] = bool(enabled)
        if was_on and not any(self._enabled) and self.input is not None and self.off_ns is None:
            self.off_ns = self.sim.clock.ns()
            self.off_cycle = self.loop.cycle

    def on_fire(self, fired: Fired) -> None:
        if self.input is None:
            self.input = fired
            self.z_at_input = self.sim.plant.pose()[2]
            self.input_cycle = self.loop.cycle
            if not any(self._enabled):
                self.off_ns = fired.clock_ns

    def mark_input(self, clock_ns: int, cycle: int) -> None:
        """An input that is not a simulator fault (software e-stop, overrun burst, kill)."""
        self.on_fire(Fired(Fault(0.0, "manual"), clock_ns, time.monotonic_ns(), self.sim.steps))
        self.input_cycle = cycle

    def tick(self) -> None:
        """After each cycle: read the wire, check the speeds."""
        now = self.sim.clock.ns()
        if self._raw:
            self._read_raw(now)
        else:
            for bus in self.buses:
                while (msg := bus.recv(0.0)) is not None:
                    if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame):
                        self._frame(msg.arbitration_id, msg.data, self._stamp(msg.timestamp, now))
        self.check_speed(now, self.qs_ns is not None)

    def _read_raw(self, now: int) -> None:
        buf, unpack, stamp_of = self._rxbuf, FRAME.unpack_from, _STAMP.unpack_from
        for rx in self._raw:
            while True:
                try:
                    n = rx.recv_into(buf)
                except BlockingIOError:
                    break
                if n < FRAME.size:
                    continue
                cid, dlc, data = unpack(buf, 0)
                if cid & _FLAGS:
                    continue
                # one receiver only gets the bare frame (inproc's fast send): stamped as read
                ts = stamp_of(buf, FRAME.size)[0] if n >= FRAME.size + _STAMP.size else time.time()
                self._frame(cid, data[: min(dlc, 8)], self._stamp(ts, now))

    def _stamp(self, timestamp: float, now: int) -> int:
        """A frame's send (`timestamp`, time.time()'s clock) on the simulator's clock (lockstep: this cycle's)."""
        return now if self.lockstep else int(timestamp * 1e9) - self._offset_ns

    def _frame(self, cid: int, data: bytes | bytearray, stamp: int) -> None:
        """One standard data frame seen on the wire at `stamp` (the simulator's clock, ns)."""
        if cid in self.rpdo_cobs:
            if len(data) < 2:
                return
            self._cw[cid] = data[0] | data[1] << 8
            if (self.input is not None and self.qs_ns is None and len(self._cw) == len(self.rpdo_cobs)
                    and all(cw == CW_QUICK_STOP for cw in self._cw.values())):
                self.qs_ns = max(stamp, self.input.clock_ns)
                self.qs_cycle = self.loop.cycle
        elif cid == self.ctrl_hb_cob:
            self.last_ctrl_hb_ns = stamp

    def check_speed(self, now: int, stopping: bool) -> None:
        """Stopped = every leg has been below 1 mm/s at least once since the stop began (the last
        leg's braking done); what the disabled, back-drivable legs do after that is reported apart."""
        if not stopping:
            return
        vel = self.sim.plant.leg_velocities()
        below = self._below
        speed = 0.0
        for i in range(6):
            v = abs(vel[i])
            speed = max(speed, v)
            if v < STILL_M_PER_S:
                below[i] = True
        self.max_speed_after_qs = max(self.max_speed_after_qs, speed)
        self.max_force_after = max(self.max_force_after, self.loop.force)
        if self.still_ns is None and all(below):
            self.still_ns = now

    def close(self) -> None:
        self.sim.plant.set_amplifier_enabled = self._real_set_enabled
        if self._watched:
            self.sim.watch_frames(None)
            self._watched = False
        for bus in self.buses:
            bus.shutdown()


def ms_between(a: int | None, b: int | None) -> float | None:
    """(b - a) in ms; None when either instant was not seen."""
    return None if a is None or b is None else (b - a) / 1e6
