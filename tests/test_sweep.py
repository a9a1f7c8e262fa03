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


# --- the issue 18 envelope: bounds, the judge, the cells ---------------------------------------------

from rtcontrol.lab.tuning import envelope  # noqa: E402


def _env_result(os_=0.1, st=0.1, sse=0.01, fault=None, final="STOPPING", contact=0.2):
    return {"force": {"overshoot_N": os_, "settling_time_s": st, "steady_state_error_N": sse},
            "contact": {"time_s": contact}, "completed": fault is None, "final_state": final, "fault": fault}


def test_envelope_bounds_scale_with_the_force_and_the_compression():
    small, large = envelope.bounds(1.0, 5000.0), envelope.bounds(50.0, 5000.0)
    assert small.overshoot_N == 0.5 and large.overshoot_N == pytest.approx(5.0)  # max(0.5 N, 10 %)
    assert small.steady_state_error_N == 0.05 and large.steady_state_error_N == pytest.approx(0.5)  # max(0.05, 1 %)
    # 0.3 s + (f_r / K_e) / (50 mm/s): 1 N on 5000 N/m is 0.2 mm, 50 N is 10 mm
    assert small.settling_time_s == pytest.approx(0.304) and large.settling_time_s == pytest.approx(0.5)
    assert envelope.compression_mm(12.0, 1000.0) == pytest.approx(12.0)


def test_envelope_judge_each_bound_and_each_failure():
    assert envelope.judge(_env_result(), 10.0, 5000.0) == []
    assert envelope.judge(_env_result(os_=0.99), 10.0, 5000.0) == []  # 10 % of 10 N is 1 N
    assert envelope.judge(_env_result(os_=1.01), 10.0, 5000.0)[0].startswith("overshoot")
    assert envelope.judge(_env_result(os_=0.51), 1.0, 5000.0)[0].startswith("overshoot")  # the 0.5 N floor
    assert envelope.judge(_env_result(sse=0.11), 10.0, 5000.0)[0].startswith("steady-state")
    assert envelope.judge(_env_result(sse=0.049), 0.5, 5000.0) == []  # the 0.05 N floor
    assert envelope.judge(_env_result(st=0.35), 10.0, 5000.0)[0].startswith("settling")  # bound 0.34 s
    assert envelope.judge(_env_result(st=0.35), 20.0, 5000.0) == []  # bound 0.38 s
    assert envelope.judge(_env_result(st=None), 10.0, 5000.0) == ["never settles"]
    assert envelope.judge(_env_result(contact=None), 10.0, 5000.0) == ["no contact"]
    faulted = envelope.judge(_env_result(fault="TRACKING_ERROR at cycle 9", final="FAULT"), 10.0, 5000.0)
    assert faulted == ["fault: TRACKING_ERROR at cycle 9"]
    assert envelope.judge(_env_result(final="ESTOP"), 10.0, 5000.0) == ["fault: ESTOP"]
    assert envelope.judge(_env_result(os_=None), 10.0, 5000.0)[0].startswith("overshoot")  # no metric, no pass
    # a run folder's summary.json: the state under `safety`
    summary = _env_result()
    del summary["final_state"], summary["completed"], summary["fault"]
    summary["safety"] = {"final_state": "STOPPING", "completed": True, "end_reason": None}
    assert envelope.judge(summary, 10.0, 5000.0) == []
    summary["safety"] = {"final_state": "FAULT", "completed": False, "end_reason": "fault: TRACKING_ERROR"}
    assert envelope.judge(summary, 10.0, 5000.0) == ["fault: TRACKING_ERROR"]


