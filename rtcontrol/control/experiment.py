"""Experiment files (YAML): what to run, validated once at load with file/key/value errors.

    name: fig9-sponge-5N          # required
    duration_s: 3.0               # required
    reference:
      pose: {z_mm: 11.0}          # offset from home: x_mm y_mm z_mm roll_deg pitch_deg yaw_deg
      # or waypoints: [{t_s: 0.0, z_mm: 15.0}, {t_s: 2.0, z_mm: 0.0}]   (linear in between)
      force_N: 5.0                # desired contact force along the platform z axis (0: none)
      source: file                # or haptic: the pose reference comes from the haptic device
    environment:                  # read by the HIL simulator only
      object: {z_mm: 9.0, stiffness_N_per_m: 4700}
    limits:
      max_force_N: 30.0           # hard maximum contact force for this experiment
    platform: ../platform.yaml    # optional: other platform/controller files (relative to this one)
    controller: ../controller.yaml

This module checks what the file alone can say (types, order of waypoints, every force reference below
the experiment's max_force_N). What needs the controller and the platform (forces against the
controller's hard limit, poses against the workspace and the legs' stroke) is rtcontrol.runs.validate's
check_experiment, run by every Setup.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtcontrol.core.config import Section, load_yaml

NAME_MAX = 100
MAX_WAYPOINTS = 1000  # each is checked against the stroke at load (16 IK points per segment)
POSE_KEYS = ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")
_SCALE = (1e-3, 1e-3, 1e-3, math.pi / 180, math.pi / 180, math.pi / 180)


def pose_offset(s: Section, allowed_extra: frozenset[str] = frozenset()) -> tuple[float, ...]:
    """An offset-from-home mapping -> (x, y, z, roll, pitch, yaw) in m and rad."""
    s.reject_unknown(set(POSE_KEYS) | allowed_extra)
    return tuple(s.number(k, 0.0) * scale for k, scale in zip(POSE_KEYS, _SCALE, strict=True))


@dataclass(frozen=True)
class Waypoint:
    t: float
    offset: tuple[float, ...]  # m, rad from home
    force: float | None  # N, or None: keep the experiment's force reference


@dataclass(frozen=True)
class Experiment:
    name: str
    duration_s: float
    waypoints: tuple[Waypoint, ...]
    force_N: float  # 0 = no force control
    source: str  # "file" or "haptic"
    max_force_N: float
    environment: dict[str, Any] = field(default_factory=dict)
    platform_file: Path | None = None
    controller_file: Path | None = None
    file: str = ""
    from_waypoints: bool = False  # the file gave `waypoints` (else `pose`): for messages naming the key
    max_force_default: bool = False  # max_force_N was not given (the default was used)

    @property
    def force_control(self) -> bool:
        return self.force_N > 0 or any(w.force for w in self.waypoints)

    @classmethod
    def from_yaml(cls, path: str | Path) -> Experiment:
        return cls.from_section(load_yaml(path))

    @classmethod
    def from_section(cls, s: Section) -> Experiment:
        s.reject_unknown({"name", "description", "duration_s", "reference", "environment", "limits",
                          "platform", "controller", "faults"})
        name = s.string("name")
        # the name becomes a run folder's name: no separators, no control characters, not . or ..
        if (not name.strip() or "/" in name or "\\" in name or not name.isprintable() or len(name) > NAME_MAX
                or name.strip(".") == ""):
            raise s.error("name", f"must be a printable name of at most {NAME_MAX} characters without '/'", name)
        duration = s.number("duration_s", gt=0, le=24 * 3600)
        ref = s.section("reference")
        ref.reject_unknown({"pose", "waypoints", "force_N", "source"})
        force = ref.number("force_N", 0.0, ge=0)
        source = ref.string("source", "file", choices=("file", "haptic"))
        if "pose" in ref and "waypoints" in ref:
            raise ref.error("pose", "give either pose or waypoints, not both")
        if "waypoints" in ref:
            raw = ref.raw("waypoints")
            if not isinstance(raw, list) or not raw:
                raise ref.error("waypoints", "must be a non-empty list of {t_s: ..., <pose keys>}", raw)
            if len(raw) > MAX_WAYPOINTS:
                raise ref.error("waypoints", f"must have at most {MAX_WAYPOINTS} waypoints", len(raw))
            points: list[Waypoint] = []
            for i, item in enumerate(raw):
                if not isinstance(item, dict):
                    raise ref.error(f"waypoints[{i}]", "must be a mapping", item)
                w = Section(item, ref.file, ref.key(f"waypoints[{i}]"))
                t = w.number("t_s", ge=0, le=24 * 3600)
                if points and t < points[-1].t:
                    raise w.error("t_s", f"waypoints must be in time order (previous t_s {points[-1].t})", t)
                wf = w.number("force_N", ge=0) if "force_N" in w else None
                points.append(Waypoint(t, pose_offset(w, frozenset({"t_s", "force_N"})), wf))
            waypoints = tuple(points)
        else:
            waypoints = (Waypoint(0.0, pose_offset(ref.section("pose", {})), None),)
        limits = s.section("limits", {})
        limits.reject_unknown({"max_force_N"})
        max_force = limits.number("max_force_N", max(30.0, 3 * force), gt=0)
        if force >= max_force:
            raise limits.error("max_force_N", f"must exceed the force reference {force:g} N", max_force)
        for i, point in enumerate(waypoints):
            if point.force is not None and point.force >= max_force:
                raise ref.error(f"waypoints[{i}].force_N",
                                f"must be below the experiment's max_force_N {max_force:g} N", point.force)
        env = s.raw("environment", {})
        if not isinstance(env, dict):
            raise s.error("environment", "must be a mapping", env)
        base = Path(s.file).parent
        plat = base / _file_name(s, "platform") if "platform" in s else None
        ctrl = base / _file_name(s, "controller") if "controller" in s else None
        return cls(name, duration, waypoints, force, source, max_force, env, plat, ctrl, s.file,
                   from_waypoints="waypoints" in ref, max_force_default="max_force_N" not in limits)


def _file_name(s: Section, key: str) -> str:
    """A file named by the experiment: refused here, naming the key, if it cannot be a path at all."""
    name = s.string(key)
    if not name or not name.isprintable():
        raise s.error(key, "must be a file name (non-empty, no NUL or control characters)", name)
    return name


class ReferenceTrack:
    """Piecewise-linear reference offsets in time; `at(t)` fills a preallocated list (no allocation)."""

    def __init__(self, experiment: Experiment, home: tuple[float, ...] | list[float]) -> None:
        self.home = [float(v) for v in home]
        self.times = [w.t for w in experiment.waypoints]
        self.poses = [[h + o for h, o in zip(self.home, w.offset, strict=True)] for w in experiment.waypoints]
        self.forces = [experiment.force_N if w.force is None else w.force for w in experiment.waypoints]
        self.pose = list(self.poses[0])
        self.force = self.forces[0]
        self._k = 0

    def at(self, t: float) -> list[float]:
        times, n = self.times, len(self.times)
        k = self._k
        if k > 0 and t < times[k]:
            k = 0  # time went backwards (a new run): search again from the start
        while k + 1 < n and t >= times[k + 1]:
            k += 1
        self._k = k
        a = self.poses[k]
        if k + 1 < n and t > times[k]:
            b = self.poses[k + 1]
            span = times[k + 1] - times[k]
            w = (t - times[k]) / span
            for i in range(6):
                self.pose[i] = a[i] + w * (b[i] - a[i])
            self.force = self.forces[k] + w * (self.forces[k + 1] - self.forces[k])
        else:
            for i in range(6):
                self.pose[i] = a[i]
            self.force = self.forces[k]
        return self.pose
