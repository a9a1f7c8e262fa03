"""hil_sim.fault_schema and hil_sim.faults: the YAML schedule, the CAN frame gate, plant events, the injector."""

from pathlib import Path

import can
import pytest

from drivers.canbus_inproc import InprocBus
from drivers.canopen402 import codecs as cc
from drivers.canopen402.config import load_can_config
from drivers.canopen402.driver import DriveEventKind as FaultKind
from hil_sim.contact import ContactObject
from hil_sim.fault_schema import KINDS, Fault, load_faults, parse_faults
from hil_sim.faults import DriveFrameGate, FaultInjector, add_object, schedule_experiment_faults
from hil_sim.plant import StewartPlant
from hil_sim.rigs import RIG_START_NS, LockstepRig
from rtcontrol.control.experiment import Experiment
from rtcontrol.core.clock import SteppedClock
from rtcontrol.core.errors import ConfigError
from rtcontrol.model.platform import Platform

CONFIG = Path(__file__).resolve().parents[1] / "config"


def test_schedule_is_validated_sorted_and_in_si_units() -> None:
    faults = parse_faults([
        {"t_s": 0.8, "kind": "can_delay", "leg": 2, "delay_ms": 5, "frames": 20, "what": "all"},
        {"t_s": 0.5, "kind": "can_drop", "leg": 3, "frames": 100},
        {"t_s": 1.0, "kind": "force_spike", "fz_N": -20.0, "duration_s": 0.05},
        {"t_s": 1.1, "kind": "object_appears", "z_mm": 3.0, "stiffness_N_per_m": 4700},
    ], "exp.yaml")
    assert [f.kind for f in faults] == ["can_drop", "can_delay", "force_spike", "object_appears"]
    drop, delay, spike, obj = faults
    assert drop.params == {"leg": 2, "what": "tpdo", "frames": 100}  # paper leg 3 = index 2
    assert delay.params["delay_s"] == pytest.approx(0.005) and delay.params["leg"] == 1
    assert spike.params["wrench"] == (0.0, 0.0, -20.0, 0.0, 0.0, 0.0)
    assert obj.params["object"] == ContactObject(z=0.003, stiffness=4700.0)


