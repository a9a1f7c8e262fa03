"""The bare controller's law: constant armature volts on every leg, run by the ordinary ControlLoop.

It has the surface ControlLoop reads from a law (dt, platform, the poses, the leg reference, phase,
the force-law figures it records, estimate_pose, reset, step) and none of the control: no force
law, impedance filter or servo. The pose is still estimated (the platform's FK, as ControlLaw does),
so the supervisor's workspace and FK checks run as in the daemon.
"""

from __future__ import annotations

from collections.abc import Sequence

from rtcontrol.control.control_law import Phase
from rtcontrol.model.platform import ForwardTracker, Platform


class _NoForceLaw:
    """What the loop records of a force law (k_int * integral): nothing, this law has none."""

    k_int = 0.0
    integral = 0.0


class HoldLaw:
    """step() returns `volts` on all six legs whatever the reference and the measurements."""

    def __init__(self, platform: Platform, dt: float, volts: float) -> None:
        self.platform = platform
        self.dt = dt
        self.volts = [float(volts)] * 6
        self.fk = ForwardTracker(platform)
        self.force_law = _NoForceLaw()
        self.phase = Phase.FREE_SPACE
        self.force_rate = 0.0
        self.z_out = 0.0
        self.u_fz = 0.0
        self.force_integral_m = 0.0  # the Law protocol's telemetry field: no force law here
        self.predicted_force = 0.0  # no force guard: only the supervisor's measured-force check applies
        self.no_contact_found = False  # no search move
        self.search_limit = float("inf")
        self.reset(platform.home)

    def reset(self, measured_pose: Sequence[float]) -> None:
        """Re-seed the pose estimate and the (unused) command from the measured pose."""
        self.measured_pose = [float(v) for v in measured_pose]
        self.fk.reset(self.measured_pose)
        self.command_pose = list(self.measured_pose)
        self.leg_reference = self.platform.inverse_list(self.measured_pose)

    def limit_force(self, max_force: float) -> None:
        """No force guard: nothing to limit."""

    def allow_search(self, allowed: bool) -> None:
        """No search move: nothing to allow."""

    def estimate_pose(self, lengths: Sequence[float]) -> list[float]:
        """FK of the measured legs, warm-started from the last estimate (raises KinematicsError)."""
        self.measured_pose = self.fk.update(lengths)
        return self.measured_pose

    def step(self, reference_pose: Sequence[float], force_reference: float | None, lengths: Sequence[float],
             rates: Sequence[float], force: float) -> list[float]:
        """The constant volts (the same list every call)."""
        return self.volts
