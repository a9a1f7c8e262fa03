"""Fig 9 with the simulator in ANOTHER PROCESS over SocketCAN vcan0..2, loopback UDP and ptys.

`hil-sim serve --lockstep` runs the plant and every emulator; `rtcontrol run --sim-info` runs the
controller against it. Both sides are deterministic in lockstep, so the run's metrics must equal
the in-process run's to the last digit. A shortened Fig 9 (same scenario, 0.6 s: contact at
~0.26 s and force control after it) keeps the emulated VM's run time bounded.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rtcontrol.run import run_experiment

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "config"
REQUIRED = os.environ.get("RTCONTROL_VCAN") == "1"


def _vcan_missing() -> str | None:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return f"no SocketCAN (AF_CAN) in this kernel: {exc}; run `python tests/vcan/vm.py`"
    missing = [c for c in ("vcan0", "vcan1", "vcan2") if not Path(f"/sys/class/net/{c}").exists()]
    return f"no {', '.join(missing)}; run `python tests/vcan/vm.py`" if missing else None


@pytest.fixture(scope="module", autouse=True)
def _vcan_present():
    reason = _vcan_missing()
    if reason is not None:
        if REQUIRED:
            pytest.fail(f"RTCONTROL_VCAN=1 but {reason}")
        pytest.skip(reason)


def short_fig9(tmp: Path) -> Path:
    text = (CONFIG / "experiments" / "fig9-sponge-5N.yaml").read_text().replace("duration_s: 1.5", "duration_s: 0.6")
    path = tmp / "fig9-short.yaml"
    # keep the experiment's relative references to the shipped config folder
    path.write_text(text + f"\nplatform: {CONFIG / 'platform.yaml'}\ncontroller: {CONFIG / 'controller.yaml'}\n")
    return path


METRICS = (("force", "overshoot_N"), ("force", "settling_time_s"), ("force", "steady_state_error_N"),
           ("contact", "time_s"), ("position", "steady_state_error_um"), ("orientation", "steady_state_error_udeg"))


@pytest.mark.timeout(800)
def test_fig9_across_processes_equals_the_in_process_run(tmp_path: Path) -> None:
    exp = short_fig9(tmp_path)
    local = run_experiment(exp, tmp_path / "local", plot=False).summary
    info = tmp_path / "sim.json"
    sim = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", "--lockstep", "--config", str(CONFIG),
                            "--experiment", str(exp), "--info", str(info)], cwd=REPO,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not info.exists() and time.monotonic() < deadline and sim.poll() is None:
            time.sleep(0.2)
        assert info.exists(), f"hil-sim serve did not start: {sim.stderr.read() if sim.poll() is not None else ''}"
        time.sleep(0.5)
        remote = run_experiment(exp, tmp_path / "remote", plot=False, sim_info=json.loads(info.read_text())).summary
    finally:
        sim.terminate()
        try:
            sim.wait(30)
        except subprocess.TimeoutExpired:
            sim.kill()
    assert remote["safety"]["completed"] and local["safety"]["completed"]
    for section, key in METRICS:
        assert remote[section][key] == local[section][key], (section, key, remote[section][key], local[section][key])
    assert remote["timing"]["cycles"] == 600  # one record per cycle of the 0.6 s experiment
