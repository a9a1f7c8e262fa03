"""rtcontrol.lab.tuning: the PSO, the gains file it writes, and scoring candidates on the lockstep simulator."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.control.control_law import ControlLaw
from rtcontrol.core import overlay
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.errors import ConfigError
from rtcontrol.lab import tuning
from rtcontrol.model.platform import Platform

CONFIG = Path(__file__).resolve().parents[1] / "config"
CONTROLLER = CONFIG / "controller.yaml"
TFILE = str(CONFIG / "tuning.yaml")
BAD = {"servo.kp_V_per_mm": 3.0, "servo.kd_V_s_per_mm": 0.15, "servo.ku": 0.6, "servo.ki_per_s": 0.0}


def _sphere(x: np.ndarray) -> list[float]:
    return [float(np.sum((row - 0.3) ** 2)) for row in x]


def test_pso_same_seed_same_result_and_converges_inside_bounds():
    lo, hi = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 2.0, 1.0])
    seen: list[np.ndarray] = []

    def cost(x: np.ndarray) -> list[float]:
        seen.append(x.copy())
        return _sphere(x)

    a = tuning.pso(cost, lo, hi, swarm=8, iterations=30, seed=7)
    b = tuning.pso(_sphere, lo, hi, swarm=8, iterations=30, seed=7)
    c = tuning.pso(_sphere, lo, hi, swarm=8, iterations=30, seed=8)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1] and a[2] == b[2]
    assert not np.array_equal(a[0], c[0])
    assert a[1] < 1e-3 and np.allclose(a[0], 0.3, atol=0.05)
    assert all(h2 <= h1 for h1, h2 in zip(a[2], a[2][1:], strict=False))  # the best never gets worse
    every = np.concatenate(seen)
    assert (every >= lo).all() and (every <= hi).all()
    assert len(seen) == 30


def test_pso_starts_one_particle_at_the_start_point():
    lo, hi = np.zeros(2), np.ones(2)
    first: list[np.ndarray] = []
    tuning.pso(lambda x: first.append(x.copy()) or _sphere(x), lo, hi, swarm=4, iterations=1, seed=0,
             start=np.array([0.25, 2.0]))
    assert np.array_equal(first[0][0], [0.25, 1.0])  # clamped into the bounds


def test_pso_resumed_from_its_state_ends_where_an_uninterrupted_run_does():
    lo, hi = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 2.0, 1.0])
    full = tuning.pso(_sphere, lo, hi, swarm=6, iterations=15, seed=5)
    states: list[dict] = []
    tuning.pso(_sphere, lo, hi, swarm=6, iterations=15, seed=5,
               on_state=lambda st: states.append(json.loads(json.dumps(st))))  # as the checkpoint file holds it
    assert [st["iteration"] for st in states] == list(range(15))
    for k in (0, 4, 13):
        resumed = tuning.pso(_sphere, lo, hi, swarm=6, iterations=15, seed=5, resume=states[k])
        assert np.array_equal(resumed[0], full[0]) and resumed[1] == full[1] and resumed[2] == full[2]


def test_quantize_and_with_gains():
    assert tuning.quantize(17.99312345, 5) == 17.993
    data = tuning.load_controller(CONTROLLER)
    out = tuning.with_gains(data, {"servo.kp_V_per_mm": 20.0})
    assert out["servo"]["kp_V_per_mm"] == 20.0
    assert data["servo"]["kp_V_per_mm"] != 20.0  # a copy
    with pytest.raises(ConfigError, match="nosuch"):
        tuning.with_gains(data, {"nosuch.k": 1.0})


def test_written_gains_load_as_a_controller_config(tmp_path):
    gains = {"servo.kp_V_per_mm": 21.5, "servo.kd_V_s_per_mm": 0.031, "servo.ku": 1.2, "servo.ki_per_s": 3.25,
             "force_law.k_f": 12.0}
    result = tuning.TuneResult(gains, 200.0, dict(gains), 900.0, [900.0, 200.0], 12, 1.0, [])
    rec = tuning.record(result, seed=3, swarm=2, iterations=2, executor="process, 1 worker(s)",
                      controller=str(CONTROLLER), tuning_file="t.yaml", force_gains=True)
    out = tuning.write_gains(tmp_path / "gains.yaml", CONTROLLER, result, rec)
    law = ControlLaw.from_yaml(Platform.from_yaml(CONFIG / "platform.yaml"), out)
    assert (law.servo.kp, law.servo.kd, law.servo.ku, law.servo.ki) == (21.5, 0.031, 1.2, 3.25)
    assert law.force_law.k_f == 12.0
    text = out.read_text()
    assert "# seed: 3" in text  # the record header
    assert overlay.load(out) == overlay.apply(overlay.load(CONTROLLER), gains)  # every other value the source's
    meta = load_yaml(tmp_path / "gains.yaml.meta.yaml").section("tuning")
    assert meta.number("cost") == 200.0 and meta.integer("seed") == 3


def test_tuning_config_errors_name_the_key(tmp_path):
    good = load_yaml(CONFIG / "tuning.yaml").data
    cfg = tuning.TuningConfig.from_section(Section(good, TFILE, ""))
    assert [p.key for p in cfg.servo_params] == ["servo.kp_V_per_mm", "servo.kd_V_s_per_mm", "servo.ku",
                                                 "servo.ki_per_s"]
    bad = dict(good, servo_gains={"servo.kp_V_per_mm": [5.0, 1.0]})
    with pytest.raises(ConfigError, match=r"servo_gains\.servo\.kp_V_per_mm.*low < high"):
        tuning.TuningConfig.from_section(Section(bad, TFILE, ""))
    bad = dict(good, servo_gains={"impedance.mass_kg": [0.5, 2.0]})
    with pytest.raises(ConfigError, match="servo.<key> or force_law.<key>"):
        tuning.TuningConfig.from_section(Section(bad, TFILE, ""))
    bad = dict(good, scenarios=[{"name": "x", "experiment": {"duration_s": -1, "reference": {}}}])
    with pytest.raises(ConfigError, match="duration_s"):
        tuning.TuningConfig.from_section(Section(bad, TFILE, ""))


def test_executor_errors(monkeypatch):
    with pytest.raises(tuning.TuningError, match="unknown executor"):
        tuning.Executor("slurm")
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(tuning.TuningError, match="pip install"):
        tuning.Executor("ray")
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    with pytest.raises(tuning.TuningError, match="pip install"):
        tuning.Executor("dask")


# --- on the simulator (short scenarios) ----------------------------------------------------------
def _short_config() -> tuning.TuningConfig:
    cfg = tuning.TuningConfig.from_yaml(CONFIG / "tuning.yaml")
    step = dataclasses.replace(cfg.scenarios[0], experiment={"name": "step", "duration_s": 0.15,
                                                             "reference": {"pose": {"z_mm": 1.0}}})
    return dataclasses.replace(cfg, scenarios=(step,))


PATHS = tuning.Paths(str(CONTROLLER), str(CONFIG))


def test_evaluate_is_deterministic_and_ranks_a_bad_gain_set_worse():
    cfg = _short_config()
    sc = cfg.scenarios[0]
    shipped = tuning.evaluate({}, sc, PATHS)
    again = tuning.evaluate({}, sc, PATHS)
    bad = tuning.evaluate(BAD, sc, PATHS)
    assert shipped == again
    assert shipped["completed"] and math.isfinite(shipped["leg_rms_um"])
    # a 1 mm step over 0.15 s: the RMS leg error is a sizeable part of the step, and a slow servo's is larger
    assert 50.0 < shipped["leg_rms_um"] < 1000.0
    assert tuning.servo_cost(bad, cfg.penalty_um) > 1.2 * tuning.servo_cost(shipped, cfg.penalty_um)


def test_a_worker_process_gives_the_inline_result():
    sc = dataclasses.replace(_short_config().scenarios[0], experiment={"name": "s", "duration_s": 0.05,
                                                                       "reference": {"pose": {"z_mm": 0.5}}})
    inline = tuning.evaluate({"servo.kp_V_per_mm": 15.0}, sc, PATHS)
    with tuning.Executor("process", 2) as ex:
        pooled = ex.map(tuning.evaluate, [({"servo.kp_V_per_mm": 15.0}, sc, PATHS)])
    assert pooled == [inline]


def test_tune_improves_a_bad_start_and_repeats_with_the_seed(tmp_path):
    cfg = _short_config()
    bad = tmp_path / "bad.yaml"
    overlay.overlay_file(CONTROLLER, bad, BAD)
    paths = tuning.Paths(str(bad), str(CONFIG))
    a = tuning.tune(paths, cfg, swarm=3, iterations=2, seed=11, progress=False)
    b = tuning.tune(paths, cfg, swarm=3, iterations=2, seed=11, progress=False)
    assert a.start_gains == BAD
    assert a.cost < a.start_cost
    assert (a.gains, a.cost, a.history) == (b.gains, b.cost, b.history)
    assert all(cfg.servo_params[i].lo <= v <= cfg.servo_params[i].hi for i, v in enumerate(a.gains.values()))


def test_total_cost_adds_weighted_force_terms_and_penalties():
    cfg = tuning.TuningConfig.from_yaml(CONFIG / "tuning.yaml")
    servo = tuning.Scenario("s", "servo", {})
    force = tuning.Scenario("f", "force", {}, bounds=cfg.bounds)
    ok = {"leg_rms_um": 100.0, "completed": True, "fraction_run": 1.0}
    b = cfg.bounds
    at_bounds = {"completed": True, "force": {"overshoot_N": b.overshoot_N, "settling_time_s": b.settling_time_s,
                                             "steady_state_error_N": b.steady_state_error_N}}
    assert tuning.total_cost([ok], [servo], cfg) == 100.0
    assert tuning.total_cost([ok, at_bounds], [servo, force], cfg) == pytest.approx(100.0 + 3 * cfg.force_weight_um)
    half = dict(ok, completed=False, fraction_run=0.5)
    assert tuning.total_cost([half], [servo], cfg) == pytest.approx(100.0 + 1.5 * cfg.penalty_um)
    unsettled = {"completed": True, "force": dict(at_bounds["force"], settling_time_s=None)}
    assert tuning.total_cost([ok, unsettled], [servo, force], cfg) == pytest.approx(100.0 + 2 * cfg.force_weight_um
                                                                                  + cfg.penalty_um)


class _InterruptAfter(tuning.Executor):
    """Inline, but Ctrl-C arrives during swarm evaluation `n` (0-based), as a user's would."""

    def __init__(self, n: int) -> None:
        super().__init__("process", 1)
        self.n, self.calls = n, 0

    def map(self, fn, args, on_done=None):  # noqa: ANN001, ANN201
        if self.calls == self.n:
            raise KeyboardInterrupt
        self.calls += 1
        return super().map(fn, args, on_done)


