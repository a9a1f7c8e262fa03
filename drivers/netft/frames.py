"""Sensor frame -> top-plate frame, and tool gravity compensation that follows the platform pose.

Conventions (pure computation, plain floats, nothing allocated per call but the returned values):
* Wrenches are [Fx, Fy, Fz, Tx, Ty, Tz] in N and N m; the sensor reports the wrench that the tool
  (and whatever touches it) exerts on the sensor, torques about the sensor origin.
* The sensor frame sits on the top plate at `mount.offset` (m, plate frame) rotated by `mount.rpy`
  (R_m = Rz(yaw) Ry(pitch) Rx(roll), rad): v_plate = R_m v_sensor. Plate-frame torques are about
  the plate origin: T_p = R_m T_s + offset x F_p.
* The platform pose's orientation R_p (same roll-pitch-yaw convention, rtcontrol.core.linalg.rotation_rpy)
  maps plate to base; gravity is -g along base z.
* Gravity compensation subtracts the tool's weight (tool_mass at tool_com in the sensor frame) and its
  moment. After a tare (hardware 0x0042 or software bias) the sensor already reads zero with the tool
  hanging at the tare orientation, so we subtract only the *change* of the tool's weight since then:
  comp = measured - (G(R_p) - G(R_tare)). Before any tare the reference is zero (absolute
  compensation; right only for a sensor without offset, like the emulator without bias).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from rtcontrol.core.config import Section
from rtcontrol.core.linalg import rotation_rpy

# platform.yaml's `ft_sensor:` keys (rtcontrol.model.platform_params.FtMount): a typo fails here too
FT_SENSOR_KEYS = frozenset({"mount_offset_m", "mount_rpy_deg", "range_N", "range_Nm", "tool_mass_kg", "tool_com_m"})


class Mount(Protocol):
    """What the driver reads of the sensor's mounting (the platform model's `ft_sensor` is one).

    A Protocol, so callers pass `platform.ft_sensor` as it is while the driver stays below the model.
    """

    @property
    def offset(self) -> Sequence[float]: ...  # m, sensor origin in the plate frame

    @property
    def rpy(self) -> Sequence[float]: ...  # rad, sensor axes relative to the plate

    @property
    def tool_mass(self) -> float: ...  # kg, the tool hanging on the sensor

    @property
    def tool_com(self) -> Sequence[float]: ...  # m, its centre of mass in the sensor frame


@dataclass(frozen=True)
class SensorMount:
    """A Mount of the driver's own: no mount (the default) or the `ft_sensor:` keys of platform.yaml it uses."""

    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tool_mass: float = 0.0
    tool_com: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def from_section(cls, s: Section) -> SensorMount:
        """The mount keys of platform.yaml's `ft_sensor:`; the ranges there are the platform model's."""
        s.reject_unknown(FT_SENSOR_KEYS)
        rpy = s.vector("mount_rpy_deg", 3, [0.0, 0.0, 0.0])
        return cls(
            offset=s.vector("mount_offset_m", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
            rpy=tuple(math.radians(v) for v in rpy),  # type: ignore[arg-type]
            tool_mass=s.number("tool_mass_kg", 0.0, ge=0),
            tool_com=s.vector("tool_com_m", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
        )


class WrenchFrames:
    """Precomputed mount rotation/offset and tool load; `apply` does compensation + transform."""

    def __init__(self, mount: Mount | None, gravity: float = 9.81) -> None:
        if mount is None:
            mount = SensorMount()
        self.mount = mount
        self.rm = rotation_rpy(*mount.rpy)
        self.offset = tuple(mount.offset)
        self.weight = mount.tool_mass * gravity  # N
        self.com = tuple(mount.tool_com)
        # Base z expressed in the plate frame (third row of R_p); identity orientation until set_pose.
        self._ez_plate = (0.0, 0.0, 1.0)
        self._g = [0.0] * 6  # tool gravity wrench in the sensor frame at the current pose
        self._gref = [0.0] * 6  # ... at the tare orientation (zero before any tare)
        self._update_gravity()

    # --- pose ---------------------------------------------------------------------------------
    def set_orientation(self, roll: float, pitch: float, yaw: float) -> None:
        """The platform's current orientation (rad); only R_p's third row is needed."""
        cp = math.cos(pitch)
        self._ez_plate = (-math.sin(pitch), cp * math.sin(roll), cp * math.cos(roll))
        self._update_gravity()

    def _update_gravity(self) -> None:
        ex, ey, ez = self._ez_plate
        r = self.rm
        # base z in the sensor frame: R_m^T (R_p^T e_z)
        sx = r[0] * ex + r[3] * ey + r[6] * ez
        sy = r[1] * ex + r[4] * ey + r[7] * ez
        sz = r[2] * ex + r[5] * ey + r[8] * ez
        w = self.weight
        fx, fy, fz = -w * sx, -w * sy, -w * sz
        cx, cy, cz = self.com
        g = self._g
        g[0], g[1], g[2] = fx, fy, fz
        g[3], g[4], g[5] = cy * fz - cz * fy, cz * fx - cx * fz, cx * fy - cy * fx

    def tool_gravity(self) -> tuple[float, ...]:
        """The tool's weight and moment the sensor reads at the current orientation (sensor frame)."""
        return tuple(self._g)

    def set_tare_reference(self) -> None:
        """Call at the moment of a tare: the tool weight at this orientation is now part of the zero."""
        self._gref[:] = self._g

    def clear_tare_reference(self) -> None:
        self._gref[:] = (0.0,) * 6

    # --- per cycle ------------------------------------------------------------------------------
    def apply(self, ws: Sequence[float], out: list[float]) -> None:
        """Sensor-frame wrench -> gravity-compensated plate-frame wrench, written into `out`."""
        g, gr = self._g, self._gref
        fx = ws[0] - (g[0] - gr[0])
        fy = ws[1] - (g[1] - gr[1])
        fz = ws[2] - (g[2] - gr[2])
        tx = ws[3] - (g[3] - gr[3])
        ty = ws[4] - (g[4] - gr[4])
        tz = ws[5] - (g[5] - gr[5])
        r = self.rm
        px = r[0] * fx + r[1] * fy + r[2] * fz
        py = r[3] * fx + r[4] * fy + r[5] * fz
        pz = r[6] * fx + r[7] * fy + r[8] * fz
        ox, oy, oz = self.offset
        out[0], out[1], out[2] = px, py, pz
        out[3] = r[0] * tx + r[1] * ty + r[2] * tz + (oy * pz - oz * py)
        out[4] = r[3] * tx + r[4] * ty + r[5] * tz + (oz * px - ox * pz)
        out[5] = r[6] * tx + r[7] * ty + r[8] * tz + (ox * py - oy * px)

    def force_along_base_z(self, wp: Sequence[float]) -> float:
        """Base-frame z component of a plate-frame force (R_p row 3 . F_p)."""
        ex, ey, ez = self._ez_plate
        return ex * wp[0] + ey * wp[1] + ez * wp[2]
