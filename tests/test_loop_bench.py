"""The whole-cycle benchmark runs the real cycle and reports its figures beside the host reference."""

from __future__ import annotations

from rtcontrol.loop_bench import bench


def test_loop_bench_reports_the_cycle_and_the_host_reference() -> None:
    f = bench(cycles=300)
    assert f["cycle_compute_cycles"] == 300
    for name in ("cycle_compute_us", "host_reference_us"):
        assert 0 < f[f"{name}_p50"] <= f[f"{name}_p99"]
    assert f["cycle_compute_us_p99"] <= f["cycle_compute_us_max"]
    assert f["cycle_p99_over_p50"] == f["cycle_compute_us_p99"] / f["cycle_compute_us_p50"]
    assert f["host_reference_p99_over_p50"] >= 1.0
