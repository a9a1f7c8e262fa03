"""The drills' report: the rows, the table, and the telemetry checks of a drill's run folder."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.runtime.telemetry import FIELDS


def check_telemetry(path: Path, cycles: int, trip_cycle: int, state: str, kind: str) -> str:
    """'ok' if telemetry.csv has rows 1..cycles without a gap and the trip cycle records state/kind."""
    if not path.exists():
        return "no telemetry.csv"
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) != FIELDS:
            return "header does not match telemetry.FIELDS"
        ci, si, fi = FIELDS.index("cycle"), FIELDS.index("state"), FIELDS.index("fault")
        expect = 1
        trip_row = None
        for row in reader:
            c = int(float(row[ci]))
            if c != expect:
                return f"gap: row for cycle {c}, expected {expect}"
            if c == trip_cycle:
                trip_row = row
            expect += 1
    if expect - 1 != cycles:
        return f"{expect - 1} rows for {cycles} cycles"
    if trip_cycle > 0:
        if trip_row is None:
            return f"no row for the trip cycle {trip_cycle}"
        st, fk = int(float(trip_row[si])), int(float(trip_row[fi]))
        if State(st).name != state or FaultKind(fk).name != kind:
            return f"trip cycle records {State(st).name}/{FaultKind(fk).name}"
    return "ok"


@dataclass
class DrillReport:
    mode: str
    rate_hz: float
    rows: list[dict[str, Any]] = field(default_factory=list)
    realtime: dict[str, list[str]] | None = None  # what RtHost applied / refused (wall clock with realtime)

    @property
    def passed(self) -> bool:
        return bool(self.rows) and all(r["passed"] for r in self.rows)

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"mode": self.mode, "rate_hz": self.rate_hz, "passed": self.passed, "drills": self.rows}
        if self.realtime is not None:
            out["realtime"] = self.realtime
        return out


def telemetry_gaps(path: Path) -> tuple[str, int, int]:
    """('ok' or the first problem, first cycle, last cycle) of a run folder's telemetry.csv."""
    if not path.exists():
        return "no telemetry.csv", -1, -1
    lines = path.read_text().splitlines()
    if not lines or tuple(lines[0].split(",")) != FIELDS:
        return "header does not match telemetry.FIELDS", -1, -1
    ci = FIELDS.index("cycle")
    cycles = [int(float(x.split(",")[ci])) for x in lines[1:] if x]
    if not cycles:
        return "no rows", -1, -1
    for a, b in zip(cycles, cycles[1:], strict=False):
        if b != a + 1:
            return f"gap: cycle {b} after {a}", cycles[0], cycles[-1]
    return "ok", cycles[0], cycles[-1]


def json_value(v: object) -> object:
    """A report value as JSON can hold it (floats rounded, NaN/inf as None)."""
    if isinstance(v, float):
        return round(v, 3) if math.isfinite(v) else None  # JSON has no NaN
    return v


def _f(v: object, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec) if isinstance(v, float | int) else str(v)


def _sigkill_detail(r: dict[str, Any]) -> str:
    if r["name"] == "daemon_sigkill_model":
        return (f"kill->off {_f(r.get('kill_to_off_ms'))} ms, last heartbeat->off "
                f"{_f(r.get('last_heartbeat_to_off_ms'))} ms (sim ticks late <= {_f(r.get('sim_tick_late_ms'))})")
    return (f"kill->off {_f(r.get('kill_to_off_ms'))} ms (the sixth EMCY), last heartbeat->off "
            f"{_f(r.get('last_heartbeat_to_off_ms'))} ms, kill->last controller frame "
            f"{_f(r.get('kill_to_last_controller_frame_ms'), '.2f')} ms [{r.get('mode', '?')}, "
            f"{_f(r.get('rate_hz'), 'g')} Hz]")


def format_table(report: DrillReport) -> str:
    """The report as a table, one line per drill and one per failure."""
    head = (f"{'drill':<22} {'result':<6} {'final state/fault':<36} {'detect':>6} {'in->QS':>7} {'QS+':>4} "
            f"{'QS->off':>8} {'in->off':>8} {'in->still':>9} {'reset':<5} telemetry")
    lines = [f"drills ({report.mode}, {report.rate_hz:g} Hz): "
             f"{sum(r['passed'] for r in report.rows)}/{len(report.rows)} passed; times in ms, detect in cycles",
             head, "-" * len(head)]
    if report.realtime is not None:
        lines[1:1] = [f"real-time: applied {', '.join(report.realtime['applied']) or 'nothing'}"] + [
            f"  warning: {w}" for w in report.realtime["warnings"]]
    for r in report.rows:
        if r["name"] in ("daemon_sigkill", "daemon_sigkill_model"):
            detail = _sigkill_detail(r)
            final = r.get("final_state", "?") + "/" + r.get("fault_kind", "?")
            lines.append(f"{r['name']:<22} {'pass' if r['passed'] else 'FAIL':<6} {final:<36} {detail}  "
                         f"telemetry {r['telemetry']}")
        else:
            lines.append(
                f"{r['name']:<22} {'pass' if r['passed'] else 'FAIL':<6} "
                f"{r.get('final_state', '?') + '/' + r.get('fault_kind', '?'):<36} {_f(r.get('detect_cycles')):>6} "
                f"{_f(r.get('input_to_qs_ms')):>7} {_f(r.get('qs_cycle_offset')):>4} {_f(r.get('qs_to_off_ms')):>8} "
                f"{_f(r.get('input_to_off_ms')):>8} {_f(r.get('input_to_still_ms')):>9} "
                f"{'ok' if r.get('reset') == 'ok' else 'FAIL':<5} {r['telemetry']}")
        busy = r.get("cycle_busy_us")
        if busy:  # wall clock: deadline -> the cycle's work done (controller, embedded simulator, observer)
            lines.append(f"    cycle busy p50 {busy['p50']:g} / p99 {busy['p99']:g} / max {busy['max']:g} us "
                         f"of {busy['period']:g}")
        if "qs_to_off_verdict" in r:  # wall clock: over the ms bound by the host's lateness, not the software's
            lines.append(f"    QS->off: {r['qs_to_off_verdict']}")
        for problem in r["failures"]:
            lines.append(f"    ! {problem}")
    return "\n".join(lines)
