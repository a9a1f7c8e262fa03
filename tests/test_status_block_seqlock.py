"""The status block's seqlock as the service process sees it: its counter never goes back, and a
snapshot is never a mix of two cycles (the counter was stored byte by byte with struct.pack_into,
zero first, so a reader could see an even 0 on both sides of a copy made mid-write)."""

from __future__ import annotations

import multiprocessing
import time

from rtcontrol.runtime.ipc import CYCLE_FIELDS, StatusBlock

WRITES = 10_000


def _read(name: str, out) -> None:  # noqa: ANN001 - a multiprocessing connection
    block = StatusBlock(name, create=False)
    prev = decreases = torn = snapshots = 0
    try:
        while prev < 2 * WRITES:
            seq = block._seq_word[0]
            decreases += seq < prev
            prev = max(prev, seq)
            snap = block.read(tries=1_000_000)
            snapshots += 1
            torn += len({float(v) for v in snap.values.values()}) != 1  # the writer sets every field to k
        out.send((decreases, torn, snapshots))
    finally:
        block.close()


def test_the_reader_never_sees_the_counter_go_back_nor_a_torn_snapshot() -> None:
    block = StatusBlock()
    ctx = multiprocessing.get_context("fork")
    rx, tx = ctx.Pipe(duplex=False)
    reader = ctx.Process(target=_read, args=(block.name, tx))
    reader.start()
    try:
        for k in range(1, WRITES + 1):
            block.values[:] = [float(k) if code == "d" else k for _, code in CYCLE_FIELDS]
            block.publish()
            pause = time.perf_counter() + 100e-6  # a cycle's gap between writes (back to back, no copy is ever whole)
            while time.perf_counter() < pause:
                pass
        assert rx.poll(60), "the reader did not finish"
        decreases, torn, snapshots = rx.recv()
        reader.join(10)
    finally:
        if reader.is_alive():
            reader.kill()
        block.close()
    assert snapshots > 0 and decreases == 0 and torn == 0
