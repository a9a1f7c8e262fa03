"""Impedance filter (eq 22), leg servo (eq 21) and force law (eq 20) as small stateful blocks."""

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from rtcontrol.control.discretize import expm
from rtcontrol.control.force_law import ForceLaw
from rtcontrol.control.impedance import ImpedanceFilter, stability_margin
from rtcontrol.control.servo import LegServo

DT = 1e-3


def paper_filter() -> ImpedanceFilter:
    return ImpedanceFilter(mass=1.0, damping=900.0, stiffness=250000.0, dt=DT)


def test_expm_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    for scale in (0.01, 1.0, 50.0, 900.0):
        a = rng.normal(size=(3, 3)) * scale
        np.testing.assert_allclose(expm(a), scipy.linalg.expm(a), rtol=1e-10, atol=1e-12)


def test_filter_is_eq_22_discretised_by_zoh() -> None:
    f = paper_filter()
    assert f.damping_ratio == pytest.approx(0.9)
    assert f.natural_frequency == pytest.approx(500.0)
    num, den = [1.0], [1.0, 900.0, 250000.0]
    numd, dend, _ = scipy.signal.cont2discrete((num, den), DT, method="zoh")
    _, ref = scipy.signal.dlsim((np.ravel(numd), dend, DT), np.ones(60))
    ours = [f.step(1.0) for _ in range(60)]
    # step() returns the state at the end of the period the force was held over: dlsim's next sample
    np.testing.assert_allclose(ours[:-1], np.ravel(ref)[1:], rtol=1e-9, atol=1e-15)


def test_filter_step_response_settles_in_about_15_ms_like_fig_7() -> None:
    f = paper_filter()
    y = np.array([f.step(1.0) for _ in range(100)])
    final = 1.0 / 250000.0
    assert y[-1] == pytest.approx(final, rel=1e-9)
    outside = np.nonzero(np.abs(y - final) > 0.02 * final)[0]
    settle_s = (outside[-1] + 1) * DT
    assert 0.008 <= settle_s <= 0.016
    assert y.max() <= final * 1.01  # xi = 0.9: at most a 0.15 % overshoot


def test_filter_output_is_zero_in_free_space() -> None:
    f = paper_filter()
    assert all(f.step(0.0) == 0.0 for _ in range(50))
    f.step(5.0)
    f.reset()
    assert f.step(0.0) == 0.0


def test_eq_19_stability_margin() -> None:
    # k = K_e / K; xi = 0.9 against the paper's objects is comfortably stable
    assert stability_margin(0.9, 4700.0, 250000.0) > 0.8
    # a stiff object with a soft virtual spring needs more damping than 0.9
    k = 100.0
    needed = 0.5 * (math.sqrt(1 + 2 * k) - 1)
    assert stability_margin(needed + 1e-9, k * 1000.0, 1000.0) > 0
    assert stability_margin(needed - 1e-3, k * 1000.0, 1000.0) < 0


def test_servo_is_eq_21_with_paper_units() -> None:
    s = LegServo()
    ref, length, rate = [0.301] * 6, [0.300] * 6, [0.002] * 6  # e = 1 mm, ldot = 2 mm/s
    u = s.step(ref, length, rate, DT)
    v = 17.993 * 1.0 - 0.0256 * 2.0
    # the integrator contributes after the step (integral of the first period)
    assert u[0] == pytest.approx(1.0128 * v)
    u = s.step(ref, length, rate, DT)
    assert u[0] == pytest.approx(1.0128 * v + 0.0255 * v * DT)
    assert s.step(ref, length, rate, DT) is u  # same list: no allocation per call


def test_servo_saturates_and_does_not_wind_up() -> None:
    s = LegServo(u_max=24.0)
    far = ([0.35] * 6, [0.30] * 6, [0.0] * 6)  # 50 mm error: 900 V unsaturated
    for _ in range(5000):
        u = s.step(*far, DT)
    assert u[0] == 24.0 and s.saturated[0]
    assert s.integral[0] == 0.0  # saturated from the first period on: nothing integrated
    # the error reverses: the output leaves saturation at once instead of unwinding for seconds
    u = s.step([0.30] * 6, [0.301] * 6, [0.0] * 6, DT)
    assert -24.0 < u[0] < 0.0
    s.reset()
    assert s.integral == [0.0] * 6 and s.output == [0.0] * 6


def test_servo_integral_removes_steady_offset_under_load() -> None:
    """A first-order leg with a constant load needs a holding voltage: the integrator supplies it."""
    s = LegServo(ki=2.0)
    length = 0.3
    load_v = 0.5  # voltage needed just to hold against the load
    for _ in range(40000):
        u = s.step([0.3] * 6, [length] * 6, [0.0] * 6, DT)[0]
        length += (u - load_v) * 0.01 * DT  # 10 mm/s per net volt
    assert abs(length - 0.3) < 1e-7


def test_force_law_is_position_control_without_contact() -> None:
    law = ForceLaw(k_f=20.0, k_int=50.0, contact_threshold=0.5, integral_limit=0.005)
    for _ in range(100):
        x = law.step(0.011, u_fz=1.0, z_out=0.0, force=0.0, dt=DT)
    assert x == 0.011 and law.integral == 0.0 and not law.integrating


