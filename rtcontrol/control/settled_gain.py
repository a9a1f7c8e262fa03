"""The force loop's gain once the force has settled (controller.yaml `force_law.scheduled.settled`).

The scheduled law integrates the measured force error at `bandwidth_per_s` (35 /s), which is what the
approach and a disturbance need. Held at its reference, that same loop moves the platform on the F/T
sensor's noise: with the noise tripled the true contact force ripples with sigma ~0.009 N (the noise
through a first-order loop at 35 /s: 0.028 N x sqrt(8.8 Hz / 111 Hz)), and that ripple adds to the
measured noise where the settling band is judged (docs/control-law.md, "The settling gap"). Once the
force error has stayed inside the band for `dwell`, the loop runs at the lower settled bandwidth
(sigma of the ripple goes as its square root); an error beyond `exit_factor` x the band (a real
disturbance: 0.2 N is ~7 sigma of the 3x noise), a new force reference or a contact loss restores the
full bandwidth at once. The law is an integrator, so the change of gain never steps the command.

Pure computation; update() allocates nothing.
"""

from __future__ import annotations


class SettledGain:
    """Factor (settled bandwidth / bandwidth, or 1) on the force loop's gain, from the force error."""

    def __init__(self, factor: float, band_floor: float, band_fraction: float, dwell: float,
                 exit_factor: float) -> None:
        if not (0 < factor <= 1 and band_floor > 0 and 0 <= band_fraction < 1 and dwell >= 0 and exit_factor >= 1):
            raise ValueError("0 < factor <= 1, band_floor > 0, 0 <= band_fraction < 1, dwell >= 0, exit_factor >= 1")
        self.factor = factor
        self.band_floor = band_floor
        self.band_fraction = band_fraction
        self.dwell = dwell
        self.exit_factor = exit_factor
        self.settled = False
        self._inside = 0.0  # s the error has stayed inside the band
        self._reference = float("nan")

    def reset(self) -> None:
        self.settled = False
        self._inside = 0.0
        self._reference = float("nan")

    def update(self, force_reference: float, force: float, dt: float) -> float:
        """One period: the gain factor for this period's integration."""
        if force_reference != self._reference:  # a new (or moving) reference: track it at full speed
            self.reset()
            self._reference = force_reference
        band = max(self.band_floor, self.band_fraction * abs(force_reference))
        err = abs(force_reference - force)
        if self.settled:
            if err > self.exit_factor * band:
                self.settled = False
                self._inside = 0.0
        elif err <= band:
            self._inside += dt
            self.settled = self._inside >= self.dwell
        else:
            self._inside = 0.0
        return self.factor if self.settled else 1.0
