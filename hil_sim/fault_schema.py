"""The fault schedule's schema: an experiment's (or a drill's) `faults:` list, parsed and validated.

Light on purpose: loading a run's configuration validates its faults without importing the plant or
the emulators (hil_sim.faults, the injector, does that). The YAML form, the kinds and their keys are
described in hil_sim.faults.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.canopen402 import codecs as cc
from hil_sim.contact import ContactObject
from hil_sim.interfaces import INJECT_KINDS
from rtcontrol.core.config import Section, load_yaml

FRAME_CLASSES = ("tpdo", "heartbeat", "emcy", "all")

# kind -> keys it accepts besides t_s and kind (validation is in _parse_params)
KINDS: dict[str, frozenset[str]] = {
    "can_drop": frozenset({"leg", "frames", "what"}),
    "can_delay": frozenset({"leg", "delay_ms", "frames", "what"}),
    "drive_fault": frozenset({"leg", "code"}),
    "drive_emcy": frozenset({"leg", "code"}),
    "drive_heartbeat_loss": frozenset({"leg", "duration_s"}),
    "ft_stall": frozenset({"duration_s"}),
    "ft_stop": frozenset(),
    "ft_status": frozenset({"status", "duration_s"}),
    "ft_corrupt": frozenset({"packet", "count"}),
    "ft_drop": frozenset({"records"}),
    "estop_press": frozenset(),
    "estop_release": frozenset(),
    "estop_heartbeat_loss": frozenset({"duration_s"}),
    "estop_garbage": frozenset({"bytes"}),
    "estop_corrupt": frozenset({"frames", "forged_flags"}),
    "estop_unplug": frozenset(),
    "haptic_garbage": frozenset({"bytes"}),
    "haptic_corrupt": frozenset({"frames"}),
    "haptic_stop": frozenset({"duration_s"}),
    "object_appears": frozenset({"z_mm", "stiffness_N_per_m", "damping_N_s_per_m", "x_mm", "y_mm"}),
    "force_spike": frozenset({"fx_N", "fy_N", "fz_N", "tx_Nm", "ty_Nm", "tz_Nm", "duration_s"}),
    "encoder_jump": frozenset({"leg", "mm"}),
}


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: when (s from the schedule's start), what, validated parameters (SI, legs 0..5)."""

    t_s: float
    kind: str
    params: dict[str, Any] = field(default_factory=dict)
    where: str = "<code>"  # file: key, for messages

    @property
    def name(self) -> str:
        extra = " ".join(f"{k}={v}" for k, v in sorted(self.params.items()))
        return f"{self.kind}({extra})" if extra else self.kind


def parse_faults(raw: object, file: str = "<faults>", key: str = "faults") -> list[Fault]:
    """Validate a `faults:` list; every error names the file, the key (faults[i].leg) and the value."""
    if raw is None:
        return []
    if not isinstance(raw, list):
        raise Section({key: raw}, file, "").error(key, "must be a list of {t_s, kind, ...} mappings", raw)
    out = []
    for i, item in enumerate(raw):
        parent = Section({f"{key}[{i}]": item}, file, "")
        if not isinstance(item, dict):
            raise parent.error(f"{key}[{i}]", "must be a mapping", item)
        s = parent.section(f"{key}[{i}]")
        kind = s.string("kind", choices=tuple(KINDS))
        s.reject_unknown({"t_s", "kind"} | KINDS[kind])
        out.append(Fault(s.number("t_s", ge=0), kind, _parse_params(kind, s), f"{file}: {s.prefix}"))
    return sorted(out, key=lambda f: f.t_s)


def load_faults(experiment_file: str | Path) -> list[Fault]:
    """The `faults:` list of an experiment file (empty when it has none)."""
    s = load_yaml(experiment_file)
    return parse_faults(s.raw("faults", None), s.file)


def _leg(s: Section) -> int:
    return s.integer("leg", ge=1, le=6) - 1


def _duration(s: Section, p: dict[str, Any]) -> None:
    if "duration_s" in s:
        p["duration_s"] = s.number("duration_s", gt=0)


def _parse_params(kind: str, s: Section) -> dict[str, Any]:
    p: dict[str, Any] = {}
    if kind in ("can_drop", "can_delay"):
        p["leg"] = _leg(s)
        p["what"] = s.string("what", "tpdo", choices=FRAME_CLASSES)
        if "frames" in s:
            p["frames"] = s.integer("frames", ge=1)
        if kind == "can_delay":
            p["delay_s"] = s.number("delay_ms", gt=0) / 1000.0
    elif kind in ("drive_fault", "drive_emcy"):
        p["leg"] = _leg(s)
        default = cc.EMCY_OVERCURRENT if kind == "drive_fault" else cc.EMCY_OVERTEMPERATURE
        p["code"] = s.integer("code", default, ge=1, le=0xFFFF)
    elif kind == "drive_heartbeat_loss":
        p["leg"] = _leg(s)
        _duration(s, p)
    elif kind in ("ft_stall", "haptic_stop", "estop_heartbeat_loss"):
        _duration(s, p)
    elif kind == "ft_status":
        p["status"] = s.integer("status", 0x80000000, ge=1, le=0xFFFFFFFF)
        _duration(s, p)
    elif kind == "ft_corrupt":
        p["packet"] = s.string("packet", "garbage", choices=INJECT_KINDS)
        p["count"] = s.integer("count", 1, ge=1, le=10_000)
    elif kind == "ft_drop":
        p["records"] = s.integer("records", ge=1)
    elif kind in ("estop_garbage", "haptic_garbage"):
        p["bytes"] = s.integer("bytes", 64, ge=1, le=65_536)
    elif kind == "estop_corrupt":
        p["frames"] = s.integer("frames", 1, ge=1)
        if "forged_flags" in s:
            p["forged_flags"] = s.integer("forged_flags", ge=0, le=0xFF)
    elif kind == "haptic_corrupt":
        p["frames"] = s.integer("frames", 1, ge=1)
    elif kind == "object_appears":
        keys = KINDS[kind]
        p["object"] = ContactObject.from_section(Section({k: v for k, v in s.data.items() if k in keys}, s.file,
                                                         s.prefix))
    elif kind == "force_spike":
        p["wrench"] = (s.number("fx_N", 0.0), s.number("fy_N", 0.0), s.number("fz_N", 0.0),
                       s.number("tx_Nm", 0.0), s.number("ty_Nm", 0.0), s.number("tz_Nm", 0.0))
        p["duration_s"] = s.number("duration_s", gt=0)
    elif kind == "encoder_jump":
        p["leg"] = _leg(s)
        mm = s.number("mm")
        if mm == 0:
            raise s.error("mm", "must be non-zero (the jump of the leg's reported position)", mm)
        p["offset_m"] = mm / 1000.0
    return p