def test_envelope_cell_overlays_the_object_the_force_and_the_pose():
    base = tuning.experiment_scenario(FIG9, "force", CFG.bounds)
    base.experiment["reference"]["pose"]["x_mm"] = 3.0
    c = envelope.Cell(20000.0, 40.0, 12.0, 1.5, (("mass_scale", 1.3),))
    sc = envelope.cell(base, c, approach_speed_mm_per_s=40.0, hard_limit_N=60.0)
    exp = sc.experiment
    assert exp["environment"]["object"] == {"z_mm": 12.0, "stiffness_N_per_m": 20000.0}
    assert exp["environment"]["plant"] == {"mass_scale": 1.3}
    assert exp["reference"]["force_N"] == 40.0
    assert exp["reference"]["pose"] == {"z_mm": 13.5, "x_mm": 3.0}  # z replaced, the rest kept
    assert exp["limits"]["max_force_N"] == 60.0  # 2 x 40 N, capped at the controller's hard limit
    # 12 mm / 40 mm/s + (0.3 + 2 mm / 50 mm/s) + the 0.5 s window + 0.1 s, rounded up to 50 ms
    assert exp["duration_s"] == pytest.approx(1.25)
    assert base.experiment["environment"]["object"]["stiffness_N_per_m"] == 4700  # untouched
    assert "plant" not in base.experiment["environment"]
    assert envelope.approach_speed({"shaping": {"max_speed_mm_per_s": 40.0},
                                    "force_law": {"approach_speed_mm_per_s": 10.0}}) == 10.0
    # the shipped scheduled law approaches slowly for a small force: the run is sized for that speed
    from rtcontrol.lab.tuning.controller import load_controller

    shipped = load_controller(CONFIG / "controller.yaml")
    slow, fast = envelope.approach_speed(shipped, 0.5), envelope.approach_speed(shipped, 50.0)
    assert 0.5 < slow < 2.5 and fast == 40.0 and envelope.approach_speed(shipped) == 40.0
    small = envelope.cell(base, envelope.Cell(20000.0, 0.5, 12.0, 1.5), approach_speed_mm_per_s=slow)
    assert small.experiment["duration_s"] >= 12.0 / slow
    with pytest.raises(ConfigError, match="exactly one"):
        envelope.cell(tuning.Scenario("x", "force", {"environment": {"objects": []}}), c)


# --- the envelope sweep: the grid, the table, the heat map, the command ------------------------------

from rtcontrol.lab.tuning import envelope_sweep  # noqa: E402


def test_envelope_grid_skips_cells_beyond_12_mm_and_spreads_the_placements():
    g = envelope_sweep.Grid((500.0, 5000.0), (2.0, 6.0, 50.0), (2.0, 14.0), (1.0,))
    cells = envelope_sweep.cells(g)
    # 6 N and 50 N on 500 N/m need 12 mm (kept, the bound itself) and 100 mm (skipped); 50 N on 5000 is 10 mm
    assert [(c.stiffness_N_per_m, c.force_N) for c in cells] == [(500, 2), (500, 6), (5000, 2), (5000, 6), (5000, 50)]
    assert [c.surface_mm for c in cells] == [2.0, 14.0, 2.0, 14.0, 2.0]  # round-robin, one cell per point
    full = envelope_sweep.cells(envelope_sweep.grid_from("coarse", [5000.0], [2.0], [2.0, 8.0], [1.0, 3.0]))
    assert [(c.surface_mm, c.ref_above_mm) for c in full] == [(2, 1), (2, 3), (8, 1), (8, 3)]  # explicit: product
    robust = envelope_sweep.cells(envelope_sweep.PRESETS["coarse"], robust=True)
    corners = {tuple(v for _, v in c.plant) for c in robust}
    assert len(corners) == 8 and all(p[3] == 3.0 for p in corners)  # every +-30 % corner, noise x 3
    assert {v for p in corners for v in p[:3]} == {0.7, 1.3}
    assert len(envelope_sweep.cells(envelope_sweep.PRESETS["fine"])) >= 100
    assert list(sweep.parse_grid("500:50000:3:log", "--stiffness")) == pytest.approx([500, 5000, 50000])
    with pytest.raises(ConfigError, match="--stiffness"):
        sweep.parse_grid("0:10:3:log", "--stiffness")


