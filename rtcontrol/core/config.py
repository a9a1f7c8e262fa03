"""Load YAML once and validate it, with errors naming the file, the key and the bad value.

A `Section` wraps one mapping of a loaded file and remembers where it came from, so every
accessor can raise a `ConfigError` that says `platform.yaml: geometry.r_t_m: must be > 0 (got -1)`.
"""

from __future__ import annotations

import math
import reprlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from rtcontrol.core import strict_yaml
from rtcontrol.core.errors import ConfigError

_MISSING = object()
_SHOWN_CHARS = 120  # a bad value is quoted in the message up to this length


def load_yaml(path: str | Path) -> Section:
    """Read a YAML file whose top level is a mapping, strictly (`rtcontrol.core.strict_yaml`): a bad file
    (not regular, over 1 MB, not UTF-8, a duplicate key, too deep, a huge integer) is a one-line ConfigError."""
    text = strict_yaml.read_text(path)
    name = strict_yaml.shown_path(path)
    data = strict_yaml.parse(text, name)
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(name, "<top level>", "must be a mapping", type(data).__name__)
    return Section(dict(data), str(path), "")  # the real path: experiments resolve their files from it


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict = 4, 12, 12, 12
_REPR.maxstring, _REPR.maxother, _REPR.maxlong = _SHOWN_CHARS, _SHOWN_CHARS, 40


class _Shown:
    """A value's repr cut to one short line, for messages: a 1 MB string, or aliases nesting a list a
    billion elements wide, must not become the message (nor take minutes to print)."""

    def __init__(self, value: object) -> None:
        text = _REPR.repr(value)
        self.text = text if len(text) <= _SHOWN_CHARS else text[:_SHOWN_CHARS] + "..."

    def __repr__(self) -> str:
        return self.text


def _finite(value: object) -> bool:
    """A real number float() can hold finitely (a huge int would raise OverflowError in math.isfinite)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    if isinstance(value, int):
        return abs(value) < strict_yaml.MAX_INT
    return math.isfinite(value)


def _not_finite(value: object) -> str:
    if isinstance(value, int) and not isinstance(value, bool):
        return "is too large (beyond +-2**63)"
    return "must be a finite number"


class Section:
    """A validated view of one mapping in a config file."""

    def __init__(self, data: Mapping[str, Any], file: str, prefix: str) -> None:
        self.data = data
        self.file = file
        self.prefix = prefix

    def key(self, name: str) -> str:
        name = str(name) if str(name).isprintable() else repr(str(name))
        if len(name) > _SHOWN_CHARS:  # keys appear only in messages: a 1 MB key must not become one
            name = name[:_SHOWN_CHARS] + "..."
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str, problem: str, value: object = None) -> ConfigError:
        if not (value is None or isinstance(value, bool | int | float) or (isinstance(value, str)
                                                                         and len(value) <= _SHOWN_CHARS)):
            value = _Shown(value)  # containers and long strings: bounded (scalars kept for callers)
        return ConfigError(strict_yaml.shown_path(self.file), self.key(name), problem, value)

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def __iter__(self) -> Iterator[str]:
        return iter(self.data)

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        if name not in self.data:
            if default is _MISSING:
                raise self.error(name, "missing required key")
            return default
        return self.data[name]

    def section(self, name: str, default: Any = _MISSING) -> Section:
        value = self.raw(name, {} if default is not _MISSING else _MISSING)
        if not isinstance(value, Mapping):
            raise self.error(name, "must be a mapping", value)
        return Section(value, self.file, self.key(name))

    def number(
        self,
        name: str,
        default: Any = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float:
        value = self.raw(name, default)
        if not _finite(value):
            raise self.error(name, _not_finite(value), value)
        value = float(value)
        if gt is not None and not value > gt:
            raise self.error(name, f"must be > {gt:g}", value)
        if ge is not None and not value >= ge:
            raise self.error(name, f"must be >= {ge:g}", value)
        if lt is not None and not value < lt:
            raise self.error(name, f"must be < {lt:g}", value)
        if le is not None and not value <= le:
            raise self.error(name, f"must be <= {le:g}", value)
        return value

    def integer(self, name: str, default: Any = _MISSING, *, ge: int | None = None, le: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, "must be an integer", value)
        if not _finite(value):
            raise self.error(name, _not_finite(value), value)
        if ge is not None and value < ge:
            raise self.error(name, f"must be >= {ge}", value)
        if le is not None and value > le:
            raise self.error(name, f"must be <= {le}", value)
        return value

    def string(self, name: str, default: Any = _MISSING, *, choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, "must be a string", value)
        if choices is not None and value not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}", value)
        return value

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, "must be true or false", value)
        return value

    def vector(self, name: str, length: int, default: Any = _MISSING) -> tuple[float, ...]:
        value = self.raw(name, default)
        if not isinstance(value, list | tuple) or len(value) != length:
            raise self.error(name, f"must be a list of {length} numbers", value)
        out = []
        for i, v in enumerate(value):
            if not _finite(v):
                raise self.error(f"{name}[{i}]", _not_finite(v), v)
            out.append(float(v))
        return tuple(out)

    def reject_unknown(self, allowed: set[str] | frozenset[str]) -> None:
        """Typos are errors: a key nobody reads is almost always a misspelt one."""
        for name in self.data:
            if name not in allowed:
                raise self.error(str(name), f"unknown key (expected one of {', '.join(sorted(allowed))})")
