"""The supervisor acting through the loop, in lockstep against the embedded simulator."""

import dataclasses
import math
from pathlib import Path

import pytest

from drivers.canopen402.statemachine import CW_QUICK_STOP
from rtcontrol.control.control_law import Phase
from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.core.clock import SteppedClock
from rtcontrol.core.errors import KinematicsError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.setup import Setup

FIG9 = CONFIG_DIR / "experiments" / "fig9-sponge-5N.yaml"


@pytest.fixture
def session(tmp_path: Path):
    s = Setup.load(FIG9, CONFIG_DIR)
    s.experiment = dataclasses.replace(s.experiment, duration_s=5.0)
    (tmp_path / "config").mkdir()
    sess = SimSession(s, tmp_path)
    assert sess.prepare()
    yield sess
    sess.close()


def run_until(loop, predicate, limit: int = 3000) -> int:  # noqa: ANN001
    for n in range(limit):
        loop.step()
        if predicate():
            return n + 1
    raise AssertionError("condition not reached")


def in_force_control(session: SimSession) -> None:
    loop = session.loop
    loop.command("start", session.setup.experiment)
    run_until(loop, lambda: loop.law.phase is Phase.FORCE)
    loop.run_lockstep(200)
    assert loop.sup.state is State.RUNNING and abs(loop.force - 5.0) < 0.5


def last_controlwords(session: SimSession) -> list[int]:
    """The controlword of the RPDO each emulated drive received since the last SYNC."""
    return [d._pending[0] for d in session.simulator.drives.drives]  # noqa: SLF001


def test_estop_in_contact_quick_stops_in_the_same_cycle_and_latches(session: SimSession) -> None:
    loop, sim = session.loop, session.simulator
    in_force_control(session)
    sim.estop.press()
    cycle_before = loop.cycle
    loop.step()  # the board reports the press at once; the driver reads it in this cycle
    assert loop.sup.state is State.ESTOP
    assert loop.sup.active.kind is FaultKind.ESTOP_BUTTON and loop.sup.active.cycle == cycle_before + 1
    assert all(cw == CW_QUICK_STOP for cw in last_controlwords(session))  # in this very cycle's RPDOs
    loop.run_lockstep(300)
    assert all(not d.amplifier_enabled for d in sim.drives.drives)  # stopped, then disabled
    sim.estop.release()
    loop.run_lockstep(50)
    assert loop.sup.state is State.ESTOP  # releasing the button does not clear the latch


def test_reset_is_refused_while_pressed_and_never_moves(session: SimSession) -> None:
    loop, sim = session.loop, session.simulator
    in_force_control(session)
    sim.estop.press()
    loop.run_lockstep(300)
    loop.command("reset")
    loop.run_lockstep(20)
    assert loop.sup.state is State.ESTOP  # button still pressed: refused
    sim.estop.release()
    loop.run_lockstep(20)
    loop.command("reset")
    loop.run_lockstep(50)
    assert loop.sup.state is State.DISABLED  # cleared, but nothing moves
    voltages = []
    for _ in range(200):
        loop.step()
        voltages.append(max(abs(v) for v in sim.plant.voltages()))
    assert max(voltages) == 0.0
    assert all(not d.amplifier_enabled for d in sim.drives.drives)
    assert loop.sup.state is State.DISABLED  # an operator must arm again


def test_software_estop_takes_the_same_path(session: SimSession) -> None:
    loop = session.loop
    in_force_control(session)
    loop.command("estop")
    loop.step()
    assert loop.sup.state is State.ESTOP and loop.sup.active.kind is FaultKind.ESTOP_SOFTWARE
    assert all(cw == CW_QUICK_STOP for cw in last_controlwords(session))


