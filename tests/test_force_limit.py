"""The contact-force limit is a limit (issue 17 item 1), in lockstep HIL with the shipped config.

The issue's two cases, which before this change tripped at 30.8 N and then held 48.5 N with the
brakes on, and ended at 37 N: the force must never exceed the experiment's max_force_N, must end
below it (the back-off after a trip releases the object), and the commanded approach into the
object stays within the 40 mm/s cap.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.runs.plot import load_csv
from rtcontrol.runs.run import run_experiment

LIMIT_N = 30.0
APPROACH_M_PER_S = 0.040  # controller.yaml force_law.approach_speed_mm_per_s

CASES = {
    # 25 N on a 20000 N/m object: 1.25 mm of compression, the impact at 40 mm/s is ~800 N/s
    "stiff-25N": """
name: stiff-25N
duration_s: 1.5
reference:
  pose: {z_mm: 15.0}
  force_N: 25.0
environment:
  object: {z_mm: 9.0, stiffness_N_per_m: 20000}
limits:
  max_force_N: 30.0
""",
    # a waypoint force step 5 -> 28 N on the Fig 9 sponge, 2 N under the limit
    "step-5-28N": """
name: step-5-28N
duration_s: 2.5
reference:
  waypoints:
    - {t_s: 0.0, z_mm: 15.0, force_N: 5.0}
    - {t_s: 1.2, z_mm: 15.0, force_N: 5.0}
    - {t_s: 1.2, z_mm: 15.0, force_N: 28.0}
  force_N: 5.0
environment:
  object: {z_mm: 9.0, stiffness_N_per_m: 4700}
limits:
  max_force_N: 30.0
""",
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("force-limit")
    cache: dict = {}

    def get(name: str) -> tuple[dict, dict]:
        if name not in cache:
            path = out / f"{name}.yaml"
            path.write_text(CASES[name])
            result = run_experiment(path, out / "runs", plot=False)
            summary = json.loads((result.folder / "summary.json").read_text())
            cache[name] = (summary, load_csv(result.folder / "telemetry.csv"))
        return cache[name]

    return get  # type: ignore[return-value]


@pytest.mark.parametrize("name", sorted(CASES))
def test_force_never_exceeds_the_limit_and_ends_below_it(runs, name: str) -> None:  # noqa: ANN001
    summary, cols = runs(name)
    force = cols["force_N"]
    assert np.max(force) < LIMIT_N, np.max(force)  # the whole record: run, trip, back-off, stop
    assert force[-1] < LIMIT_N
    kinds = [e["kind"] for e in summary["safety"]["events"] if e["kind"] != "ESTOP_LINK"]
    if kinds:  # tripped (on the predicted force): backed off to zero force, then stopped
        assert kinds == [FaultKind.CONTACT_FORCE.name]
        assert summary["safety"]["final_state"] == State.FAULT.name
        assert abs(force[-1]) < 0.3  # released: the brakes hold the platform off the object
        assert np.all(cols["volt_1"][-5:] == 0.0)  # and the drives are off
    else:
        assert summary["safety"]["completed"]


@pytest.mark.parametrize("name", sorted(CASES))
def test_commanded_approach_stays_within_the_cap(runs, name: str) -> None:  # noqa: ANN001
    _, cols = runs(name)
    running = cols["state"] == int(State.RUNNING)
    dt = cols["t_s"][1] - cols["t_s"][0]
    rate = np.diff(cols["cmd_z"]) / dt
    assert np.max(rate[running[1:]]) <= APPROACH_M_PER_S * (1 + 1e-9)
    # the plate itself at first contact: within the cap, up to the servo's overshoot of a ramp (10 %)
    first = int(np.argmax((cols["force_N"] > 0.3) & running))
    v = np.diff(cols["meas_z"][first - 5:first + 10]) / dt
    assert np.max(v) <= 1.1 * APPROACH_M_PER_S


# Holding 25 N on the stiff object, a disturbance pushes the tool 10 N further for 0.1 s (the simulator's
# force_spike: an external wrench on the plate, which the F/T reads): the force genuinely exceeds the
# 30 N limit, whatever the law does (the shipped law alone settles at 25 N without a trip)
PUSHED = CASES["stiff-25N"].replace("name: stiff-25N", "name: pushed-25N") + """faults:
  - {t_s: 0.9, kind: force_spike, fz_N: -10.0, duration_s: 0.1}
