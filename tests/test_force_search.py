"""The search move (issue 18: a reference pose short of the surface still gets its force; none found is a fault).

Unit tests of rtcontrol.control.search_move.SearchMove (arming, the no-contact verdict), and lockstep runs
on the shipped config: a reference pose 2 mm short of the Fig 9 sponge reaches 5 N inside the bounds, and
with no object the search stops inside the workspace and trips FAULT NO_CONTACT (not a silent hold, not
WORKSPACE). The coarse envelope grid (tests/test_force_envelope.py) has cells 2 mm short of the surface too.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from rtcontrol.control.search_move import SearchMove
from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.lab.tuning import envelope


def _search() -> SearchMove:
    return SearchMove(0.03, 0.4, 0.6, dwell_periods=3)


def test_armed_when_force_control_begins_and_not_without_a_force() -> None:
    s = _search()
    assert not s.update(0.0, False)
    assert s.update(0.0, True)
    assert not s.update(0.0, False)  # position control: off


def test_an_advancing_reference_leads_until_it_stops() -> None:
    s = _search()
    assert s.update(0.0, True)
    assert not s.update(0.001, True)  # a ramp onto the object keeps its own pace
    assert not s.update(0.002, True)
    assert s.update(0.002, True)  # stopped short of the surface: the search takes over


def test_a_withdrawing_reference_disarms_only_after_contact() -> None:
    s = _search()
    assert s.update(0.010, True)
    assert s.update(0.009, True)  # moving away before any contact: still searching
    s.contact()
    assert not s.update(0.008, True)  # after contact: leaving the object (paper Fig 17)
    assert not s.update(0.008, True)  # at rest after withdrawing: stays off
    assert not s.update(0.0085, True)  # advancing again: armed, the reference leads ...
    assert s.update(0.0085, True)  # ... and once it stops, the search goes on


def test_disabled_never_arms() -> None:
    s = _search()
    s.enabled = False
    assert not s.update(0.0, True)
    assert not s.update(0.001, True)


def test_exhausted_after_dwell_periods_at_the_limit_in_a_row() -> None:
    s = _search()
    s.update(0.0, True)
    s.count(True)
    s.count(True)
    s.count(False)  # left the limit: the count restarts
    s.count(True)
    s.count(True)
    assert not s.exhausted
    s.count(True)
    assert s.exhausted


def test_legs_ok_is_the_stroke() -> None:
    s = _search()
    assert s.legs_ok([0.4, 0.5, 0.6, 0.5, 0.5, 0.5])
    assert not s.legs_ok([0.5, 0.5, 0.61, 0.5, 0.5, 0.5])
    assert not s.legs_ok([0.39, 0.5, 0.5, 0.5, 0.5, 0.5])


@pytest.fixture
def sim(tmp_path: Path):  # noqa: ANN201
    from rtcontrol.core.paths import CONFIG_DIR
    from rtcontrol.runs.session import SimSession
    from rtcontrol.runs.setup import Setup

    sessions = []

    def start(z_mm: float, force_N: float, duration_s: float, objects: bool = True):  # noqa: ANN202
        s = Setup.load(CONFIG_DIR / "experiments" / "fig9-sponge-5N.yaml", CONFIG_DIR)
        w = s.experiment.waypoints[0]
        offset = (*w.offset[:2], z_mm / 1000.0, *w.offset[3:])
        env = dict(s.experiment.environment) if objects else {}
        s.experiment = dataclasses.replace(s.experiment, duration_s=duration_s, force_N=force_N,
                                           waypoints=(dataclasses.replace(w, offset=offset),), environment=env,
                                           max_force_N=50.0)
        folder = tmp_path / f"run{len(sessions)}"
        (folder / "config").mkdir(parents=True)
        sess = SimSession(s, folder)
        sessions.append(sess)
        assert sess.prepare()
        sess.loop.command("start", s.experiment)
        return sess

    yield start
    for sess in sessions:
        sess.close()


def test_a_reference_short_of_the_surface_gets_its_force(sim) -> None:  # noqa: ANN001
    sess = sim(7.0, 5.0, 2.0)  # the sponge's surface at 9 mm, the reference pose 2 mm short of it
    loop = sess.loop
    forces = []
    contact = None
    for _ in range(2000):
        loop.step()
        if loop.sup.state is not State.RUNNING:
            break
        forces.append(loop.force)
        if contact is None and loop.force > 0.3:
            contact = len(forces)
    assert loop.sup.state is not State.FAULT
    assert contact is not None and len(forces) - contact > 700  # touched at ~1.1 s (8 mm/s from home)
    b = envelope.bounds(5.0, 4700.0)
    assert max(forces) - 5.0 <= b.overshoot_N
    tail = forces[-500:]
    assert abs(sum(tail) / len(tail) - 5.0) <= b.steady_state_error_N
    assert loop.law.command_pose[2] - loop.home[2] > 0.010  # pressed past the surface, beyond the reference


def test_no_object_in_reach_is_a_named_fault(sim) -> None:  # noqa: ANN001
    sess = sim(7.0, 20.0, 1.3, objects=False)  # 20 N: the approach's full 40 mm/s
    loop = sess.loop
    for _ in range(1300):
        loop.step()
        if loop.sup.state is not State.RUNNING:
            break
    assert loop.sup.state is State.FAULT and loop.sup.active is not None
    assert loop.sup.active.kind is FaultKind.NO_CONTACT
    z_hi = loop.sup.limits.workspace_hi[2]
    assert loop.sup.active.limit == pytest.approx(z_hi - 0.5e-3)  # the search's margin inside the workspace
    assert z_hi - 1e-3 < loop.law.measured_pose[2] - loop.home[2] < z_hi  # stopped inside it
    assert [e.kind for e in loop.sup.events][-1:] == [FaultKind.NO_CONTACT]  # (after the start-up e-stop link)
    assert FaultKind.WORKSPACE not in [e.kind for e in loop.sup.events]
