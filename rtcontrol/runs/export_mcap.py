"""run.mcap of a run folder: telemetry, the CAN frames and the safety events on the folder's one time base.

Opens in Foxglove (the `/platform/*` channels use Foxglove's well-known JSON schemas) and in PlotJuggler
(every channel is JSON with a JSON schema; numbers carry their unit in the field name). Written after the
run, or in the service process, from the files of the folder: never in the real-time process or its cycle.

Time (docs/run-folder.md): t = 0 at the experiment's start (its first RUNNING cycle), telemetry.csv's
`t_s`. An MCAP timestamp is unsigned nanoseconds and the cycles before the start have t < 0, so every
message's log_time is `t0_unix_ns + t_s * 1e9`: the metadata record `time_base` says `t0_unix_ns`
(the wall clock at t = 0, as near as the folder knows it) and each message carries its `t_s` too.
can.log is on the same base (its timestamps are t); a frame's t is its timestamp less summary.json's
`time_base.can_log_t0_s` (0.0; an older folder's can.log kept its recorder's clock and said its offset there).

Channels (one message per telemetry row on each `/telemetry/*` and `/platform/*` channel, one per frame
on `/can`, one per safety event on `/events`):

    /telemetry/pose     rtcontrol.Pose       reference, commanded z, measured (FK), m and rad
    /telemetry/force    rtcontrol.Force      force reference and measurement, the force law's terms
    /telemetry/legs     rtcontrol.Legs       leg references, lengths, rates, drive commands (arrays of 6)
    /telemetry/state    rtcontrol.State      state, phase and fault by name (and their numbers), feedback age
    /telemetry/timing   rtcontrol.Timing     wake-up latency, compute time, missed periods
    /platform/pose      foxglove.PoseInFrame the measured top-plate pose in frame `base`
    /platform/reference foxglove.PoseInFrame the reference pose (z as commanded by the force law)
    /can                rtcontrol.CanFrame   bus, id, data (hex), direction, as can.log has them
    /events             foxglove.Log         the supervisor's safety events (summary.json), level ERROR
"""

from __future__ import annotations

import csv
import heapq
import json
import math
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtcontrol.control.control_law import Phase
from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.core.linalg import quaternion_rpy

MCAP_NAME = "run.mcap"

_NUM = {"type": "number"}
# telemetry's numbers: null where the record has NaN (JSON has none: a lockstep run's wake-up latency, a lost
# feedback); the schema says so, or a validating reader rejects the message
_NUM_OR_NULL = {"type": ["number", "null"]}
_NUMS6 = {"type": "array", "items": _NUM_OR_NULL, "minItems": 6, "maxItems": 6}


def _schema(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "required": ["t_s", "cycle", *props],
            "properties": {"t_s": _NUM, "cycle": {"type": "integer"}, **props}}


_POSE_AXES = (("x", "m"), ("y", "m"), ("z", "m"), ("roll", "rad"), ("pitch", "rad"), ("yaw", "rad"))

# (topic, schema name, JSON schema, units by field): the groups of telemetry.csv's columns
POSE_FIELDS = {f"{src}_{a}_{u}": f"{src}_{a}" for src in ("ref", "meas") for a, u in _POSE_AXES}
FORCE_FIELDS = {"force_ref_N": "force_ref_N", "force_N": "force_N", "force_rate_N_per_s": "force_rate_N_per_s",
                "z_out_m": "z_out_m", "u_fz": "u_fz", "force_integral_m": "force_integral_m"}
TIMING_FIELDS = {"wakeup_latency_us": "wakeup_latency_us", "compute_us": "compute_us",
                 "deadline_missed": "deadline_missed", "missed_total": "missed_total"}
LEG_GROUPS = {"leg_ref_m": "leg_ref_", "leg_m": "leg_", "leg_rate_m_per_s": "leg_rate_", "volt_V": "volt_"}

TELEMETRY_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/telemetry/pose": ("rtcontrol.Pose", _schema("rtcontrol.Pose", {
        **{k: _NUM_OR_NULL for k in POSE_FIELDS}, "cmd_z_m": _NUM_OR_NULL})),
    "/telemetry/force": ("rtcontrol.Force", _schema("rtcontrol.Force", {k: _NUM_OR_NULL for k in FORCE_FIELDS})),
    "/telemetry/legs": ("rtcontrol.Legs", _schema("rtcontrol.Legs", {k: _NUMS6 for k in LEG_GROUPS})),
    "/telemetry/state": ("rtcontrol.State", _schema("rtcontrol.State", {
        "state": {"type": "string", "enum": [s.name for s in State]},
        "phase": {"type": "string", "enum": [p.name for p in Phase]},
        "fault": {"type": "string"},
        "state_id": {"type": "integer"}, "phase_id": {"type": "integer"}, "fault_id": {"type": "integer"},
        "drive_missing": {"type": "integer"}, "ft_age_periods": _NUM_OR_NULL})),
    "/telemetry/timing": ("rtcontrol.Timing", _schema("rtcontrol.Timing", {k: _NUM_OR_NULL for k in TIMING_FIELDS})),
}

