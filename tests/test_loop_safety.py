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
    loop = session.loop
    exp = dataclasses.replace(session.setup.experiment, force_N=10.0, max_force_N=7.0)
    loop.command("start", exp)
    run_until(loop, lambda: loop.sup.state is State.FAULT)
    event = loop.sup.active
    assert event.kind is FaultKind.CONTACT_FORCE and event.limit == 7.0 and event.value > 7.0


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