@pytest.mark.parametrize(("item", "key", "text"), [
    ({"t_s": 0.1, "kind": "can_dorp", "leg": 1}, "faults[0].kind", "must be one of"),
    ({"t_s": 0.1, "kind": "can_drop", "leg": 7}, "faults[0].leg", "<= 6"),
    ({"t_s": 0.1, "kind": "ft_stall", "leg": 1}, "faults[0].leg", "unknown key"),
    ({"t_s": -1, "kind": "estop_press"}, "faults[0].t_s", ">= 0"),
    ({"kind": "estop_press"}, "faults[0].t_s", "missing"),
    ({"t_s": 0.1, "kind": "force_spike", "fz_N": 5}, "faults[0].duration_s", "missing"),
    ({"t_s": 0.1, "kind": "ft_corrupt", "packet": "bad"}, "faults[0].packet", "must be one of"),
    ("estop_press", "faults[0]", "must be a mapping"),
])
def test_schedule_errors_name_file_key_and_value(item: object, key: str, text: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_faults([item], "exp.yaml")
    msg = str(err.value)
    assert "exp.yaml" in msg and key in msg and text in msg


def test_every_kind_parses_with_its_defaults() -> None:
    needs = {"leg": 1, "delay_ms": 1, "records": 2, "duration_s": 0.1, "z_mm": 1.0, "stiffness_N_per_m": 100.0,
             "mm": 2.0}
    for kind, keys in KINDS.items():
        item = {"t_s": 0.0, "kind": kind, **{k: v for k, v in needs.items() if k in keys}}
        if kind != "force_spike" and kind not in ("drive_heartbeat_loss", "ft_status", "ft_stall", "haptic_stop",
                                                  "estop_heartbeat_loss"):
            item.pop("duration_s", None)
        (f,) = parse_faults([item], "exp.yaml")
        assert f.kind == kind


def test_experiment_files_carry_their_faults(tmp_path: Path) -> None:
    exp = tmp_path / "e.yaml"
    exp.write_text("name: e\nduration_s: 1\nreference: {pose: {z_mm: 1}}\n"
                   "faults:\n  - {t_s: 0.2, kind: estop_press}\n  - {t_s: 0.1, kind: ft_drop, records: 4}\n")
    Experiment.from_yaml(exp)  # the experiment schema accepts the key
    assert [(f.t_s, f.kind) for f in load_faults(exp)] == [(0.1, "ft_drop"), (0.2, "estop_press")]
    assert load_faults(CONFIG / "experiments" / "fig9-sponge-5N.yaml") == []
    sim = _FakeSim()
    sim.plant.time = 2.0
    inj = schedule_experiment_faults(sim, exp)
    assert [(t, name) for t, _, name in sim.events] == [(2.1, "ft_drop(records=4)"), (2.2, "estop_press")]
    sim.run_due(2.2)
    assert [f.fault.kind for f in inj.fired] == ["ft_drop", "estop_press"] and ("drop_records", 4) in sim.ft.calls


def test_gate_drops_and_delays_only_the_chosen_frames() -> None:
    tx, rx = InprocBus("faults-gate"), InprocBus("faults-gate")
    clock = SteppedClock(RIG_START_NS)
    gate = DriveFrameGate(tx, clock.seconds)
    msg = can.Message(arbitration_id=0x183, data=bytearray(8), is_extended_id=False)
    other = can.Message(arbitration_id=0x703, data=b"\x05", is_extended_id=False)
    try:
        gate.add(frozenset({0x183}), frames=2)
        for k in range(3):
            msg.data[0] = k
            gate.send(msg)
            gate.send(other)
        got = [(m.arbitration_id, m.data[0]) for m in iter(lambda: rx.recv(0.0), None)]
        assert got == [(0x703, 5), (0x703, 5), (0x183, 2), (0x703, 5)] and gate.dropped == 2

        gate.add(frozenset({0x183}), delay_s=0.005)
        msg.data[0] = 7
        gate.send(msg)
        msg.data[0] = 8  # the drive re-packs its message in place: the held frame is a copy
        assert rx.recv(0.0) is None
        clock.advance(4_000_000)
        gate.release()
        assert rx.recv(0.0) is None
        clock.advance(2_000_000)
        gate.clear()
        gate.send(other)  # any later send releases what is due first
        assert [(m.arbitration_id, m.data[0]) for m in iter(lambda: rx.recv(0.0), None)] == [(0x183, 7), (0x703, 5)]
    finally:
        tx.shutdown()
        rx.shutdown()


def test_delayed_tpdos_arrive_late_and_lost_ones_fault_the_leg() -> None:
    """Through the real driver: a 1.5-period delay makes TPDOs late (no fault for 2 frames); loss faults."""
    platform = Platform.from_yaml(CONFIG / "platform.yaml")
    rig = LockstepRig(load_can_config(CONFIG / "devices.yaml"), platform)
    rig.bring_up()
    try:
        drive = rig.emulator.by_leg[4]
        gate = DriveFrameGate(drive.bus, rig.clock.seconds)
        drive.bus = gate
        for _ in range(5):
            rig.step()
        rig.drives.drain_events()
        gate.add(frozenset({cc.COB_TPDO1 + drive.node_id}), delay_s=1.5 * rig.period_s, frames=2)
        for _ in range(6):
            fb = rig.step()
            gate.release(rig.clock.seconds() + rig.period_s)  # what the injector's after-RPDO hook does
        assert rig.drives.health().tpdo_late[4] == 2
        assert fb.all_fresh and rig.drives.drain_events() == []  # 2 < tpdo_missing_limit
        gate.add(frozenset({cc.COB_TPDO1 + drive.node_id}))
        for _ in range(3):
            rig.step()
        events = rig.drives.drain_events()
        assert [(e.leg, e.kind) for e in events] == [(4, FaultKind.TPDO_MISSING)]
        # the event carries the limit it is about, so the fault reads "3 vs limit 3", not "vs limit 0"
        assert (events[0].code, events[0].limit) == (3, rig.drives.cfg.tpdo_missing_limit) == (3, 3)
    finally:
        rig.close()


def test_an_object_appears_in_the_plant() -> None:
    plant = StewartPlant.from_yaml(CONFIG / "platform.yaml")
    assert plant.contact_force() == 0.0
    add_object(plant, ContactObject(z=-0.001, stiffness=5000.0))  # 1 mm below the tool: pressed at once
    assert len(plant.contacts) == 1
    assert plant.contact_force() == pytest.approx(-5.0, rel=1e-3)


class _Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def __getattr__(self, name: str):  # noqa: ANN204
        return lambda *a: self.calls.append((name, *a))


class _FakeSim:
    """Enough of hil_sim.simulator.Simulator for the injector's dispatch (a real plant)."""

    def __init__(self) -> None:
        self.plant = StewartPlant.from_yaml(CONFIG / "platform.yaml")
        self.events: list = []
        self.ft, self.estop, self.haptic, self.drives = _Recorder(), _Recorder(), _Recorder(), _Recorder()
        self.drives.drives = []
        self.clock = SteppedClock(RIG_START_NS)
        self.steps = 0

    def at(self, t_s: float, action, name: str) -> None:  # noqa: ANN001
        self.events.append((t_s, action, name))

    def run_due(self, t: float) -> None:
        for e in [e for e in self.events if e[0] <= t]:
            self.events.remove(e)
            e[1]()


def test_injector_applies_on_the_plant_clock_and_undoes_timed_faults() -> None:
    sim = _FakeSim()
    inj = FaultInjector(sim)
    seen = []
    inj.on_fire = seen.append
    inj.schedule(parse_faults([
        {"t_s": 0.1, "kind": "force_spike", "fz_N": -20.0, "duration_s": 0.05},
        {"t_s": 0.2, "kind": "ft_stall", "duration_s": 0.1},
        {"t_s": 0.2, "kind": "estop_press"},
        {"t_s": 0.3, "kind": "drive_fault", "leg": 6, "code": 0x4310},
        {"t_s": 0.3, "kind": "haptic_garbage", "bytes": 9},
    ], "x.yaml"), t0_s=1.0)
    sim.run_due(1.05)
    assert seen == [] and sim.plant._ext == (0.0,) * 6  # noqa: SLF001
    sim.run_due(1.1)
    assert sim.plant._ext[2] == -20.0  # noqa: SLF001
    sim.run_due(1.2)
    assert sim.plant._ext == (0.0,) * 6  # noqa: SLF001 - the spike's end ran (at 1.15)
    assert ("stall", True) in sim.ft.calls and ("press",) in sim.estop.calls
    sim.run_due(1.31)
    assert ("stall", False) in sim.ft.calls
    assert ("inject_fault", 5, 0x4310) in sim.drives.calls and ("inject_garbage", 9) in sim.haptic.calls
    assert [f.fault.kind for f in seen] == ["force_spike", "ft_stall", "estop_press", "drive_fault", "haptic_garbage"]
    inj.clear()
    assert ("resume_heartbeat",) in sim.estop.calls


def test_fault_names_are_readable() -> None:
    assert Fault(0.0, "can_drop", {"leg": 2, "frames": 3}).name == "can_drop(frames=3 leg=2)"
    assert Fault(0.0, "estop_press").name == "estop_press"


def test_schedule_in_a_session_delays_tpdos_and_spikes_the_force(tmp_path: Path) -> None:
    """Against the real loop: delayed TPDOs arrive late without a fault; a force spike reaches the F/T reading."""
    from rtcontrol.control.supervisor import State
    from rtcontrol.runs.session import SimSession
    from rtcontrol.runs.setup import Setup

    setup = Setup.load(CONFIG / "experiments" / "free-space-precision.yaml", CONFIG)
    (tmp_path / "config").mkdir()
    session = SimSession(setup, tmp_path, telemetry=False)
    try:
        assert session.prepare()
        loop, sim = session.loop, session.simulator
        inj = FaultInjector(sim)
        dt = setup.law.dt
        inj.schedule(parse_faults([
            {"t_s": 0.0, "kind": "can_delay", "leg": 2, "delay_ms": 1.5 * dt * 1000, "frames": 2},
            {"t_s": 0.05, "kind": "force_spike", "fz_N": -20.0, "duration_s": 0.02},
        ], "x.yaml"))
        late0 = loop.dev.drives.health().tpdo_late[1]
        forces = []
        for _ in range(round(0.1 / dt)):
            loop.step()
            forces.append(loop.force)
        assert loop.dev.drives.health().tpdo_late[1] - late0 == 2
        assert loop.sup.state is State.HOLD  # two late frames < tpdo_missing_limit: no fault
        assert max(forces) > 15.0 and abs(forces[-1]) < 2.0  # the spike was felt, and it ended
        gate = inj.gates[1]
        inj.restore()
        assert "after_write" not in vars(sim) and sim.drives.by_leg[1].bus is gate.bus  # hooks taken out
    finally:
        session.close()


def test_encoder_jump_offsets_only_the_reported_position_and_clears() -> None:
    """Issue 17 item 4's input: leg 3's 0x6064 jumps 2 mm and stays off; the plant and the others do not."""
    from unittest.mock import MagicMock

    with pytest.raises(ConfigError, match=r"faults\[0\]\.mm"):
        parse_faults([{"t_s": 0.0, "kind": "encoder_jump", "leg": 3, "mm": 0}], "exp.yaml")
    (f,) = parse_faults([{"t_s": 0.0, "kind": "encoder_jump", "leg": 3, "mm": 2.0}], "exp.yaml")
    assert f.params == {"leg": 2, "offset_m": 0.002}
    platform = Platform.from_yaml(CONFIG / "platform.yaml")
    rig = LockstepRig(load_can_config(CONFIG / "devices.yaml"), platform)
    rig.bring_up()
    try:
        before = list(rig.step().length_m)
        injector = FaultInjector(MagicMock(drives=rig.emulator, clock=rig.clock, steps=0))  # F/T, boards: mocks
        injector.apply(f)
        rig.step()
        after = list(rig.step().length_m)
        assert after[2] - before[2] == pytest.approx(0.002, abs=2e-6)
        assert [after[i] - before[i] for i in (0, 1, 3, 4, 5)] == pytest.approx([0.0] * 5, abs=2e-6)
        assert rig.plant.leg_lengths()[2] == pytest.approx(before[2], abs=2e-6)
        injector.clear()
        rig.step()
        assert rig.step().length_m[2] == pytest.approx(before[2], abs=2e-6)
    finally:
        rig.close()
