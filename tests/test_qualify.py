"""rtcontrol qualify: the cyclictest histogram it reads, and one short run of the real loop against
the simulator process (structure and bookkeeping only: the figures depend on the host)."""

from __future__ import annotations

import json
import subprocess
import types
from pathlib import Path

import pytest

from rtcontrol.core.errors import RtControlError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab import qualify

HISTOGRAM = "# /dev/cpu_dma_latency set to 0us\n# Histogram\n" + "".join(
    f"{us:06d} {n:06d}\n" for us, n in [(0, 0), (5, 10), (6, 40), (7, 30), (8, 15), (9, 0), (50, 4), (400, 1)]
) + "# Total: 000000100\n# Min Latencies: 00005\n# Avg Latencies: 00010\n# Max Latencies: 00412\n" \
    "# Histogram Overflows: 00000\n# Thread 0:\n"


def test_cyclictest_percentiles_from_its_histogram(monkeypatch: pytest.MonkeyPatch) -> None:
    seen = {}

    def run(args, **kw):  # noqa: ANN001, ANN003
        seen["args"] = args
        return types.SimpleNamespace(stdout=HISTOGRAM)

    monkeypatch.setattr(qualify.shutil, "which", lambda exe: "/usr/bin/cyclictest")
    monkeypatch.setattr(qualify.subprocess, "run", run)
    r = qualify.cyclictest(3, 1000, 80, 1)
    # 100 samples: 10 at 5 us, 40 at 6, 30 at 7, 15 at 8, 4 at 50, 1 at 400
    assert r == {"p50": 6.0, "p99": 50.0, "max": 412.0, "samples": 100}
    assert seen["args"][seen["args"].index("-i") + 1] == "1000" and seen["args"][-2:] == ["-a", "1"]