def test_fk_failure_holds_the_last_pose_and_faults(session: SimSession, monkeypatch: pytest.MonkeyPatch) -> None:
    loop = session.loop
    in_force_control(session)
    before = list(loop.law.measured_pose)

    def fail(lengths):  # noqa: ANN001, ANN202
        raise KinematicsError("injected", 30, 1e-3)

    monkeypatch.setattr(loop.law.fk, "update", fail)
    loop.step()
    assert loop.sup.state is State.FAULT and loop.sup.active.kind is FaultKind.FK_NOT_CONVERGED
    assert loop.law.measured_pose == before
    assert all(cw == CW_QUICK_STOP for cw in last_controlwords(session))


def test_contact_force_limit_is_named_with_value_and_limit(session: SimSession) -> None:
    # a force reference above the limit no longer trips: the law's force guard stops pressing under
    # it (tests/test_force_limit.py); a limit that drops under the force held in contact does
    loop = session.loop
    in_force_control(session)
    loop.sup.max_force = 4.0
    run_until(loop, lambda: loop.sup.state is State.FAULT, 5)
    event = loop.sup.active
    assert event.kind is FaultKind.CONTACT_FORCE and event.limit == 4.0 and event.value > 4.0


def test_force_reference_above_the_limit_is_held_under_it(session: SimSession) -> None:
    loop = session.loop
    exp = dataclasses.replace(session.setup.experiment, force_N=10.0, max_force_N=7.0)
    loop.command("start", exp)
    peak = 0.0
    for _ in range(1400):
        loop.step()
        peak = max(peak, loop.force)
    assert peak < 7.0 and loop.sup.state in (State.RUNNING, State.STOPPING, State.HOLD, State.FAULT)


def test_ft_stall_is_a_timeout_fault(session: SimSession) -> None:
    loop, sim = session.loop, session.simulator
    sim.ft.stall()
    n = run_until(loop, lambda: loop.sup.state is State.FAULT, 50)
    assert loop.sup.active.kind is FaultKind.FT_TIMEOUT
    assert n == session.setup.limits.feedback_timeout_periods


def test_drive_fault_is_named_with_its_leg(session: SimSession) -> None:
    loop, sim = session.loop, session.simulator
    sim.drives.inject_fault(3)
    run_until(loop, lambda: loop.sup.state is State.FAULT, 50)
    assert loop.sup.active.kind is FaultKind.DRIVE_FAULT and loop.sup.active.index == 3


def test_repeated_overruns_are_a_fault(session: SimSession, monkeypatch: pytest.MonkeyPatch) -> None:
    """Wall-clock policy on a fake clock: every cycle takes 2.5 periods -> 2 periods skipped each time."""
    loop = session.loop
    period = loop.period_ns
    clock = SteppedClock(start_ns=10**12)
    real_step = loop.step

    def slow_step() -> None:
        real_step()
        clock.advance(int(2.5 * period))

    monkeypatch.setattr(loop, "step", slow_step)
    loop.lockstep = False  # wall-clock path; the simulator still answers inline
    limit = session.setup.limits.overruns_in_a_row
    done = loop.run_wallclock(limit + 5, until=lambda: loop.sup.state is State.FAULT, clock=clock)
    assert loop.sup.state is State.FAULT and loop.sup.active.kind is FaultKind.DEADLINE_OVERRUNS
    assert done == limit
    assert loop.missed_total == 2 * limit  # whole periods skipped, never caught up in a burst
    assert math.isclose(loop.sup.active.value, limit)


@pytest.mark.parametrize("order", [("estop", "reset"), ("reset", "estop")])
def test_estop_wins_over_a_reset_in_the_same_cycle(session: SimSession, order: tuple[str, str]) -> None:
    """Issue 17 item 5: a reset queued in the cycle of a software e-stop must not discard it."""
    loop, sim = session.loop, session.simulator
    sim.drives.inject_fault(3)  # a latched protective stop that a reset could clear
    run_until(loop, lambda: loop.sup.state is State.FAULT, 50)
    loop.run_lockstep(300)
    for name in order:
        loop.command(name)
    loop.run_lockstep(50)
    assert loop.sup.state is State.ESTOP and loop.sup.active.kind is FaultKind.ESTOP_SOFTWARE
    loop.command("reset")  # a later, deliberate reset clears it (nothing pressed)
    loop.run_lockstep(50)
    assert loop.sup.state is State.DISABLED


