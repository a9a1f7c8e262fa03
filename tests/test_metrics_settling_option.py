"""The averaged settling option (rtcontrol.runs.metrics settling_time_averaged_s) on synthetic force traces.

It must let zero-mean sensor noise that crosses the band sample by sample pass, and must not hide a real
force ripple at the plate's frequencies (the 25 Hz leg mode) above the band.
"""

import math

import numpy as np
import pytest
from scipy import signal

from rtcontrol.lab.tuning import envelope, envelope_sweep
from rtcontrol.runs import metrics

DT = 1e-3
N_AVG = int(round(metrics.SETTLING_AVERAGE_S / DT))


def _cols(force: np.ndarray, ref: float) -> dict[str, np.ndarray]:
    """Telemetry columns of a run that touches at t = 0.1 s (force from then on) with a constant reference."""
    n = force.size
    zeros = np.zeros(n)
    cols = {k: zeros for k in ("ref_x", "ref_y", "cmd_z", "meas_x", "meas_y", "meas_z", "ref_roll", "ref_pitch",
                               "ref_yaw", "meas_roll", "meas_pitch", "meas_yaw", "compute_us", "missed_total")}
    cols.update({"t_s": np.arange(n) * DT, "force_N": force, "force_ref_N": np.full(n, ref),
                 "wakeup_latency_us": np.full(n, math.nan)})
    return cols


def _trace(ref: float, extra: np.ndarray, approach: int = 100, rise_s: float = 0.03) -> np.ndarray:
    """0 before contact, then a first-order rise to ref (time constant rise_s) plus `extra`."""
    t = np.arange(extra.size) * DT
    f = ref * (1 - np.exp(-t / rise_s)) + extra
    f = np.maximum(f, 0.31)  # in contact from the first sample (threshold 0.3)
    return np.concatenate((np.zeros(approach), f))


def _force(cols: dict[str, np.ndarray]) -> dict:
    return metrics.summarize(cols, 0.3, settling_average_s=metrics.SETTLING_AVERAGE_S)["force"]


def test_sample_to_sample_noise_beyond_the_band_passes_the_option_not_the_shipped_metric():
    # +-0.12 N alternating every sample: every sample is outside the +-0.1 N band, its 5 ms mean is 0.024 N
    n = 2000
    wiggle = 0.12 * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    f = _force(_cols(_trace(2.0, wiggle), 2.0))
    assert f["settling_time_s"] is None  # the shipped metric: never inside
    assert f["settling_time_averaged_s"] is not None and f["settling_time_averaged_s"] < 0.2


def test_filtered_white_noise_under_the_band_passes_the_option_more_often():
    """The 3x F/T noise after the driver's 100 Hz Butterworth (sigma ~0.028 N): over 40 seeded 1.5 s runs
    the shipped metric is thrown out of the band late by single excursions far more often than the option."""
    b, a = signal.butter(2, 100.0, fs=1.0 / DT)
    late_shipped = late_option = 0
    for seed in range(40):
        noise = signal.lfilter(b, a, np.random.default_rng(seed).normal(0.0, 0.06, 1500))
        assert 0.02 < np.std(noise[200:]) < 0.035
        f = _force(_cols(_trace(1.0, noise), 1.0))
        late_shipped += f["settling_time_s"] is None or f["settling_time_s"] > 0.3
        late_option += f["settling_time_averaged_s"] is None or f["settling_time_averaged_s"] > 0.3
    assert late_shipped >= 4  # 7 of 40 with these seeds: 3.5 sigma met by chance after the bound
    assert late_option <= late_shipped / 4  # 1 of 40


@pytest.mark.parametrize("freq_hz", [25.0, 35.0])
def test_a_real_ringing_above_the_band_fails_the_option(freq_hz: float):
    # the leg mode ringing at 1.1x the band floor (after the 5 ms mean: >= 0.95 of it, still outside)
    n = 1500
    t = np.arange(n) * DT
    ring = 0.11 * np.sin(2 * math.pi * freq_hz * t)
    f = _force(_cols(_trace(1.0, ring), 1.0))
    # both "settle" only within the ringing's last period before the run's end (the rule's end effect)
    assert f["settling_time_s"] > 1.4 - 1 / freq_hz
    assert f["settling_time_averaged_s"] > 1.4 - 1 / freq_hz
    assert metrics.mean_gain(freq_hz, N_AVG, DT) >= 0.95
    assert metrics.mean_gain(25.0, N_AVG, DT) >= 0.97


