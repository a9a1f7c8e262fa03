"""Tiny dense linear algebra in pure Python for the per-cycle path.

numpy's per-call overhead (~1-5 us) dominates 3-vectors and 6x6 matrices, so the cycle's maths uses
plain floats and lists. Nothing here allocates more than a handful of small lists.
"""

from __future__ import annotations

import math
from collections.abc import Callable

Vec3 = tuple[float, float, float]


def rotation_rpy(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll), row-major 9-tuple (XYZ fixed axes, eq 7's R_XYZ)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    )  # fmt: skip


def rpy_from_rotation(r: tuple[float, ...]) -> Vec3:
    """Inverse of rotation_rpy for |pitch| < pi/2."""
    pitch = math.asin(max(-1.0, min(1.0, -r[6])))
    roll = math.atan2(r[7], r[8])
    yaw = math.atan2(r[3], r[0])
    return roll, pitch, yaw


def mat3_vec(r: tuple[float, ...], v: Vec3) -> Vec3:
    x, y, z = v
    return (
        r[0] * x + r[1] * y + r[2] * z,
        r[3] * x + r[4] * y + r[5] * z,
        r[6] * x + r[7] * y + r[8] * z,
    )


def mat3T_vec(r: tuple[float, ...], v: Vec3) -> Vec3:
    x, y, z = v
    return (
        r[0] * x + r[3] * y + r[6] * z,
        r[1] * x + r[4] * y + r[7] * z,
        r[2] * x + r[5] * y + r[8] * z,
    )


def _generate_lu6() -> tuple[Callable, Callable]:
    """Straight-line 6x6 LU with partial pivoting, generated once at import.

    Unrolled code runs about twice as fast as loops in CPython (no range objects, no index
    arithmetic), which is what makes Newton-Raphson FK fit the cycle budget.
    """
    n = 6
    f = ["def lu_factor6(a):", "    a = [row[:] for row in a]; perm = [0, 1, 2, 3, 4, 5]"]
    for k in range(n):
        f.append(f"    p = {k}; m = abs(a[{k}][{k}])")
        for i in range(k + 1, n):
            f.append(f"    v = abs(a[{i}][{k}])")
            f.append(f"    if v > m: m = v; p = {i}")
        f.append("    if m < 1e-300: raise ZeroDivisionError('singular matrix')")
        f.append(f"    if p != {k}: a[{k}], a[p] = a[p], a[{k}]; perm[{k}], perm[p] = perm[p], perm[{k}]")
        f.append(f"    rk = a[{k}]; inv = 1.0 / rk[{k}]")
        for i in range(k + 1, n):
            f.append(f"    ri = a[{i}]; g = ri[{k}] * inv; ri[{k}] = g")
            if k + 1 < n:
                f.append("    " + "; ".join(f"ri[{j}] -= g * rk[{j}]" for j in range(k + 1, n)))
    f.append("    return a, perm")
    s = ["def lu_solve6(lu, b):", "    a, perm = lu"]
    for i in range(n):
        terms = " - ".join([f"b[perm[{i}]]"] + [f"a[{i}][{j}] * y{j}" for j in range(i)])
        s.append(f"    y{i} = {terms}")
    for i in range(n - 1, -1, -1):
        terms = " - ".join([f"y{i}"] + [f"a[{i}][{j}] * x{j}" for j in range(i + 1, n)])
        s.append(f"    x{i} = ({terms}) / a[{i}][{i}]")
    s.append("    return [" + ", ".join(f"x{i}" for i in range(n)) + "]")
    namespace: dict = {}
    exec("\n".join(f) + "\n\n" + "\n".join(s), namespace)  # noqa: S102 - our own generated code
    return namespace["lu_factor6"], namespace["lu_solve6"]


lu_factor6, lu_solve6 = _generate_lu6()
lu_factor6.__doc__ = "LU-factor a 6x6 list-of-lists (copied); raises ZeroDivisionError if singular."
lu_solve6.__doc__ = "Solve with a factorisation from lu_factor6; returns a new list."


def solve6(a: list[list[float]], b: list[float]) -> list[float]:
    """Solve a x = b for 6x6 a (a and b are not modified)."""
    return lu_solve6(lu_factor6(a), b)


def quaternion_rpy(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of R = Rz(yaw) Ry(pitch) Rx(roll), the platform's convention (rtcontrol.model.platform)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)
