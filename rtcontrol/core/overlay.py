"""YAML overlays on parsed data: a copy of a config with some keys changed, never a regex on its text.

Keys are dotted paths into nested mappings (`"timing.rate_hz"`, `"ft_sensor.software_bias_samples"`);
a path must exist unless `create=True`, so a typo or a moved key fails loudly instead of silently
changing nothing. Lists are edited by the caller on the parsed data (`load` / `dump`).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from rtcontrol.core import strict_yaml
from rtcontrol.core.errors import ConfigError


def load(path: str | Path) -> dict[str, Any]:
    """A YAML mapping file, parsed as strictly as load_yaml parses it (an empty file is an empty mapping):
    a copy must not silently resolve a duplicate key that the original is refused for."""
    data = strict_yaml.parse(strict_yaml.read_text(path), strict_yaml.shown_path(path)) or {}
    if not isinstance(data, dict):
        raise ConfigError(str(path), "(top level)", f"must be a mapping, not {type(data).__name__}")
    return data


def dump(data: Mapping[str, Any], path: str | Path, header: str | None = None) -> Path:
    """Write `data` as YAML (keys in their order), with `header` as a leading comment."""
    text = yaml.safe_dump(dict(data), sort_keys=False)
    if header:
        text = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) + text
    Path(path).write_text(text)
    return Path(path)


def apply(data: Mapping[str, Any], changes: Mapping[str, Any], *, create: bool = False,
          where: str = "<data>") -> dict[str, Any]:
    """A deep copy of `data` with each dotted key of `changes` set to its value."""
    out = copy.deepcopy(dict(data))
    for dotted, value in changes.items():
        node: Any = out
        parts = dotted.split(".")
        for i, part in enumerate(parts):
            if not isinstance(node, dict):
                raise ConfigError(where, ".".join(parts[:i]), f"is not a mapping, cannot set {dotted}")
            if i == len(parts) - 1:
                if part not in node and not create:
                    raise ConfigError(where, dotted, "no such key to replace")
                node[part] = copy.deepcopy(value)
            else:
                if part not in node:
                    if not create:
                        raise ConfigError(where, ".".join(parts[:i + 1]), f"no such key (setting {dotted})")
                    node[part] = {}
                node = node[part]
    return out


def overlay_file(src: str | Path, dst: str | Path, changes: Mapping[str, Any], *, create: bool = False,
                 header: str | None = None) -> Path:
    """`dst` = the YAML file `src` with `changes` applied (see `apply`); `dst` may be `src`."""
    return dump(apply(load(src), changes, create=create, where=str(src)), dst, header)
