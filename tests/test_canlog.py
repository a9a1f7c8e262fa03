"""rtcontrol.service.canlog (a run's can.log) on python-can's `virtual` interface in one process, and its use.

The virtual bus hands a sent frame to the other buses' queues before send() returns, and stop()
drains what is queued before it writes, so every count below is exact without waiting on a clock.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from drivers.canopen402.config import BusConfig
from rtcontrol.control.experiment import Experiment
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs.setup import Setup
from rtcontrol.runtime import ipc
from rtcontrol.service import canlog, recorder, service

EXPERIMENT = CONFIG_DIR / "experiments" / "fig9-sponge-5N.yaml"


def _channels(n: int) -> list[str]:
    tag = uuid.uuid4().hex[:8]  # virtual channels are process-wide: none shared with another test
    return [f"canlog-{tag}-{i}" for i in range(n)]


@pytest.fixture
def virtual_pair():
    """(listening buses named can0/can1, sending buses on the same channels)."""
    chans = _channels(2)
    rx = [can.Bus(interface="virtual", channel=c) for c in chans]
    tx = [can.Bus(interface="virtual", channel=c) for c in chans]
    yield [("can0", rx[0]), ("can1", rx[1])], tx
    for b in rx + tx:
        b.shutdown()


def _frames(n: int, bus: int) -> list[can.Message]:
    return [can.Message(arbitration_id=0x180 + bus * 0x10 + (i % 6), data=bytes([bus, i & 0xFF, i >> 8, 0xA5]),
                        is_extended_id=False) for i in range(n)]


def test_frames_from_other_buses_are_in_the_file_with_ids_data_and_bus_names(tmp_path: Path, virtual_pair) -> None:
    listeners, tx = virtual_pair
    path = tmp_path / "can.log"
    rec = canlog.CanRecorder(path, listeners).start()
    sent = {0: _frames(300, 0), 1: _frames(200, 1)}
    for i in range(300):  # interleaved over the two buses
        for b in (0, 1):
            if i < len(sent[b]):
                tx[b].send(sent[b][i])
    ext = can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True)
    tx[1].send(ext)
    entry = rec.stop()
    assert entry == {"file": "can.log", "frames": 501, "dropped": 0, "buses": ["can0", "can1"]}
    assert rec.frames == 501 and rec.dropped == 0

    got = list(can.LogReader(str(path)))
    assert len(got) == 501
    by_bus = {name: [m for m in got if m.channel == name] for name in ("can0", "can1")}
    assert len(by_bus["can0"]) == 300 and len(by_bus["can1"]) == 201
    for b, name in ((0, "can0"), (1, "can1")):  # per bus: every frame, in the order sent
        assert [(m.arbitration_id, bytes(m.data)) for m in by_bus[name][:len(sent[b])]] == \
            [(m.arbitration_id, bytes(m.data)) for m in sent[b]]
    last = by_bus["can1"][-1]
    assert last.is_extended_id and last.arbitration_id == 0x1ABCDE and bytes(last.data) == b"\x01\x02"
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)  # one time order across the buses
    assert abs(stamps[-1] - time.time()) < 3600  # wall clock (the bus's timestamps), not a monotonic count


def test_stop_is_idempotent_and_flushes(tmp_path: Path, virtual_pair) -> None:
    listeners, tx = virtual_pair
    path = tmp_path / "can.log"
    rec = canlog.CanRecorder(path, listeners, hold_s=0.0, flush_s=0.01).start()
    rec.set_t0(0.0)  # t = 0 known (here the bus clock's own zero): the writer writes as the frames come
    for m in _frames(20, 0):
        tx[0].send(m)
    deadline = time.monotonic() + 30  # the writer flushes while the run goes on (a crash loses little)
    while len(path.read_text().splitlines()) < 20:
        assert time.monotonic() < deadline, "frames not flushed to the file while recording"
        time.sleep(0.01)
    for m in _frames(5, 1):
        tx[1].send(m)
    first = rec.stop()
    text = path.read_text()
    assert first["frames"] == 25 and len(text.splitlines()) == 25
    tx[0].send(_frames(1, 0)[0])  # after the stop: not recorded
    assert rec.stop() == first
    assert path.read_text() == text
    with pytest.raises(RuntimeError):
        rec.start()


def test_stop_without_start_writes_nothing_and_open_shuts_its_own_buses(tmp_path: Path) -> None:
    chans = _channels(2)
    configs = [BusConfig("can0", "virtual", chans[0], 1_000_000), BusConfig("can1", "virtual", chans[1], 1_000_000)]
    rec = canlog.CanRecorder.open(tmp_path / "can.log", configs)
    assert rec.names == ["can0", "can1"] and rec.own_buses
    assert rec.stop()["frames"] == 0 and not (tmp_path / "can.log").exists()

    rec = canlog.CanRecorder.open(tmp_path / "can.log", configs).start()
    with can.Bus(interface="virtual", channel=chans[1]) as tx:
        tx.send(can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False))
    rec.stop()
    assert [(m.channel, m.arbitration_id) for m in can.LogReader(str(tmp_path / "can.log"))] == [("can1", 0x77F)]
    with pytest.raises(can.CanOperationError):
        rec.buses[0][1].recv(0)  # shut down by the recorder that opened it


def test_only_socketcan_is_recorded_and_the_daemon_says_why() -> None:
    assert canlog.not_recordable("socketcan") is None
    for interface in ("localcan", "inproc", "virtual", "pcan"):
        assert canlog.not_recordable(interface)
    assert "sendto" in canlog.not_recordable("localcan")

    buses = [BusConfig("can0", "socketcan", "can0", 1_000_000), BusConfig("can1", "localcan", "rt-can1", 1_000_000)]
    rec, skipped = recorder.can_log_plan(buses, sim=False)
    assert [b.name for b in rec] == ["can0"] and list(skipped) == ["can1"]
    assert recorder.can_log_line(rec, skipped).startswith("can.log: recording can0 (socketcan can0); not can1")
    rec, skipped = recorder.can_log_plan(buses, sim=True)  # the embedded simulator's buses are inproc
    assert rec == [] and set(skipped) == {"can0", "can1"} and "--sim" in skipped["can0"]
    assert "not recorded" in recorder.can_log_line(rec, skipped)


def _snap() -> ipc.Snapshot:
    return ipc.Snapshot(values={"state": 2, "finished_runs": 1}, experiment="fig9", events=())


def test_the_service_run_folder_summary_has_the_can_log_entry(tmp_path: Path) -> None:
    setup = Setup.load(EXPERIMENT, CONFIG_DIR)
    exp = Experiment.from_yaml(EXPERIMENT)
    localcan = [BusConfig(n, "localcan", f"rt-{n}", 1_000_000) for n in ("can0", "can1", "can2")]

    # a non-socketcan config: nothing recorded, and summary.json says why
    buses, skipped = recorder.can_log_plan(localcan, sim=False)
    assert buses == []
    (tmp_path / "a").mkdir()
    rec = recorder.RunRecorder(tmp_path / "a", exp, 1, 0, 0, 250.0, None, recorder.skipped_reason(skipped), skipped)
    rec.close()
    summary = recorder.write_summary(rec, setup, _snap(), False, plot=False)
    assert summary["can_log"]["file"] is None and "localcan" in summary["can_log"]["reason"]
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["can_log"] == summary["can_log"]
    assert not (tmp_path / "a" / "can.log").exists()

    # a recorded one: the recorder is stopped when the summary is written, its counts in the entry
    chan = _channels(1)[0]
    (tmp_path / "b").mkdir()
    can_rec = canlog.CanRecorder.open(tmp_path / "b" / "can.log", [BusConfig("can2", "virtual", chan, 1_000_000)])
    rec = recorder.RunRecorder(tmp_path / "b", exp, 1, 0, 0, 250.0, can_rec.start())
    with can.Bus(interface="virtual", channel=chan) as tx:
        for m in _frames(7, 2):
            tx.send(m)
    rec.close()
    summary = recorder.write_summary(rec, setup, _snap(), False, plot=False)
    assert summary["can_log"] == {"file": "can.log", "frames": 7, "dropped": 0, "buses": ["can2"]}
    assert len(list(can.LogReader(str(tmp_path / "b" / "can.log")))) == 7
    assert rec.finish_can_log() == summary["can_log"]  # idempotent


def test_the_service_opens_a_started_recorder_or_says_why_not(tmp_path: Path) -> None:
    import logging

    svc = service.Service.__new__(service.Service)  # only what _open_can_log uses
    svc.log = logging.getLogger("test_canlog")
    svc.can_skipped = {}
    chan = _channels(1)[0]
    svc.can_buses = [BusConfig("can0", "virtual", chan, 1_000_000)]
    rec, reason = svc._open_can_log(tmp_path)
    assert rec is not None and reason is None
    with can.Bus(interface="virtual", channel=chan) as tx:
        tx.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))  # a SYNC
    assert rec.stop()["frames"] == 1
    svc.can_buses = [BusConfig("can0", "socketcan", "nosuchcan9", 1_000_000)]  # no such interface anywhere
    rec, reason = svc._open_can_log(tmp_path)
    assert rec is None and reason.startswith("could not open the buses") and "can0" in reason


class StallingBus:
    """A bus whose reader thread is held up once for `stall_s` when `trigger` is set: a reader thread that a
    busy machine does not schedule, while the other buses' readers go on."""

    def __init__(self, bus: can.BusABC, stall_s: float) -> None:
        self.bus = bus
        self.stall_s = stall_s
        self.trigger = threading.Event()
        self.stalled = threading.Event()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.trigger.is_set() and not self.stalled.is_set():
            self.stalled.set()
            time.sleep(self.stall_s)
        return self.bus.recv(timeout)


