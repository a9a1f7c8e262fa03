"""The one validation of a configuration and an experiment, beyond each file's own schema.

`Setup.build` (so `rtcontrol run`, the daemon's start-up, tuning) and `rtcontrol check-config` call these
same functions, so whatever one refuses the other refuses. (The simulator's own sections are parsed by
rtcontrol.runs.setup's check_simulation and check_environment, through rtcontrol.runs.sim: this module
imports no simulator.) Each checks what a single file cannot:
numbers of one file against another's (a force reference against the controller's hard limit, the F/T
filter against the control rate's Nyquist frequency, a pose against the workspace and the legs' stroke).
Every refusal is a ConfigError naming the file, the key and the value. Bounds: docs/config-validation.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from drivers.canopen402.busload import BusLoad
from drivers.wiring import DeviceConfig
from rtcontrol.control.control_law import ControlLaw
from rtcontrol.control.experiment import POSE_KEYS, Experiment
from rtcontrol.control.impedance import stability_margin
from rtcontrol.control.shaping import RateLimiter
from rtcontrol.control.supervisor import FEEDBACK_TIMEOUT_MAX_S, Limits
from rtcontrol.core.config import Section
from rtcontrol.core.errors import ConfigError
from rtcontrol.core.strict_yaml import shown_path
from rtcontrol.model.platform import Platform
from rtcontrol.runtime import rt

# objects the drive driver writes or reads at start-up (drivers/canopen402/driver.py): an EDS without
# them passed check-config and failed when the drives were opened
EDS_OBJECTS = (0x1006, 0x1016, 0x1017, 0x1400, 0x1600, 0x1800, 0x1A00, 0x6040, 0x6041, 0x605A, 0x6060, 0x6061)
SEGMENT_SAMPLES = 16  # points checked between two waypoints (IK is not linear in the pose)
_UNITS = (1e-3, 1e-3, 1e-3, math.pi / 180, math.pi / 180, math.pi / 180)  # file units (mm, deg) -> m, rad


@dataclass(frozen=True)
class Controller:
    """controller.yaml, validated against the platform: the law, the supervisor's limits, shaping, timing."""

    law: ControlLaw
    limits: Limits
    shaper: RateLimiter
    timing: rt.RtSettings
    file: str


def check_platform(platform: Platform, file: str | Path) -> str:
    """platform.yaml beyond its schema: home inside the soft stroke, a leg speed limit the actuator can reach.

    Returns a one-line summary (check-config prints it).
    """
    file = str(file)
    legs = platform.legs
    home = platform.inverse_list(list(platform.home))
    if legs is None:
        raise _error(file, "legs", "missing required key (the supervisor's leg limits)")
    lo, hi = legs.length_min + legs.soft_margin, legs.length_max - legs.soft_margin
    for i, length in enumerate(home):
        if not lo < length < hi:
            raise _error(file, "geometry.home_height_m", f"the home pose puts leg {i + 1} at {length * 1000:.1f} "
                              f"mm, outside the soft stroke {lo * 1000:.1f}-{hi * 1000:.1f} mm",
                              platform.geometry.home_height)
    act = platform.actuator
    if act is not None:
        # the supervisor's LEG_VELOCITY limit above the no-load speed (supply / back-EMF) can never trip
        no_load = act.supply_V / act.motor.Kb * act.pitch / (2 * math.pi)
        if legs.velocity_max > no_load:
            raise _error(file, "legs.velocity_max_m_per_s", f"must be <= the actuator's no-load speed "
                              f"{no_load:.3f} m/s (supply_V / Kb x pitch / 2 pi)", legs.velocity_max)
    return (f"home legs {home[0] * 1000:.1f} mm, stroke {legs.length_min * 1000:.0f}-"
            f"{legs.length_max * 1000:.0f} mm")


def check_controller(platform: Platform, ctl: Section) -> Controller:
    """controller.yaml: the law, the limits (bounded by the platform and the control rate), shaping, timing."""
    law = ControlLaw.from_section(platform, ctl)
    rate = 1.0 / law.dt
    limits = Limits.from_sections(platform.legs, ctl.section("limits"), platform=platform, rate_hz=rate)
    # shaping is not bounded by the legs' speed: tuning steps the reference unshaped on purpose, and
    # the supervisor's LEG_VELOCITY limit (bounded in check_platform) is what stops a fast leg
    shaper = RateLimiter.from_section(ctl.section("shaping"), law.dt)
    return Controller(law, limits, shaper, timing(ctl.section("timing", {})), ctl.file)