# --- issue 17 items 2-4 and 6: every measurement and command finite, six F/T axes, encoders, stalls ---
def law_state(loop) -> list[float]:  # noqa: ANN001
    law = loop.law
    return [law.force_law.integral, law.impedance.z, law.impedance.z_dot, law.force_rate, law.u_fz,
            *law.command_pose, *law.measured_pose, *law.servo.integral]


def rearm_and_hold(session: SimSession) -> None:
    loop = session.loop
    loop.command("reset")
    loop.run_lockstep(50)
    assert loop.sup.state is State.DISABLED
    loop.command("arm")
    run_until(loop, lambda: loop.sup.state is State.HOLD, 3000)
    loop.run_lockstep(100)
    assert loop.sup.state is State.HOLD and all(math.isfinite(v) for v in loop.volts)


def test_nan_ft_sample_trips_in_the_same_cycle_and_the_law_stays_finite(session: SimSession) -> None:
    from rtcontrol.lab.drills.special import NonFiniteFt

    loop = session.loop
    in_force_control(session)
    real = loop.dev.ft
    loop.dev.ft = NonFiniteFt(real, 5)
    cycle = loop.cycle + 1
    loop.step()
    assert loop.sup.state is State.FAULT
    a = loop.sup.active
    assert a.kind is FaultKind.NON_FINITE_FT and a.cycle == cycle and a.index == 0
    assert all(cw == CW_QUICK_STOP for cw in last_controlwords(session))
    loop.run_lockstep(300)
    assert all(math.isfinite(v) for v in law_state(loop))
    loop.dev.ft = real
    rearm_and_hold(session)


def test_nan_leg_length_trips_and_never_reaches_fk(session: SimSession, monkeypatch: pytest.MonkeyPatch) -> None:
    loop = session.loop
    in_force_control(session)
    drives = loop.dev.drives
    real = drives.collect

    def collect(deadline=None):  # noqa: ANN001, ANN202
        fb = real(deadline)
        fb.length_m[2] = math.nan
        return fb

    monkeypatch.setattr(drives, "collect", collect)
    loop.step()
    assert loop.sup.active.kind is FaultKind.NON_FINITE_LEG and loop.sup.active.index == 2
    loop.run_lockstep(100)
    assert all(math.isfinite(v) for v in loop.law.measured_pose)
    monkeypatch.setattr(drives, "collect", real)
    rearm_and_hold(session)