def test_a_stalled_reader_does_not_break_the_time_order_across_buses(tmp_path: Path, virtual_pair) -> None:
    """The file is merged by timestamp with a watermark per bus, not by arrival: frames of a bus whose reader
    lags (here 0.6 s, past the old 0.2 s hold-back) still go in before the other buses' later frames."""
    listeners, tx = virtual_pair
    stalling = StallingBus(listeners[0][1], stall_s=0.6)
    path = tmp_path / "can.log"
    rec = canlog.CanRecorder(path, [("can0", stalling), listeners[1]]).start()  # type: ignore[list-item]
    frames = {0: _frames(60, 0), 1: _frames(60, 1)}
    for i in range(60):
        if i == 10:
            stalling.trigger.set()
        for b in (0, 1):
            tx[b].send(frames[b][i])
        time.sleep(0.02)
    assert stalling.stalled.wait(30)
    entry = rec.stop()
    assert entry["frames"] == 120 and "late" not in entry, entry
    got = list(can.LogReader(str(path)))
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)
    assert [m.channel for m in got].count("can0") == 60


def test_a_frame_later_than_the_reorder_window_is_written_and_counted(tmp_path: Path, virtual_pair) -> None:
    listeners, tx = virtual_pair
    stalling = StallingBus(listeners[0][1], stall_s=1.0)
    rec = canlog.CanRecorder(tmp_path / "can.log", [("can0", stalling), listeners[1]], hold_s=0.2,  # type: ignore[list-item]
                             flush_s=0.02).start()
    rec.set_t0(0.0)
    stalling.trigger.set()
    time.sleep(0.1)  # can0's reader is stalled now
    tx[0].send(_frames(1, 0)[0])
    time.sleep(0.05)
    tx[1].send(_frames(1, 1)[0])
    deadline = time.monotonic() + 30
    while rec.frames < 1:  # can1's frame goes out once held for hold_s, without waiting for can0
        assert time.monotonic() < deadline
        time.sleep(0.02)
    entry = rec.stop()
    assert entry["frames"] == 2 and entry["late"] == 1, entry


