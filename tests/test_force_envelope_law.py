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
