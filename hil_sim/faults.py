"""Fault injection into the HIL simulator: a schedule parsed from YAML, applied through `Simulator.at`.

An experiment (or a drill) lists its faults; times count from when the schedule is applied
(`FaultInjector.schedule(faults, t0_s)`, t0 defaults to the plant's current time)::

    faults:
      - {t_s: 0.5, kind: can_drop, leg: 3, frames: 100}        # leg 3's TPDOs lost (paper numbering 1..6)
      - {t_s: 0.8, kind: can_delay, leg: 2, delay_ms: 5, frames: 20, what: all}
      - {t_s: 1.0, kind: drive_fault, leg: 5, code: 0x2310}     # Fault state + EMCY
      - {t_s: 1.0, kind: drive_emcy, leg: 1, code: 0x4310}      # an EMCY frame only
      - {t_s: 1.2, kind: ft_stall, duration_s: 0.1}
      - {t_s: 1.4, kind: ft_status, status: 0x00010000}
      - {t_s: 1.5, kind: ft_corrupt, packet: garbage, count: 3}
      - {t_s: 2.0, kind: estop_press}
      - {t_s: 2.0, kind: estop_heartbeat_loss, duration_s: 0.2}
      - {t_s: 2.1, kind: haptic_garbage, bytes: 64}
      - {t_s: 2.5, kind: object_appears, z_mm: 3.0, stiffness_N_per_m: 4700}
      - {t_s: 3.0, kind: force_spike, fz_N: -20.0, duration_s: 0.05}   # also fx_N fy_N, tx_Nm ty_Nm tz_Nm
      - {t_s: 3.5, kind: encoder_jump, leg: 2, mm: 2.0}          # the leg's reported position jumps, stays off

The schedule's schema (parsing and validation: Fault, parse_faults, load_faults, the kinds and
their keys in KINDS) is hil_sim.fault_schema, light enough for loading a run's configuration; this
module applies the faults to a simulator. Leg numbers are the paper's 1..6 (devices.yaml); internally
0..5. Forces are base frame at the tool point, +z up (an object pressing down on the tool is a
negative fz). Times are simulated plant time, so schedules are deterministic in lockstep.

CAN loss/delay for one drive is a `DriveFrameGate` put in place of that emulated drive's bus
object (EmulatedDrive.bus, which only its own cyclic/heartbeat/EMCY frames go through; SDO
answers use the network and are never touched), and of its raw TPDO send on the frame path
(EmulatedDrive.send_frame, DriveEmulator.use_frames). Delays are quantised to the control period: a
held frame reaches the bus at the end of the last cycle before its due time (the injector hooks
the simulator's after-RPDO step), so the controller drains it as late at the next SYNC, as it
would a frame delayed on the wire past its collect deadline.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from drivers.canopen402 import codecs as cc
from drivers.canopen402.rawframes import HEAD, to_message
from hil_sim.contact import ContactObject, ContactSet
from hil_sim.fault_schema import FRAME_CLASSES, KINDS, Fault, load_faults, parse_faults

# the schema's names, for the callers that import them from here
__all__ = ["FRAME_CLASSES", "KINDS", "DriveFrameGate", "Fault", "FaultInjector", "Fired", "add_object", "drive_cobs",
           "load_faults", "parse_faults", "schedule_experiment_faults"]


# --- the CAN hook -------------------------------------------------------------------------------
@dataclass
class _Rule:
    cobs: frozenset[int]
    delay_s: float  # 0: drop
    remaining: int | None  # frames still to affect; None: until cleared


class DriveFrameGate:
    """Stands in for one emulated drive's bus: drops or delays the frames it sends with chosen COB-IDs.

    Everything else (recv, shutdown, ...) is the wrapped bus's. Held frames are copies (the drive
    re-packs its TPDO message in place) and leave in order once their release time has passed.
    """

    def __init__(self, bus: can.BusABC, clock_s: Callable[[], float]) -> None:
        self.bus = bus
        self.clock_s = clock_s
        self.rules: list[_Rule] = []
        self.held: list[tuple[float, can.Message]] = []
        self.dropped = 0
        self.delayed = 0
        self.frame_out: Callable[[bytearray], None] | None = None  # the drive's raw send it stands in front of

    def add(self, cobs: frozenset[int], *, delay_s: float = 0.0, frames: int | None = None) -> None:
        self.rules.append(_Rule(cobs, delay_s, frames))

    def clear(self) -> None:
        """No more loss or delay; frames already held still go out at their time."""
        self.rules.clear()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.release()
        if not self._taken(msg.arbitration_id, lambda: msg):
            self.bus.send(msg, timeout)

    def send_frame(self, frame: bytearray) -> None:
        """The drive's raw TPDO send (the frame path), gated as `send` is; what passes goes to `frame_out`."""
        self.release()
        if not self._taken(HEAD.unpack_from(frame, 0)[0], lambda: to_message(frame)):
            assert self.frame_out is not None
            self.frame_out(frame)

    def _taken(self, cid: int, message: Callable[[], can.Message]) -> bool:
        """Whether a rule drops or holds this frame (held: a copy, released through `bus.send`)."""
        for rule in self.rules:
            if cid in rule.cobs and (rule.remaining is None or rule.remaining > 0):
                if rule.remaining is not None:
                    rule.remaining -= 1
                if rule.delay_s > 0:
                    msg = message()
                    copy = can.Message(arbitration_id=cid, data=bytes(msg.data), is_extended_id=msg.is_extended_id)
                    self.held.append((self.clock_s() + rule.delay_s, copy))
                    self.delayed += 1
                else:
                    self.dropped += 1
                self.rules = [r for r in self.rules if r.remaining is None or r.remaining > 0]
                return True
        return False

    def release(self, until_s: float | None = None) -> None:
        """Send the held frames due by `until_s` (default: now)."""
        if not self.held:
            return
        now = self.clock_s() if until_s is None else until_s
        while self.held and self.held[0][0] <= now:
            _, msg = self.held.pop(0)
            self.bus.send(msg, 0.0)

    def __getattr__(self, name: str) -> Any:  # noqa: ANN401 - everything else is the real bus's
        return getattr(self.bus, name)


