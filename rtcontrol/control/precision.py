"""The encoder floor: how precisely the leg encoders can tell the pose, through the kinematics.

Each leg's length is known to one encoder count (q = ball-screw pitch / counts per revolution:
2 mm / 4096 = 0.488 um on the shipped platform). A servo that holds every leg at the count nearest
its reference leaves each leg error within +-q/2, and the pose error that follows is
J^-1 (leg errors), J = d(leg lengths)/d(x, y, z, roll, pitch, yaw) (Platform.jacobian_rpy: the pose
coordinates the run summary compares). Its worst case per axis is
q/2 * sum_j |J^-1[axis, j]| (every leg off by half a count in the unlucky direction). No controller
that sees the platform only through these encoders can promise better.

On the shipped geometry the orientation floor is ~300 udeg (yaw; ~160 udeg roll and pitch) and the
position floor ~0.8 um per axis (x, y; 0.27 um z) in the worst case, with means of ~75 udeg and
~0.28 um over uniformly distributed leg residuals (docs/control-law.md, free space).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rtcontrol.model.platform import Platform


@dataclass(frozen=True)
class EncoderFloor:
    """Worst-case pose errors with every leg within half a count of its reference."""

    position_m: tuple[float, float, float]  # per axis x, y, z
    orientation_rad: tuple[float, float, float]  # roll, pitch, yaw

    @property
    def position_um(self) -> float:
        """The Euclidean worst case (um): all three axes at their worst at once."""
        return math.hypot(*self.position_m) * 1e6

    @property
    def orientation_udeg(self) -> float:
        """The largest of the three angle floors (udeg): the run summary's orientation error is the largest
        of the three angle errors."""
        return max(self.orientation_rad) * 180.0 / math.pi * 1e6


def encoder_floor(platform: Platform, pose: Sequence[float], counts: float = 0.5) -> EncoderFloor:
    """The floor at `pose` (absolute, as Platform.inverse takes it) for leg errors of `counts` counts.

    Raises ValueError when the platform has no actuator (no encoder resolution) or the pose is singular.
    """
    if platform.actuator is None:
        raise ValueError("the platform has no actuator section: no encoder resolution")
    q = platform.actuator.metres_per_count * counts
    jac = np.asarray(platform.jacobian_rpy(pose), dtype=float)
    if not np.all(np.isfinite(jac)) or abs(np.linalg.det(jac)) < 1e-12:
        raise ValueError("singular pose: the legs do not determine it")
    worst = np.abs(np.linalg.inv(jac)).sum(axis=1) * q
    return EncoderFloor(
        position_m=(float(worst[0]), float(worst[1]), float(worst[2])),
        orientation_rad=(float(worst[3]), float(worst[4]), float(worst[5])),
    )
