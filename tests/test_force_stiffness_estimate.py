"""The online contact-stiffness estimate (rtcontrol.control.stiffness_estimate) and the scheduled law's loop."""

import math
import random

import pytest

from rtcontrol.control.scheduled_force_law import ScheduledForceLaw
from rtcontrol.control.stiffness_estimate import StiffnessEstimate
from rtcontrol.core.config import Section
from rtcontrol.core.errors import ConfigError


def _est(**kw: float) -> StiffnessEstimate:
    return StiffnessEstimate(initial=20000.0, k_min=200.0, k_max=100000.0, **kw)


@pytest.mark.parametrize("k_true", [500.0, 4700.0, 50000.0])
def test_converges_to_the_slope_whatever_the_surface_and_noise(k_true: float) -> None:
    rng = random.Random(3)
    est = _est()
    z_s = 0.3123  # unknown to the estimator: it works on increments
    for i in range(2000):
        z = z_s + i * 2e-6  # 2 mm/s at 1 kHz
        est.update(z, k_true * (z - z_s) + rng.gauss(0.0, 0.005))
    assert est.updates > 3
    assert abs(est.value - k_true) < 0.1 * k_true


def test_holds_still_without_excitation_and_stays_in_bounds() -> None:
    est = _est()
    for i in range(51):  # 20 um steps: every one is a pair, the last one the anchor
        est.update(0.3 + i * 2e-5, 4700.0 * i * 2e-5)
    k = est.value
    rng = random.Random(1)
    for _ in range(5000):  # at rest on the anchor: noise only, no pair is taken
        est.update(0.3 + 50 * 2e-5, 4.7 + rng.gauss(0.0, 0.01))
    assert est.value == k
    z0 = 0.3 + 50 * 2e-5
    est.update(z0 + 1e-5, 4.6)  # 10 um on and 0.1 N less: a short pair against the estimate's sign is noise
    assert est.value == k
    for i in range(1, 40):  # a force that falls as the plate advances by long steps: clamped at the lower bound
        est.update(z0 + i * 1e-4, 4.7 - i * 0.5)
    assert est.value == 200.0
    est.reset()
    assert est.value == 20000.0 and est.updates == 0


def test_config_errors_name_the_key() -> None:
    good = {"initial_N_per_m": 20000, "min_N_per_m": 200, "max_N_per_m": 100000}
    StiffnessEstimate.from_section(Section(good, "controller.yaml", "force_law.scheduled.stiffness_estimate"))
    for bad, key in (({**good, "initial_N_per_m": 1e6}, "initial_N_per_m"),
                     ({**good, "max_N_per_m": 100}, "max_N_per_m"),
                     ({**good, "forgetting": 1.5}, "forgetting"), ({**good, "bogus": 1}, "bogus")):
        with pytest.raises(ConfigError, match=key):
            StiffnessEstimate.from_section(Section(bad, "controller.yaml", "force_law.scheduled.stiffness_estimate"))


def _loop(k_true: float, f_ref: float, bandwidth: float = 45.0) -> list[float]:
    """The law against an ideal plate (z = command) and a spring at 0.3 m: the force each period."""
    law = ScheduledForceLaw(bandwidth, _est(), contact_threshold=0.3, offset_limit=0.06, release_speed=0.04,
                            withdraw_speed=0.04)
    dt, z_s, z = 0.001, 0.3, 0.3 + 0.31 / k_true  # just in contact
    z_ref = z + 0.002  # the reference (frozen at contact) lies 2 mm into the object: the law re-bases on z

    def speed(_fr: float, _f: float, _k: float | None) -> float:
        return 0.04

    forces, f_prev = [], 0.0
    for _ in range(600):
        f = k_true * max(0.0, z - z_s)
        z = law.step(z_ref, f_ref, f, (f - f_prev) / dt, z, dt, speed, x_start=z)
        f_prev = f
        forces.append(f)
    return forces


@pytest.mark.parametrize("k_true, f_ref", [(500.0, 0.5), (4700.0, 5.0), (50000.0, 50.0), (50000.0, 0.5)])
def test_loop_time_constant_is_the_same_for_every_object_and_force(k_true: float, f_ref: float) -> None:
    forces = _loop(k_true, f_ref)
    # first order at 45 /s once K_e is estimated: within 2 % of the reference well inside 0.3 s, no overshoot
    band = max(0.02 * f_ref, 0.01)
    settled = next(i for i, f in enumerate(forces) if all(abs(g - f_ref) <= band for g in forces[i:]))
    assert settled * 0.001 < 0.3
    assert max(forces) <= f_ref * 1.02 + 0.01
    assert math.isclose(forces[-1], f_ref, rel_tol=1e-3)


def _law(lead: float, deadband: float) -> ScheduledForceLaw:
    return ScheduledForceLaw(35.0, _est(), contact_threshold=0.3, offset_limit=0.06, release_speed=0.04,
                             withdraw_speed=0.04, lead=lead, lead_stiffness=20000.0, lead_deadband=deadband)


def _one_step(law: ScheduledForceLaw, force_rate: float) -> float:
    fast = lambda fr, f, k: 1.0  # noqa: E731 - no braking bound in the way
    law.step(0.01, 5.0, 4.0, force_rate, 0.0, 1e-3, fast)  # first contact period (re-bases the offset)
    law.offset = 0.0
    return law.step(0.01, 5.0, 4.0, force_rate, 0.0, 1e-3, fast) - 0.01


@pytest.mark.parametrize("rate", [20.0, -20.0, 25.0])
def test_the_lead_ignores_a_force_rate_inside_its_deadband(rate: float) -> None:
    assert _one_step(_law(0.01, 25.0), rate) == pytest.approx(_one_step(_law(0.0, 0.0), rate))


def test_the_lead_acts_on_the_force_rate_beyond_its_deadband() -> None:
    plain, banded = _one_step(_law(0.01, 0.0), 100.0), _one_step(_law(0.01, 25.0), 100.0)
    none = _one_step(_law(0.0, 0.0), 100.0)
    assert plain < banded < none  # withdraws on a rising force, less by the deadband
    assert (none - banded) / (none - plain) == pytest.approx(0.75)  # lead x (100 - 25) against lead x 100


def test_the_braking_bound_in_contact_may_assume_a_slower_stop_than_the_approach() -> None:
    from rtcontrol.control.control_law import ApproachSpeed

    a = ApproachSpeed(50000.0, 0.010, 0.5, 0.1, 0.3, 1e-3, 0.04, contact_reaction_s=0.013)
    same = ApproachSpeed(50000.0, 0.010, 0.5, 0.1, 0.3, 1e-3, 0.04)
    assert a.speed(5.0) == pytest.approx(same.speed(5.0)) == pytest.approx(5.2 / (50000 * 0.010))
    assert a.in_contact(5.0, 0.3, None) == pytest.approx(5.2 / (50000 * 0.013))
    assert same.in_contact(5.0, 0.3, None) == pytest.approx(same.speed(5.0))
