"""Reference shaping: every move starts from the measured pose, each axis is rate-limited and, when an
acceleration limit is configured, acceleration-limited as well.

With the rate limit alone a step becomes a ramp whose velocity jumps at both ends; the leg servos then
overshoot the end of the ramp by the lag they carried (tens of um on a 40 mm move at 40 mm/s, enough to
trip the workspace limit when the move ends at its edge). With `max_accel_mm_per_s2` (and its angular
twin) each axis follows a trapezoidal velocity profile instead: it accelerates at most at the limit,
and decelerates so that it arrives at the target with zero velocity (the braking distance is that of
the discrete profile, so it never passes the target).
"""

from __future__ import annotations

import math
from collections.abc import Sequence


class RateLimiter:
    """Per-axis slew limit on a 6-vector pose reference (m/s on x, y, z; rad/s on the angles), with an
    optional acceleration limit (m/s^2, rad/s^2; inf: none, the reference's velocity may jump)."""

    def __init__(
        self, max_speed: float, max_rate: float, dt: float,
        max_accel: float = math.inf, max_angular_accel: float = math.inf,
    ) -> None:
        if not (max_speed > 0 and max_rate > 0 and dt > 0 and max_accel > 0 and max_angular_accel > 0):
            raise ValueError("speeds, accelerations and the period must be > 0")
        self.dt = dt
        self.steps = [max_speed * dt] * 3 + [max_rate * dt] * 3  # largest change per period
        # largest change of the per-period step per period (inf: no acceleration limit)
        self.dsteps = [max_accel * dt * dt] * 3 + [max_angular_accel * dt * dt] * 3
        self.value = [0.0] * 6
        self.velocity = [0.0] * 6  # the last period's change, per axis (m or rad per period)

    @classmethod
    def from_section(cls, s, dt: float) -> RateLimiter:  # noqa: ANN001 - rtcontrol.core.config.Section
        s.reject_unknown({"max_speed_mm_per_s", "max_rate_deg_per_s", "max_accel_mm_per_s2",
                          "max_angular_accel_deg_per_s2"})
        speed = s.number("max_speed_mm_per_s", gt=0) / 1000.0
        rate = math.radians(s.number("max_rate_deg_per_s", gt=0))
        accel = s.number("max_accel_mm_per_s2", gt=0) / 1000.0 if "max_accel_mm_per_s2" in s else math.inf
        angular = (math.radians(s.number("max_angular_accel_deg_per_s2", gt=0))
                   if "max_angular_accel_deg_per_s2" in s else math.inf)
        return cls(speed, rate, dt, accel, angular)

    def reset(self, pose: Sequence[float]) -> None:
        for k in range(6):
            self.value[k] = float(pose[k])
            self.velocity[k] = 0.0

    def step(self, target: Sequence[float]) -> list[float]:
        v, vel, steps, dsteps = self.value, self.velocity, self.steps, self.dsteps
        inf = math.inf
        for k in range(6):
            d = target[k] - v[k]
            if d == 0.0 and vel[k] == 0.0:
                # at rest on the target (most axes, most cycles): what the branches below give, without the maths
                vel[k] = 0.0
                v[k] += 0.0
                continue
            s = steps[k]
            a = dsteps[k]
            if a == inf:
                move = s if d > s else (-s if d < -s else d)
            else:
                # the largest step w = a (n + f) (n whole, 0 <= f < 1) from which braking by `a` per
                # period covers exactly |d|: w + (w - a) + ... + a f = a ((n + 1) f + n (n + 1) / 2)
                r = abs(d) / a
                n = math.floor(math.sqrt(0.25 + 2.0 * r) - 0.5)
                f = min(1.0, max(0.0, (r - 0.5 * n * (n + 1)) / (n + 1)))
                want = min(s, a * (n + f))
                want = want if d >= 0.0 else -want
                prev = vel[k]
                move = prev + a if want > prev + a else (prev - a if want < prev - a else want)
                if (d >= 0.0 and move > d) or (d < 0.0 and move < d):
                    move = d  # the last step lands on the target (and the velocity drops to zero)
            vel[k] = move
            v[k] += move
        return v