def test_force_law_integrates_only_above_threshold_and_resets_below() -> None:
    law = ForceLaw(k_f=20.0, k_int=50.0, contact_threshold=0.5, integral_limit=0.005)
    z_out = 5.0 / 250000.0
    x = law.step(0.011, u_fz=-0.5, z_out=z_out, force=0.4, dt=DT)  # below threshold
    assert law.integral == 0.0 and x == pytest.approx(0.011 - 20 * 0.5 * z_out)
    for n in range(1, 11):
        x = law.step(0.011, u_fz=-0.5, z_out=z_out, force=5.0, dt=DT)
        assert law.integral == pytest.approx(-20 * 0.5 * z_out * DT * n)
    p = -20 * 0.5 * z_out
    assert x == pytest.approx(0.011 + p + 50.0 * law.integral)
    assert law.integrating
    law.step(0.011, u_fz=-0.5, z_out=z_out, force=0.1, dt=DT)  # contact lost
    assert law.integral == 0.0 and not law.integrating


def test_force_law_integrator_is_clamped() -> None:
    law = ForceLaw(k_f=1000.0, k_int=100.0, contact_threshold=0.5, integral_limit=0.002)
    for _ in range(100000):
        law.step(0.0, u_fz=-1.0, z_out=1e-4, force=10.0, dt=DT)
    assert law.clamped
    assert law.k_int * law.integral == pytest.approx(-0.002)
    law.step(0.0, u_fz=1.0, z_out=1e-7, force=10.0, dt=DT)  # leaves the clamp at once
    assert not law.clamped and law.k_int * law.integral > -0.002


def test_force_law_release_is_a_ramp_and_hold_freezes() -> None:
    law = ForceLaw(k_f=20.0, k_int=100.0, contact_threshold=0.5, integral_limit=0.01, release_speed=0.04)
    for _ in range(200):
        law.step(0.0, u_fz=1.0, z_out=1e-4, force=5.0, dt=DT)
    offset = law.k_int * law.integral
    assert offset > 0.002
    frozen = law.integral
    law.step(0.0, u_fz=1.0, z_out=1e-4, force=5.0, dt=DT, hold=True)
    assert law.integral == frozen and not law.integrating
    # contact lost: the offset falls by release_speed * dt per period, never in one jump
    previous = offset
    for _ in range(1000):
        law.step(0.0, u_fz=0.0, z_out=0.0, force=0.0, dt=DT)
        now = law.k_int * law.integral
        assert previous - now <= 0.04 * DT + 1e-15
        previous = now
    assert law.integral == 0.0


def test_force_law_cap_bounds_the_output_and_the_integrator_does_not_wind_up_behind_it() -> None:
    law = ForceLaw(k_f=16.0, k_int=200.0, contact_threshold=0.3, integral_limit=0.008)
    step = 0.040 * DT  # 40 mm/s
    x = 0.0
    for _ in range(200):  # force far below its reference: the law wants to press hard
        x = law.step(0.0, u_fz=1.0, z_out=4e-5, force=5.0, dt=DT, x_max=x + step)
        assert law.modification == x  # x_ref = 0: the recorded modification is what was commanded
        # nothing stored beyond the cap (the P part alone may exceed it: then the integral holds)
        assert law.integral <= max(0.0, (x - 16.0 * 4e-5) / law.k_int) + 1e-15
    assert x == pytest.approx(200 * step)
    # the cap lifted: the output continues from where it was, no surge of stored integral
    uncapped = law.step(0.0, u_fz=1.0, z_out=4e-5, force=5.0, dt=DT)
    assert uncapped - x <= 16.0 * 4e-5 * 200.0 * DT + 1e-12
    # a cap that does not bind changes nothing, bit for bit
    a = ForceLaw(k_f=16.0, k_int=200.0, contact_threshold=0.3, integral_limit=0.008)
    b = ForceLaw(k_f=16.0, k_int=200.0, contact_threshold=0.3, integral_limit=0.008)
    for _ in range(50):
        assert a.step(0.01, 0.3, 2e-5, 5.0, DT) == b.step(0.01, 0.3, 2e-5, 5.0, DT, x_max=1.0)


def test_force_guard_predicts_over_the_reaction_time() -> None:
    from rtcontrol.control.force_guard import ForceGuard

    g = ForceGuard(DT, latency_periods=2, drive_stop_s=0.008, margin_N=1.0)
    assert g.reaction_s == pytest.approx(0.010)
    assert g.predict(20.0, 800.0) == pytest.approx(28.0)
    assert g.predict(20.0, -800.0) == 20.0  # a falling force is not extrapolated down
    g.max_force = 30.0
    assert not g.exceeded(20.0, 900.0) and g.exceeded(21.0, 900.0)
    # the law's allowance: full far from the limit, scaled by the headroom, none at the soft limit
    assert g.press_fraction(10.0, 200.0) == 1.0
    assert g.press_fraction(25.0, 400.0) == pytest.approx(4.0 / 8.0)
    assert g.press_fraction(29.0, 0.0) == 0.0
    assert ForceGuard(DT).press_fraction(1e6, 1e6) == 1.0  # no limit set: never in the way


def test_supervisor_trips_on_the_predicted_force() -> None:
    from rtcontrol.control.supervisor import FaultKind, Limits, State, Supervisor

    lim = Limits(0.1, 0.5, 0.2, (-1.0,) * 6, (1.0,) * 6, 30.0, 0.003, 20, 3, 2.0, 0.001)
    sup = Supervisor(lim)
    sup.state = State.RUNNING
    assert sup.check_predicted_force(1, 29.9)
    assert not sup.check_predicted_force(2, 30.2)
    assert sup.state is State.FAULT and sup.active.kind is FaultKind.CONTACT_FORCE
    assert sup.active.value == 30.2 and sup.active.limit == 30.0