def timing(t: Section) -> rt.RtSettings:
    """controller.yaml `timing`: the real-time settings of the loop's process."""
    t.reject_unknown({"sched_fifo_priority", "cpu", "lock_memory", "freeze_gc", "dma_latency"})
    cpu = t.raw("cpu", None)
    if cpu is not None and (not isinstance(cpu, int) or isinstance(cpu, bool) or not 0 <= cpu < 4096):
        raise t.error("cpu", "must be a CPU number or null", cpu)
    return rt.RtSettings(
        priority=t.integer("sched_fifo_priority", 80, ge=0, le=99),
        cpu=cpu,
        lock_memory=t.boolean("lock_memory", True),
        freeze_gc=t.boolean("freeze_gc", True),
        dma_latency=t.boolean("dma_latency", True),
    )


def check_devices(devices: DeviceConfig, controller: Controller) -> list[BusLoad]:
    """devices.yaml against the controller: CAN bus load and feedback timeouts at the control rate, the F/T
    low-pass below Nyquist, the haptic workspace inside the supervisor's. Returns the bus loads."""
    file = devices.file
    rate = 1.0 / controller.law.dt
    loads = devices.can.check_bus_load(rate)
    check_eds(devices)
    most = max(1, int(FEEDBACK_TIMEOUT_MAX_S * rate))
    if devices.can.tpdo_missing_limit > most:
        raise _error(file, "can.tpdo_missing_limit", f"must be <= {most} ({FEEDBACK_TIMEOUT_MAX_S:g} s at "
                          f"{rate:g} Hz)", devices.can.tpdo_missing_limit)
    ft = devices.ft
    if ft.timeout_periods > most:
        raise _error(file, "ft_sensor.timeout_periods", f"must be <= {most} ({FEEDBACK_TIMEOUT_MAX_S:g} s at "
                          f"{rate:g} Hz)", ft.timeout_periods)
    if ft.filter.kind != "none" and not ft.filter.cutoff_hz < rate / 2:
        # the filter runs at the control rate: at or over Nyquist a Butterworth is unstable and a
        # first-order filter is no filter
        raise _error(file, "ft_sensor.filter.cutoff_hz", f"must be below Nyquist, {rate / 2:g} Hz at the "
                          f"control rate {rate:g} Hz ({controller.file} rate_hz)", ft.filter.cutoff_hz)
    if devices.haptic is not None:
        m = devices.haptic.mapping
        lim = controller.limits
        # the operator's reference must not ask the legs for more than the supervisor allows
        if m.rate_limit_mm_per_s / 1000.0 > lim.leg_velocity:
            raise _error(file, "haptic.rate_limit_mm_per_s", f"must be <= the legs' speed limit "
                         f"{lim.leg_velocity * 1000:g} mm/s (platform.yaml legs.velocity_max_m_per_s)",
                         m.rate_limit_mm_per_s)
        for k, key in enumerate(POSE_KEYS):
            a, b = m.workspace_lo[k] * _UNITS[k], m.workspace_hi[k] * _UNITS[k]
            if a < lim.workspace_lo[k] - 1e-12 or b > lim.workspace_hi[k] + 1e-12:
                raise _error(file, f"haptic.workspace.{key}", "must lie inside the controller's workspace "
                                  f"{_shown_range(lim, k)} ({controller.file} limits.workspace)",
                                  [m.workspace_lo[k], m.workspace_hi[k]])
    return loads


def check_eds(devices: DeviceConfig) -> None:
    """devices.yaml `can.eds`: parsed as the drive driver parses it, with the objects it uses at start-up."""
    import canopen  # python-can and canopen: only where devices are checked, not on importing this module

    path = devices.can.eds_path
    try:
        od = canopen.import_od(str(path), 1)
    except Exception as exc:  # noqa: BLE001 - any failure of the third-party parser is a bad file
        raise _error(devices.file, "can.eds", f"not a readable EDS ({type(exc).__name__}: "
                     f"{' '.join(str(exc).split())[:120]})", str(path)) from exc
    missing = [f"0x{index:04X}" for index in EDS_OBJECTS if index not in od]
    if missing:
        raise _error(devices.file, "can.eds", f"lacks objects the drive driver uses: {', '.join(missing)}", str(path))