_TIME = {"type": "object", "title": "time", "required": ["sec", "nsec"], "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
_VEC3 = {"type": "object", "required": list("xyz"), "properties": {a: _NUM for a in "xyz"}}
_QUAT = {"type": "object", "required": list("xyzw"), "properties": {a: _NUM for a in "xyzw"}}
# Foxglove's well-known schemas (foxglove.PoseInFrame, foxglove.Log; JSON Schema): the same fields, types and
# required lists (checked against the published schemas: docs/mcap.md), without their descriptions
POSE_IN_FRAME = {"title": "foxglove.PoseInFrame", "type": "object", "required": ["timestamp", "frame_id", "pose"],
                 "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                                "pose": {"type": "object", "required": ["position", "orientation"],
                                         "properties": {"position": _VEC3, "orientation": _QUAT}}}}
LOG = {"title": "foxglove.Log", "type": "object", "required": ["timestamp", "level", "message", "name", "file", "line"],
       "properties": {"timestamp": _TIME, "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
                      "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
                      "line": {"type": "integer", "minimum": 0}}}
LOG_ERROR = 4  # foxglove.LogLevel
CAN_FRAME = {"title": "rtcontrol.CanFrame", "type": "object", "required": [
    "t_s", "bus", "id", "id_hex", "extended", "remote", "fd", "dlc", "data", "direction"], "properties": {
    "t_s": _NUM, "bus": {"type": "string"}, "id": {"type": "integer"}, "id_hex": {"type": "string"},
    "extended": {"type": "boolean"}, "remote": {"type": "boolean"}, "fd": {"type": "boolean"},
    "dlc": {"type": "integer"}, "data": {"type": "string", "description": "payload bytes, hex"},
    "direction": {"type": "string", "description": "can.log's R (received) / T (sent) of the recording side"}}}

UNITS = {"m": "metres", "rad": "radians", "N": "newtons", "N_per_s": "newtons per second", "us": "microseconds",
         "V": "volts (drive command)", "m_per_s": "metres per second", "t_s": "seconds since the experiment's start"}


@dataclass
class ExportResult:
    path: Path
    rows: int
    frames: int
    events: int
    t0_unix_ns: int
    counts: dict[str, int] = field(default_factory=dict)


def _name(enum: Any, value: float) -> str:  # noqa: ANN401 - an IntEnum class
    v = int(value)
    return enum(v).name if v in enum._value2member_map_ else str(v)


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None  # JSON has no NaN (a lockstep run's wake-up latency is NaN)


def read_telemetry(path: Path) -> Iterator[dict[str, float]]:
    """telemetry.csv's rows (a half-written last line, from a killed recorder, left out)."""
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return
        n = len(header)
        for row in reader:
            if len(row) != n:
                continue
            try:
                yield dict(zip(header, map(float, row), strict=True))
            except ValueError:
                continue


@dataclass
class CanFrame:
    timestamp: float
    bus: str
    can_id: int
    extended: bool
    remote: bool
    fd: bool
    data: str
    direction: str


def read_can_log(path: Path) -> Iterator[CanFrame]:
    """can.log's frames (candump -L lines as python-can's Logger writes them: `(ts) bus ID#DATA [R|T]`)."""
    with path.open() as f:
        for line in f:
            parts = line.split()
            if len(parts) < 3 or not parts[0].startswith("("):
                continue
            try:
                ts = float(parts[0][1:-1])
                ident, _, data = parts[2].partition("#")
                fd = data.startswith("#")
                if fd:
                    data = data[2:]  # `##<flags><data>`: the flags nibble, then the payload
                remote = data.startswith("R")
                frame = CanFrame(ts, parts[1], int(ident, 16), len(ident) > 3, remote, fd,
                                 "" if remote else data.lower(), parts[3] if len(parts) > 3 else "")
            except ValueError:
                continue
            yield frame


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def time_base(folder: Path) -> dict[str, Any]:
    """summary.json's `time_base` (an older folder has none: t_s taken as it is, can.log not placed)."""
    try:
        return dict(json.loads((folder / "summary.json").read_text()).get("time_base") or {})
    except (OSError, ValueError):
        return {}


