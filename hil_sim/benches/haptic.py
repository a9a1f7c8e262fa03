"""Hot-path figures of the haptic bridge driver (drivers.haptic) for `rtcontrol bench --json`."""

from __future__ import annotations

import os
import time
import tty

from drivers.haptic import MSG_POSE, POSE, HapticBridge, HapticConfig
from drivers.haptic_mapping import HapticMapping, HapticMappingParams
from drivers.serialframe import encode_frame


def bench() -> dict[str, float]:
    """Hot-path figures (median µs, 2000 calls): mapping update, and a full step parsing one POSE on a pty."""
    params = HapticMappingParams()
    mapping = HapticMapping(params)
    q = [0.999, 0.01, 0.02, 0.03]
    upd = []
    for i in range(2000):
        pos = [i * 0.01, 0.0, -i * 0.01]
        t0 = time.perf_counter_ns()
        mapping.update(pos, q, 1, 0.001)
        upd.append(time.perf_counter_ns() - t0)
    master, slave = os.openpty()
    tty.setraw(slave)
    bridge = HapticBridge(HapticConfig(port=os.ttyname(slave), pose_timeout_ms=1e9))
    steps = []
    try:
        bridge.open()
        for i in range(2000):
            os.write(master, encode_frame(MSG_POSE, i, POSE.pack(i, i, 0, -i, 32000, 300, 200, 100, 1, 1, 0)))
            deadline = time.monotonic() + 1.0
            while bridge.port._poller.poll(0) == [] and time.monotonic() < deadline:
                pass  # wait for the pty to deliver; time only the step that finds the frame
            t0 = time.perf_counter_ns()
            bridge.step(i, 0.001, 1.0, 2.0, 3.0)
            steps.append(time.perf_counter_ns() - t0)
            os.read(master, 4096)
    finally:
        bridge.close()
        os.close(master)
        os.close(slave)
    upd.sort()
    steps.sort()
    return {"haptic_mapping_update_us": upd[1000] / 1000, "haptic_step_pose_us": steps[1000] / 1000}