def check_experiment(exp: Experiment, platform: Platform, controller: Controller) -> None:
    """An experiment against the controller and the platform.

    Refused, never clamped: a force reference (pose or any waypoint) at or over the controller's hard
    limit; an experiment `limits.max_force_N` over the controller's `limits.max_force_N` (an experiment
    may only lower the hard limit: silently running at the lower of the two hid typos like 300 for 30);
    a pose or waypoint outside the workspace, or one (or a point between two) that puts a leg outside
    the soft stroke; objects eq 19 does not allow (the simulator's parse of `environment:` is
    rtcontrol.runs.setup.check_environment's).
    """
    lim = controller.limits
    file = exp.file
    for key, force in _forces(exp):
        if force >= lim.max_force:
            raise _error(file, key, f"must be below the controller's hard force limit {lim.max_force:g} N "
                              f"({controller.file} limits.max_force_N)", force)
    if exp.max_force_N > lim.max_force:
        how = " (the default, max(30, 3 x force_N))" if exp.max_force_default else ""
        raise _error(file, "limits.max_force_N", f"must be <= the controller's hard limit {lim.max_force:g} N "
                          f"({controller.file} limits.max_force_N): an experiment may only lower it{how}",
                          exp.max_force_N)
    where = [_pose_key(exp, i) for i in range(len(exp.waypoints))]
    for i, w in enumerate(exp.waypoints):
        for k, key in enumerate(POSE_KEYS):
            if not lim.workspace_lo[k] - 1e-12 <= w.offset[k] <= lim.workspace_hi[k] + 1e-12:
                raise _error(file, f"{where[i]}.{key}", f"outside the workspace {_shown_range(lim, k)} "
                                  f"({controller.file} limits.workspace)", round(w.offset[k] / _UNITS[k], 9))
    home = [float(v) for v in platform.home]
    for i, w in enumerate(exp.waypoints):
        prev = exp.waypoints[i - 1].offset if i else (0.0,) * 6  # the first move starts at home
        for j in range(SEGMENT_SAMPLES, 0, -1):  # the waypoint itself first, then the way to it
            f = j / SEGMENT_SAMPLES
            pose = [h + a + f * (b - a) for h, a, b in zip(home, prev, w.offset, strict=True)]
            for leg, length in enumerate(platform.inverse_list(pose)):
                if not lim.leg_min <= length <= lim.leg_max:
                    between = "" if j == SEGMENT_SAMPLES else f" on the way from {where[i - 1] if i else 'home'}"
                    raise _error(file, where[i], f"puts leg {leg + 1} at {length * 1000:.1f} mm{between}, "
                                      f"outside the soft stroke {lim.leg_min * 1000:.1f}-{lim.leg_max * 1000:.1f} mm")
    check_objects(exp, controller.law)
    check_reachable(exp, platform, controller)


def _object_sections(exp: Experiment) -> list[Section]:
    """The objects of `environment:` (`object:` and `objects:`), as sections naming their keys."""
    env = Section(exp.environment, exp.file, "environment")
    objects = []
    if "object" in env:
        objects.append(env.section("object"))
    if "objects" in env:
        raw = env.raw("objects")
        if not isinstance(raw, list):
            raise env.error("objects", "must be a list of mappings", raw)
        for i, item in enumerate(raw):
            if not isinstance(item, dict):
                raise env.error(f"objects[{i}]", "must be a mapping", item)
            objects.append(Section(item, exp.file, env.key(f"objects[{i}]")))
    return objects