def export(folder: str | Path, out: str | Path | None = None, t0_unix_ns: int | None = None) -> ExportResult:
    """Write `out` (default folder/run.mcap) from the folder's telemetry.csv, can.log and summary.json.

    `t0_unix_ns`: the wall clock at t = 0; by default telemetry.csv's modification time less its last t_s
    (the drainer wrote the last row as the run ended: exact to a drain interval in wall-clock runs; in
    lockstep, simulated time has no wall clock and this only puts the run on the day it ran).
    """
    from mcap.writer import CompressionType, Writer  # here only: the real-time process never imports mcap

    folder = Path(folder)
    out = Path(out) if out is not None else folder / MCAP_NAME
    tb = time_base(folder)
    csv_path = folder / "telemetry.csv"
    if t0_unix_ns is None and tb.get("t0_unix_ns") is not None:
        t0_unix_ns = int(tb["t0_unix_ns"])  # the daemon's estimate of the start's wall-clock time
    if t0_unix_ns is None:
        t0_unix_ns = csv_path.stat().st_mtime_ns - int(round(_last_t(csv_path) * 1e9))
    t0_unix_ns = max(t0_unix_ns, 0)
    counts: dict[str, int] = {}
    tmp = out.with_name(out.name + ".part")
    with tmp.open("wb") as stream:
        # every index (message indexes included): Foxglove's indexed reader finds a chunk's messages through them
        w = Writer(stream, compression=CompressionType.ZSTD)
        w.start(profile="", library="rtcontrol")
        channels: dict[str, int] = {}

        def channel(topic: str, name: str, schema: dict[str, Any], meta: dict[str, str] | None = None) -> None:
            sid = w.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid,
                                                 metadata=meta or {})
            counts[topic] = 0

        def put(topic: str, log_ns: int, msg: dict[str, Any]) -> None:
            log_ns = max(log_ns, 0)
            w.add_message(channels[topic], log_time=log_ns, publish_time=log_ns, sequence=counts[topic],
                          data=json.dumps(msg, separators=(",", ":")).encode())
            counts[topic] += 1

        units = "unit suffixes: " + ", ".join(f"_{k} {v}" for k, v in UNITS.items())
        for topic, (name, schema) in TELEMETRY_SCHEMAS.items():
            channel(topic, name, schema, {"units": units})
        channel("/platform/pose", "foxglove.PoseInFrame", POSE_IN_FRAME, {"source": "FK of the encoder readings"})
        channel("/platform/reference", "foxglove.PoseInFrame", POSE_IN_FRAME,
                {"source": "reference pose, z as commanded by the force law (cmd_z)"})
        channel("/can", "rtcontrol.CanFrame", CAN_FRAME, {"source": "can.log"})
        channel("/events", "foxglove.Log", LOG, {"source": "summary.json safety.events and startup_events"})

        can_t0 = tb.get("can_log_t0_s")
        can_log = folder / "can.log"
        frames = _can_messages(can_log, float(can_t0), t0_unix_ns) if can_log.is_file() and can_t0 is not None \
            else iter(())
        # in log_time order across channels (a reader need not sort): telemetry and can.log are each in order
        # streamed, file to file: an hour at 1 kHz is 3.6 million rows
        for ns, topic, msg in heapq.merge(_telemetry_messages(read_telemetry(csv_path), t0_unix_ns), frames,
                                          _event_messages(folder, tb, t0_unix_ns), key=lambda m: m[0]):
            put(topic, ns, msg)

        w.add_metadata("time_base", {
            "t0_unix_ns": str(t0_unix_ns),
            "definition": "t = 0 at the experiment's first RUNNING cycle; log_time = t0_unix_ns + t_s * 1e9",
            **{k: str(v) for k, v in tb.items()}})
        w.add_metadata("units", dict(UNITS))
        w.finish()
    tmp.replace(out)
    return ExportResult(out, counts["/telemetry/state"], counts["/can"], counts["/events"], t0_unix_ns, counts)


Message = tuple[int, str, dict[str, Any]]


def _last_t(path: Path) -> float:
    """t_s of telemetry.csv's last whole row (read from the end of the file), 0 if there is none."""
    with path.open("rb") as f:
        f.seek(0, 2)
        f.seek(max(0, f.tell() - 8192))
        lines = f.read().decode(errors="replace").splitlines()
    for line in reversed(lines[1:] if len(lines) > 1 else []):
        parts = line.split(",")
        try:
            return float(parts[1])
        except (IndexError, ValueError):
            continue
    return 0.0


