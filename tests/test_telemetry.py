"""The telemetry ring and its drainer process: nothing recorded is lost, even on SIGKILL."""

import csv
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from rtcontrol.runtime.telemetry import FIELDS, TelemetryRing, drain_to_csv


def rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_ring_round_trip_and_loss_counting() -> None:
    ring = TelemetryRing(capacity=8)
    try:
        for k in range(5):
            ring.values[0] = k
            ring.values[1] = k * 0.001
            ring.push()
        got, seen, lost = ring.read_since(0)
        assert [r[0] for r in got] == [0, 1, 2, 3, 4] and seen == 5 and lost == 0
        for k in range(5, 25):
            ring.values[0] = k
            ring.push()
        got, seen, lost = ring.read_since(seen)
        assert lost == 20 - 8 and [r[0] for r in got] == list(range(17, 25))  # the newest capacity kept
    finally:
        ring.close()


def test_drainer_writes_every_record_and_stops(tmp_path: Path) -> None:
    import multiprocessing

    ring = TelemetryRing(capacity=4096)
    out = tmp_path / "t.csv"
    proc = multiprocessing.get_context("fork").Process(target=drain_to_csv, args=(ring.name, str(out)))
    proc.start()
    try:
        for k in range(3000):
            ring.values[0] = k
            ring.push()
            if k % 500 == 0:
                time.sleep(0.01)
        ring.request_stop()
        proc.join(10)
    finally:
        ring.close()
    got = rows(out)
    assert list(got[0].keys()) == list(FIELDS)
    assert [int(float(r["cycle"])) for r in got] == list(range(3000))


def test_sigkill_of_the_realtime_process_loses_nothing_already_recorded(tmp_path: Path) -> None:
    """The producer is SIGKILLed mid-stream; the drainer notices its parent died and drains the rest."""
    out = tmp_path / "t.csv"
    marker = tmp_path / "count"
    child = textwrap.dedent(f"""
        import multiprocessing, os, time
        from rtcontrol.runtime.telemetry import TelemetryRing, drain_to_csv
        ring = TelemetryRing(capacity=1 << 15)
        multiprocessing.get_context("fork").Process(target=drain_to_csv, args=(ring.name, {str(out)!r})).start()
        k = 0
        while True:
            ring.values[0] = k
            ring.push()
            k += 1
            if k % 100 == 0:
                open({str(marker)!r}, "w").write(str(k))
                time.sleep(0.002)
    """)
    proc = subprocess.Popen([sys.executable, "-c", child])
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not marker.exists() or int(marker.read_text() or 0) < 2000):
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        written = int(marker.read_text())  # records pushed up to at least this count before the kill
    finally:
        if proc.poll() is None:
            proc.kill()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # the drainer finishes on its own
        got = rows(out) if out.exists() else []
        if got and int(float(got[-1]["cycle"])) >= written - 1:
            break
        time.sleep(0.05)
    cycles = [int(float(r["cycle"])) for r in got]
    assert cycles == list(range(len(cycles)))  # complete and in order
    assert len(cycles) >= written
