"""The ring's write counter as the drainer sees it: never a value the producer did not store, never backwards.

`struct.pack_into` zeroes its target before writing it byte by byte; when the producer published its
count that way, a drainer reading it in between saw 0 and wrote the ring's records to the CSV again
(in the emulated VM: telemetry.csv with its first few hundred rows twice, docs/vcan.md).
"""

from __future__ import annotations

import multiprocessing
import struct

from rtcontrol.runtime.telemetry import TelemetryRing


def test_a_count_below_what_was_read_adds_no_rows_and_does_not_move_the_drainer_back() -> None:
    ring = TelemetryRing(capacity=64)
    try:
        for k in range(5):
            ring.values[0] = k
            ring.push()
        rows, seen, lost = ring.read_since(0)
        assert [r[0] for r in rows] == [0, 1, 2, 3, 4] and seen == 5 and lost == 0
        struct.pack_into("<Q", ring.shm.buf, 0, 0)  # what a read in the middle of the old store returned
        assert ring.read_since(seen) == ([], 5, 0)
        for k in range(5, 8):
            ring.values[0] = k
            ring.push()
        rows, seen, _ = ring.read_since(seen)
        assert [r[0] for r in rows] == [5, 6, 7] and seen == 8  # each record once
    finally:
        ring.close()


def _watch(name: str, total: int, out) -> None:  # noqa: ANN001 - a multiprocessing connection
    ring = TelemetryRing(name=name, create=False, untrack=False)
    prev, decreases, reads = 0, 0, 0
    try:
        while prev < total:
            n = ring._words[0]
            reads += 1
            if n < prev:
                decreases += 1
            prev = max(prev, n)
        out.send((decreases, reads))
    finally:
        ring.detach()


def test_the_drainer_never_reads_a_count_below_one_it_read_before() -> None:
    total = 100_000
    ring = TelemetryRing(capacity=1 << 10)
    rx, tx = multiprocessing.get_context("fork").Pipe(duplex=False)
    watcher = multiprocessing.get_context("fork").Process(target=_watch, args=(ring.name, total, tx))
    watcher.start()
    try:
        for k in range(total):
            ring.values[0] = k
            ring.push()
        assert rx.poll(60), "the watcher did not finish"
        decreases, reads = rx.recv()
        watcher.join(10)
    finally:
        if watcher.is_alive():
            watcher.kill()
        ring.close()
    assert reads > 0 and decreases == 0  # the old byte-wise store: ~1 read in 100 saw a smaller count here
