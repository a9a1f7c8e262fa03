"""The shipped force law (controller.yaml force_law.kind scheduled) on a handful of envelope cells, in lockstep.

Each cell: the object's stiffness and surface height and the force reference changed, nothing else
(the controller is not told the object); bounds of issue 18 after first contact: overshoot <=
max(0.5 N, 10 % f_r), steady-state error <= max(0.05 N, 1 % f_r), settling <= 0.3 s + compression /
(50 mm/s), no fault. The cells are the issue's own failures and the envelope's corners; the coarse
grid is the envelope sweep's test.
"""

from __future__ import annotations

from typing import Any

import pytest

from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab.tuning.config import Paths, Scenario
from rtcontrol.lab.tuning.controller import load_controller
from rtcontrol.lab.tuning.simulate import simulate

CONTROLLER = CONFIG_DIR / "controller.yaml"


def _cell(stiffness: float, force: float, surface_mm: float, seconds: float) -> dict[str, Any]:
    compression_mm = 1000.0 * force / stiffness
    return {"name": f"k{stiffness:g}-f{force:g}-h{surface_mm:g}", "duration_s": seconds,
            "reference": {"pose": {"z_mm": surface_mm + compression_mm + 2.0}, "force_N": force},
            "environment": {"object": {"z_mm": surface_mm, "stiffness_N_per_m": stiffness}},
            "limits": {"max_force_N": min(60.0, max(30.0, 2.0 * force))}}


@pytest.mark.parametrize("stiffness, force, surface_mm, seconds", [
    (4700.0, 25.0, 9.0, 1.6),     # issue: FAULT TRACKING_ERROR, then 32 N held
    (20000.0, 50.0, 14.0, 1.8),   # issue: FAULT TRACKING_ERROR; 14 mm: the surface's far end
    (30000.0, 1.0, 2.0, 2.0),     # issue: CONTACT_FORCE, 19-29 N impact; slow approach for 1 N on a stiff object
    (500.0, 5.0, 5.0, 1.9),       # softest object, 10 mm compression
])
def test_cell_meets_the_envelope_bounds(stiffness: float, force: float, surface_mm: float, seconds: float) -> None:
    exp = _cell(stiffness, force, surface_mm, seconds)
    r = simulate(Scenario(exp["name"], "force", exp, "<test>"), load_controller(CONTROLLER),
                 Paths(str(CONTROLLER), str(CONFIG_DIR)))
    assert r["completed"], r
    assert r["contact"]["time_s"] is not None
    f = r["force"]
    assert f["overshoot_N"] <= max(0.5, 0.1 * force), f
    assert f["steady_state_error_N"] <= max(0.05, 0.01 * force), f
    assert f["settling_time_s"] is not None
    assert f["settling_time_s"] <= 0.3 + (force / stiffness) / 0.05, f


def _controller_with(**force_law: Any) -> Any:
    import copy

    from rtcontrol.control.control_law import ControlLaw
    from rtcontrol.core.config import Section
    from rtcontrol.model.platform import Platform

    data = copy.deepcopy(load_controller(CONTROLLER))
    for key, value in force_law.items():
        node, *path = key.split(".")
        target = data["force_law"]
        for p in [node, *path][:-1]:
            target = target[p]
        target[[node, *path][-1]] = value
    return ControlLaw.from_section(Platform.from_yaml(CONFIG_DIR / "platform.yaml"),
                                   Section(data, str(CONTROLLER), ""))


def test_the_shipped_law_and_its_derived_limits() -> None:
    law = _controller_with()
    assert law.scheduled is not None and law.approach is not None
    assert abs(law.scheduled.offset_limit - 0.060) < 1e-9  # the workspace's z span, not 8 mm
    # the approach speed grows with the force reference up to the cap
    speeds = [law.approach.speed(f) for f in (0.5, 1.0, 5.0, 50.0)]
    assert speeds == sorted(speeds) and speeds[-1] == 0.040 and speeds[0] < 0.002
    assert _controller_with(kind="paper").scheduled is None


@pytest.mark.parametrize("key, value, named", [
    ("kind", "fuzzy", "force_law.kind"),
    ("scheduled.bandwidth_per_s", -1.0, "force_law.scheduled.bandwidth_per_s"),
    ("scheduled.approach.min_speed_mm_per_s", 50.0, "force_law.scheduled.approach.min_speed_mm_per_s"),
    ("scheduled.stiffness_estimate.initial_N_per_m", 1e7, "initial_N_per_m"),
    ("scheduled.typo", 1.0, "typo"),
])
def test_bad_scheduled_config_names_file_and_key(key: str, value: Any, named: str) -> None:
    from rtcontrol.core.errors import ConfigError

    with pytest.raises(ConfigError, match=named.replace(".", r"\.")) as err:
        _controller_with(**{key: value})
    assert "controller.yaml" in str(err.value)


def test_the_correction_stops_pressing_once_the_legs_saturate() -> None:
    """A plate that cannot follow (here: one that does not move at all, 1 N of 5 N on the object): the
    law's rate alone would run the command ahead at ~9 mm/s into TRACKING_ERROR (a heavily damped
    plant did so across processes); once a servo is at its supply voltage the command stops advancing."""
    law = _controller_with()
    home = list(law.platform.home)
    law.reset(home)
    lengths = law.platform.inverse_list(home)
    rates = [0.0] * 6
    worst = 0.0
    for _ in range(250):  # 1 s at 250 Hz
        law.estimate_pose(lengths)
        law.step(home, 5.0, lengths, rates, 1.0)
        worst = max(worst, max(r - m for r, m in zip(law.leg_reference, lengths, strict=True)))
    assert True in law.servo.saturated  # the legs were asked for all they have ...
    u_max, gain = law.servo.u_max, law.servo.kp * law.servo.ku * 1000.0  # V per m of leg error
    assert worst < 1.2 * u_max / gain, worst  # ... and not more: the lead stopped near saturation (~1.3 mm)
