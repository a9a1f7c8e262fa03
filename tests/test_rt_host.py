"""rtcontrol.runtime.rt.RtHost: what apply() sets is reported, and release() gives the process back as it was."""

from __future__ import annotations

import gc
import os
import re
from pathlib import Path

import pytest

from rtcontrol.runtime.rt import RtHost, RtSettings


def _locked_kb() -> int:
    return int(re.search(r"VmLck:\s+(\d+)", Path("/proc/self/status").read_text()).group(1))


@pytest.mark.skipif(os.geteuid() != 0 or len(os.sched_getaffinity(0)) < 2, reason="needs root and 2 CPUs")
def test_apply_then_release_restores_scheduler_affinity_memory_lock_and_collector() -> None:
    before = os.sched_getaffinity(0)
    cpu = max(before)
    host = RtHost(RtSettings(priority=5, cpu=cpu, lock_memory=True, freeze_gc=True, dma_latency=False))
    try:
        report = host.apply()
        assert report.warnings == []
        assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 5
        assert os.sched_getaffinity(0) == {cpu}
        assert _locked_kb() > 0 and not gc.isenabled()
    finally:
        host.release()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert os.sched_getaffinity(0) == before
    assert _locked_kb() == 0 and gc.isenabled()
    host.release()  # twice: nothing left to undo, no error


def test_settings_left_alone_are_not_reported() -> None:
    host = RtHost(RtSettings(priority=0, cpu=None, lock_memory=False, freeze_gc=False, dma_latency=False))
    assert host.apply().applied == []
    host.release()
