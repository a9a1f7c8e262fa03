"""Counts-per-unit calibration from the sensor's web server (`GET /netftapi2.xml`).

The Net F/T reports force/torque in counts; `cfgcpf` / `cfgcpt` in netftapi2.xml give counts per
force/torque unit of the active configuration, and `scfgfu` / `scfgtu` name those units. We convert
to SI here once, at start-up, so the cycle multiplies counts by a single precomputed scale.
Stdlib only: urllib for the request, xml.etree for the document (root `<netft>` on the box).
"""

from __future__ import annotations

import math
import urllib.error
import urllib.request
import xml.etree.ElementTree as ET
from dataclasses import dataclass

from rtcontrol.core.errors import DeviceTimeout, DriverError, ProtocolError

# Unit strings as the box spells them (several firmware spellings) -> SI factor.
FORCE_UNITS_TO_N = {
    "N": 1.0, "kN": 1000.0, "lbf": 4.4482216152605, "klbf": 4448.2216152605,
    "kgf": 9.80665, "kg": 9.80665, "gf": 0.00980665, "g": 0.00980665,
}  # fmt: skip
TORQUE_UNITS_TO_NM = {
    "Nm": 1.0, "N-m": 1.0, "N m": 1.0, "Nmm": 0.001, "N-mm": 0.001, "kNm": 1000.0, "kN-m": 1000.0,
    "lbf-in": 0.112984829, "lbfin": 0.112984829, "lbf-ft": 1.3558179483, "lbfft": 1.3558179483,
    "kgf-cm": 0.0980665, "kg-cm": 0.0980665, "kgfcm": 0.0980665,
}  # fmt: skip


class CalibrationError(ProtocolError):
    """netftapi2.xml is missing, malformed or carries unusable values."""


@dataclass(frozen=True)
class Calibration:
    counts_per_force: float  # counts per force unit (force_unit)
    counts_per_torque: float  # counts per torque unit (torque_unit)
    force_unit: str = "N"
    torque_unit: str = "Nm"
    rdt_rate_hz: float | None = None  # comrdtrate, when the document has it

    @property
    def force_scale(self) -> float:
        """Newtons per count."""
        return FORCE_UNITS_TO_N[self.force_unit] / self.counts_per_force

    @property
    def torque_scale(self) -> float:
        """Newton metres per count."""
        return TORQUE_UNITS_TO_NM[self.torque_unit] / self.counts_per_torque


def _text(root: ET.Element, tag: str) -> str | None:
    el = root.find(f".//{tag}") if root.tag != tag else root
    if el is None or el.text is None:
        return None
    return el.text.strip()


def _positive(root: ET.Element, tag: str, source: str) -> float:
    text = _text(root, tag)
    if text is None:
        raise CalibrationError(f"{source}: <{tag}> missing")
    try:
        value = float(text)
    except ValueError:
        raise CalibrationError(f"{source}: <{tag}> is not a number (got {text!r})") from None
    if not math.isfinite(value) or value <= 0:
        raise CalibrationError(f"{source}: <{tag}> must be a positive number (got {text!r})")
    return value


def _counts_per_unit(root: ET.Element, tag: str, source: str) -> float:
    """cfgcpf / cfgcpt: as the config's bounds (drivers.netft.config), 1 .. 2**31 - 1 counts per unit."""
    value = _positive(root, tag, source)
    if not 1.0 <= value <= 2**31 - 1:
        raise CalibrationError(f"{source}: <{tag}> must be 1 .. 2147483647 counts per unit (got {value:g})")
    return value


def parse_netftapi2(document: bytes | str, source: str = "netftapi2.xml") -> Calibration:
    """Calibration from the XML text; errors name the source and the offending element."""
    try:
        root = ET.fromstring(document)
    except ET.ParseError as exc:
        raise CalibrationError(f"{source}: not well-formed XML ({exc})") from None
    cpf = _counts_per_unit(root, "cfgcpf", source)
    cpt = _counts_per_unit(root, "cfgcpt", source)
    fu = _text(root, "scfgfu") or "N"
    tu = _text(root, "scfgtu") or "Nm"
    if fu not in FORCE_UNITS_TO_N:
        raise CalibrationError(f"{source}: <scfgfu> unknown force unit (got {fu!r})")
    if tu not in TORQUE_UNITS_TO_NM:
        raise CalibrationError(f"{source}: <scfgtu> unknown torque unit (got {tu!r})")
    rate_text = _text(root, "comrdtrate")
    rate = None
    if rate_text:
        try:
            rate = float(rate_text)
        except ValueError:
            raise CalibrationError(f"{source}: <comrdtrate> is not a number (got {rate_text!r})") from None
    return Calibration(cpf, cpt, fu, tu, rate)


def fetch_calibration(url: str, timeout_s: float = 2.0) -> Calibration:
    """GET the document and parse it (start-up only: this blocks for up to timeout_s)."""
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as resp:  # noqa: S310 - operator-configured URL
            body = resp.read()
    except TimeoutError as exc:
        raise DeviceTimeout(f"{url}: no answer within {timeout_s:g} s") from exc
    except urllib.error.HTTPError as exc:
        raise CalibrationError(f"{url}: HTTP {exc.code} {exc.reason}") from exc
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        if isinstance(reason, TimeoutError):
            raise DeviceTimeout(f"{url}: no answer within {timeout_s:g} s") from exc
        raise DriverError(f"{url}: cannot fetch calibration ({reason})") from exc
    return parse_netftapi2(body, url)