def test_an_interrupted_tune_resumed_from_its_checkpoint_ends_with_the_uninterrupted_gains(tmp_path):
    cfg = _short_config()
    bad = tmp_path / "bad.yaml"
    overlay.overlay_file(CONTROLLER, bad, BAD)
    paths = tuning.Paths(str(bad), str(CONFIG))
    kw = {"swarm": 3, "iterations": 3, "seed": 11, "progress": False}
    full = tuning.tune(paths, cfg, **kw)
    ck = tmp_path / "gains.yaml.checkpoint.json"
    with pytest.raises(KeyboardInterrupt):
        tuning.tune(paths, cfg, executor=_InterruptAfter(2), checkpoint=ck, **kw)
    saved = json.loads(ck.read_text())
    assert saved["pso"]["iteration"] == 1 and not list(tmp_path.glob(".*.tmp"))  # two evaluations kept, whole
    resumed = tuning.tune(paths, cfg, checkpoint=ck, resume=ck, **kw)
    assert (resumed.gains, resumed.cost, resumed.history) == (full.gains, full.cost, full.history)
    assert (resumed.start_cost, resumed.evaluations, resumed.details) == (full.start_cost, full.evaluations,
                                                                         full.details)
    assert json.loads(ck.read_text())["pso"]["iteration"] == 2
    # a checkpoint of another run is refused before anything runs; so is resuming a finished one unchanged
    with pytest.raises(tuning.TuningError, match="seed"):
        tuning.tune(paths, cfg, resume=ck, **dict(kw, seed=12))
    with pytest.raises(tuning.TuningError, match="adds none"):
        tuning.tune(paths, cfg, resume=ck, **kw)


