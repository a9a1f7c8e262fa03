"""The free-space blocks on their own (issue 18): the acceleration-limited shaping, the servo's
integrator that rests while the reference moves or inside the deadband, and the encoder floor."""

import math

import numpy as np
import pytest

from rtcontrol.control.precision import encoder_floor
from rtcontrol.control.servo import LegServo
from rtcontrol.control.shaping import RateLimiter
from rtcontrol.core.config import Section
from rtcontrol.core.errors import ConfigError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import Platform

DT = 1e-3


def profile(limiter: RateLimiter, target: list[float], periods: int) -> np.ndarray:
    return np.array([list(limiter.step(target)) for _ in range(periods)])


def test_shaping_ends_a_step_at_rest_without_passing_the_target() -> None:
    lim = RateLimiter(0.04, math.radians(10), DT, max_accel=0.4, max_angular_accel=math.radians(100))
    lim.reset([0.0] * 6)
    target = [0.0399, -0.003, 0.004, math.radians(1), math.radians(-1), math.radians(14.9)]
    x = profile(lim, target, 2500)
    v = np.diff(np.vstack([np.zeros(6), x]), axis=0) / DT
    a = np.diff(np.vstack([np.zeros(6), v]), axis=0) / DT
    assert np.allclose(x[-1], target, atol=0.0)  # arrived exactly
    for k in range(6):
        sign = math.copysign(1.0, target[k])
        assert np.all(sign * x[:, k] <= sign * target[k] + 1e-15), k  # never past the target
        assert np.max(np.abs(v[:, k])) <= (0.04 if k < 3 else math.radians(10)) * (1 + 1e-9)
        amax = 0.4 if k < 3 else math.radians(100)
        assert np.max(np.abs(a[:, k])) <= amax * (1 + 1e-6), k  # the landing step included
    # x, the long move, reaches full speed, brakes, and takes the trapezoid's time (0.0399/0.04 + 0.1 s)
    stop_x = int(np.nonzero(np.diff(x[:, 0]))[0][-1]) + 1
    assert 1.09 < (stop_x + 1) * DT < 1.11


def test_shaping_without_acceleration_limit_is_the_plain_rate_limit() -> None:
    lim = RateLimiter(0.04, math.radians(10), DT)
    lim.reset([0.0] * 6)
    x = profile(lim, [0.001, 0, 0, 0, 0, 0], 30)
    assert x[0, 0] == pytest.approx(4e-5) and x[24, 0] == pytest.approx(0.001)


def test_shaping_config_validated() -> None:
    ok = {"max_speed_mm_per_s": 40.0, "max_rate_deg_per_s": 10.0, "max_accel_mm_per_s2": 400.0,
          "max_angular_accel_deg_per_s2": 100.0}
    lim = RateLimiter.from_section(Section(ok, "c.yaml", "shaping"), DT)
    assert lim.dsteps[0] == pytest.approx(0.4 * DT * DT)
    with pytest.raises(ConfigError, match="shaping.max_accel_mm_per_s2"):
        RateLimiter.from_section(Section({**ok, "max_accel_mm_per_s2": -1.0}, "c.yaml", "shaping"), DT)


def test_servo_integrator_rests_while_the_reference_moves() -> None:
    servo = LegServo(ki=10.0, integrate_below=0.5e-3, legs=1)
    lengths, rates = [0.30], [0.0]
    servo.step([0.3002], lengths, rates, DT)  # the first period after a reset counts as standing still
    first = servo.integral[0]
    for k in range(1, 100):  # a 40 mm/s ramp with the leg lagging 0.2 mm
        servo.step([0.3002 + 4e-5 * k], [0.30 + 4e-5 * k], rates, DT)
    assert servo.integral == [first] and servo.holding == [True]
    servo.step([0.3002 + 4e-5 * 99], [0.30 + 4e-5 * 99], rates, DT)  # the reference stopped: it integrates
    assert servo.integral[0] > first and servo.holding == [False]
    plain = LegServo(ki=10.0, legs=1)  # the default integrates all the time
    plain.step([0.3002], lengths, rates, DT)
    plain.step([0.3003], lengths, rates, DT)
    assert plain.integral[0] > 0.0


def test_servo_integrator_rests_inside_the_deadband() -> None:
    servo = LegServo(ki=10.0, deadband=0.25e-6, legs=2)
    for _ in range(10):
        servo.step([0.3 + 0.24e-6, 0.3 + 0.26e-6], [0.3, 0.3], [0.0, 0.0], DT)
    assert servo.integral[0] == 0.0 and servo.integral[1] > 0.0


def test_servo_config_validated() -> None:
    base = {"kp_V_per_mm": 18.0, "kd_V_s_per_mm": 0.0256, "ku": 1.0, "ki_per_s": 10.0,
            "integrate_below_mm_per_s": 0.5, "integral_deadband_um": 0.25}
    servo = LegServo.from_section(Section(base, "c.yaml", "servo"), 24.0)
    assert servo.integrate_below == pytest.approx(0.5e-3) and servo.deadband == pytest.approx(0.25e-6)
    for key, bad in (("integrate_below_mm_per_s", 0.0), ("integral_deadband_um", -0.1)):
        with pytest.raises(ConfigError, match=f"servo.{key}"):
            LegServo.from_section(Section({**base, key: bad}, "c.yaml", "servo"), 24.0)


def test_encoder_floor_bounds_every_half_count_leg_error() -> None:
    platform = Platform.from_yaml(CONFIG_DIR / "platform.yaml")
    pose = np.array(platform.home) + np.array([0.005, -0.003, 0.004, 0.017, -0.017, 0.017])
    floor = encoder_floor(platform, pose)
    q = platform.actuator.metres_per_count
    assert q == pytest.approx(0.002 / 4096)
    legs = np.array(platform.inverse(pose))
    rng = np.random.default_rng(3)
    worst = np.zeros(6)
    for signs in rng.choice([-0.5, 0.5], size=(64, 6)):  # corners of the half-count box
        est = np.array(platform.forward(legs + signs * q, guess=pose))
        worst = np.maximum(worst, np.abs(est - pose))
    bound = np.array([*floor.position_m, *floor.orientation_rad])
    assert np.all(worst <= bound * 1.01)  # linearisation: within 1 %
    assert np.all(worst >= 0.5 * bound)  # and the floor is reached in order of magnitude
    assert 250 < floor.orientation_udeg < 350 and 0.9 < floor.position_um < 1.5
    assert encoder_floor(platform, pose, counts=1.0).orientation_udeg == pytest.approx(2 * floor.orientation_udeg)
