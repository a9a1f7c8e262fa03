"""The force loop's settled bandwidth (controller.yaml force_law.scheduled.settled; rtcontrol/control/settled_gain.py).

Once the force has held its band for a dwell the scheduled law integrates at the lower settled bandwidth,
so the F/T noise moves the platform less; a real disturbance, a new reference or a contact loss restores
the full bandwidth.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from rtcontrol.control.scheduled_force_law import ScheduledForceLaw
from rtcontrol.control.settled_gain import SettledGain
from rtcontrol.control.stiffness_estimate import StiffnessEstimate
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab.tuning.config import Paths, Scenario
from rtcontrol.lab.tuning.controller import load_controller
from rtcontrol.lab.tuning.simulate import simulate

CONTROLLER = CONFIG_DIR / "controller.yaml"
DT = 1e-3
SETTLED = {"bandwidth_per_s": 10.0, "band_floor_N": 0.1, "band_fraction": 0.02, "dwell_ms": 50.0, "exit_factor": 2.0}


def _gain() -> SettledGain:
    return SettledGain(10.0 / 35.0, 0.1, 0.02, 0.05, 2.0)


def test_settles_after_the_dwell_inside_the_band_and_not_before() -> None:
    g = _gain()
    assert g.update(5.0, 4.0, DT) == 1.0  # 1 N off: not settled
    factors = [g.update(5.0, 5.05, DT) for _ in range(60)]  # inside the +-0.1 N band
    assert factors[:49] == [1.0] * 49 and factors[49:] == [pytest.approx(10.0 / 35.0)] * 11
    # a noise sample beyond the band but within 2x of it keeps it settled
    assert g.update(5.0, 5.15, DT) == pytest.approx(10.0 / 35.0)


def test_a_real_disturbance_a_new_reference_or_a_reset_restore_the_full_bandwidth() -> None:
    g = _gain()
    for _ in range(60):
        g.update(5.0, 5.0, DT)
    assert g.settled
    assert g.update(5.0, 5.25, DT) == 1.0 and not g.settled  # beyond 2 x 0.1 N
    for _ in range(60):
        g.update(5.0, 5.0, DT)
    assert g.update(6.0, 5.95, DT) == 1.0  # a new reference: the dwell starts again
    for _ in range(60):
        g.update(6.0, 6.0, DT)
    g.reset()
    assert not g.settled and g.update(6.0, 6.0, DT) == 1.0
    # a dwell interrupted by an excursion beyond the band starts again
    g = _gain()
    for _ in range(40):
        g.update(5.0, 5.0, DT)
    g.update(5.0, 5.2, DT)
    assert [g.update(5.0, 5.0, DT) for _ in range(40)] == [1.0] * 40
    with pytest.raises(ValueError):
        SettledGain(1.5, 0.1, 0.02, 0.05, 2.0)


def test_the_law_integrates_at_the_settled_rate_once_settled() -> None:
    def law(settled: SettledGain | None) -> ScheduledForceLaw:
        return ScheduledForceLaw(35.0, StiffnessEstimate(5000.0, 200.0, 1e5, 0.9), 0.3, 0.06, 0.04, 0.04,
                                 settled=settled)

    def free(*_: object) -> float:
        return 1.0  # no braking bound here

    plain, slow = law(None), law(_gain())
    for lw in (plain, slow):  # 60 periods 0.05 N under the reference (inside its band), the plate not moving
        for _ in range(60):
            lw.step(0.0, 5.0, 4.95, 0.0, 0.0, DT, free)
    # both integrated the same up to the dwell (50 periods), then the settled one at 10/35 of the rate
    step = 35.0 * 0.05 / 5000.0 * DT
    assert plain.offset == pytest.approx(60 * step, rel=1e-6)
    assert slow.offset == pytest.approx((49 + 11 * 10.0 / 35.0) * step, rel=1e-6)
    slow.step(0.0, 5.0, 0.0, 0.0, 0.0, DT, free)  # contact lost: the settled state goes with it
    assert slow.settled is not None and not slow.settled.settled


def _controller(settled: dict[str, Any] | None) -> dict[str, Any]:
    data = copy.deepcopy(load_controller(CONTROLLER))
    sc = data["force_law"]["scheduled"]
    sc.pop("settled", None)
    if settled is not None:
        sc["settled"] = settled
    return data


@pytest.mark.parametrize("key, value", [("bandwidth_per_s", 50.0), ("bandwidth_per_s", 0.0), ("exit_factor", 0.5),
                                        ("band_fraction", 1.0), ("dwell_ms", -1.0), ("typo", 1.0)])
def test_bad_settled_config_names_file_and_key(key: str, value: float) -> None:
    from rtcontrol.control.control_law import ControlLaw
    from rtcontrol.core.config import Section
    from rtcontrol.core.errors import ConfigError
    from rtcontrol.model.platform import Platform

    bad = dict(SETTLED, **{key: value})
    with pytest.raises(ConfigError, match=rf"force_law\.scheduled\.settled\.?.*{key}") as err:
        ControlLaw.from_section(Platform.from_yaml(CONFIG_DIR / "platform.yaml"),
                                Section(_controller(bad), str(CONTROLLER), ""))
    assert "controller.yaml" in str(err.value)


def _true_force_sigma(controller: dict[str, Any]) -> tuple[float, float, dict[str, Any]]:
    """A robustness-grid cell in lockstep (2670 N/m, 4.06 N, 1.3x mass, 0.7x motors and friction, 3x noise):
    std of the plant's true contact force and its largest deviation from the reference over the last 0.5 s."""
    exp = {"name": "settled", "duration_s": 1.3, "reference": {"pose": {"z_mm": 4.0}, "force_N": 4.06},
           "environment": {"object": {"z_mm": 2.0, "stiffness_N_per_m": 2670.0},
                           "plant": {"mass_scale": 1.3, "motor_constant_scale": 0.7, "friction_scale": 0.7,
                                     "ft_noise_scale": 3.0}}}
    true: list[float] = []
    t: list[float] = []

    def probe(session: Any) -> None:  # noqa: ANN401 - the SimSession
        t.append(session.loop.run_time)
        true.append(-session.simulator.plant.contact_force())

    r = simulate(Scenario("settled", "force", exp, "<test>"), controller, Paths(str(CONTROLLER), str(CONFIG_DIR)),
                 on_cycle=probe)
    tail = np.asarray(t) >= t[-1] - 0.5
    f = np.asarray(true)[tail]
    return float(np.std(f)), float(np.max(np.abs(f - 4.06))), r


def test_settled_bandwidth_lowers_the_true_force_ripple_on_noise_in_lockstep() -> None:
    full_sigma, full_dev, full = _true_force_sigma(_controller(None))
    slow_sigma, slow_dev, slow = _true_force_sigma(_controller(SETTLED))
    for r in (full, slow):
        assert r["completed"] and r["force"]["overshoot_N"] <= 0.5 and r["force"]["steady_state_error_N"] <= 0.05
    assert slow_sigma < 0.6 * full_sigma  # ~sqrt(10 / 35) of it
    assert slow_dev < 0.5 * max(0.1, 0.02 * 4.06)  # the true force well inside the settling band
