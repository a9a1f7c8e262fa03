"""Contact environment: the objects an experiment puts above the tool, as one-sided spring-dampers.

An experiment's ``environment:`` mapping declares them (DESIGN.md)::

    environment:
      object: {z_mm: 9.0, stiffness_N_per_m: 4700}            # one object, or
      objects: [{z_mm: 9.0, stiffness_N_per_m: 2300, damping_N_s_per_m: 20, x_mm: 10}, ...]

* ``z_mm``: height of the object's surface above the tool point's *home* height (base z). The
  platform pushes up (+z) into it; the object pushes back along -z. The surface is frictionless,
  so the contact force is purely vertical.
* ``stiffness_N_per_m`` (> 0), ``damping_N_s_per_m`` (>= 0, default 0): the force on the tool is
  ``-max(0, K d + C d_dot)`` along z for a penetration ``d > 0`` -- never pulling (no adhesion).
* ``x_mm``, ``y_mm`` (default 0): where on the tool the object touches, as an offset from the tool
  point in the top-plate frame (x, y of that frame). An off-centre contact puts a moment on the
  F/T sensor; 0, 0 is the tool point itself.

Pure computation, no I/O: the plant calls :meth:`ContactSet.evaluate` every physics sub-step.
"""

from __future__ import annotations

from dataclasses import dataclass

from rtcontrol.core.config import Section

_OBJECT_KEYS = frozenset({"z_mm", "stiffness_N_per_m", "damping_N_s_per_m", "x_mm", "y_mm"})


@dataclass(frozen=True)
class ContactObject:
    """One object: surface height (m, relative to the tool point's home height), K, C, touch offset."""

    z: float
    stiffness: float
    damping: float = 0.0
    x: float = 0.0  # m, top-plate frame offset of the touching point from the tool point
    y: float = 0.0

    @classmethod
    def from_section(cls, s: Section) -> ContactObject:
        s.reject_unknown(_OBJECT_KEYS)
        return cls(
            z=s.number("z_mm") / 1000.0,
            stiffness=s.number("stiffness_N_per_m", gt=0),
            damping=s.number("damping_N_s_per_m", 0.0, ge=0),
            x=s.number("x_mm", 0.0) / 1000.0,
            y=s.number("y_mm", 0.0) / 1000.0,
        )


def parse_environment(s: Section) -> tuple[ContactObject, ...]:
    """Objects of an experiment's ``environment:`` section (``object:`` and/or ``objects:``)."""
    s.reject_unknown({"object", "objects"})
    out = []
    if "object" in s:
        out.append(ContactObject.from_section(s.section("object")))
    if "objects" in s:
        items = s.raw("objects")
        if not isinstance(items, list):
            raise s.error("objects", "must be a list of mappings", items)
        for k, item in enumerate(items):
            if not isinstance(item, dict):
                raise s.error(f"objects[{k}]", "must be a mapping", item)
            out.append(ContactObject.from_section(Section(item, s.file, s.key(f"objects[{k}]"))))
    return tuple(out)


class ContactSet:
    """The objects placed for one plant: absolute surface heights, evaluated on the plate state.

    ``tool`` is the tool point in the top-plate frame and ``tool_home_z`` its base-frame height
    at the home pose.
    """

    def __init__(self, objects: tuple[ContactObject, ...], tool: tuple[float, float, float], tool_home_z: float):
        self.objects = objects
        tx, ty, tz = tool
        # (point in plate frame, absolute surface z, K, C) per object, flattened for the hot path
        self._items = tuple(((tx + o.x, ty + o.y, tz), tool_home_z + o.z, o.stiffness, o.damping) for o in objects)
        self.forces = [0.0] * len(objects)  # last z force (N, <= 0) of each object on the tool
        self.points = [(0.0, 0.0, 0.0)] * len(objects)  # last touching points, plate-relative, base frame

    def __len__(self) -> int:
        return len(self._items)

    def evaluate(
        self,
        px: float,
        py: float,
        pz: float,
        r: list[float],
        v: list[float],
        phx: float = 0.0,
        phy: float = 0.0,
        phz: float = 0.0,
    ) -> tuple[float, float, float]:
        """Total contact wrench about the plate origin, (Fz, Tx, Ty) base frame (Fx = Fy = Tz = 0).

        ``r`` is the plate rotation matrix (row-major 9 list), ``v`` the twist [v, omega] (base
        frame); ``ph*`` a small rotation (rad) not yet applied to ``r`` (the plant's current block).
        """
        fz_sum = tx_sum = ty_sum = 0.0
        wx, wy = v[3], v[4]
        forces = self.forces
        for k, ((cx, cy, cz), surface, stiff, damp) in enumerate(self._items):
            ax = r[0] * cx + r[1] * cy + r[2] * cz
            ay = r[3] * cx + r[4] * cy + r[5] * cz
            az = r[6] * cx + r[7] * cy + r[8] * cz
            if phx or phy or phz:  # first order in the pending rotation
                ax, ay, az = ax + phy * az - phz * ay, ay + phz * ax - phx * az, az + phx * ay - phy * ax
            pen = pz + az - surface
            if pen <= 0.0:
                forces[k] = 0.0
                continue
            vz = v[2] + wx * ay - wy * ax  # z of v + omega x a
            push = stiff * pen + damp * vz
            if push <= 0.0:
                forces[k] = 0.0
                continue
            fz = -push
            forces[k] = fz
            self.points[k] = (ax, ay, az)
            fz_sum += fz
            tx_sum += ay * fz  # a x (0, 0, fz)
            ty_sum -= ax * fz
        return fz_sum, tx_sum, ty_sum

    def potential(self, pz: float, r: list[float]) -> float:
        """Elastic energy stored in the objects (J), for energy bookkeeping."""
        e = 0.0
        for (cx, cy, cz), surface, stiff, _damp in self._items:
            pen = pz + r[6] * cx + r[7] * cy + r[8] * cz - surface
            if pen > 0.0:
                e += 0.5 * stiff * pen * pen
        return e