def _fake_row(k, f, ok, fault=None, settle=0.1):
    c = envelope.Cell(k, f, 2.0, 1.0)
    res = {"force": {"overshoot_N": 0.1, "settling_time_s": settle, "steady_state_error_N": 0.01, "max_N": f},
           "contact": {"time_s": 0.1}, "completed": fault is None, "final_state": "FAULT" if fault else "STOPPING",
           "fault": fault}
    r = envelope_sweep.row(res, c, 1.0)
    assert r["pass"] is (ok and fault is None and settle is not None)
    return c, r


def test_envelope_table_heatmap_and_report_from_rows(tmp_path):
    grid = envelope_sweep.Grid((500.0, 5000.0), (1.0, 50.0), (2.0,), (1.0,))
    made = [_fake_row(500.0, 1.0, True), _fake_row(5000.0, 1.0, False, "TRACKING_ERROR"),
            _fake_row(5000.0, 50.0, False, settle=None)]
    result = envelope_sweep.EnvelopeResult(grid, [c for c, _ in made], [r for _, r in made], 12.5)
    assert result.passed == 1 and result.pass_fraction == pytest.approx(1 / 3)
    worst, fail, codes = envelope_sweep.summary_grid(result)
    assert np.isnan(fail[1, 0])  # 50 N on 500 N/m: not run
    assert fail[0, 0] == 0 and fail[0, 1] == 1 and codes[0][1] == "F" and codes[1][1] == "U"
    assert worst[0, 0] == pytest.approx(0.1 / 0.34, abs=1e-4)  # settling 0.1 s of 0.3 + 2 mm / 50 mm/s (> 0.1 / 0.5 N)
    lines = envelope_sweep.report(result, "fig9")
    assert lines[0].startswith("envelope fig9: 1/3 cells pass (33.3 %)")
    assert "TRACKING_ERROR" in lines[1] and "never settles" in lines[2]
    table = envelope_sweep.write_csv(result, tmp_path / "envelope.csv")
    rows = list(csv.DictReader(table.open()))
    assert [r["pass"] for r in rows] == ["True", "False", "False"] and rows[1]["fault"] == "TRACKING_ERROR"
    plot = envelope_sweep.plot_heatmap(result, tmp_path / "heatmap-envelope.png", "fig9")
    assert plot.stat().st_size > 5000


def test_envelope_command_on_the_simulator(tmp_path, capsys):
    """`rtcontrol sweep --robust` on the Fig 9 cell itself (4700 N/m, 5 N, surface 9 mm, reference 2 mm past
    it): the shipped law meets the envelope there on a plant 30 % heavier, with 30 % stronger motors, 30 %
    more friction and 3x the F/T noise (the first robustness corner)."""
    from rtcontrol.cli.main import main

    code = main(["sweep", str(FIG9), "--config", str(CONFIG), "--robust", "--stiffness", "4700", "--force", "5",
                 "--surface", "9", "--ref-above", "2", "--workers", "1", "--quiet", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0
    assert out.startswith("robustness grid fig9-sponge-5N: 1/1 cells pass (100.0 %)"), out
    folder = next(tmp_path.glob("fig9-sponge-5N-robust-*"))
    rows = list(csv.DictReader((folder / "robust.csv").open()))
    assert len(rows) == 1 and rows[0]["pass"] == "True"
    assert rows[0]["plant"] == "mass_scale=1.3 motor_constant_scale=1.3 friction_scale=1.3 ft_noise_scale=3"
    assert float(rows[0]["steady_state_error_N"]) <= float(rows[0]["steady_state_bound_N"])
    assert (folder / "heatmap-robust.png").stat().st_size > 5000
    assert main(["sweep", str(FIG9), "--config", str(CONFIG), "--surface", "9", "--out", str(tmp_path)]) == 2
