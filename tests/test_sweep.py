"""rtcontrol.lab.tuning.sweep: grids, cells, the Fig 9 flags, and a small grid on the lockstep simulator."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import yaml

from rtcontrol.core.config import load_yaml
from rtcontrol.core.errors import ConfigError
from rtcontrol.lab import tuning
from rtcontrol.lab.tuning import sweep

CONFIG = Path(__file__).resolve().parents[1] / "config"
FIG9 = CONFIG / "experiments" / "fig9-sponge-5N.yaml"
CFG = tuning.TuningConfig.from_yaml(CONFIG / "tuning.yaml")


def test_parse_grid():
    g = sweep.parse_grid("1000:20000:10", "--stiffness")
    assert g.size == 10 and g[0] == 1000 and g[-1] == 20000 and np.allclose(np.diff(g), 19000 / 9)
    assert list(sweep.parse_grid("1,5,7.5", "--force")) == [1.0, 5.0, 7.5]
    assert list(sweep.parse_grid("3:9:1", "--force")) == [3.0]
    for bad in ("1:2", "a:b:3", "1:2:0", ""):
        with pytest.raises(ConfigError, match="--force"):
            sweep.parse_grid(bad, "--force")


def test_cell_replaces_stiffness_force_and_keeps_the_base():
    base = tuning.experiment_scenario(FIG9, "force", CFG.bounds)
    c = sweep.cell(base, 12000.0, 40.0)
    assert c.experiment["environment"]["object"]["stiffness_N_per_m"] == 12000.0
    assert c.experiment["reference"]["force_N"] == 40.0
    assert c.experiment["limits"]["max_force_N"] == 80.0  # must exceed the force reference
    assert base.experiment["environment"]["object"]["stiffness_N_per_m"] == 4700  # untouched
    two = tuning.Scenario("x", "force", {"environment": {"objects": []}})
    with pytest.raises(ConfigError, match="exactly one"):
        sweep.cell(two, 1000.0, 1.0)


def _result(os_=0.1, st=0.05, sse=0.01, completed=True, contact=0.2):
    return {"force": {"overshoot_N": os_, "settling_time_s": st, "steady_state_error_N": sse},
            "contact": {"time_s": contact}, "completed": completed, "final_state": "STOPPING", "fault": None}


def test_judge_against_the_fig9_bounds():
    b = CFG.bounds
    assert sweep.judge(_result(), 3000.0, 10.0, CFG) == []
    assert sweep.judge(_result(os_=b.overshoot_N * 2), 3000.0, 10.0, CFG)[0].startswith("overshoot")
    assert sweep.judge(_result(sse=b.steady_state_error_N * 3), 3000.0, 10.0, CFG)[0].startswith("steady-state")
    assert sweep.judge(_result(st=None), 3000.0, 10.0, CFG) == ["never settles"]
    mid = (CFG.fig9_settling_time_s + b.settling_time_s) / 2  # passes elsewhere, fails the Fig 9 case itself
    assert sweep.judge(_result(st=mid), 3000.0, 10.0, CFG) == []
    assert sweep.judge(_result(st=mid), *sweep.FIG9_OBJECT, CFG)[0].startswith("settling")
    assert sweep.judge(_result(contact=None), 3000.0, 10.0, CFG) == ["no contact"]
    assert sweep.judge(_result(completed=False), 3000.0, 10.0, CFG)[0].startswith("fault")


def test_small_sweep_on_the_simulator(tmp_path):
    exp = load_yaml(FIG9).data
    path = tmp_path / "fig9-copy.yaml"
    path.write_text(yaml.safe_dump(exp))
    # the force law can press at most (reference - object) + its integrator clamp into the object
    ctl = load_yaml(CONFIG / "controller.yaml").section("force_law")
    reach_mm = exp["reference"]["pose"]["z_mm"] - exp["environment"]["object"]["z_mm"] + ctl.number("integral_limit_mm")
    k = 2000.0
    reachable, unreachable = 0.25 * reach_mm * k / 1000.0, 1.5 * reach_mm * k / 1000.0  # N
    shortfall = unreachable - reach_mm * k / 1000.0  # N the spring cannot give at the clamp
    # the paper's law (eq 20), whose reach is that clamp; the shipped scheduled law reaches to the workspace
    controller = load_yaml(CONFIG / "controller.yaml").data
    controller["force_law"]["kind"] = "paper"
    (tmp_path / "controller.yaml").write_text(yaml.safe_dump(controller))
    paths = tuning.Paths(str(tmp_path / "controller.yaml"), str(CONFIG))
    result = sweep.run_sweep(path, [k], [reachable, unreachable], paths, CFG, progress=False)
    ok, far = result.rows
    assert ok["completed"] and ok["contact_time_s"] is not None
    assert far["steady_state_error_N"] > 0.5 * shortfall
    assert ok["steady_state_error_N"] < 0.1 * far["steady_state_error_N"]
    assert not far["pass"] and "steady-state error" in far["reasons"]
    table = sweep.write_csv(result, tmp_path / "sweep.csv")
    rows = list(csv.DictReader(table.open()))
    assert [float(r["force_N"]) for r in rows] == [reachable, unreachable]
    assert rows[1]["pass"] == "False"
    plots = sweep.plot_heatmaps(result, tmp_path, "t", CFG)
    assert [p.name for p in plots] == ["heatmap-overshoot_N.png", "heatmap-settling_time_s.png",
                                       "heatmap-steady_state_error_N.png"]
    assert all(p.stat().st_size > 1000 for p in plots)
    assert result.grid("force_N").shape == (2, 1)
