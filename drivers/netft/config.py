"""The `ft_sensor:` section of config/devices.yaml, validated into a typed NetFTConfig."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rtcontrol.core.config import Section, load_yaml

from .rdt import RDT_PORT

FILTER_KINDS = ("none", "first_order", "butterworth2")
# Ceilings (docs/config-validation.md). The filter's Nyquist bound and the timeout's bound in time need
# the control rate: rtcontrol's Setup checks them against controller.yaml rate_hz.
TIMEOUT_PERIODS_MAX = 1000
HTTP_TIMEOUT_MAX_S = 30.0
BIAS_SAMPLES_MAX = 100_000
CUTOFF_MAX_HZ = 3500.0  # half the Net F/T's 7 kHz internal rate: no control rate can carry more
BIAS_MODES = ("none", "software", "hardware")

_KEYS = frozenset({
    "host", "port", "local_port", "http_port", "url", "counts_per_force", "counts_per_torque",
    "http_timeout_s", "timeout_periods", "filter", "bias_on_start", "software_bias_samples",
    "kernel_filter",
})  # fmt: skip


@dataclass(frozen=True)
class FilterConfig:
    kind: str = "butterworth2"
    cutoff_hz: float = 100.0


@dataclass(frozen=True)
class NetFTConfig:
    host: str = "127.0.0.1"
    port: int = RDT_PORT
    local_port: int = 0  # 0: any free port (the sensor answers whatever port the request came from)
    url: str = ""  # netftapi2.xml address; derived from host/http_port when not given
    counts_per_force: float | None = None  # None = "auto": read cfgcpf over HTTP at start-up
    counts_per_torque: float | None = None  # None = "auto": read cfgcpt over HTTP at start-up
    http_timeout_s: float = 2.0
    timeout_periods: int = 5
    filter: FilterConfig = FilterConfig()
    bias_on_start: str = "software"
    software_bias_samples: int = 200
    kernel_filter: bool = True  # connect() the socket so the kernel drops other sources

    @property
    def auto_calibration(self) -> bool:
        return self.counts_per_force is None or self.counts_per_torque is None

    @classmethod
    def from_section(cls, s: Section) -> NetFTConfig:
        s.reject_unknown(_KEYS)
        host = s.string("host")
        if not host:
            raise s.error("host", "must not be empty", host)
        http_port = s.integer("http_port", 80, ge=1, le=65535)
        url = s.string("url", "") or f"http://{host}:{http_port}/netftapi2.xml"
        if not url.startswith(("http://", "https://")):
            raise s.error("url", "must be an http:// or https:// address", url)
        f = s.section("filter", {})
        f.reject_unknown({"type", "cutoff_hz"})
        kind = f.string("type", "butterworth2", choices=FILTER_KINDS)
        cutoff = f.number("cutoff_hz", 100.0, gt=0, lt=CUTOFF_MAX_HZ)
        return cls(
            host=host,
            port=s.integer("port", RDT_PORT, ge=1, le=65535),
            local_port=s.integer("local_port", 0, ge=0, le=65535),
            url=url,
            counts_per_force=_counts(s, "counts_per_force"),
            counts_per_torque=_counts(s, "counts_per_torque"),
            http_timeout_s=s.number("http_timeout_s", 2.0, gt=0, le=HTTP_TIMEOUT_MAX_S),
            timeout_periods=s.integer("timeout_periods", 5, ge=1, le=TIMEOUT_PERIODS_MAX),
            filter=FilterConfig(kind, cutoff),
            bias_on_start=s.string("bias_on_start", "software", choices=BIAS_MODES),
            software_bias_samples=s.integer("software_bias_samples", 200, ge=1, le=BIAS_SAMPLES_MAX),
            kernel_filter=s.boolean("kernel_filter", True),
        )

    @classmethod
    def from_yaml(cls, path: str | Path = "config/devices.yaml") -> NetFTConfig:
        return cls.from_section(load_yaml(path).section("ft_sensor"))


COUNTS_PER_UNIT_MIN = 1.0
COUNTS_PER_UNIT_MAX = float(2**31 - 1)


def _counts(s: Section, name: str) -> float | None:
    """A positive number of counts per N (or N m), or the string `auto`; never a silent default."""
    value = s.raw(name)
    if value == "auto":
        return None
    if isinstance(value, str):
        raise s.error(name, "must be a positive number or 'auto'", value)
    # below 1 count per unit the sensor could not resolve a newton; above int32 one unit would not fit the
    # RDT's counts: a value out there reads every force scaled away (and the force limit would never trip)
    return s.number(name, ge=COUNTS_PER_UNIT_MIN, le=COUNTS_PER_UNIT_MAX)