def test_the_record_names_the_executors_real_worker_count(monkeypatch):
    assert tuning.Executor("process", 1).describe() == "process, 1 worker(s)"
    with tuning.Executor("process", 3) as ex:
        assert ex.workers == 3 and ex.describe() == "process, 3 worker(s)"

    class Client:  # an external dask cluster: 2 workers of 4 threads, whatever --workers says
        def __init__(self, address=None, **kw):  # noqa: ANN001
            self.address = address

        def nthreads(self) -> dict[str, int]:
            return {"tcp://a:1": 4, "tcp://b:1": 4}

        def close(self) -> None:
            pass

    monkeypatch.setitem(sys.modules, "dask.distributed", types.SimpleNamespace(Client=Client))
    with tuning.Executor("dask", 2, "tcp://head:8786") as ex:
        assert ex.workers == 8 and ex.describe() == "dask, 8 worker thread(s) on the cluster"
    ray = types.SimpleNamespace(is_initialized=lambda: True, cluster_resources=lambda: {"CPU": 24.0})
    monkeypatch.setitem(sys.modules, "ray", ray)
    with tuning.Executor("ray", 2, "ray://head:10001") as ex:
        assert ex.workers == 24 and ex.describe() == "ray, 24 CPU(s) on the cluster"


def test_tune_cli_names_the_checkpoint_on_ctrl_c_and_passes_resume(tmp_path, monkeypatch, capsys):
    from rtcontrol.cli.main import main

    calls: list[dict] = []

    def fake_tune(paths, cfg, **kw):  # noqa: ANN001, ANN202
        calls.append(kw)
        Path(kw["checkpoint"]).write_text("{}")
        raise KeyboardInterrupt

    monkeypatch.setattr(tuning, "tune", fake_tune)
    out = tmp_path / "g.yaml"
    argv = ["tune", "--config", str(CONFIG), "--workers", "1", "--quiet", "--out", str(out)]
    assert main(argv) == 130
    ck = tmp_path / "g.yaml.checkpoint.json"
    assert calls[0]["checkpoint"] == ck and calls[0]["resume"] is None
    assert f"--resume {ck}" in capsys.readouterr().err
    assert main([*argv, "--resume", str(ck)]) == 130
    assert calls[1]["resume"] == str(ck) and calls[1]["checkpoint"] == ck


def test_force_gains_are_refused_under_the_scheduled_law(tmp_path, capsys):
    """k_f and k_int_per_s only act under kind: paper: tuning them for the shipped (scheduled) law is refused
    before any run, by the library and by the command line (exit 2, the file and key named)."""
    cfg = tuning.TuningConfig.from_yaml(TFILE)
    paths = tuning.Paths(str(CONTROLLER), str(CONFIG))
    assert load_yaml(CONTROLLER).data["force_law"]["kind"] == "scheduled"
    with pytest.raises(tuning.TuningError, match=r"force_law\.kind is 'scheduled'.*only kind: paper"):
        tuning.tune(paths, cfg, force_gains=True, swarm=2, iterations=1, executor=tuning.Executor("process", 1))
    from rtcontrol.cli.main import main

    out = tmp_path / "g.yaml"
    assert main(["tune", "--config", str(CONFIG), "--force-gains", "--out", str(out), "--workers", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "controller.yaml" in err and "force_law.kind" in err and not out.exists()
