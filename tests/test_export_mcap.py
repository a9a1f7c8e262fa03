"""run.mcap of a lockstep Fig 9 run, read back with the mcap reader: channels, schemas, counts, time base."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs import export_mcap
from rtcontrol.runs.run import run_experiment

FIG9 = CONFIG_DIR / "experiments" / "fig9-sponge-5N.yaml"
TELEMETRY_TOPICS = ["/telemetry/pose", "/telemetry/force", "/telemetry/legs", "/telemetry/state",
                    "/telemetry/timing", "/platform/pose", "/platform/reference"]


def _no_nan(token: str) -> float:
    raise AssertionError(f"{token} in a JSON message (PlotJuggler and Foxglove read strict JSON)")


_TYPES = {"number": (int, float), "integer": int, "string": str, "boolean": bool, "array": list, "object": dict}


def _conforms(value: object, schema: dict, where: str) -> None:
    """The subset of JSON Schema the channels use: type (a null only where the type allows it), properties
    (every field declared), required, items, enum, minimum/maximum."""
    kinds = schema.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else kinds
        assert any(value is None if k == "null" else isinstance(value, _TYPES[k]) and
                   not (k != "boolean" and isinstance(value, bool)) for k in kinds), (where, value, kinds)
    if "enum" in schema:
        assert value in schema["enum"], (where, value)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        assert schema.get("minimum", value) <= value <= schema.get("maximum", value), (where, value)
    if isinstance(value, dict) and "properties" in schema:
        assert set(value) <= set(schema["properties"]), (where, set(value) - set(schema["properties"]))
        assert set(schema.get("required", ())) <= set(value), (where, set(schema["required"]) - set(value))
        for k, v in value.items():
            _conforms(v, schema["properties"][k], f"{where}.{k}")
    if isinstance(value, list) and "items" in schema:
        for v in value:
            _conforms(v, schema["items"], f"{where}[]")


@pytest.fixture(scope="module")
def fig9(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_experiment(FIG9, tmp_path_factory.mktemp("runs"), plot=False).folder


def test_fig9_run_mcap_reads_back_on_the_folders_time_base(fig9: Path) -> None:
    path = fig9 / "run.mcap"
    assert path.is_file()  # written by default, beside telemetry.csv
    with (fig9 / "telemetry.csv").open() as f:
        rows = list(csv.DictReader(f))
    frames = [line for line in (fig9 / "can.log").read_text().splitlines() if line.startswith("(")]
    summary = json.loads((fig9 / "summary.json").read_text())
    tb = summary["time_base"]

    with path.open("rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        assert s is not None and s.statistics is not None
        topics = {c.topic: c for c in s.channels.values()}
        assert sorted(topics) == sorted([*TELEMETRY_TOPICS, "/can", "/events"])
        schemas = {c.topic: s.schemas[c.schema_id] for c in s.channels.values()}
        assert {t: schemas[t].name for t in ("/platform/pose", "/events", "/can", "/telemetry/state")} == {
            "/platform/pose": "foxglove.PoseInFrame", "/events": "foxglove.Log", "/can": "rtcontrol.CanFrame",
            "/telemetry/state": "rtcontrol.State"}
        for t, ch in topics.items():
            assert ch.message_encoding == "json" and schemas[t].encoding == "jsonschema"
            json.loads(schemas[t].data)
        counts = {topics_by_id.topic: n for i, n in s.statistics.channel_message_counts.items()
                  for topics_by_id in [s.channels[i]]}
        assert {t: counts[t] for t in TELEMETRY_TOPICS} == {t: len(rows) for t in TELEMETRY_TOPICS}
        assert counts["/can"] == len(frames) > 10_000
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        t0_ns = int(meta["time_base"]["t0_unix_ns"])
        assert meta["time_base"]["t0_cycle"] == str(tb["t0_cycle"])

        state_msgs, can_msgs, last, checked = [], [], -1, set()
        schemas_read: dict[str, dict] = {}
        for schema, ch, msg in reader.iter_messages(log_time_order=False):
            assert msg.log_time >= last  # written in time order: no reader has to sort
            last = msg.log_time
            body = json.loads(msg.data, parse_constant=_no_nan)
            if ch.topic not in schemas_read:
                schemas_read[ch.topic] = json.loads(schema.data)
            _conforms(body, schemas_read[ch.topic], ch.topic)  # every message says what its schema says
            checked.add(ch.topic)
            if ch.topic == "/telemetry/state":
                state_msgs.append((msg.log_time, body))
            elif ch.topic == "/can":
                can_msgs.append((msg.log_time, body))

    assert checked == set(topics)
    # timestamps are t_s on the one time base: log_time = t0_unix_ns + t_s
    assert [ns - t0_ns for ns, _ in state_msgs] == [round(float(r["t_s"]) * 1e9) for r in rows]
    assert [b["cycle"] for _, b in state_msgs] == [int(r["cycle"]) for r in rows]
    first_running = next(b for _, b in state_msgs if b["state"] == "RUNNING")
    assert first_running["t_s"] == 0.0 and first_running["cycle"] == tb["t0_cycle"]
    assert {b["phase"] for _, b in state_msgs} >= {"FREE_SPACE", "IMPACT", "FORCE"}
    assert {b["state"] for _, b in state_msgs} >= {"ESTOP", "DISABLED", "HOLD", "RUNNING"}
    # CAN frames on the same base: can.log's timestamp (on it already: can_log_t0_s is 0), in can.log's order
    assert tb["can_log_t0_s"] == 0.0
    ts0 = float(frames[0].split()[0][1:-1])
    assert can_msgs[0][0] - t0_ns == round((ts0 - tb["can_log_t0_s"]) * 1e9)
    first = frames[0].split()
    assert (can_msgs[0][1]["bus"], can_msgs[0][1]["id_hex"], can_msgs[0][1]["data"]) == (
        first[1], first[2].split("#")[0], first[2].split("#")[1].lower())
    # one SYNC a cycle: the SYNC of the first RUNNING cycle is stamped t = 0, the cycles before it t < 0
    syncs = [b["t_s"] for _, b in can_msgs if b["id"] == 0x80 and b["bus"] == "can0"]
    assert len(syncs) == len(rows) and syncs.index(0.0) == tb["t0_cycle"] - 1
    assert [round(t, 6) for t in syncs] == [round(float(r["t_s"]), 6) for r in rows]


def test_export_rewrites_the_file_from_the_folder(fig9: Path, tmp_path: Path) -> None:
    r = export_mcap.export(fig9, tmp_path / "again.mcap")
    assert r.rows == sum(1 for _ in (fig9 / "telemetry.csv").open()) - 1
    assert r.path.stat().st_size > 0
    assert r.events == len(json.loads((fig9 / "summary.json").read_text())["safety"]["startup_events"])
    print(f"run.mcap {(fig9 / 'run.mcap').stat().st_size} B, telemetry.csv {(fig9 / 'telemetry.csv').stat().st_size} B,"
          f" can.log {(fig9 / 'can.log').stat().st_size} B")


def test_quaternion_is_the_platforms_rpy() -> None:
    import numpy as np

    from rtcontrol.model.platform import rotation_rpy

    roll, pitch, yaw = 0.1, -0.2, 0.3
    x, y, z, w = export_mcap.quaternion_rpy(roll, pitch, yaw)
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(r.reshape(-1), np.asarray(rotation_rpy(roll, pitch, yaw)).reshape(-1))


def test_the_start_up_latch_is_told_from_the_run(fig9: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from rtcontrol.cli.summary import print_summary

    s = json.loads((fig9 / "summary.json").read_text())
    assert s["safety"]["events"] == []  # nothing happened during the run
    (latch,) = s["safety"]["startup_events"]  # the e-stop board's link, latched until its first heartbeat
    assert latch["kind"] == "ESTOP_LINK" and latch["cycle"] < s["time_base"]["t0_cycle"]
    print_summary(s, fig9, as_json=False)
    first = capsys.readouterr().out.splitlines()[0]
    assert "0 safety events during the run (1 at start-up, cleared by the start-up reset: ESTOP_LINK)" in first


def test_a_killed_run_folder_is_put_on_the_time_base_by_summarize(fig9: Path, tmp_path: Path) -> None:
    import shutil

    from rtcontrol.runs.folder import mark_incomplete, rebase_can_log
    from rtcontrol.runs.run import summarize_interrupted

    folder = tmp_path / "killed"
    shutil.copytree(fig9, folder)
    (folder / "summary.json").unlink()
    mark_incomplete(folder, "started")
    text = (folder / "telemetry.csv").read_text().splitlines()
    raw = [text[0]]
    for line in text[1:-300]:  # as the drainer left it when the process died: t_s = cycle * dt
        parts = line.split(",")
        parts[1] = f"{int(parts[0]) * 0.001:.10g}"
        raw.append(",".join(parts))
    (folder / "telemetry.csv").write_text("\n".join(raw) + "\n")
    done = json.loads((fig9 / "summary.json").read_text())
    clock = done["time_base"]["can_log_clock_at_t0_s"]
    assert clock == 1.0 + done["time_base"]["t0_cycle"] * 0.001  # the stepped clock: 1 s + cycle * dt
    rebase_can_log(folder / "can.log", -clock)  # and can.log as the simulator left it: on its stepped clock
    assert (folder / "can.log").read_text().startswith("(1.000000) ")
    s = summarize_interrupted(folder)
    assert s["time_base"]["t0_cycle"] == done["time_base"]["t0_cycle"]
    assert s["contact"]["time_s"] == done["contact"]["time_s"]
    assert s["timing"]["mode"] == "lockstep"  # told from the telemetry: no wake-up measured
    assert s["safety"]["events"] == [] and [e["kind"] for e in s["safety"]["startup_events"]] == ["ESTOP_LINK"]
    with (folder / "telemetry.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert next(float(r["t_s"]) for r in rows if r["state"] == "3") == 0.0
    assert float(rows[0]["t_s"]) < 0
    # lockstep (no wake-up measured): can.log is put back on the base, as the finished run's
    assert s["time_base"]["can_log_t0_s"] == 0.0 and s["time_base"]["can_log_clock_at_t0_s"] == clock
    assert (folder / "can.log").read_text() == (fig9 / "can.log").read_text()
    shutil.copyfile(fig9 / "summary.json", folder / "summary.json")
    again = summarize_interrupted(folder)  # `summarize --force` on a finished folder keeps can.log's place
    assert again["time_base"] == done["time_base"]


def _can_log(folder: Path) -> list[tuple[float, str, int, str]]:
    """can.log as python-can's reader gives it: (timestamp, bus, id, data hex)."""
    import can

    return [(m.timestamp, str(m.channel), m.arbitration_id, bytes(m.data).hex())
            for m in can.LogReader(str(folder / "can.log"))]