def _telemetry_messages(rows: Iterator[dict[str, float]], t0_unix_ns: int) -> Iterator[Message]:
    for r in rows:
        t = r["t_s"]
        ns = t0_unix_ns + int(round(t * 1e9))
        head = {"t_s": t, "cycle": int(r["cycle"])}
        yield ns, "/telemetry/pose", {**head, **{k: _finite(r[src]) for k, src in POSE_FIELDS.items()},
                                       "cmd_z_m": _finite(r["cmd_z"])}
        yield ns, "/telemetry/force", {**head, **{k: _finite(r[src]) for k, src in FORCE_FIELDS.items()}}
        yield ns, "/telemetry/legs", {**head, **{k: [_finite(r[f"{p}{i}"]) for i in range(1, 7)]
                                                 for k, p in LEG_GROUPS.items()}}
        yield ns, "/telemetry/state", {**head, "state": _name(State, r["state"]), "phase": _name(Phase, r["phase"]),
                                       "fault": _name(FaultKind, r["fault"]), "state_id": int(r["state"]),
                                       "phase_id": int(r["phase"]), "fault_id": int(r["fault"]),
                                       "drive_missing": int(r["drive_missing"]),
                                       "ft_age_periods": _finite(r["ft_age_periods"])}
        yield ns, "/telemetry/timing", {**head, **{k: _finite(r[src]) for k, src in TIMING_FIELDS.items()}}
        stamp = _stamp(max(ns, 0))
        for topic, (x, y, z, pre) in (("/platform/pose", ("meas_x", "meas_y", "meas_z", "meas_")),
                                      ("/platform/reference", ("ref_x", "ref_y", "cmd_z", "ref_"))):
            if not all(math.isfinite(r[k]) for k in (x, y, z, f"{pre}roll", f"{pre}pitch", f"{pre}yaw")):
                continue  # foxglove.PoseInFrame takes numbers only: no pose this cycle (the /telemetry row has nulls)
            qx, qy, qz, qw = quaternion_rpy(r[f"{pre}roll"], r[f"{pre}pitch"], r[f"{pre}yaw"])
            yield ns, topic, {"timestamp": stamp, "frame_id": "base", "pose": {
                "position": {"x": r[x], "y": r[y], "z": r[z]},
                "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}}


def _can_messages(path: Path, can_t0: float, t0_unix_ns: int) -> Iterator[Message]:
    for fr in read_can_log(path):
        t = fr.timestamp - can_t0
        yield t0_unix_ns + int(round(t * 1e9)), "/can", {
            "t_s": round(t, 9), "bus": fr.bus, "id": fr.can_id,
            "id_hex": f"{fr.can_id:08X}" if fr.extended else f"{fr.can_id:03X}", "extended": fr.extended,
            "remote": fr.remote, "fd": fr.fd, "dlc": len(fr.data) // 2, "data": fr.data, "direction": fr.direction}


def _event_messages(folder: Path, tb: dict[str, Any], t0_unix_ns: int) -> Iterator[Message]:
    dt = float(tb.get("dt_s") or 0.0)
    t0_cycle = tb.get("t0_cycle")
    out = []
    for ev in _events(folder):
        c = ev.get("cycle")
        t = (c - t0_cycle) * dt if isinstance(c, int) and isinstance(t0_cycle, int) and dt else 0.0
        ns = t0_unix_ns + int(round(t * 1e9))
        out.append((ns, "/events", {"timestamp": _stamp(max(ns, 0)), "level": LOG_ERROR, "name": "supervisor",
                                    "message": json.dumps(ev, sort_keys=True), "file": "summary.json", "line": 0}))
    yield from sorted(out, key=lambda m: m[0])


def _events(folder: Path) -> list[dict[str, Any]]:
    try:
        safety = json.loads((folder / "summary.json").read_text()).get("safety") or {}
    except (OSError, ValueError):
        return []
    return [*({**e, "startup": True} for e in safety.get("startup_events") or []), *(safety.get("events") or [])]


def export_in_child(folder: str | Path, niceness: int = 10, timeout_s: float = 3600.0) -> None:
    """export(folder) in a child process at a lower priority: the daemon's service process keeps draining
    the ring and answering its socket meanwhile (an hour's run is minutes of JSON and zstd, and a thread
    would hold the service's GIL through them). Raises RuntimeError with the child's last words if it fails."""
    part = Path(folder) / (MCAP_NAME + ".part")
    try:
        proc = subprocess.run([sys.executable, "-m", "rtcontrol.runs.export_mcap", str(folder), str(niceness)],
                              capture_output=True, text=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        part.unlink(missing_ok=True)
        raise RuntimeError(f"run.mcap of {folder}: not done in {timeout_s:g} s (rtcontrol export RUN --mcap)") from None
    if proc.returncode != 0:
        part.unlink(missing_ok=True)
        raise RuntimeError(f"run.mcap of {folder}: exit {proc.returncode}: {proc.stderr.strip()[-2000:]}")


if __name__ == "__main__":  # export_in_child's process
    os.nice(int(sys.argv[2]) if len(sys.argv) > 2 else 0)
    export(sys.argv[1])
