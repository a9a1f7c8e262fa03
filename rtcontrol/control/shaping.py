"""Reference shaping: every move starts from the measured pose, each axis is rate-limited."""

from __future__ import annotations

import math
from collections.abc import Sequence


class RateLimiter:
    """Per-axis slew limit on a 6-vector pose reference (m/s on x, y, z; rad/s on the angles)."""

    def __init__(self, max_speed: float, max_rate: float, dt: float) -> None:
        self.steps = [max_speed * dt] * 3 + [max_rate * dt] * 3
        self.value = [0.0] * 6

    @classmethod
    def from_section(cls, s, dt: float) -> RateLimiter:  # noqa: ANN001 - rtcontrol.core.config.Section
        s.reject_unknown({"max_speed_mm_per_s", "max_rate_deg_per_s"})
        speed = s.number("max_speed_mm_per_s", gt=0) / 1000.0
        return cls(speed, math.radians(s.number("max_rate_deg_per_s", gt=0)), dt)

    def reset(self, pose: Sequence[float]) -> None:
        for k in range(6):
            self.value[k] = float(pose[k])

    def step(self, target: Sequence[float]) -> list[float]:
        v, steps = self.value, self.steps
        for k in range(6):
            d = target[k] - v[k]
            s = steps[k]
            v[k] += s if d > s else (-s if d < -s else d)
        return v
