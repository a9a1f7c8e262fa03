"""Hot-path figures of the Net F/T driver (drivers.netft) for `rtcontrol bench --json`.

ft_read_us: one control period's read() with one new record queued (drain, unpack, sequence check,
calibrate, gravity compensation for a tilted pose, frame transform, Butterworth filter).
ft_read_idle_us: read() when nothing arrived (the BlockingIOError path, ageing, filter).
ft_unpack_us: the bare 36-byte struct unpack_from.
Medians in microseconds via time.perf_counter_ns; the records travel over real loopback UDP.
"""

from __future__ import annotations

import math
import statistics
import time

from drivers.netft import rdt
from drivers.netft.config import FilterConfig, NetFTConfig
from drivers.netft.driver import NetFTSensor
from hil_sim.netft_emulator import NetFTEmulator  # the emulator is the sensor here
from rtcontrol.model.platform_params import FtMount


def bench(n: int = 2000) -> dict[str, float]:
    mount = FtMount((0.0, 0.0, 0.015), (0.0, 0.0, math.radians(30)), (130.0,) * 3, (10.0,) * 3, 0.12, (0, 0, 0.03))
    wrench = (1.0, -2.0, 5.0, 0.01, 0.02, -0.03)
    orientation = (0.01, -0.02, 0.03)
    with NetFTEmulator(lambda: wrench, http_port=None) as emu:
        host, port = emu.address
        cfg = NetFTConfig(
            host=host, port=port, counts_per_force=1e6, counts_per_torque=1e6, bias_on_start="none",
            filter=FilterConfig("butterworth2", 100.0), timeout_periods=1_000_000,
        )  # fmt: skip
        with NetFTSensor(cfg, mount) as drv:
            drv.start()
            emu.wait_for_client(5.0)
            clock = time.perf_counter_ns
            fresh, idle = [], []
            for _ in range(n):
                emu.publish()
                drv.wait(1.0)
                t0 = clock()
                drv.read(orientation)
                t1 = clock()
                drv.read(orientation)
                t2 = clock()
                fresh.append(t1 - t0)
                idle.append(t2 - t1)
    buf = rdt.pack_record(1, 2, 0, (1, 2, 3, 4, 5, 6))
    unpack_from = rdt.RECORD.unpack_from
    parse = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        unpack_from(buf)
        parse.append(time.perf_counter_ns() - t0)
    return {
        "ft_read_us": statistics.median(fresh) / 1000.0,
        "ft_read_idle_us": statistics.median(idle) / 1000.0,
        "ft_unpack_us": statistics.median(parse) / 1000.0,
    }


if __name__ == "__main__":
    print(bench())
