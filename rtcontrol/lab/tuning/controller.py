"""The controller file as plain data, and a candidate's gains applied to it."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from rtcontrol.core.config import load_yaml
from rtcontrol.core.errors import ConfigError

_CONTROLLER_KEYS = {"rate_hz", "impedance", "force_law", "servo", "fuzzy", "limits", "shaping", "timing"}


def load_controller(path: str | Path) -> dict[str, Any]:
    """A controller.yaml as plain data (validated with its own platform on use)."""
    data = dict(load_yaml(path).data)
    unknown = set(data) - _CONTROLLER_KEYS
    if unknown:
        raise ConfigError(str(path), sorted(unknown)[0], f"not a controller key (allowed: {sorted(_CONTROLLER_KEYS)})")
    return data


def with_gains(controller: dict[str, Any], gains: dict[str, float]) -> dict[str, Any]:
    """A deep copy of controller data with dotted keys ("servo.kp_V_per_mm") replaced."""
    out = copy.deepcopy(controller)
    for key, value in gains.items():
        section, _, name = key.partition(".")
        if not isinstance(out.get(section), dict):
            raise ConfigError("<gains>", key, "no such controller section")
        out[section][name] = float(value)
    return out
