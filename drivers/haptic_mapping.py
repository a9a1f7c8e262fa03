"""Teleoperation mapping, pure computation: stylus pose -> platform reference, platform force -> feedback.

Reference (offset from the platform's home, platform base frame): ``[x_mm, y_mm, z_mm, roll_deg,
pitch_deg, yaw_deg]``, orientation as roll-pitch-yaw about the fixed axes (R = Rz Ry Rx, the
convention of rtcontrol.model.platform).

Clutching: when the dead-man button goes down, the stylus pose and the current reference are
stored; while it is held the target is

    target = reference_at_clutch + scale * A(stylus - stylus_at_clutch)

where A is the signed axis permutation `axis_map` (platform axis i <- sign * stylus axis k). For
orientation the stylus's rotation since the clutch, R_rel = R * R_clutch^T (base-frame increment),
is re-expressed in platform axes (P R_rel P^T), converted to roll/pitch/yaw and scaled. The target
is clamped to the workspace box and the reference moves toward it at most `rate_limit * dt` per
axis and cycle. Releasing the button freezes the reference where it is.

Force feedback (stylus frame, N) = A^T (force_scale * measured platform force), its magnitude
clamped to `force_max_N` (direction kept).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from rtcontrol.core.config import Section

AXES = ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")
_AXIS_NAMES = {"x": 1, "y": 2, "z": 3}


@dataclass(frozen=True)
class HapticMappingParams:
    deadman_button: int = 0
    axis_map: tuple[int, int, int] = (1, 2, 3)  # signed 1-based stylus axis feeding platform x, y, z
    position_scale: float = 0.1
    orientation_scale: float = 0.5
    workspace_lo: tuple[float, ...] = (-20.0, -20.0, -15.0, -5.0, -5.0, -10.0)
    workspace_hi: tuple[float, ...] = (20.0, 20.0, 15.0, 5.0, 5.0, 10.0)
    rate_limit_mm_per_s: float = 20.0
    rate_limit_deg_per_s: float = 10.0
    force_scale: float = 0.2
    force_max_N: float = 3.0

    KEYS = frozenset(
        {
            "deadman_button",
            "axis_map",
            "position_scale",
            "orientation_scale",
            "workspace",
            "rate_limit_mm_per_s",
            "rate_limit_deg_per_s",
            "force_scale",
            "force_max_N",
        }
    )

    @classmethod
    def from_section(cls, s: Section) -> HapticMappingParams:
        """Read the mapping keys of the `haptic:` section (the caller rejects unknown keys)."""
        d = cls()
        names = s.raw("axis_map", ["x", "y", "z"])
        if not isinstance(names, list | tuple) or len(names) != 3:
            raise s.error("axis_map", "must be a list of 3 signed axis names like [x, -z, y]", names)
        axis_map = []
        for name in names:
            if not isinstance(name, str) or name.lstrip("+-") not in _AXIS_NAMES:
                raise s.error("axis_map", "entries must be x, y, z with an optional sign", names)
            axis_map.append(-_AXIS_NAMES[name[1:]] if name.startswith("-") else _AXIS_NAMES[name.lstrip("+")])
        if sorted(abs(a) for a in axis_map) != [1, 2, 3]:
            raise s.error("axis_map", "must use each stylus axis once", names)
        lo, hi = list(d.workspace_lo), list(d.workspace_hi)
        ws = s.section("workspace", {})
        ws.reject_unknown(set(AXES))
        for i, axis in enumerate(AXES):
            if axis in ws:
                a, b = ws.vector(axis, 2)
                if not a <= 0.0 <= b:
                    raise ws.error(axis, "must be [min, max] with min <= 0 <= max (home inside)", [a, b])
                lo[i], hi[i] = a, b
        return cls(
            deadman_button=s.integer("deadman_button", d.deadman_button, ge=0, le=15),
            axis_map=tuple(axis_map),  # type: ignore[arg-type]
            position_scale=s.number("position_scale", d.position_scale, gt=0),
            orientation_scale=s.number("orientation_scale", d.orientation_scale, ge=0),
            workspace_lo=tuple(lo),
            workspace_hi=tuple(hi),
            rate_limit_mm_per_s=s.number("rate_limit_mm_per_s", d.rate_limit_mm_per_s, gt=0),
            rate_limit_deg_per_s=s.number("rate_limit_deg_per_s", d.rate_limit_deg_per_s, gt=0),
            force_scale=s.number("force_scale", d.force_scale),
            force_max_N=s.number("force_max_N", d.force_max_N, ge=0),
        )


def quat_to_matrix(w: float, x: float, y: float, z: float) -> tuple[float, ...]:
    """Row-major rotation matrix of a (normalised here) quaternion w + xi + yj + zk."""
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0.0 else 0.0
    return (
        1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y),
        s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x),
        s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y),
    )  # fmt: skip


def quat_from_rpy(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll), angles in rad."""
    cr, sr = math.cos(roll * 0.5), math.sin(roll * 0.5)
    cp, sp = math.cos(pitch * 0.5), math.sin(pitch * 0.5)
    cy, sy = math.cos(yaw * 0.5), math.sin(yaw * 0.5)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def matrix_to_rpy(r: Sequence[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of R = Rz(yaw) Ry(pitch) Rx(roll), row-major."""
    sp = -r[6]
    pitch = math.asin(1.0 if sp > 1.0 else -1.0 if sp < -1.0 else sp)
    return math.atan2(r[7], r[8]), pitch, math.atan2(r[3], r[0])


class HapticMapping:
    """Stateful clutch + clamp + rate limiter; `update()` once per control cycle."""

    def __init__(self, params: HapticMappingParams, reference: Sequence[float] | None = None) -> None:
        self.params = params
        self._bit = 1 << params.deadman_button
        self._idx = [abs(a) - 1 for a in params.axis_map]
        self._sgn = [1.0 if a > 0 else -1.0 for a in params.axis_map]
        self._lo = list(params.workspace_lo)
        self._hi = list(params.workspace_hi)
        self.reference = [0.0] * 6  # the output, updated in place
        if reference is not None:
            for i in range(6):
                self.reference[i] = min(max(float(reference[i]), self._lo[i]), self._hi[i])
        self.engaged = False
        self._p0 = [0.0, 0.0, 0.0]
        self._q0 = (1.0, 0.0, 0.0, 0.0)
        self._ref0 = [0.0] * 6
        self._target = [0.0] * 6
        self._force = [0.0, 0.0, 0.0]

    def update(self, position_mm: Sequence[float], quat: Sequence[float], buttons: int, dt: float) -> list[float]:
        """Advance one cycle of `dt` s; returns the (reused) reference list."""
        ref = self.reference
        engaged = bool(buttons & self._bit)
        if engaged and not self.engaged:  # clutch in: remember where both sides are
            self._p0[0], self._p0[1], self._p0[2] = position_mm[0], position_mm[1], position_mm[2]
            self._q0 = (quat[0], quat[1], quat[2], quat[3])
            self._ref0[:] = ref
        self.engaged = engaged
        if not engaged:
            return ref
        p = self.params
        tgt = self._target
        idx, sgn, p0, ref0 = self._idx, self._sgn, self._p0, self._ref0
        ks = p.position_scale
        for i in range(3):
            k = idx[i]
            tgt[i] = ref0[i] + ks * sgn[i] * (position_mm[k] - p0[k])
        # q_rel = q * conj(q0): the rotation the stylus made since the clutch, in its base frame
        w1, x1, y1, z1 = quat[0], quat[1], quat[2], quat[3]
        w0, x0, y0, z0 = self._q0
        m = quat_to_matrix(
            w1 * w0 + x1 * x0 + y1 * y0 + z1 * z0,
            -w1 * x0 + x1 * w0 - y1 * z0 + z1 * y0,
            -w1 * y0 + x1 * z0 + y1 * w0 - z1 * x0,
            -w1 * z0 - x1 * y0 + y1 * x0 + z1 * w0,
        )
        # P R P^T for a signed permutation: element (i, j) = s_i s_j R[k_i][k_j]; rpy needs 5 of the 9
        k0, k1, k2 = idx
        s0, s1, s2 = sgn
        sp = -s2 * s0 * m[3 * k2 + k0]
        pitch = math.asin(1.0 if sp > 1.0 else -1.0 if sp < -1.0 else sp)
        roll = math.atan2(s2 * s1 * m[3 * k2 + k1], m[3 * k2 + k2])
        yaw = math.atan2(s1 * s0 * m[3 * k1 + k0], m[3 * k0 + k0])
        ko = p.orientation_scale * (180.0 / math.pi)
        tgt[3] = ref0[3] + ko * roll
        tgt[4] = ref0[4] + ko * pitch
        tgt[5] = ref0[5] + ko * yaw
        lo, hi = self._lo, self._hi
        step_mm = p.rate_limit_mm_per_s * dt
        step_deg = p.rate_limit_deg_per_s * dt
        for i in range(6):
            t = tgt[i]
            t = lo[i] if t < lo[i] else hi[i] if t > hi[i] else t
            lim = step_mm if i < 3 else step_deg
            d = t - ref[i]
            ref[i] += lim if d > lim else -lim if d < -lim else d
        return ref

    def force_feedback(self, fx: float, fy: float, fz: float) -> list[float]:
        """Stylus-frame feedback force (N) from the measured platform force (N); reused list."""
        p = self.params
        out = self._force
        plat = (fx, fy, fz)
        for k in range(3):
            out[k] = 0.0
        for i in range(3):
            out[self._idx[i]] = self._sgn[i] * p.force_scale * plat[i]
        mag = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
        if mag > p.force_max_N:
            s = p.force_max_N / mag
            out[0] *= s
            out[1] *= s
            out[2] *= s
        return out