def test_a_decaying_ringing_settles_about_when_it_does_on_the_shipped_metric():
    # a real transient: 25 Hz ringing decaying from 1 N. The option sees it at 97.5 % amplitude and up to 4 ms
    # later, so its last excursion is the shipped one's or one half-period (20 ms) earlier, never more
    n = 1500
    t = np.arange(n) * DT
    ring = 1.0 * np.exp(-t / 0.1) * np.sin(2 * math.pi * 25.0 * t)
    f = _force(_cols(_trace(5.0, ring, rise_s=0.005), 5.0))
    shipped, option = f["settling_time_s"], f["settling_time_averaged_s"]
    assert shipped is not None and option is not None
    assert shipped - 0.5 / 25.0 - DT <= option <= shipped + metrics.SETTLING_AVERAGE_S
    assert shipped > 0.2  # the ringing is what set it


def test_the_option_is_absent_unless_asked_and_leaves_the_shipped_metrics_alone():
    rng = np.random.default_rng(1)
    cols = _cols(_trace(2.0, rng.normal(0.0, 0.03, 1500)), 2.0)
    plain = metrics.summarize(cols, 0.3)["force"]
    both = _force(cols)
    assert "settling_time_averaged_s" not in plain and "settling_average_s" not in plain
    assert both["settling_average_s"] == metrics.SETTLING_AVERAGE_S
    assert {k: v for k, v in both.items() if k not in ("settling_time_averaged_s", "settling_average_s")} == plain


def test_trailing_mean_and_mean_gain():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert metrics.trailing_mean(x, 3) == pytest.approx([1.0, 1.5, 2.0, 3.0, 4.0, 5.0])
    assert metrics.trailing_mean(x, 1) is x
    assert metrics.mean_gain(0.0, 5, DT) == 1.0
    assert metrics.mean_gain(200.0, 5, DT) == pytest.approx(0.0, abs=1e-12)  # one full period in the window


def test_the_envelope_judges_the_averaged_settling_and_tables_the_per_sample_one():
    res = {"force": {"overshoot_N": 0.1, "settling_time_s": 0.6, "settling_time_averaged_s": 0.05,
                     "steady_state_error_N": 0.01, "max_N": 1.0},
           "contact": {"time_s": 0.1}, "completed": True, "final_state": "STOPPING", "fault": None}
    assert envelope.judge(res, 1.0, 5000.0) == []  # the envelope's rule: the 5 ms mean settled at 0.05 s
    assert envelope.judge(res, 1.0, 5000.0, settling="per_sample") == ["settling 0.6 s > 0.304"]
    # a run folder's summary.json has no averaged figure: judged per sample, the stricter rule
    plain = {**res, "force": {k: v for k, v in res["force"].items() if k != "settling_time_averaged_s"}}
    assert envelope.judge(plain, 1.0, 5000.0) == ["settling 0.6 s > 0.304"]
    c = envelope.Cell(5000.0, 1.0, 2.0, 1.0)
    row = envelope_sweep.row(res, c, 1.0)
    assert row["pass"] is True and row["pass_per_sample"] is False and row["settling_time_averaged_s"] == 0.05
    result = envelope_sweep.EnvelopeResult(envelope_sweep.Grid((5000.0,), (1.0,)), [c], [row], 1.0)
    assert result.passed == 1 and result.passed_per_sample == 0
    lines = envelope_sweep.report(result, "x")
    assert lines[0].startswith("envelope x: 1/1 cells pass")
    assert lines[-1].startswith("  (settling judged on the force error's 5 ms mean; on every sample instead: 0/1 cells")
    late = {**res, "force": {**res["force"], "settling_time_averaged_s": None}}  # never settled on the mean
    assert envelope.judge(late, 1.0, 5000.0) == ["never settles"]
    assert envelope_sweep._code(envelope_sweep.row(late, c, 1.0)) == "U"
