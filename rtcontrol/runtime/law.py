"""What the loop needs of a control law: the `update` of read -> update -> write.

rtcontrol.control.control_law.ControlLaw (the paper's force/impedance law) is one; the drills'
hold controller (constant volts on the legs) is another. The loop owns the states and the
safety actions; the law only turns references and measurements into six voltages.

Per cycle, in the states where the drives are energised (HOLD, RUNNING, STOPPING):

    estimate_pose(lengths)       when every leg's feedback is fresh; raise KinematicsError when
                                 FK fails (the loop then trips FK_NOT_CONVERGED and holds)
    step(reference_pose, force_reference, lengths, rates, force) -> six volts
                                 force_reference None: no force control. May return the same
                                 list every call (the loop copies nothing).

On enable the loop calls reset(measured_pose) and holds `measured_pose`; a run starts from
`command_pose` and a controlled stop holds it. `leg_reference` is what the supervisor checks the
legs' tracking against. `phase`, `force_rate`, `z_out`, `u_fz` and `force_integral_m` are only
recorded (telemetry): a law without them reports zeros.

Contact-force limit: the loop gives the law the run's hard limit with `limit_force(newtons)` (on
enable and at every start); `predicted_force` is the force a stop decided in the last step would
end at (rtcontrol.control.force_guard), which the supervisor checks against that limit after the
law ran. A law without a force guard reports 0.0 there (the measured-force check still applies).

Search move: `allow_search(False)` at a start where the operator drives the pose (haptic); after a
RUNNING step `no_contact_found` True makes the loop trip NO_CONTACT (value: the commanded z, limit:
`search_limit`, both from home). A law that never searches reports False and inf.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from rtcontrol.model.platform import Platform


class Law(Protocol):
    @property
    def dt(self) -> float: ...  # the control period (s)
    @property
    def platform(self) -> Platform: ...
    @property
    def measured_pose(self) -> Sequence[float]: ...  # the last FK estimate (x y z in m, roll pitch yaw in rad)
    @property
    def command_pose(self) -> Sequence[float]: ...  # the pose the law commanded last
    @property
    def leg_reference(self) -> Sequence[float]: ...  # the leg lengths the law commanded last (m)
    @property
    def phase(self) -> int: ...
    @property
    def force_rate(self) -> float: ...
    @property
    def z_out(self) -> float: ...
    @property
    def u_fz(self) -> float: ...
    @property
    def force_integral_m(self) -> float: ...
    @property
    def predicted_force(self) -> float: ...  # N: the force a stop decided now would end at
    @property
    def no_contact_found(self) -> bool: ...  # a search for the surface reached its limit untouched
    @property
    def search_limit(self) -> float: ...  # absolute z (m) that search stops at (inf: none)

    def limit_force(self, max_force: float) -> None: ...
    def allow_search(self, allowed: bool) -> None: ...  # per experiment: may the law search for contact

    def reset(self, measured_pose: Sequence[float]) -> None: ...
    def estimate_pose(self, lengths: Sequence[float]) -> Sequence[float]: ...
    def step(
        self,
        reference_pose: Sequence[float],
        force_reference: float | None,
        lengths: Sequence[float],
        rates: Sequence[float],
        force: float,
    ) -> Sequence[float]: ...
