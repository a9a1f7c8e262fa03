"""Stewart platform kinematics (paper eq 1-9): joint layout, IK, Jacobian, Newton-Raphson FK.

Conventions
-----------
* A pose is ``[x, y, z, roll, pitch, yaw]``: the top-plate frame's origin in the base frame (m) and
  its orientation as roll-pitch-yaw about the *fixed* base axes X, then Y, then Z (rad), i.e.
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (eq 7's R_XYZ). ``z`` is absolute: home is
  ``[0, 0, home_height, 0, 0, 0]``.
* Leg i runs from base joint B_i to top joint T_i (eq 1-6, i = 1..6 stored at index i-1).
* ``jacobian(pose)`` is eq 8: ``ldot = J @ [v, omega]`` with ``omega`` the angular velocity in the
  base frame; its rows are ``[n_i, (R T_i) x n_i]`` and ``J.T`` maps leg forces to the platform
  wrench (eq 9). ``jacobian_rpy(pose)`` is the derivative of ``inverse`` with respect to the pose
  coordinates themselves, which is what Newton-Raphson needs.

Everything here is pure computation on plain floats: the control cycle calls ``inverse`` and
``forward`` every period, where numpy's per-call overhead would cost more than the arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.errors import KinematicsError
from rtcontrol.core.linalg import lu_factor6, lu_solve6, rotation_rpy
from rtcontrol.model.platform_params import Actuator, FtMount, Geometry, LegLimits, MovingMass

PoseLike = Sequence[float] | np.ndarray


def joint_angles(theta: float) -> list[float]:
    """Eq 2-3 / 5-6: angular positions of the six joints on one plate, i = 1..6."""
    out = []
    for i in range(1, 7):
        if i % 2 == 1:
            out.append(i * math.pi / 3.0 - theta / 2.0)
        else:
            out.append(out[-1] + theta)
    return out


class Platform:
    """Geometry and kinematics of one Stewart platform, plus its physical parameters."""

    def __init__(
        self,
        geometry: Geometry,
        legs: LegLimits | None = None,
        moving_mass: MovingMass | None = None,
        actuator: Actuator | None = None,
        ft_sensor: FtMount | None = None,
        *,
        fk_tolerance: float = 1e-12,
        fk_max_iterations: int = 30,
    ) -> None:
        self.geometry = geometry
        self.legs = legs
        self.moving_mass = moving_mass
        self.actuator = actuator
        self.ft_sensor = ft_sensor
        self.fk_tolerance = fk_tolerance
        self.fk_max_iterations = fk_max_iterations
        g = geometry
        self._top = [(g.r_t * math.cos(a), g.r_t * math.sin(a), 0.0) for a in joint_angles(g.theta_t)]
        self._base = [(g.r_b * math.cos(a), g.r_b * math.sin(a), 0.0) for a in joint_angles(g.theta_b)]
        self._pairs = tuple(zip(self._top, self._base, strict=True))
        self.home = np.array([0.0, 0.0, g.home_height, 0.0, 0.0, 0.0])
        self._home_t = tuple(float(v) for v in self.home)
        self.last_iterations = 0

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def from_yaml(cls, path: str | Path) -> Platform:
        """Load config/platform.yaml (geometry is required; the physical sections when present)."""
        return cls.from_section(load_yaml(path))

    @classmethod
    def from_section(cls, s: Section) -> Platform:
        s.reject_unknown({"geometry", "legs", "moving_mass", "actuator", "ft_sensor", "kinematics", "simulation"})
        kin = s.section("kinematics", {})
        kin.reject_unknown({"fk_tolerance", "fk_max_iterations"})
        return cls(
            Geometry.from_section(s.section("geometry")),
            LegLimits.from_section(s.section("legs")) if "legs" in s else None,
            MovingMass.from_section(s.section("moving_mass")) if "moving_mass" in s else None,
            Actuator.from_section(s.section("actuator")) if "actuator" in s else None,
            FtMount.from_section(s.section("ft_sensor")) if "ft_sensor" in s else None,
            fk_tolerance=kin.number("fk_tolerance", 1e-12, gt=0),
            fk_max_iterations=kin.integer("fk_max_iterations", 30, ge=1),
        )

    # --- geometry -----------------------------------------------------------------------------
    @property
    def top_joints(self) -> np.ndarray:
        """T_i in the top-plate frame, shape (6, 3)."""
        return np.array(self._top)

    @property
    def base_joints(self) -> np.ndarray:
        """B_i in the base frame, shape (6, 3)."""
        return np.array(self._base)

    # --- kinematics ---------------------------------------------------------------------------
    def leg_vectors(self, pose: PoseLike) -> list[tuple[float, float, float]]:
        """L_i = R T_i + P - B_i (eq 7), base frame."""
        x, y, z, roll, pitch, yaw = (float(v) for v in pose)
        r = rotation_rpy(roll, pitch, yaw)
        out = []
        for (tx, ty, tz), (bx, by, bz) in zip(self._top, self._base, strict=True):
            out.append((
                r[0] * tx + r[1] * ty + r[2] * tz + x - bx,
                r[3] * tx + r[4] * ty + r[5] * tz + y - by,
                r[6] * tx + r[7] * ty + r[8] * tz + z - bz,
            ))  # fmt: skip
        return out

    def inverse(self, pose: PoseLike) -> np.ndarray:
        """Leg lengths (m) for a pose (eq 7)."""
        return np.array(self.inverse_list(pose))

    def inverse_list(self, pose: PoseLike) -> list[float]:
        """Like inverse() but returns a plain list (the cycle's allocation-light variant)."""
        x, y, z, roll, pitch, yaw = pose
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = rotation_rpy(roll, pitch, yaw)
        sqrt = math.sqrt
        out = []
        for (tx, ty, _tz), (bx, by, _bz) in self._pairs:  # planar joints: T_z = B_z = 0
            a = r0 * tx + r1 * ty + x - bx
            b = r3 * tx + r4 * ty + y - by
            c = r6 * tx + r7 * ty + z
            out.append(sqrt(a * a + b * b + c * c))
        return out

    def _rows(self, pose: PoseLike) -> tuple[list[float], list[list[float]], tuple[float, ...]]:
        """Leg lengths and eq 8 rows [n, (R T) x n] for one pose."""
        x, y, z, roll, pitch, yaw = (float(v) for v in pose)
        r = rotation_rpy(roll, pitch, yaw)
        lengths = []
        rows = []
        for (tx, ty, tz), (bx, by, bz) in zip(self._top, self._base, strict=True):
            px = r[0] * tx + r[1] * ty + r[2] * tz
            py = r[3] * tx + r[4] * ty + r[5] * tz
            pz = r[6] * tx + r[7] * ty + r[8] * tz
            lx, ly, lz = px + x - bx, py + y - by, pz + z - bz
            length = math.sqrt(lx * lx + ly * ly + lz * lz)
            nx, ny, nz = lx / length, ly / length, lz / length
            lengths.append(length)
            rows.append([nx, ny, nz, py * nz - pz * ny, pz * nx - px * nz, px * ny - py * nx])
        return lengths, rows, (roll, pitch, yaw)

    def jacobian(self, pose: PoseLike) -> np.ndarray:
        """Eq 8: ldot = J [v; omega], omega the base-frame angular velocity. Shape (6, 6)."""
        return np.array(self._rows(pose)[1])

    @staticmethod
    def _rpy_rate_map(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
        """E with omega = E @ [roll_dot, pitch_dot, yaw_dot] for R = Rz Ry Rx (row-major)."""
        cp, sp = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        return (cy * cp, -sy, 0.0, sy * cp, cy, 0.0, -sp, 0.0, 1.0)

    def jacobian_rpy(self, pose: PoseLike) -> np.ndarray:
        """d(leg lengths)/d(pose coordinates): eq 8's J times blockdiag(I, E(rpy))."""
        return np.array(self._rows_rpy(pose)[1])

    def _rows_rpy(self, pose: PoseLike) -> tuple[list[float], list[list[float]]]:
        lengths, rows, (roll, pitch, yaw) = self._rows(pose)
        e = self._rpy_rate_map(roll, pitch, yaw)
        for row in rows:
            wx, wy, wz = row[3], row[4], row[5]
            row[3] = wx * e[0] + wy * e[3] + wz * e[6]
            row[4] = wx * e[1] + wy * e[4] + wz * e[7]
            row[5] = wx * e[2] + wy * e[5] + wz * e[8]
        return lengths, rows

    def forward(self, lengths: PoseLike, guess: PoseLike | None = None) -> np.ndarray:
        """Pose from six leg lengths by Newton-Raphson on eq 7, warm-started from ``guess``.

        Iterates ``pose -= J_rpy^-1 (inverse(pose) - lengths)`` until the largest leg-length
        residual is at most ``fk_tolerance`` (m, default 1e-12) within ``fk_max_iterations``
        steps (default 30). Raises KinematicsError when it does not converge, the Jacobian is
        singular, or the iterate diverges (non-finite, or pitch at +-90 deg).
        """
        return np.array(self.forward_list(lengths, guess))

    def forward_list(self, lengths: PoseLike, guess: PoseLike | None = None) -> list[float]:
        """forward() returning a plain list (see newton for the iteration)."""
        target = [float(v) for v in lengths]
        pose = list(self._home_t if guess is None else (float(v) for v in guess))
        pose, _, self.last_iterations = self.newton(target, pose, None, 0.1)
        return pose

    def newton(
        self, target: list[float], pose: list[float], lu: object, refresh_ratio: float
    ) -> tuple[list[float], object, int]:
        """Newton-Raphson on eq 7 from `pose` (modified in place) to leg lengths `target`.

        The Jacobian is LU-factored when needed and reused while each step shrinks the residual by
        at least 1/refresh_ratio (near the root a chord step is almost as good as a full one and
        costs one IK instead of a new factorisation); otherwise it is re-evaluated at the current
        iterate. `lu` may carry a factorisation from an earlier call. Convergence is judged on the
        true residual. Returns (pose, the factorisation to reuse, steps taken).
        """
        tol = self.fk_tolerance
        rows = None
        if lu is None:  # lengths and Jacobian rows in one pass: the first step needs both
            current, rows = self._rows_rpy(pose)
        else:
            current = self.inverse_list(pose)
        res = [c - t for c, t in zip(current, target, strict=True)]
        residual = max(abs(v) for v in res)
        steps = 0
        while residual > tol:
            if steps >= self.fk_max_iterations:
                self.last_iterations = steps
                raise KinematicsError(
                    f"forward kinematics did not converge in {self.fk_max_iterations} iterations "
                    f"(residual {residual:.3e} m > {tol:.1e} m)",
                    steps,
                    residual,
                )
            if lu is None:
                if rows is None:
                    _, rows = self._rows_rpy(pose)
                try:
                    lu = lu_factor6(rows)
                except ZeroDivisionError:
                    raise KinematicsError("forward kinematics: singular Jacobian", steps, residual) from None
            step = lu_solve6(lu, res)
            for k in range(6):
                pose[k] -= step[k]
            steps += 1
            if not all(math.isfinite(v) for v in pose) or abs(pose[4]) >= math.pi / 2:
                raise KinematicsError("forward kinematics diverged", steps, residual)
            previous = residual
            current = self.inverse_list(pose)
            res = [c - t for c, t in zip(current, target, strict=True)]
            residual = max(abs(v) for v in res)
            rows = None
            if residual > refresh_ratio * previous:
                lu = None  # slow contraction: the reused Jacobian is too far off here
        return pose, lu, steps

    def tool_point(self, pose: PoseLike) -> np.ndarray:
        """The contact point (geometry.tool_point_m, top-plate frame) in the base frame."""
        x, y, z, roll, pitch, yaw = (float(v) for v in pose)
        r = rotation_rpy(roll, pitch, yaw)
        tx, ty, tz = self.geometry.tool_point
        return np.array([
            r[0] * tx + r[1] * ty + r[2] * tz + x,
            r[3] * tx + r[4] * ty + r[5] * tz + y,
            r[6] * tx + r[7] * ty + r[8] * tz + z,
        ])  # fmt: skip


class ForwardTracker:
    """Forward kinematics along a trajectory (the control cycle's FK), warm in every sense.

    It keeps the last pose *and* the last Jacobian factorisation: between consecutive 1 kHz samples
    the legs move by micrometres, so a chord step with the previous factorisation converges as
    fast as a fresh Newton step at a fraction of the cost, and identical encoder readings cost
    nothing. The factorisation is refreshed whenever a step contracts the residual less than
    a thousandfold (a fresh one contracts it ~1e4-fold between samples). A constant-velocity
    predictor seeds each solve. Results meet the same tolerance as Platform.forward, and it raises
    KinematicsError likewise.
    """

    def __init__(self, platform: Platform, pose: PoseLike | None = None) -> None:
        self.platform = platform
        self.reset(platform.home if pose is None else pose)

    def reset(self, pose: PoseLike) -> None:
        self.pose = [float(v) for v in pose]
        self._lengths: list[float] | None = None
        self._previous: list[float] | None = None
        self._lu: object = None  # the last Jacobian factorisation (Platform.newton's)
        self.iterations = 0

    def update(self, lengths: PoseLike) -> list[float]:
        target = [float(v) for v in lengths]
        if target == self._lengths:
            self.iterations = 0
            return self.pose
        last, prev = self.pose, self._previous
        # predictor: constant velocity from the last two solutions (a smooth trajectory's next pose
        # is then off by its acceleration only); convergence is judged on the true residual anyway
        pose = [2.0 * a - b for a, b in zip(last, prev, strict=True)] if prev is not None else list(last)
        pose, self._lu, self.iterations = self.platform.newton(target, pose, self._lu, 1e-3)
        self._previous = self.pose
        self.pose = pose
        self._lengths = target
        return pose