def test_missing_cyclictest_names_the_package(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(qualify.shutil, "which", lambda exe: None)
    with pytest.raises(RtControlError, match="apt-get install rt-tests"):
        qualify.cyclictest(1, 1000, 80, None)


def test_without_socketcan_the_simulator_process_talks_localcan(tmp_path: Path) -> None:
    cfg, transport = qualify.simulator_config(CONFIG_DIR, tmp_path)
    text = (cfg / "devices.yaml").read_text()
    if transport == "socketcan":  # a machine with vcan0..2: used as configured
        assert cfg == CONFIG_DIR
    else:
        assert transport.startswith("localcan") and "socketcan" not in text and text.count("interface: localcan") == 3


@pytest.mark.timeout(300)
def test_a_short_qualify_run_reports_both_distributions_and_the_contract(tmp_path: Path) -> None:
    import shutil
    import sys

    if shutil.which("cyclictest") is None:
        pytest.skip("cyclictest (rt-tests) not installed")
    out = subprocess.run([sys.executable, "-m", "rtcontrol.cli", "qualify", "--seconds", "1", "--json"],
                         capture_output=True, text=True, timeout=240, check=False)
    assert out.returncode in (0, 1), out.stderr[-2000:]  # 1 = contract not met on this host: still a report
    r = json.loads(out.stdout)
    ours = r["rtcontrol"]
    assert ours["cycles"] == 1000 and r["period_us"] == 1000
    for dist in (r["cyclictest_wakeup_latency_us"], r["cyclictest_idle_host_wakeup_latency_us"],
                 ours["wakeup_latency_us"], ours["compute_us"]):
        assert 0 <= dist["p50"] <= dist["p99"] <= dist["max"]
    # the ratio compares like with like: cyclictest measured with the simulator process up
    assert r["p99_ratio"] == pytest.approx(ours["wakeup_latency_us"]["p99"] / r["cyclictest_wakeup_latency_us"]["p99"],
                                           rel=1e-2)
    assert r["p99_ratio_to_idle_host"] == pytest.approx(
        ours["wakeup_latency_us"]["p99"] / r["cyclictest_idle_host_wakeup_latency_us"]["p99"], rel=1e-2)
    assert ours["simulator"]["process"].startswith("hil-sim serve")
    assert 0.0 <= ours["feedback_in_time_fraction"] <= 1.0
    # SYNC -> last TPDO as the controller saw it, beside the bus model's wire time (check-config's figure)
    rtt = ours["sync_to_last_tpdo_us"]
    assert rtt["modelled_wire_us"] == pytest.approx(325.0)  # 1 Mbit/s, SYNC + 2 TPDOs, worst-case stuffing
    assert 0 <= rtt["cycles_without_every_tpdo"] <= ours["cycles"]
    if rtt["cycles_without_every_tpdo"] < ours["cycles"]:
        assert 0 < rtt["p50"] <= rtt["p99"] <= rtt["max"]
    assert set(ours["cycle_split_us"]) == {"sync", "tpdo_wait", "ft", "estop", "update", "rpdo", "record"}
    assert all(0 <= v["p50"] <= v["p99"] for v in ours["cycle_split_us"].values())
    assert r["timing_contract"]["met"] == (out.returncode == 0)
    # the simulator's own split of each SYNC (hil-sim serve --stats), wall clock on the timed wire
    split = ours["simulator"]["split_us"]
    assert set(split) == {"answer", "release_late", "sync_read_late", "plant"}
    assert all(0 <= v["p50"] <= v["p99"] for v in split.values())
    assert any("cpu_dma_latency" in p or "SCHED_FIFO" in p or "CPU" in p for p in ours["simulator"]["placement"])
    # the stall witness ran on every CPU while the loop did, and said whether a fault followed a host stall
    import os

    stalls = ours["host_stalls"]
    assert set(stalls["during_loop"]) == {str(c) for c in os.sched_getaffinity(0)}
    assert all(v["stalls"] >= v["over_1ms"] >= 0 for v in stalls["during_loop"].values())
    assert ("before_fault" in stalls) == (ours["fault"] is not None)


def test_the_simulator_is_kept_off_the_loops_cpu_with_all_its_threads() -> None:
    import os
    import sys

    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU: nothing to place")
    loop_cpu = min(os.sched_getaffinity(0))
    code = ("import threading, time\n"
            "for _ in range(2): threading.Thread(target=time.sleep, args=(30,), daemon=True).start()\n"
            "print('up', flush=True); time.sleep(30)")
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "up"
        done = qualify._place_simulator(child.pid, qualify.rt.RtSettings(cpu=loop_cpu), busy_poll=False)
        tids = os.listdir(f"/proc/{child.pid}/task")
        assert len(tids) == 3 and done[0].startswith("simulator on CPU")
        for tid in tids:
            assert loop_cpu not in os.sched_getaffinity(int(tid))
    finally:
        child.kill()
        child.wait()


def test_the_stall_witness_records_a_late_wake_up_with_the_deadline_it_missed() -> None:
    from rtcontrol.lab import stall_witness as sw

    t = [0]
    oversleep = {3: 2_300_000}  # the 3rd sleep ends 2.3 ms late: the host stopped the witness

    def sleep(s: float) -> None:
        n = sleep.calls = getattr(sleep, "calls", 0) + 1
        t[0] += round(s * 1e9) + oversleep.get(n, 1_000)

    stalls, wakes = sw.watch(0.005, period_us=500, over_us=500, clock_ns=lambda: t[0], sleep=sleep)
    assert stalls == [(1_500_000, 2300.0)]  # deadline 3 x 500 us, 2.3 ms late; 1 us late wake-ups are not stalls
    # after a stall longer than a period the next deadline counts from the wake-up (one stall, not five)
    assert wakes == 1 + (5_000_000 - 1_501_000 - 2_300_000) // 501_000 + 3


def test_a_fault_is_put_down_to_a_stall_that_overlaps_the_periods_before_it() -> None:
    from rtcontrol.lab import stall_witness as sw

    report = {"period_us": 500, "over_us": 500, "priority": 99, "per_cpu": {
        "0": {"stalls": [(10_000_000, 2000.0), (50_000_000, 600.0)]},  # 10.0-12.0 ms; 50.0-50.6 ms
        "1": {"stalls": [(19_000_000, 4000.0)]}}}  # 19-23 ms: the other CPU still stopped at 20 ms
    assert [s.cpu for s in sw.near(report, 20_000_000, 6_000_000, 500_000)] == [1]
    assert [(s.cpu, s.late_us) for s in sw.near(report, 15_000_000, 6_000_000, 500_000)] == [(0, 2000.0)]
    assert sw.near(report, 40_000_000, 6_000_000, 500_000) == []
    out = qualify.host_stalls(report, (0, 30_000_000), 20_000_000)
    assert out["during_loop"]["0"] == {"stalls": 1, "longest_us": 2000.0, "over_1ms": 1, "warnings": []}
    assert out["before_fault"] == [{"cpu": 1, "late_us": 4000.0, "ends_ms_before_fault": -3.0}]
    assert "before_fault" not in qualify.host_stalls(report, (0, 30_000_000), None)
