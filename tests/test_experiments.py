"""The paper's experiments in lockstep HIL through the real drivers and wire protocols.

Bounds from the control-loop issue, asserted on each run's summary.json, with the shipped config
and no per-scenario tuning.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.runs.plot import load_csv
from rtcontrol.runs.run import run_experiment

EXPERIMENTS = Path(__file__).resolve().parents[1] / "config" / "experiments"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Each scenario once per test session (every run is deterministic)."""
    out = tmp_path_factory.mktemp("runs")
    cache: dict = {}

    def get(name: str) -> tuple[dict, Path]:
        if name not in cache:
            result = run_experiment(EXPERIMENTS / f"{name}.yaml", out)
            summary = json.loads((result.folder / "summary.json").read_text())
            cache[name] = (summary, result.folder)
        return cache[name]

    return get  # type: ignore[return-value]


def assert_completed(s: dict) -> None:
    assert s["safety"]["completed"], s["safety"]
    assert s["safety"]["events"] == [], s["safety"]
    # the only start-up event allowed: the e-stop chain latched until its first heartbeat, cleared by the reset
    kinds = [e["kind"] for e in s["safety"]["startup_events"]]
    assert all(k == "ESTOP_LINK" for k in kinds), kinds


def test_fig9_sponge_5N(runs) -> None:  # noqa: ANN001
    s, folder = runs("fig9-sponge-5N")
    assert_completed(s)
    f = s["force"]
    assert f["overshoot_N"] <= 0.5
    assert f["settling_time_s"] is not None and f["settling_time_s"] <= 0.1
    assert f["steady_state_error_N"] <= 0.05
    for name in ("telemetry.csv", "can.log", "plot.png", "summary.json", "config/experiment.yaml"):
        assert (folder / name).exists(), name
    assert s["timing"]["mode"] == "lockstep" and s["timing"]["wakeup_latency_us"]["p50"] is None  # no deadlines


@pytest.mark.parametrize("name", ["fig10-sponge-10N", "fig18-spring-2300", "fig19-spring-5000"])
def test_other_objects_and_forces(runs, name: str) -> None:  # noqa: ANN001
    s, _ = runs(name)
    assert_completed(s)
    f = s["force"]
    assert f["overshoot_N"] <= 0.5
    assert f["settling_time_s"] is not None and f["settling_time_s"] <= 0.3
    assert f["steady_state_error_N"] <= 0.05


def test_fig17_leaves_contact_without_spike(runs) -> None:  # noqa: ANN001
    s, folder = runs("fig17-leave-contact")
    assert_completed(s)
    cols = load_csv(folder / "telemetry.csv")
    running = cols["state"] == 3
    force, ref = cols["force_N"][running], cols["force_ref_N"][running]
    t = cols["t_s"][running] - cols["t_s"][running][0]
    assert np.max(force) <= np.max(ref) + 0.5  # no spike above the reference
    # it was in force control, then left the object and ended in free space
    held = (t > 0.9) & (t < 1.2)
    assert np.all(np.abs(force[held] - 10.0) < 0.5)
    assert np.all(force[t > 2.0] < 0.3)
    assert cols["meas_z"][running][-1] - cols["meas_z"][0] < 0.5e-3


def test_free_space_precision(runs) -> None:  # noqa: ANN001
    s, _ = runs("free-space-precision")
    assert_completed(s)
    assert s["contact"]["time_s"] is None
    assert s["position"]["steady_state_error_um"] <= 0.5


def test_haptic_teleoperation_moves_the_platform_and_feeds_force_back(tmp_path: Path) -> None:
    from rtcontrol.core.paths import CONFIG_DIR
    from rtcontrol.runs.session import SimSession
    from rtcontrol.runs.setup import Setup

    s = Setup.load(EXPERIMENTS / "haptic-teleoperation.yaml", CONFIG_DIR)
    (tmp_path / "config").mkdir()
    session = SimSession(s, tmp_path)
    try:
        assert session.prepare()
        loop, sim = session.loop, session.simulator
        peak_z, peak_force = -1.0, 0.0
        loop.command("start", s.experiment)
        for _ in range(int(s.experiment.duration_s / s.law.dt)):
            loop.step()
            peak_z = max(peak_z, loop.law.measured_pose[2] - float(s.platform.home[2]))
            peak_force = max(peak_force, loop.force)
        feedback = [f for f in sim.haptic.forces if f[4]]  # frames with the enable flag
    finally:
        session.close()
    # stylus +100 mm at scale 0.1 -> platform +10 mm, 1 mm into the 4700 N/m sponge
    assert 9.5e-3 < peak_z < 10.5e-3
    assert 3.0 < peak_force < 6.0
    # the operator felt it: scale 0.2 -> about 1 N, pushing the stylus down (-z)
    assert feedback and min(f[3] for f in feedback) < -0.6
    assert all(abs(f[1]) <= 3.0 and abs(f[2]) <= 3.0 and abs(f[3]) <= 3.0 for f in feedback)