def test_frames_are_held_until_t0_then_written_on_the_runs_time_base(tmp_path: Path, virtual_pair) -> None:
    """The service confirms a run's start after its first frames: they wait, then all go out at stamp - t0,
    the ones before the start negative, in a file python-can's reader takes as it is."""
    listeners, tx = virtual_pair
    path = tmp_path / "can.log"
    rec = canlog.CanRecorder(path, listeners, hold_s=0.0, flush_s=0.01).start()
    before = _frames(5, 0)
    a = time.time()
    for m in before:  # the virtual bus stamps each frame time.time() as it is sent
        tx[0].send(m)
    b = time.time()
    time.sleep(0.2)  # many flush intervals, hold_s 0: still nothing written, t = 0 is not known
    assert rec.frames == 0 and path.read_text() == ""
    t0 = time.time()  # the start
    time.sleep(0.01)
    c = time.time()
    for m in _frames(4, 1):
        tx[1].send(m)
    d = time.time()
    rec.set_t0(t0)
    deadline = time.monotonic() + 30
    while rec.frames < 9:
        assert time.monotonic() < deadline, "frames not written once t0 was set"
        time.sleep(0.01)
    rec.set_t0(t0 + 5.0)  # once: a second call changes nothing
    tx[0].send(_frames(1, 0)[0])
    e = time.time()
    rec.stop()
    got = list(can.LogReader(str(path)))
    assert len(got) == 10
    us = 1e-6  # the file's resolution
    assert all(a - t0 - us <= m.timestamp <= b - t0 + us < 0 for m in got[:5])  # before the start: negative
    assert all(0 < c - t0 - us <= m.timestamp <= d - t0 + us for m in got[5:9])
    assert d - t0 - us <= got[9].timestamp <= e - t0 + us
    assert [m.timestamp for m in got] == sorted(m.timestamp for m in got)


