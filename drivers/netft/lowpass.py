"""Six-channel low-pass filter run once per control period, coefficients precomputed.

* `first_order`: exact discretisation of 1/(tau s + 1), tau = 1/(2 pi fc): y += (1 - a)(x - y),
  a = exp(-2 pi fc T).
* `butterworth2`: 2nd-order Butterworth by the bilinear transform with the cutoff pre-warped, so the
  -3 dB point is exactly fc (identical to scipy.signal.butter(2, fc, fs=1/T)); direct form II
  transposed.
* `none`: pass-through.
Unity DC gain in every case; `reset(x)` starts the state at steady state on x (no start-up transient).
"""

from __future__ import annotations

import math
from collections.abc import Sequence


class LowPass6:
    def __init__(self, kind: str, cutoff_hz: float, rate_hz: float) -> None:
        if kind not in ("none", "first_order", "butterworth2"):
            raise ValueError(f"unknown filter type {kind!r}")
        if not (cutoff_hz > 0 and rate_hz > 0):
            raise ValueError(f"filter cutoff and rate must be > 0 (got {cutoff_hz!r} Hz at {rate_hz!r} Hz)")
        if kind == "butterworth2" and cutoff_hz >= rate_hz / 2:
            raise ValueError(f"Butterworth cutoff {cutoff_hz:g} Hz must be below Nyquist ({rate_hz / 2:g} Hz)")
        self.kind = kind
        self.cutoff_hz = cutoff_hz
        self.rate_hz = rate_hz
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz / rate_hz)
        k = math.tan(math.pi * cutoff_hz / rate_hz) if kind == "butterworth2" else 0.0
        norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
        self.b = (k * k * norm, 2.0 * k * k * norm, k * k * norm)
        self.a = (2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm)
        self._y = [0.0] * 6
        self._z1 = [0.0] * 6
        self._z2 = [0.0] * 6

    def reset(self, x: Sequence[float] | None = None) -> None:
        """Steady state on x (zeros by default)."""
        b0, b1, b2 = self.b
        a1, a2 = self.a
        for i in range(6):
            v = 0.0 if x is None else float(x[i])
            self._y[i] = v
            self._z1[i] = v * (b1 - a1 + b2 - a2)
            self._z2[i] = v * (b2 - a2)

    def step(self, x: Sequence[float], out: list[float]) -> None:
        """Advance one period with input x; writes the outputs into `out` (may be x itself)."""
        kind = self.kind
        if kind == "butterworth2":
            b0, b1, b2 = self.b
            a1, a2 = self.a
            z1, z2 = self._z1, self._z2
            for i in range(6):
                xi = x[i]
                y = b0 * xi + z1[i]
                z1[i] = b1 * xi - a1 * y + z2[i]
                z2[i] = b2 * xi - a2 * y
                out[i] = y
        elif kind == "first_order":
            a = self.alpha
            ys = self._y
            for i in range(6):
                y = ys[i] + a * (x[i] - ys[i])
                ys[i] = y
                out[i] = y
        else:
            for i in range(6):
                out[i] = x[i]
