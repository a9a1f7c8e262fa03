"""Whether SocketCAN vcan0..2 exist here, and the autouse fixture every cross-process SocketCAN test module uses.

The tests in tests/vcan and tests/vcan_extra (their conftest.py files import `vcan_present`) run where
vcan exists: a lab PC, or the VM of tests/vcan/vm.py. Elsewhere they skip with the reason, unless
RTCONTROL_VCAN=1 (set by the launcher, inside the VM and natively), which turns a missing vcan into a
failure: in CI the harness (tests/test_vcan_harness.py) runs them there and never lets them skip.
"""

from __future__ import annotations

import os

import pytest

from hil_sim.spawn import vcan_missing  # the one check, shared with qualify and the drills


@pytest.fixture(scope="module", autouse=True)
def vcan_present() -> None:
    reason = vcan_missing()
    if reason is not None:
        if os.environ.get("RTCONTROL_VCAN") == "1":
            pytest.fail(f"RTCONTROL_VCAN=1 but {reason}")
        pytest.skip(reason)
