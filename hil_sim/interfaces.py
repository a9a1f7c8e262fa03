"""Contracts between the simulator's parts: the plant and the device emulators that wrap it.

The plant (hil_sim.plant) is pure computation; emulators (CAN drives, F/T sensor) read and drive
it through these protocols, so a drive emulator can run on a simple first-order leg model in
its own tests and on the full Stewart dynamics in the HIL simulator.

Conventions shared by every emulator:
* Leg ``i`` (0..5) is the paper's leg i+1 (rtcontrol.model.platform ordering).
* Encoder position counts are zero at the retracted end stop: ``counts = round((l - length_min) /
  (pitch / counts_per_rev))`` (hil_sim.sensors implements the quantisation).
* Lockstep timing per SYNC k: (1) the plant advances one control period with the voltages applied
  at SYNC k-1, (2) the emulators sample it and answer (TPDOs, F/T record), (3) commands received
  since SYNC k-1 are latched as the voltages for the next period.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

# The corrupt datagrams the F/T emulator can send (NetFTEmulator.inject; faults' `ft_corrupt` packet).
INJECT_KINDS = ("short", "long", "garbage", "out_of_order", "duplicate", "foreign")


class LegPlant(Protocol):
    """What a drive emulator needs from the mechanics: six legs driven by armature voltages."""

    def set_voltages(self, volts: Sequence[float]) -> None:
        """Armature voltages (V) held until the next call; the plant saturates at the supply."""

    def set_amplifier_enabled(self, leg: int, enabled: bool) -> None:
        """A disabled amplifier (drive not in Operation enabled, or power cut) applies no voltage."""

    def advance(self, dt: float) -> None:
        """Integrate the physics over dt seconds (internally sub-stepped)."""

    def leg_lengths(self) -> Sequence[float]:
        """Joint-to-joint leg lengths (m)."""

    def leg_velocities(self) -> Sequence[float]:
        """Leg extension rates (m/s)."""


class WrenchSource(Protocol):
    """What the F/T emulator needs: the wrench the sensor measures, in the sensor frame."""

    def sensor_wrench(self) -> Sequence[float]:
        """[Fx, Fy, Fz, Tx, Ty, Tz] in N and N m, sensor frame, before noise/bias/quantisation."""