def test_the_service_puts_t0_at_the_deadline_of_the_start_cycle(tmp_path: Path) -> None:
    """RunFolders estimates where cycle t0's deadline fell on the wall clock from the drains' timing (each
    record pushed latency + compute after its deadline, drained some time later), to within the shortest
    drain delay, not a drain interval; the recorder writes can.log on it, the marker keeps it for summarize."""
    import logging
    import random

    from rtcontrol.runs.folder import mark_incomplete, marker_time_base
    from rtcontrol.runtime.telemetry import FIELDS

    setup = Setup.load(EXPERIMENT, CONFIG_DIR)
    exp = Experiment.from_yaml(EXPERIMENT)
    rate, dt = 1000.0, 0.001
    runs = recorder.RunFolders(setup, rate, logging.getLogger("test_canlog"))
    origin = 1.7e9 + 0.123456  # the wall clock of cycle 0's deadline
    now = {"t": origin}
    runs.wall = lambda: now["t"]
    rng = random.Random(7)
    idx = {n: i for i, n in enumerate(FIELDS)}

    def row(c: int, missed: int) -> tuple[float, ...]:
        r = [0.0] * len(FIELDS)
        r[idx["cycle"]], r[idx["t_s"]], r[idx["missed_total"]] = c, c * dt, missed
        r[idx["state"]] = 3.0 if c >= 300 * 20 - 150 else 2.0  # RUNNING from t0 on, HOLD before
        r[idx["wakeup_latency_us"]], r[idx["compute_us"]] = 40.0 + rng.random() * 60, 150.0 + rng.random() * 100
        return tuple(r)

    cycle, missed = 0, 0
    rows = []
    for tick in range(300):  # 20 ms drains, each one a random 0.02-2 ms after its last record was pushed
        batch = []
        for _ in range(20):
            cycle += 1
            if tick == 100 and not batch:
                missed += 3  # an overrun: three periods skipped, the deadlines move on without cycles
            batch.append(row(cycle, missed))
        last = batch[-1]
        pushed = origin + (cycle + missed) * dt + (last[idx["wakeup_latency_us"]] + last[idx["compute_us"]]) * 1e-6
        now["t"] = pushed + 2e-5 + rng.random() * 2e-3
        runs.feed(batch)
        rows.extend(batch)
    t0 = cycle - 150  # the start was 150 cycles ago (its rows already drained)
    folder = tmp_path / "run"
    folder.mkdir()
    mark_incomplete(folder, "started")
    chan = _channels(1)[0]
    can_rec = canlog.CanRecorder.open(folder / "can.log", [BusConfig("can0", "virtual", chan, 1_000_000)]).start()
    rec = runs.begin(folder, exp, 1, t0, 0, can_rec, None, {})
    truth = origin + (t0 + missed) * dt
    assert abs(rec.t0_unix_s - truth) < 1e-4  # within 0.1 ms (the drain interval is 20 ms)
    assert can_rec.clock_at_t0_s == rec.t0_unix_s
    noted = marker_time_base(folder)
    assert noted["t0_cycle"] == t0 and noted["can_log_t0_s"] == 0.0
    assert noted["can_log_clock_at_t0_s"] == round(rec.t0_unix_s, 6)
    assert noted["t0_unix_ns"] == round(rec.t0_unix_s * 1e9)
    assert rec.rows == 151  # the rows from t0 on (t0 itself included), already drained, in telemetry.csv
    rec.close()
    can_rec.stop()
    # the service killed here: `summarize` finds from the marker that can.log is on the time base
    from rtcontrol.runs.run import summarize_interrupted

    s = summarize_interrupted(folder)
    assert s["time_base"]["t0_cycle"] == t0 and s["time_base"]["can_log_t0_s"] == 0.0
    assert s["time_base"]["can_log_clock_at_t0_s"] == noted["can_log_clock_at_t0_s"]
