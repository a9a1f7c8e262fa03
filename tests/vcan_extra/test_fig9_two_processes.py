"""Fig 9 with the simulator in ANOTHER PROCESS over SocketCAN vcan0..2, loopback UDP and ptys.

`hil-sim serve --lockstep` runs the plant and every emulator; `rtcontrol run --sim-info` runs the
controller against it. Both sides are deterministic in lockstep, so the run's metrics and its
telemetry, every record of the whole run (start-up and stop included), must equal the in-process
run's, as over localcan on the host (tests/test_two_processes.py). A shortened Fig 9 (same scenario,
0.6 s with the sponge at 3 mm: contact at ~0.3 s and force control after it) keeps the emulated VM's run time bounded.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the shared two-process support
from two_process_support import compare_runs  # noqa: E402

from rtcontrol.core.paths import CONFIG_DIR  # noqa: E402


@pytest.fixture
def slow_sdo():
    """SDO answers come from another process in a slow (and maybe loaded) VM: canopen's 0.3 s is too short."""
    import canopen.sdo.client

    old = canopen.sdo.client.SdoClient.RESPONSE_TIMEOUT
    canopen.sdo.client.SdoClient.RESPONSE_TIMEOUT = 10.0
    yield
    canopen.sdo.client.SdoClient.RESPONSE_TIMEOUT = old


@pytest.mark.timeout(900)
def test_fig9_across_processes_equals_the_in_process_run(tmp_path: Path, slow_sdo) -> None:  # noqa: ANN001
    local, remote, diff = compare_runs(CONFIG_DIR, tmp_path, 0.6, surface_mm=3.0)  # shipped config: socketcan vcan0..2
    assert local["safety"]["completed"] and remote["safety"]["completed"]
    assert local["contact"]["time_s"] is not None
    assert remote["timing"]["cycles"] == local["timing"]["cycles"]
    for section in ("force", "contact", "position", "orientation", "safety"):
        assert remote[section] == local[section], section
    assert diff is None, diff