def test_nan_fk_pose_trips_and_the_law_keeps_the_last_good_pose(session: SimSession,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    loop = session.loop
    in_force_control(session)
    before = list(loop.law.measured_pose)
    monkeypatch.setattr(loop.law.fk, "update", lambda lengths: [math.nan] * 6)
    loop.step()
    assert loop.sup.active.kind is FaultKind.NON_FINITE_POSE
    assert loop.law.measured_pose == before
    assert all(cw == CW_QUICK_STOP for cw in last_controlwords(session))


def test_nan_command_is_never_written(session: SimSession, monkeypatch: pytest.MonkeyPatch) -> None:
    loop, sim = session.loop, session.simulator
    in_force_control(session)
    real = loop.law.step

    def step(*args):  # noqa: ANN002, ANN202
        out = list(real(*args))
        out[4] = math.inf
        return out

    monkeypatch.setattr(loop.law, "step", step)
    loop.step()
    assert loop.sup.active.kind is FaultKind.NON_FINITE_COMMAND and loop.sup.active.index == 4
    assert list(loop.volts) == [0.0] * 6
    assert all(cw == CW_QUICK_STOP for cw in last_controlwords(session))  # the quick stop in this cycle
    assert all(pending[1] == 0 for pending in (d._pending for d in sim.drives.drives))  # noqa: SLF001
    monkeypatch.setattr(loop.law, "step", real)
    loop.run_lockstep(300)
    rearm_and_hold(session)


def wrench_fault(session: SimSession, fault: dict, phase: str = "force") -> object:
    from hil_sim.faults import FaultInjector, parse_faults

    loop = session.loop
    if phase == "force":
        in_force_control(session)
    else:
        loop.run_lockstep(50)
    FaultInjector(session.simulator).schedule(parse_faults([{"t_s": 0.0, **fault}]))
    run_until(loop, lambda: loop.sup.state is State.FAULT, 30)
    return loop.sup.active


@pytest.mark.parametrize(("fault", "kind", "index"), [
    ({"kind": "force_spike", "fz_N": 500.0, "duration_s": 0.05}, FaultKind.FT_OVER_RANGE, 2),  # a +500 N pull
    ({"kind": "force_spike", "fz_N": 100.0, "duration_s": 0.05}, FaultKind.PULL_FORCE, 2),
    ({"kind": "force_spike", "fx_N": 1000.0, "duration_s": 0.05}, FaultKind.FT_OVER_RANGE, 0),
    ({"kind": "force_spike", "fy_N": -100.0, "duration_s": 0.05}, FaultKind.LATERAL_FORCE, 1),
    ({"kind": "force_spike", "tz_Nm": 20.0, "duration_s": 0.05}, FaultKind.FT_OVER_RANGE, 5),
    ({"kind": "force_spike", "tz_Nm": -7.0, "duration_s": 0.05}, FaultKind.TORQUE_LIMIT, 5),
])
def test_every_ft_axis_is_supervised(session: SimSession, fault: dict, kind: FaultKind, index: int) -> None:
    event = wrench_fault(session, fault)
    assert event.kind is kind and event.index == index


def test_a_2mm_encoder_jump_while_holding_trips_with_its_leg(session: SimSession) -> None:
    from hil_sim.faults import FaultInjector, parse_faults

    loop, sim = session.loop, session.simulator
    loop.run_lockstep(50)
    assert loop.sup.state is State.HOLD
    z0 = sim.plant.pose()[2]
    FaultInjector(sim).schedule(parse_faults([{"t_s": 0.0, "kind": "encoder_jump", "leg": 4, "mm": 2.0}]))
    cycle = loop.cycle + 1
    run_until(loop, lambda: loop.sup.state is State.FAULT, 5)
    a = loop.sup.active
    assert a.kind is FaultKind.ENCODER_JUMP and a.index == 3 and a.cycle == cycle
    loop.run_lockstep(100)
    assert abs(sim.plant.pose()[2] - z0) < 20e-6  # the servo never chased it


def test_an_encoder_jump_in_a_move_trips_too(session: SimSession) -> None:
    event = wrench_fault(session, {"kind": "encoder_jump", "leg": 1, "mm": -1.0})
    assert event.kind is FaultKind.ENCODER_JUMP and event.index == 0


def test_a_stall_longer_than_the_feedback_timeout_is_a_fault(session: SimSession,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """A 3 s stall of one cycle: before, one overrun and RUNNING went on."""
    loop = session.loop
    in_force_control(session)
    clock = SteppedClock(start_ns=10**12)
    real_step = loop.step
    stalls = [3.0]

    def step() -> None:
        real_step()
        clock.advance(loop.period_ns // 2 + (int(stalls.pop() * 1e9) if stalls else 0))

    monkeypatch.setattr(loop, "step", step)
    loop.lockstep = False
    loop.run_wallclock(10, until=lambda: loop.sup.state is State.FAULT, clock=clock)
    a = loop.sup.active
    assert loop.sup.state is State.FAULT and a.kind is FaultKind.REALTIME_STALL
    assert a.value == 3001 and a.limit == session.setup.limits.feedback_timeout_periods
