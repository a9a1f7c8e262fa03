"""The controller and `hil-sim serve` as two processes (CAN over drivers.canbus_local on this
host, which has no SocketCAN; tests/vcan repeats this over real vcan in a VM): the Fig 9
experiment in lockstep gives the same summary and the same telemetry, cycle for cycle, as the
in-process run, since both are deterministic."""

from __future__ import annotations

from pathlib import Path

import pytest
from two_process_support import compare_runs

from hil_sim.spawn import local_config
from rtcontrol.run import CONFIG_DIR


@pytest.mark.timeout(300)
def test_fig9_across_processes_equals_the_in_process_run(tmp_path: Path) -> None:
    config = local_config(CONFIG_DIR, tmp_path / "config")
    local, remote, diff = compare_runs(config, tmp_path, 0.6)
    assert local["safety"]["completed"] and remote["safety"]["completed"]
    assert local["contact"]["time_s"] is not None  # contact and force control happened within the 0.6 s
    assert remote["timing"]["cycles"] == local["timing"]["cycles"]
    for section in ("force", "contact", "position", "orientation", "safety"):
        assert remote[section] == local[section], section
    assert diff is None, diff