"""
PUSH_S = 0.1


def test_the_trip_backs_off_instead_of_braking_in_contact(tmp_path: Path) -> None:
    """After the trip the commanded z only withdraws, and the force falls to zero while the drives
    are still enabled (before this change the quick stop's braking added 18 N and held it)."""
    path = tmp_path / "pushed-25N.yaml"
    path.write_text(PUSHED)
    result = run_experiment(path, tmp_path / "runs", plot=False)
    summary = json.loads((result.folder / "summary.json").read_text())
    cols = load_csv(result.folder / "telemetry.csv")
    kinds = [e["kind"] for e in summary["safety"]["events"] if e["kind"] != "ESTOP_LINK"]
    assert kinds == [FaultKind.CONTACT_FORCE.name], summary["safety"]
    assert summary["safety"]["final_state"] == State.FAULT.name
    fault = cols["state"] == int(State.FAULT)
    k = int(np.argmax(fault))
    assert np.max(cols["force_N"][:k]) > 25.0 - 0.5  # it tripped in contact, holding its reference
    cmd = cols["cmd_z"][k:]
    assert np.all(np.diff(cmd) <= 1e-12)  # never pressing again
    released = int(np.argmax(cols["force_N"][k:] < 0.3))
    assert released > 0 and np.any(cols["volt_1"][k:k + released] != 0.0)  # driven back, not braked
    after_push = cols["t_s"] >= cols["t_s"][k] + PUSH_S + 0.01
    assert np.max(cols["force_N"][after_push]) < 0.3  # once the push is over the object is released ...
    assert np.all(cols["volt_1"][-5:] == 0.0)  # ... and the drives are off


def test_shipped_experiments_stay_far_from_the_guard() -> None:
    """The paper's scenarios never come near their limits: the guard leaves them alone."""
    from rtcontrol.control.force_guard import ForceGuard

    g = ForceGuard(0.001)
    g.max_force = LIMIT_N
    # the largest force and rate of the shipped scenarios (10.1 N, ~200 N/s at the impact)
    assert g.press_fraction(10.1, 200.0) == 1.0 and not g.exceeded(10.1, 200.0)


def test_pure_position_control_into_an_object_stops_pressing(tmp_path: Path) -> None:
    """No force reference, a pose 6 mm into a 20000 N/m object (pure position control would press
    120 N): the guard stops the advance and the trip backs off; the force stays under the limit."""
    path = tmp_path / "press.yaml"
    path.write_text("""
name: press
duration_s: 1.0
reference:
  pose: {z_mm: 15.0}
environment:
  object: {z_mm: 9.0, stiffness_N_per_m: 20000}
limits:
  max_force_N: 30.0
""")
    result = run_experiment(path, tmp_path / "runs", plot=False)
    cols = load_csv(result.folder / "telemetry.csv")
    assert np.max(cols["force_N"]) < LIMIT_N
    assert cols["force_N"][-1] < LIMIT_N


# --- the back-off, cycle by cycle, through the loop ---------------------------------------------

@pytest.fixture
def session(tmp_path: Path):  # noqa: ANN201
    import dataclasses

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


def _tripped_in_contact(session) -> None:  # noqa: ANN001
    """5 N on the Fig 9 sponge, then the limit drops under it: a contact-force trip in contact."""
    loop = session.loop
    loop.command("start", session.setup.experiment)
    for _ in range(3000):  # the approach speed depends on the force reference (issue 18): run until in contact
        loop.step()
        if loop.force > 4.5:
            break
    assert loop.sup.state is State.RUNNING and loop.force > 4.5
    loop.sup.max_force = 4.0
    loop.step()
    assert loop.sup.state is State.FAULT and loop.sup.active.kind is FaultKind.CONTACT_FORCE
    assert loop.retreating


def _controlwords(session) -> list[int]:  # noqa: ANN001
    return [d._pending[0] for d in session.simulator.drives.drives]  # noqa: SLF001


def test_back_off_releases_the_object_then_stops_and_disables(session) -> None:  # noqa: ANN001
    from drivers.canopen402.statemachine import CW_QUICK_STOP

    loop = session.loop
    _tripped_in_contact(session)
    assert all(cw != CW_QUICK_STOP for cw in _controlwords(session))  # still driven
    z0 = loop.law.measured_pose[2]
    n = 0
    while loop.retreating:
        loop.step()
        n += 1
        assert n < 1000
    assert loop.force < 0.3 and loop.law.measured_pose[2] < z0  # released, by moving away
    for _ in range(400):
        loop.step()
    assert loop.sup.state is State.FAULT
    assert not any(d.amplifier_enabled for d in session.simulator.drives.drives)
    assert abs(loop.force) < 0.3  # the brakes hold it off the object


def test_estop_during_the_back_off_quick_stops_at_once(session) -> None:  # noqa: ANN001
    from drivers.canopen402.statemachine import CW_QUICK_STOP

    loop = session.loop
    _tripped_in_contact(session)
    loop.step()
    session.simulator.estop.press()
    loop.step()
    assert loop.sup.state is State.ESTOP and not loop.retreating
    assert all(cw == CW_QUICK_STOP for cw in _controlwords(session))


def test_another_fault_during_the_back_off_ends_it_with_the_quick_stop(session) -> None:  # noqa: ANN001
    from drivers.canopen402.statemachine import CW_QUICK_STOP

    loop = session.loop
    _tripped_in_contact(session)
    session.simulator.drives.inject_fault(2)
    for _ in range(5):
        loop.step()
        if not loop.retreating:
            break
    assert not loop.retreating
    assert any(e.kind is FaultKind.DRIVE_FAULT for e in loop.sup.events)
    assert all(cw == CW_QUICK_STOP for i, cw in enumerate(_controlwords(session)) if i != 2)
