"""The low-pass filter against scipy's design and an analytic first-order response."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from drivers.netft.lowpass import LowPass6


def run(f: LowPass6, x: np.ndarray) -> np.ndarray:
    out = np.empty_like(x)
    buf = [0.0] * 6
    for k in range(x.shape[0]):
        f.step(list(x[k]), buf)
        out[k] = buf
    return out


@pytest.mark.parametrize("fc,fs", [(100.0, 1000.0), (30.0, 1000.0), (400.0, 1000.0), (5.0, 7000.0)])
def test_butterworth_matches_scipy(fc, fs):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(500, 6))
    b, a = signal.butter(2, fc, fs=fs)
    f = LowPass6("butterworth2", fc, fs)
    np.testing.assert_allclose(f.b, b, rtol=1e-12)
    np.testing.assert_allclose((1.0,) + f.a, a, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(run(f, x), signal.lfilter(b, a, x, axis=0), atol=1e-12)


def test_butterworth_minus_3db_at_cutoff():
    f = LowPass6("butterworth2", 100.0, 1000.0)
    _, h = signal.freqz(f.b, (1.0,) + f.a, worN=[100.0], fs=1000.0)
    assert abs(h[0]) == pytest.approx(1 / math.sqrt(2), rel=1e-9)


def test_first_order_step_response_is_exact():
    fc, fs = 20.0, 1000.0
    f = LowPass6("first_order", fc, fs)
    y = run(f, np.ones((50, 6)))
    k = np.arange(1, 51)
    np.testing.assert_allclose(y[:, 2], 1 - np.exp(-2 * math.pi * fc * k / fs), rtol=1e-12)


@pytest.mark.parametrize("kind", ["butterworth2", "first_order", "none"])
def test_reset_starts_at_steady_state(kind):
    f = LowPass6(kind, 50.0, 1000.0)
    x = [1.0, -2.0, 3.5, 0.1, 0.0, -7.0]
    f.reset(x)
    y = run(f, np.tile(x, (20, 1)))
    np.testing.assert_allclose(y, np.tile(x, (20, 1)), atol=1e-12)


def test_rejects_bad_design():
    with pytest.raises(ValueError, match="Nyquist"):
        LowPass6("butterworth2", 500.0, 1000.0)
    with pytest.raises(ValueError):
        LowPass6("chebyshev", 50.0, 1000.0)
    with pytest.raises(ValueError):
        LowPass6("first_order", 0.0, 1000.0)
