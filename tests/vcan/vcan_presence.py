"""Whether SocketCAN vcan0..2 exist here, and the autouse fixture every cross-process SocketCAN test module uses.

The tests in tests/vcan and tests/vcan_extra (their conftest.py files import `vcan_present`) run where
vcan exists: a lab PC, or the VM of tests/vcan/vm.py. Elsewhere they skip with the reason, unless
RTCONTROL_VCAN=1 (set by the launcher, inside the VM and natively), which turns a missing vcan into a
failure: in CI the harness (tests/test_vcan_harness.py) runs them there and never lets them skip.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

CHANNELS = ("vcan0", "vcan1", "vcan2")  # the `can:` buses of config/devices.yaml


def vcan_missing(channels: tuple[str, ...] = CHANNELS) -> str | None:
    """None if SocketCAN works and every channel exists, else why not (with what to do)."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return f"no SocketCAN (AF_CAN) in this kernel: {exc}; run `python tests/vcan/vm.py`"
    missing = [c for c in channels if not Path(f"/sys/class/net/{c}").exists()]
    if missing:
        return f"no {', '.join(missing)} (ip link add dev vcan0 type vcan); run `python tests/vcan/vm.py`"
    return None


@pytest.fixture(scope="module", autouse=True)
def vcan_present() -> None:
    reason = vcan_missing()
    if reason is not None:
        if os.environ.get("RTCONTROL_VCAN") == "1":
            pytest.fail(f"RTCONTROL_VCAN=1 but {reason}")
        pytest.skip(reason)
