"""`rtcontrol run --sim --wallclock`: the same experiment in real time, the embedded simulator inline.

A subprocess (the real-time settings are applied to the whole process), on a test config at 500 Hz
(the wall-clock drills' rate: this 2-core machine holds it with the simulator inline; at 250 Hz the
1 kHz gains fault on Fig 9's impact) that tolerates long overrun streaks. No assertion depends on the
machine's speed: the run happened on the wall clock, finished, and left its folder.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rtcontrol.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]


def _config(folder: Path) -> Path:
    cfg = folder / "config"
    shutil.copytree(ROOT / "config", cfg)
    ctl = (cfg / "controller.yaml").read_text()
    for pattern, value in ((r"(?m)^rate_hz: .*$", "rate_hz: 500"), (r"(?m)^  cpu: .*$", "  cpu: null"),
                           (r"(?m)^  dma_latency: .*$", "  dma_latency: false"),
                           (r"(?m)^  overruns_in_a_row: .*$", "  overruns_in_a_row: 200"),
                           # a 100 ms stall of this shared machine is not what this test is about
                           (r"(?m)^  feedback_timeout_periods: .*$", "  feedback_timeout_periods: 50")):
        ctl, n = re.subn(pattern, value, ctl)
        assert n == 1, pattern
    (cfg / "controller.yaml").write_text(ctl)
    return cfg


def test_wallclock_run_measures_wakeups_and_leaves_the_run_folder(tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    out = tmp_path / "runs"
    proc = subprocess.run(
        [sys.executable, "-m", "rtcontrol.cli", "run", "--sim", "--wallclock", "--json", "--config", str(cfg),
         "--out", str(out), str(cfg / "experiments" / "fig9-sponge-5N.yaml")],
        capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode in (0, 1), proc.stderr[-2000:]
    summary = json.loads(proc.stdout)
    t = summary["timing"]
    assert t["mode"] == "wallclock"
    assert t["wakeup_latency_us"]["p50"] is not None  # measured against absolute deadlines (lockstep has none)
    assert summary["safety"]["completed"], summary["safety"]
    assert t["cycles"] >= int(1.5 * 500)  # the RUNNING cycles: the whole experiment
    (folder,) = out.iterdir()
    for name in ("telemetry.csv", "can.log", "plot.png", "summary.json", "config/controller.yaml"):
        assert (folder / name).exists(), name
    assert summary["contact"]["time_s"] is not None, "the platform reached the object"
    # one time base: one SYNC a cycle, so the SYNCs can.log has before t = 0 are the cycles before the start
    # (can.log keeps the simulator's clock; time_base places it), give or take a wake-up's lateness
    tb = summary["time_base"]
    syncs = [float(line.split()[0][1:-1]) - tb["can_log_t0_s"] for line in (folder / "can.log").read_text().splitlines()
             if " can0 080#" in line]
    before = sum(t < -tb["dt_s"] / 2 for t in syncs)
    assert abs(before - (tb["t0_cycle"] - 1)) <= 2, (before, tb)
    assert (folder / "run.mcap").stat().st_size > 0


def test_lockstep_and_wallclock_exclude_each_other() -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["run", "--sim", "--lockstep", "--wallclock", "x.yaml"])
    assert info.value.code == 2
