"""After a fault in contact the platform does not keep pressing (issue 18): it backs off to zero force.

Lockstep HIL with the shipped config: 5 N on the Fig 9 sponge, then a fault that is not a force
fault trips in contact. Before, a TRACKING_ERROR quick-stopped where the plate was and the brakes
held whatever force the stop ended at (32 N against a 25 N reference in the issue); now the loop
backs off along -z as after CONTACT_FORCE, then stops. A drive fault (nothing to back off with)
still quick-stops.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from rtcontrol.control.supervisor import FaultKind, State


@pytest.fixture
def session(tmp_path: Path):  # noqa: ANN201
    from rtcontrol.core.paths import CONFIG_DIR
    from rtcontrol.runs.session import SimSession
    from rtcontrol.runs.setup import Setup

    s = Setup.load(CONFIG_DIR / "experiments" / "fig9-sponge-5N.yaml", CONFIG_DIR)
    s.experiment = dataclasses.replace(s.experiment, duration_s=5.0)
    (tmp_path / "config").mkdir()
    sess = SimSession(s, tmp_path)
    assert sess.prepare()
    yield sess
    sess.close()


def _in_contact(session) -> None:  # noqa: ANN001
    loop = session.loop
    loop.command("start", session.setup.experiment)
    for _ in range(3000):
        loop.step()
        if loop.force > 4.9:
            break
    for _ in range(100):
        loop.step()
    assert loop.sup.state is State.RUNNING and abs(loop.force - 5.0) < 0.3


@pytest.mark.parametrize("kind", [FaultKind.TRACKING_ERROR, FaultKind.DEADLINE_OVERRUNS])
def test_a_fault_in_contact_backs_off_to_zero_force(session, kind: FaultKind) -> None:  # noqa: ANN001
    loop = session.loop
    _in_contact(session)
    z0 = loop.law.measured_pose[2]
    loop.sup.trip(kind, loop.cycle, 3.1, 3.0)
    peak = loop.force
    for _ in range(1500):
        loop.step()
        peak = max(peak, loop.force)
    assert loop.sup.state is State.FAULT and loop.sup.active.kind is kind
    assert peak <= 5.0 + 0.5  # never pressing harder than the reference
    assert abs(loop.force) < 0.3 and loop.law.measured_pose[2] < z0  # released by moving away
    assert not any(d.amplifier_enabled for d in session.simulator.drives.drives)  # then stopped


def test_a_drive_fault_in_contact_still_quick_stops(session) -> None:  # noqa: ANN001
    loop = session.loop
    _in_contact(session)
    session.simulator.drives.inject_fault(2)
    for _ in range(5):
        loop.step()
    assert loop.sup.state is State.FAULT and not loop.retreating