def test_one_event_has_one_time_in_can_log_telemetry_mcap_and_summary(fig9: Path) -> None:
    """The first RUNNING cycle's drive command, and the cycle of first contact: the same t in every file.

    Leg 1's RPDO (0x201 on can0: controlword, then the command in mV) carries telemetry's volt_1 of its cycle."""
    summary = json.loads((fig9 / "summary.json").read_text())
    tb = summary["time_base"]
    with (fig9 / "telemetry.csv").open() as f:
        rows = list(csv.DictReader(f))
    frames = _can_log(fig9)  # python-can reads the negative timestamps of the start-up as they are
    assert frames[0][0] < 0 and [f[0] for f in frames] == sorted(f[0] for f in frames)
    rpdo = {round(t, 6): int.from_bytes(bytes.fromhex(d)[2:4], "little", signed=True)
            for t, bus, i, d in frames if bus == "can0" and i == 0x201}
    syncs = [t for t, bus, i, _ in frames if bus == "can0" and i == 0x80]
    assert sum(t < 0 for t in syncs) == tb["t0_cycle"] - int(rows[0]["cycle"])  # one a cycle before the start

    start = next(r for r in rows if r["state"] == "3")  # State.RUNNING
    from rtcontrol.runs.setup import Setup

    threshold = Setup.load(FIG9, CONFIG_DIR).law.force_law.contact_threshold  # controller.yaml's
    contact = next(r for r in rows if r["state"] == "3" and float(r["force_N"]) > threshold)
    assert int(start["cycle"]) == tb["t0_cycle"] and float(start["t_s"]) == 0.0
    assert float(contact["t_s"]) == summary["contact"]["time_s"] > 0
    for r in (start, contact):  # can.log: that cycle's SYNC and leg 1's command, at the row's t_s
        t = float(r["t_s"])
        assert t in syncs
        assert abs(rpdo[t] - float(r["volt_1"]) * 1000) <= 1, (t, rpdo[t], r["volt_1"])
    assert rpdo[0.0] != rpdo[-0.001]  # the start is where the command changes

    with (fig9 / "run.mcap").open("rb") as f:
        reader = make_reader(f)
        t0_ns = int({m.name: m.metadata for m in reader.iter_metadata()}["time_base"]["t0_unix_ns"])
        at: dict[tuple[str, int], list[dict]] = {}
        for _, ch, msg in reader.iter_messages(topics=["/can", "/telemetry/force", "/telemetry/state"]):
            body = json.loads(msg.data)
            at.setdefault((ch.topic, msg.log_time - t0_ns), []).append(body)
    for r in (start, contact):
        ns = round(float(r["t_s"]) * 1e9)
        (state,) = at[("/telemetry/state", ns)]
        (force,) = at[("/telemetry/force", ns)]
        assert state["cycle"] == int(r["cycle"]) and state["state"] == "RUNNING"
        assert force["force_N"] == float(r["force_N"])
        cmd = [b for b in at[("/can", ns)] if b["bus"] == "can0" and b["id"] == 0x201]
        assert len(cmd) == 1 and cmd[0]["t_s"] == float(r["t_s"])
    first_contact = at[("/telemetry/force", round(summary["contact"]["time_s"] * 1e9))][0]
    assert first_contact["force_N"] > threshold