def check_objects(exp: Experiment, law: ControlLaw) -> None:
    """Eq 19 for each object of `environment:`: xi >= 0.5 (sqrt(1 + 2 K_e/K) - 1), else a config error."""
    objects = _object_sections(exp)
    xi, k_filter = law.impedance.damping_ratio, law.impedance.stiffness
    for o in objects:
        o.number("z_mm")
        ke = o.number("stiffness_N_per_m", gt=0)
        margin = stability_margin(xi, ke, k_filter)
        if margin < 0:
            raise o.error("stiffness_N_per_m", f"eq 19 stability needs xi >= {xi - margin:.3f} against the "
                          f"filter's K = {k_filter:g} N/m, the controller has xi = {xi:.3f}", ke)


def contact_height(force: float, objects: list[tuple[float, float]]) -> float:
    """The tool's z offset from home (m) at which the objects, (surface z m, stiffness N/m) each, press
    back with `force` N in total: the springs act in parallel once touched (the simulator's contact)."""
    total_k, total_kz = 0.0, 0.0
    ordered = sorted(objects)
    for i, (z, k) in enumerate(ordered):
        total_k += k
        total_kz += k * z
        height = (force + total_kz) / total_k  # force = sum k_j (height - z_j) over the touched ones
        if i == len(ordered) - 1 or height <= ordered[i + 1][0]:
            return height
    raise AssertionError("unreachable")


def check_reachable(exp: Experiment, platform: Platform, controller: Controller) -> None:
    """Each force reference against the objects the experiment declares (`environment:`, which the simulator
    knows and the controller does not): the height at which they press back with that force, f_r / K_e into
    the object, must lie inside the workspace's z range, and that pose (the waypoint's x, y and angles)
    must keep every leg inside the soft stroke. Else no law could reach the force: a config error naming
    the force's key and value. (The force against the force limits is refused in check_experiment and
    Experiment; plate tilt is ignored: the objects' heights are taken at the tool's own z.)"""
    sections = _object_sections(exp)
    if not sections:
        return
    objects = [(o.number("z_mm") / 1000.0, o.number("stiffness_N_per_m", gt=0)) for o in sections]
    lim = controller.limits
    home = [float(v) for v in platform.home]
    for i, w in enumerate(exp.waypoints):
        force = exp.force_N if w.force is None else w.force
        if force <= 0:
            continue
        key = f"reference.waypoints[{i}].force_N" if w.force is not None else "reference.force_N"
        z = contact_height(force, objects)
        what = f"needs z = {z * 1000:.2f} mm against {_described(sections, objects)}"
        if z > lim.workspace_hi[2] + 1e-12:
            raise _error(exp.file, key, f"unreachable: it {what}, beyond the workspace's {lim.workspace_hi[2] * 1000:g}"
                              f" mm ({Path(controller.file).name} limits.workspace.z_mm)", force)
        pose = [h + o for h, o in zip(home, w.offset, strict=True)]
        pose[2] = home[2] + z
        for leg, length in enumerate(platform.inverse_list(pose)):
            if not lim.leg_min <= length <= lim.leg_max:
                raise _error(exp.file, key, f"unreachable: it {what}, which puts leg {leg + 1} at "
                                  f"{length * 1000:.1f} mm, outside the soft stroke {lim.leg_min * 1000:.1f}-"
                                  f"{lim.leg_max * 1000:.1f} mm", force)


def _described(sections: list[Section], objects: list[tuple[float, float]]) -> str:
    if len(objects) == 1:
        z, k = objects[0]
        return f"{sections[0].prefix.rstrip('.')} (surface {z * 1000:g} mm, {k:g} N/m)"
    return f"the {len(objects)} objects of environment"


def _error(file: str, key: str, problem: str, value: object = None) -> ConfigError:
    return ConfigError(shown_path(file), key, problem, value)


def _forces(exp: Experiment) -> list[tuple[str, float]]:
    out = [("reference.force_N", exp.force_N)]
    out += [(f"reference.waypoints[{i}].force_N", w.force) for i, w in enumerate(exp.waypoints) if w.force is not None]
    return out


def _pose_key(exp: Experiment, i: int) -> str:
    return f"reference.waypoints[{i}]" if exp.from_waypoints else "reference.pose"


def _shown_range(lim: Limits, k: int) -> str:
    unit = "mm" if k < 3 else "deg"
    return f"[{lim.workspace_lo[k] / _UNITS[k]:g}, {lim.workspace_hi[k] / _UNITS[k]:g}] {unit}"
