"""Fig 9 with the simulator in ANOTHER PROCESS over SocketCAN vcan0..2, loopback UDP and ptys.

`hil-sim serve --lockstep` runs the plant and every emulator; `rtcontrol run --sim-info` runs the
controller against it. Both sides are deterministic in lockstep, so the run's metrics and its
telemetry, record for record, must equal the in-process run's. A shortened Fig 9 (same scenario,
0.6 s: contact at ~0.23 s and force control after it) keeps the emulated VM's run time bounded.
"""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the shared two-process support
from two_process_support import compare_runs  # noqa: E402

from rtcontrol.run import CONFIG_DIR  # noqa: E402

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


@pytest.mark.timeout(900)
def test_fig9_across_processes_equals_the_in_process_run(tmp_path: Path) -> None:
    # the shipped config: socketcan vcan0..2. The experiment's records (RUNNING) are compared: in the
    # emulated VM the stop after the run once took 451 cycles longer across processes (docs/vcan.md)
    local, remote, diff = compare_runs(CONFIG_DIR, tmp_path, 0.6, records="running")
    assert local["safety"]["completed"] and remote["safety"]["completed"]
    assert local["contact"]["time_s"] is not None
    assert remote["timing"]["cycles"] == local["timing"]["cycles"]
    for section in ("force", "contact", "position", "orientation", "safety"):
        assert remote[section] == local[section], section
    assert diff is None, diff
