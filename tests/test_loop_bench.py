"""The whole-cycle benchmark runs the real cycle and reports its figures beside the host reference."""

from __future__ import annotations

from rtcontrol.lab.loop_bench import bench


def test_loop_bench_reports_the_cycle_and_the_host_reference() -> None:
    f = bench(cycles=300)
    assert f["cycle_compute_cycles"] == 300
    for name in ("cycle_compute_us", "host_reference_us"):
        assert 0 < f[f"{name}_p50"] <= f[f"{name}_p99"]
    assert f["cycle_compute_us_p99"] <= f["cycle_compute_us_max"]
    assert f["cycle_p99_over_p50"] == f["cycle_compute_us_p99"] / f["cycle_compute_us_p50"]
    assert f["host_reference_p99_over_p50"] >= 1.0
    from rtcontrol.lab.loop_bench import PARTS

    for part in (*PARTS, "other"):  # every part of the cycle timed (the e-stop board is configured)
        assert 0 < f[f"cycle_part_{part}_us_p50"] <= f[f"cycle_part_{part}_us_p99"], part
    assert 0 < f["cycle_io_floor_us_p50"] <= f["cycle_io_floor_us_p99"]
    from rtcontrol.runtime.loop import CYCLE_SPLIT

    for part in CYCLE_SPLIT:  # the loop's own split of the whole-cycle run
        assert 0 < f[f"cycle_split_{part}_us_p50"] <= f[f"cycle_split_{part}_us_p99"], part
    # the parts inside compute_us add up to no more than it (record is outside)
    inside = sum(f[f"cycle_split_{p}_us_p50"] for p in CYCLE_SPLIT if p != "record")
    assert inside <= f["cycle_compute_us_p99"]
    # measured as the real-time process runs: what controller.yaml's timing applied here is stated
    import os

    if os.geteuid() == 0:
        assert "SCHED_FIFO priority" in f["cycle_realtime_settings"], f["cycle_realtime_settings"]
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # and given back afterwards
    from drivers.canopen402 import driver

    # the cyclic CAN path the figures are of: compiled when the extension is built and not turned off
    pure = driver._compiled is None or os.environ.get("RTCONTROL_CAN_PURE_PYTHON") == "1"
    assert f["cycle_can_path"] == ("python" if pure else "compiled")


def test_io_floor_run_makes_the_law_free_and_still_cycles_the_io(monkeypatch) -> None:  # noqa: ANN001
    """The floor run must not call the law, FK or the checks, and must still do every cycle's I/O."""
    from drivers.canopen402.driver import LegDrives
    from rtcontrol.control.control_law import ControlLaw
    from rtcontrol.lab import loop_bench

    calls = {"law_at_sync": 0, "sync": 0}
    law_step, send_sync = ControlLaw.step, LegDrives.send_sync

    def counting_step(self, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
        calls["law_at_sync"] = calls["sync"]  # the cycle of the last law call
        return law_step(self, *a, **k)

    def counting_sync(self):  # noqa: ANN001, ANN202
        calls["sync"] += 1
        return send_sync(self)

    monkeypatch.setattr(ControlLaw, "step", counting_step)
    monkeypatch.setattr(LegDrives, "send_sync", counting_sync)
    loop_bench._io_floor(300, loop_bench.CONFIG_DIR)
    # start-up and the 200 warm-up cycles run the law; the 300 measured ones only the I/O
    assert calls["law_at_sync"] > 0 and calls["sync"] >= 500
    assert calls["law_at_sync"] <= calls["sync"] - 300


def test_bench_run_merges_the_parts_and_states_the_hosts_speed(monkeypatch) -> None:  # noqa: ANN001
    import sys
    import types

    from rtcontrol.lab import bench as bench_cli

    part = types.ModuleType("fake_part")
    part.bench = lambda: {"a_us": 1.23456, "n": 3}
    monkeypatch.setitem(sys.modules, "fake_part", part)
    figures = bench_cli.run(parts=(("fake_part", "a part"),))
    assert figures["a_us"] == 1.235 and figures["n"] == 3  # floats rounded to ns, the rest as given
    # the calibration that docs/timing.md quotes beside every figure: a few microseconds on any host
    assert 0.05 < figures["host"]["calibration_us"] < 100.0
