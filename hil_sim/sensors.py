"""Sensor models of the HIL simulator: leg encoders (CiA 402 counts) and the F/T sensor.

* :class:`Encoder` quantises a leg length and rate the way a CiA 402 drive reports them:
  0x6064 position actual value ``round((l - length_min) / (pitch / counts_per_rev))`` (zero at the
  retracted end stop, hil_sim.interfaces) and 0x606C velocity actual value in counts/s.
* :class:`FtMountModel` turns the forces acting on the tool (contact, external, its own weight)
  into the wrench the sensor measures in its own frame (what ``WrenchSource.sensor_wrench`` returns).
* :class:`FtSampler` adds what a real F/T sensor adds on top: an internal sample rate (new samples
  only every 1/rate s, held in between, with a sample counter like the Net F/T ``ft_sequence``),
  Gaussian noise from a seeded RNG and a constant bias, and saturation at the sensing range.

Pure computation; nothing here reads a clock (the caller passes simulated time).
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence

from rtcontrol.core.config import Section
from rtcontrol.core.linalg import rotation_rpy
from rtcontrol.model.platform_params import Actuator, FtMount, LegLimits


class Encoder:
    """Leg position/velocity <-> CiA 402 counts for one actuator type."""

    def __init__(self, actuator: Actuator, legs: LegLimits) -> None:
        self.metres_per_count = actuator.pitch / actuator.counts_per_rev
        self.length_min = legs.length_min
        self._inv = 1.0 / self.metres_per_count

    def position_counts(self, length: float) -> int:
        """0x6064: counts from the retracted end stop (round to nearest)."""
        return round((length - self.length_min) * self._inv)

    def velocity_counts(self, rate: float) -> int:
        """0x606C: leg rate in counts/s (the drive's velocity estimate, rounded to 1 count/s)."""
        return round(rate * self._inv)

    def length(self, counts: int) -> float:
        """Leg length (m) a position count stands for (what the controller decodes)."""
        return self.length_min + counts * self.metres_per_count


class FtMountModel:
    """Wrench seen by the sensor, in the sensor frame, from the forces on the tool below it.

    The sensor frame sits at ``mount_offset_m`` in the top-plate frame, rotated by
    ``mount_rpy_deg``; the tool (``tool_mass_kg`` at ``tool_com_m``, sensor frame) hangs below its
    measuring face. The sensor reports the wrench the tool applies to it (ATI convention), quasi-
    statically: sum of the external forces on the tool and the tool's weight, torque about the
    sensor origin. The tool's own inertia (m_tool * a) is neglected (0.12 kg at < 1 m/s^2).
    """

    def __init__(self, mount: FtMount, gravity: float) -> None:
        self.offset = mount.offset
        self.r_mount = rotation_rpy(*mount.rpy)
        rm = self.r_mount
        tx, ty, tz = mount.tool_com
        # tool centre of mass in the plate frame
        self.tool_com_plate = (
            mount.offset[0] + rm[0] * tx + rm[1] * ty + rm[2] * tz,
            mount.offset[1] + rm[3] * tx + rm[4] * ty + rm[5] * tz,
            mount.offset[2] + rm[6] * tx + rm[7] * ty + rm[8] * tz,
        )
        self.tool_weight = mount.tool_mass * gravity

    def wrench(
        self,
        r: Sequence[float],
        contacts: Sequence[tuple[tuple[float, float, float], tuple[float, float, float]]],
        external: Sequence[float] | None = None,
        external_point: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> list[float]:
        """Sensor-frame [Fx, Fy, Fz, Tx, Ty, Tz].

        ``r``: plate rotation (row-major 9). ``contacts``: (point, force) pairs, the point relative
        to the plate origin and both in the base frame. ``external``: a base-frame wrench at
        ``external_point`` (plate-relative, base frame), torque about that point.
        """
        ox, oy, oz = self.offset
        so = (r[0] * ox + r[1] * oy + r[2] * oz, r[3] * ox + r[4] * oy + r[5] * oz, r[6] * ox + r[7] * oy + r[8] * oz)
        cx, cy, cz = self.tool_com_plate
        com = (r[0] * cx + r[1] * cy + r[2] * cz, r[3] * cx + r[4] * cy + r[5] * cz, r[6] * cx + r[7] * cy + r[8] * cz)
        fx = fy = 0.0
        fz = -self.tool_weight
        # weight at the tool COM: d x (0, 0, -w)
        dx, dy = com[0] - so[0], com[1] - so[1]
        mx = dy * fz
        my = -dx * fz
        mz = 0.0
        for (px, py, pz), (gx, gy, gz) in contacts:
            dx, dy, dz = px - so[0], py - so[1], pz - so[2]
            fx += gx
            fy += gy
            fz += gz
            mx += dy * gz - dz * gy
            my += dz * gx - dx * gz
            mz += dx * gy - dy * gx
        if external is not None:
            gx, gy, gz, ex, ey, ez = external
            dx, dy, dz = (external_point[0] - so[0], external_point[1] - so[1], external_point[2] - so[2])
            fx += gx
            fy += gy
            fz += gz
            mx += ex + dy * gz - dz * gy
            my += ey + dz * gx - dx * gz
            mz += ez + dx * gy - dy * gx
        # base -> sensor frame: R_s = R R_mount, components = R_s^T w
        rm = self.r_mount
        rs = [sum(r[3 * i + k] * rm[3 * k + j] for k in range(3)) for i in range(3) for j in range(3)]
        return [
            rs[0] * fx + rs[3] * fy + rs[6] * fz,
            rs[1] * fx + rs[4] * fy + rs[7] * fz,
            rs[2] * fx + rs[5] * fy + rs[8] * fz,
            rs[0] * mx + rs[3] * my + rs[6] * mz,
            rs[1] * mx + rs[4] * my + rs[7] * mz,
            rs[2] * mx + rs[5] * my + rs[8] * mz,
        ]


class FtSampler:
    """Internal sample rate, noise, bias and range saturation of the F/T sensor.

    ``update(t, wrench_fn)`` brings the sensor up to simulated time ``t``: when one or more
    internal sample instants (k / rate_hz) have passed it takes a new sample of ``wrench_fn()``
    (the true sensor-frame wrench now; samples skipped inside one update share it), adds bias and
    noise and clips to the range. ``sequence`` counts internal samples like the Net F/T
    ``ft_sequence``. Deterministic for a given seed.
    """

    def __init__(
        self,
        rate_hz: float = 7000.0,
        noise_std: Sequence[float] = (0.0,) * 6,
        bias: Sequence[float] = (0.0,) * 6,
        range_: Sequence[float] = (math.inf,) * 6,
        seed: int = 0,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self.period = 1.0 / rate_hz
        self.noise_std = tuple(float(v) for v in noise_std)
        self.bias = tuple(float(v) for v in bias)
        self.range = tuple(float(v) for v in range_)
        self._rng = random.Random(seed)
        self.sequence = -1  # no sample yet
        self.value = [0.0] * 6
        self.saturated = False

    @classmethod
    def from_section(cls, s: Section, mount: FtMount | None = None, seed: int | None = None) -> FtSampler:
        """``simulation.ft_sensor`` keys: rate_hz, noise_std_N, noise_std_Nm, bias_N[3], bias_Nm[3], seed."""
        s.reject_unknown({"rate_hz", "noise_std_N", "noise_std_Nm", "bias_N", "bias_Nm", "seed"})
        n_f = s.number("noise_std_N", 0.0, ge=0)
        n_t = s.number("noise_std_Nm", 0.0, ge=0)
        rng = (*mount.range_N, *mount.range_Nm) if mount is not None else (math.inf,) * 6
        return cls(
            rate_hz=s.number("rate_hz", 7000.0, gt=0),
            noise_std=(n_f, n_f, n_f, n_t, n_t, n_t),
            bias=(*s.vector("bias_N", 3, [0.0] * 3), *s.vector("bias_Nm", 3, [0.0] * 3)),
            range_=rng,
            seed=s.integer("seed", 0) if seed is None else seed,
        )

    def update(self, t: float, wrench_fn) -> list[float]:  # noqa: ANN001 - any zero-arg callable
        """Latest sample at simulated time t (s)."""
        k = math.floor(t / self.period + 1e-9)
        if k > self.sequence:
            self.sequence = k
            w = wrench_fn()
            gauss = self._rng.gauss
            sat = False
            out = self.value
            for j in range(6):
                v = w[j] + self.bias[j]
                if self.noise_std[j] > 0.0:
                    v += gauss(0.0, self.noise_std[j])
                lim = self.range[j]
                if v > lim:
                    v, sat = lim, True
                elif v < -lim:
                    v, sat = -lim, True
                out[j] = v
            self.saturated = sat
        return self.value
