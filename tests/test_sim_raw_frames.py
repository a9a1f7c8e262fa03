"""The embedded simulator on the raw frame path (wall clock) answers as on the python-can Message path (lockstep).

Both paths are run in lockstep here, so the comparison is exact: the same session, the same controller,
only the simulator's side of the buses differs (hil_sim.simulator `raw_frames`).
"""

from __future__ import annotations

import csv
import dataclasses
from collections import defaultdict
from pathlib import Path

import can
import pytest

from drivers.canopen402 import codecs as cc
from drivers.canopen402.rawframes import FRAME_SIZE, pack_message
from hil_sim.fault_schema import Fault
from hil_sim.faults import FaultInjector
from hil_sim.frame_log import RECORD, FrameRecorder, RecordingFrameBus
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.setup import Setup

RUN_CYCLES = 300  # into Fig 9's approach: every drive enabled, moving, TPDOs and RPDOs each cycle


def _session_run(tmp_path: Path, raw: bool, faults: tuple[Fault, ...] = ()) -> tuple[dict, list[list[str]], SimSession]:
    s = Setup.load(CONFIG_DIR / "experiments" / "fig9-sponge-5N.yaml", CONFIG_DIR)
    s.experiment = dataclasses.replace(s.experiment, duration_s=5.0)
    folder = tmp_path / ("raw" if raw else "messages")
    (folder / "config").mkdir(parents=True)
    session = SimSession(s, folder, lockstep=True, raw_frames=raw)
    try:
        assert session.prepare()
        loop = session.loop
        assert loop is not None
        loop.command("start", s.experiment)
        if faults:
            assert session.simulator is not None
            FaultInjector(session.simulator).schedule(list(faults))
        loop.run_lockstep(RUN_CYCLES)
    finally:
        session.close()
    per_channel: dict[str, list[str]] = defaultdict(list)
    for line in (folder / "can.log").read_text().splitlines():
        ts, channel, rest = line.split(" ", 2)
        per_channel[channel].append(f"{ts} {rest}")
    with (folder / "telemetry.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    keep = [i for i, name in enumerate(rows[0]) if name != "compute_us"]  # the host's clock, not the run's
    return per_channel, [[r[i] for i in keep] for r in rows], session


def _cyclic(lines: list[str], direction: str) -> list[str]:
    first_sync = next(i for i, line in enumerate(lines) if " 080#" in line)
    return [line for line in lines[first_sync:] if line.endswith(direction)]


def test_raw_frame_path_gives_the_message_paths_frames_and_run(tmp_path: Path) -> None:
    msg_log, msg_tel, msg_session = _session_run(tmp_path, raw=False)
    raw_log, raw_tel, raw_session = _session_run(tmp_path, raw=True)
    assert raw_session.simulator is not None and msg_session.simulator is not None
    assert all(isinstance(b, RecordingFrameBus) for b in raw_session.simulator.drives.buses)
    assert not any(isinstance(b, RecordingFrameBus) for b in msg_session.simulator.drives.buses)
    assert len(msg_tel) > RUN_CYCLES and raw_tel == msg_tel  # the controller saw the same drives, cycle for cycle
    # every channel's frames, each with its time, id, data and direction: the same frames, and from the
    # first SYNC on (the start-up's SDO runs on a service thread) in the same order in each direction, the
    # controller's as the drives read them (R), the drives' as they sent them (T). (Between the two the
    # Message log has arrival order on the drives' socket, the raw record handling order: a drive's frame
    # sent while the controller's wait unread is recorded before them.)
    assert sorted(raw_log) == sorted(msg_log) and len(raw_log) == 3
    for channel, lines in msg_log.items():
        assert len(lines) > 2 * RUN_CYCLES
        assert sorted(raw_log[channel]) == sorted(lines), channel
        for direction in (" R", " T"):
            want = _cyclic(lines, direction)
            assert len(want) > RUN_CYCLES and _cyclic(raw_log[channel], direction) == want, (channel, direction)
    tpdo = f"{cc.COB_TPDO1 + 1:03X}#"
    assert any(tpdo in line and line.endswith(" T") for lines in raw_log.values() for line in lines)


def test_a_dropped_tpdo_is_dropped_on_the_raw_path_too(tmp_path: Path) -> None:
    drop = (Fault(0.0, "can_drop", {"leg": 2, "what": "tpdo", "frames": 2}),)
    msg_log, msg_tel, _ = _session_run(tmp_path, raw=False, faults=drop)
    raw_log, raw_tel, _ = _session_run(tmp_path, raw=True, faults=drop)
    assert raw_tel == msg_tel
    assert {k: sorted(v) for k, v in raw_log.items()} == {k: sorted(v) for k, v in msg_log.items()}
    can_cfg = Setup.load(CONFIG_DIR / "experiments" / "fig9-sponge-5N.yaml", CONFIG_DIR).devices.can
    leg3 = next(d for d in can_cfg.drives if d.leg == 2)
    other = next(d for d in can_cfg.drives if d.bus == leg3.bus and d.leg != 2)
    lines = next(v for k, v in raw_log.items() if k == leg3.bus)

    def tpdos(node: int) -> int:
        return sum(1 for line in lines if f" {cc.COB_TPDO1 + node:03X}#" in line)

    assert tpdos(other.node_id) - tpdos(leg3.node_id) == 2  # leg 3's TPDO missing at exactly two SYNCs


def test_recorder_writes_what_it_recorded_in_order() -> None:
    t = [10.0]
    rec = FrameRecorder(lambda: t[0])
    frames = [can.Message(arbitration_id=0x80, data=b"", is_extended_id=False),
              can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
              can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True)]
    for i, m in enumerate(frames):
        buf = bytearray(FRAME_SIZE)
        pack_message(buf, m)
        t[0] = 10.0 + i
        rec.add(i % 2, i == 0, buf)
    assert len(rec) == 3 and len(rec.data) == 3 * RECORD.size
    got = list(rec.messages(["a", "b"]))
    want = [(10.0, "a", True), (11.0, "b", False), (12.0, "a", False)]
    assert [(m.timestamp, m.channel, m.is_rx) for m in got] == want
    for m, g in zip(frames, got, strict=True):
        assert (g.arbitration_id, g.is_extended_id, bytes(g.data)) == (m.arbitration_id, m.is_extended_id,
                                                                       bytes(m.data))
    seen: list[can.Message] = []

    class Sink(can.Listener):
        def on_message_received(self, msg: can.Message) -> None:
            seen.append(msg)

    assert rec.write(Sink(), ["a", "b"]) == 3 and [m.arbitration_id for m in seen] == [0x80, 0x181, 0x1ABCDE]


@pytest.mark.parametrize("lockstep", [True, False])
def test_sessions_off_lockstep_take_the_raw_path_by_default(lockstep: bool) -> None:
    s = Setup.load(CONFIG_DIR / "experiments" / "free-space-precision.yaml", CONFIG_DIR)
    session = SimSession(s, None, lockstep=lockstep, telemetry=False)
    try:
        assert session.simulator is not None
        raw = all(isinstance(b, RecordingFrameBus) for b in session.simulator.drives.buses)
        assert raw is (not lockstep)
    finally:
        session.close()
