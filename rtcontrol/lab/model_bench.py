"""Hot-path figures of the platform model: IK, warm FK and one cycle's control-law maths."""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path

from rtcontrol.control.control_law import ControlLaw
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import ForwardTracker, Platform

CONFIG = CONFIG_DIR


def median_us(fn: Callable[[int], object], calls: int) -> float:
    """Median wall time of fn(i) over `calls` calls, in microseconds (each call timed alone)."""
    clock = time.perf_counter_ns
    samples = []
    for i in range(calls):
        t0 = clock()
        fn(i)
        samples.append(clock() - t0)
    return statistics.median(samples) / 1000.0


def trajectory(platform: Platform, n: int) -> list[list[float]]:
    """A smooth 1 kHz trajectory through the workspace (circle in x-y, bobbing z, small tilts)."""
    out = []
    for i in range(n):
        t = i * 1e-3
        out.append([
            0.01 * math.sin(2 * t), 0.01 * math.cos(2 * t), platform.geometry.home_height + 0.005 * math.sin(3 * t),
            0.02 * math.sin(t), 0.02 * math.cos(1.3 * t), 0.03 * math.sin(0.7 * t),
        ])  # fmt: skip
    return out


def bench(calls: int = 2000, config_dir: Path = CONFIG) -> dict[str, float]:
    platform = Platform.from_yaml(config_dir / "platform.yaml")
    poses = trajectory(platform, calls + 1)
    lengths = [platform.inverse_list(p) for p in poses]
    ik_us = median_us(lambda i: platform.inverse_list(poses[i]), calls)
    # FK as the cycle runs it: warm from the previous cycle's pose and Jacobian (ForwardTracker)
    tracker = ForwardTracker(platform, poses[0])
    fk_warm_us = median_us(lambda i: tracker.update(lengths[i + 1]), calls)
    # the stateless Platform.forward, warm-started from the previous pose only
    fk_warm_stateless_us = median_us(lambda i: platform.forward_list(lengths[i + 1], poses[i]), calls)

    law = ControlLaw.from_yaml(platform, config_dir / "controller.yaml")
    law.reset(poses[0])
    rates = [0.0] * 6

    def cycle(i: int) -> None:
        force = 4.0 + 2.0 * math.sin(i * 0.01)  # in contact, force around its reference
        law.estimate_pose(lengths[i])
        law.step(poses[i], 5.0, lengths[i], rates, force)

    control_law_us = median_us(cycle, calls)
    return {"ik_us": ik_us, "fk_warm_us": fk_warm_us, "fk_warm_stateless_us": fk_warm_stateless_us,
            "control_law_us": control_law_us}