def drive_cobs(node_id: int, what: str) -> frozenset[int]:
    """COB-IDs of one drive's outgoing frame class (the driver maps TPDO1 at 0x180 + node)."""
    table = {
        "tpdo": {cc.COB_TPDO1 + node_id},
        "heartbeat": {cc.COB_HEARTBEAT + node_id},
        "emcy": {cc.COB_EMCY + node_id},
    }
    if what == "all":
        return frozenset(set().union(*table.values()))
    return frozenset(table[what])


# --- applying faults to a Simulator ------------------------------------------------------------
@dataclass(frozen=True)
class Fired:
    """A fault that took effect: simulator clock (ns), monotonic ns and the simulator's step count then."""

    fault: Fault
    clock_ns: int
    monotonic_ns: int
    step: int


class FaultInjector:
    """Applies Faults to one hil_sim.simulator.Simulator, now or on its plant clock; can undo them."""

    def __init__(self, sim: Any) -> None:  # noqa: ANN401 - hil_sim.simulator.Simulator
        self.sim = sim
        self.fired: list[Fired] = []
        self.gates: dict[int, DriveFrameGate] = {}
        self.encoder_offsets: dict[int, float] = {}  # leg -> m added to its reported position
        self.on_fire: Callable[[Fired], None] | None = None

    def schedule(self, faults: list[Fault], t0_s: float | None = None) -> None:
        """Each fault at plant time t0 + t_s (t0: the plant's time now)."""
        t0 = self.sim.plant.time if t0_s is None else t0_s
        for f in faults:
            self.sim.at(t0 + f.t_s, lambda f=f: self.apply(f), f.name)

    def apply(self, f: Fault) -> None:
        """Inject one fault now (from a Simulator.at action, i.e. right after a SYNC in lockstep)."""
        sim, p = self.sim, f.params
        k = f.kind
        if k in ("can_drop", "can_delay"):
            drive = sim.drives.by_leg[p["leg"]]
            self.gate(p["leg"]).add(drive_cobs(drive.node_id, p["what"]), delay_s=p.get("delay_s", 0.0),
                                    frames=p.get("frames"))
        elif k == "drive_fault":
            sim.drives.inject_fault(p["leg"], p["code"])
        elif k == "drive_emcy":
            drive = sim.drives.by_leg[p["leg"]]
            data = cc.encode_emcy(p["code"], cc.error_register_for(p["code"]))
            drive.bus.send(can.Message(arbitration_id=cc.COB_EMCY + drive.node_id, data=data, is_extended_id=False),
                           0.0)
        elif k == "drive_heartbeat_loss":
            drive = sim.drives.by_leg[p["leg"]]
            drive.heartbeat_silenced = True
            self._later(p, lambda: setattr(drive, "heartbeat_silenced", False), f)
        elif k == "ft_stall":
            sim.ft.stall(True)
            self._later(p, lambda: sim.ft.stall(False), f)
        elif k == "ft_stop":
            sim.ft.stop_streaming()
        elif k == "ft_status":
            sim.ft.set_status(p["status"])
            self._later(p, lambda: sim.ft.set_status(0), f)
        elif k == "ft_corrupt":
            for _ in range(p["count"]):
                sim.ft.inject(p["packet"])
        elif k == "ft_drop":
            sim.ft.drop_records(p["records"])
        elif k == "estop_press":
            sim.estop.press()
        elif k == "estop_release":
            sim.estop.release()
        elif k == "estop_heartbeat_loss":
            sim.estop.stop_heartbeat()
            self._later(p, sim.estop.resume_heartbeat, f)
        elif k == "estop_garbage":
            sim.estop.inject_garbage(p["bytes"])
        elif k == "estop_corrupt":
            sim.estop.corrupt_next(p["frames"], p.get("forged_flags"))
        elif k == "estop_unplug":
            sim.estop.unplug()
        elif k == "haptic_garbage":
            sim.haptic.inject_garbage(p["bytes"])
        elif k == "haptic_corrupt":
            sim.haptic.corrupt_next(p["frames"])
        elif k == "haptic_stop":
            sim.haptic.stop_stream()
            self._later(p, sim.haptic.resume_stream, f)
        elif k == "object_appears":
            add_object(sim.plant, p["object"])
        elif k == "encoder_jump":
            self.encoder_jump(p["leg"], p["offset_m"])
        elif k == "force_spike":
            sim.plant.set_external_wrench(p["wrench"])
            self._later(p, lambda: sim.plant.set_external_wrench((0.0,) * 6), f)
        else:  # parse_faults only builds known kinds
            raise ValueError(f"unknown fault kind {k!r}")
        fired = Fired(f, sim.clock.ns(), time.monotonic_ns(), sim.steps)
        self.fired.append(fired)
        if self.on_fire is not None:
            self.on_fire(fired)

    def _later(self, p: dict[str, Any], undo: Callable[[], None], f: Fault) -> None:
        if "duration_s" in p:
            self.sim.at(self.sim.plant.time + p["duration_s"], undo, f"end of {f.name}")

    def encoder_jump(self, leg: int, offset_m: float) -> None:
        """Leg `leg`'s reported position (0x6064) jumps by offset_m and stays off (a slipped count, a glitch).

        The emulated drive's own `sample` is wrapped on the instance: the plant and the velocity it
        reports are untouched, only the position it sends. clear() takes the offset out again.
        """
        drive = self.sim.drives.by_leg[leg]
        total = self.encoder_offsets.get(leg, 0.0) + offset_m
        self.encoder_offsets[leg] = total
        real = type(drive).sample.__get__(drive)

        def sample(length: float, velocity: float, metres_per_count: float, length_min: float) -> None:
            real(length + total, velocity, metres_per_count, length_min)

        drive.sample = sample

    def gate(self, leg: int) -> DriveFrameGate:
        """The frame gate of leg `leg` (0..5), installed in place of its drive's bus on first use."""
        gate = self.gates.get(leg)
        if gate is None:
            if not self.gates:
                self._hook_release()
            drive = self.sim.drives.by_leg[leg]
            gate = DriveFrameGate(drive.bus, self.sim.clock.seconds)
            drive.bus = gate
            if drive.send_frame is not None:  # the frame path: its TPDOs do not go through drive.bus
                gate.frame_out = drive.send_frame
                drive.send_frame = gate.send_frame
            self.gates[leg] = gate
        return gate

    def _hook_release(self) -> None:
        """Held frames due before the next SYNC go out at the end of this cycle (after the RPDOs):
        the controller then drains them as late at that SYNC, as it would a frame delayed on the wire."""
        sim = self.sim
        real = sim.after_write

        def after_write() -> None:
            real()
            horizon = sim.clock.seconds() + sim.period_s
            for g in self.gates.values():
                g.release(horizon)

        sim.after_write = after_write

    def clear(self) -> None:
        """Undo what can be undone: CAN gates open, streams resume, no external wrench (objects stay)."""
        sim = self.sim
        for gate in self.gates.values():
            gate.clear()
        for d in sim.drives.drives:
            d.heartbeat_silenced = False
        sim.ft.stall(False)
        sim.ft.set_status(0)
        sim.estop.resume_heartbeat()
        sim.haptic.resume_stream()
        sim.plant.set_external_wrench((0.0,) * 6)
        for leg in self.encoder_offsets:
            vars(sim.drives.by_leg[leg]).pop("sample", None)  # the class's sample again
        self.encoder_offsets.clear()

    def restore(self) -> None:
        """Take the gates out again (each drive gets its own bus back)."""
        for leg, gate in self.gates.items():
            drive = self.sim.drives.by_leg[leg]
            drive.bus = gate.bus
            if gate.frame_out is not None:
                drive.send_frame = gate.frame_out
        if self.gates:
            del self.sim.after_write  # the instance's hook; the class method again
        self.gates.clear()


def schedule_experiment_faults(sim: Any, experiment_file: str | Path) -> FaultInjector:  # noqa: ANN401
    """The experiment's `faults:` on `sim` (a Simulator), times from now; the injector records what fired."""
    injector = FaultInjector(sim)
    injector.schedule(load_faults(experiment_file))
    return injector


def add_object(plant: Any, obj: ContactObject) -> None:  # noqa: ANN401 - hil_sim.plant.StewartPlant
    """An object appears above the tool: the plant's contact set is rebuilt with it (read every block)."""
    old = plant.contacts
    home_z = float(plant.platform.home[2]) + plant.tool[2]
    plant.contacts = ContactSet((*old.objects, obj), plant.tool, home_z)
