"""The cross-process SocketCAN tests (tests/vcan) run where vcan exists: natively, or in a VM booted here.

The host kernel of dev/CI machines has no AF_CAN, so tests/vcan skips in this suite; this test runs
them through tests/vcan/vm.py and requires that they actually ran and passed. If no VM can boot here
it fails (the launcher exits non-zero with the cause), never skips.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# tests in tests/vcan: cross-process CAN x3, can.log. Only what needs a kernel CAN stack runs in the VM;
# Fig 9 across processes is tests/test_two_processes.py over localcan here, over vcan by hand (tests/vcan_extra).
VCAN_TESTS = 4


@pytest.mark.vcan_vm
@pytest.mark.timeout(900)
def test_cross_process_socketcan_tests_pass_where_vcan_exists():
    cmd = [sys.executable, "tests/vcan/vm.py", "--timeout", "840", "--",
           ".venv/bin/python", "-m", "pytest", "-q", "--durations=0", "tests/vcan"]  # fmt: skip
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=880)
    out = r.stdout + r.stderr
    assert r.returncode == 0, f"vcan run failed (exit {r.returncode}):\n{out[-6000:]}"
    summary = re.search(r"^=*\s*(\d+) passed(.*) in [\d.]+s", out, re.MULTILINE)
    assert summary, f"no pytest summary line in the vcan run:\n{out[-3000:]}"
    assert int(summary.group(1)) == VCAN_TESTS and "skipped" not in summary.group(2), summary.group(0)
