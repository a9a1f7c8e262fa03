"""Plant sensor models, contact parsing and the real-time stepper."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import pytest
import yaml

from hil_sim.contact import ContactObject, ContactSet, parse_environment
from hil_sim.plant import SimulationParams, StewartPlant, load_simulation
from hil_sim.plant_bench import bench
from hil_sim.realtime import RealtimeStepper
from hil_sim.sensors import Encoder, FtMountModel, FtSampler
from rtcontrol.core.config import Section
from rtcontrol.core.errors import ConfigError
from rtcontrol.model.platform_params import FtMount

CONFIG = Path(__file__).resolve().parents[1] / "config" / "platform.yaml"


@pytest.fixture(scope="module")
def platform():
    return load_simulation(CONFIG)[0]


# --- encoder ------------------------------------------------------------------------------------
def test_encoder_counts_follow_the_cia402_convention(platform):
    enc = Encoder(platform.actuator, platform.legs)
    mpc = platform.actuator.pitch / platform.actuator.counts_per_rev
    lmin = platform.legs.length_min
    assert enc.position_counts(lmin) == 0
    assert enc.position_counts(lmin + 1000.4 * mpc) == 1000
    assert enc.position_counts(lmin + 1000.6 * mpc) == 1001
    assert enc.position_counts(lmin - 2 * mpc) == -2
    stroke = enc.position_counts(platform.legs.length_max)
    assert stroke == round((platform.legs.length_max - lmin) / mpc)
    assert abs(enc.length(enc.position_counts(0.3217)) - 0.3217) <= mpc / 2
    assert enc.velocity_counts(0.01) == round(0.01 / mpc)
    assert enc.velocity_counts(-0.01) == -enc.velocity_counts(0.01)


# --- contact parsing ----------------------------------------------------------------------------
def env(text: str) -> Section:
    return Section(yaml.safe_load(text), "exp.yaml", "environment")


def test_environment_parses_object_and_objects():
    objs = parse_environment(env("""
object: {z_mm: 9.0, stiffness_N_per_m: 4700}
objects:
  - {z_mm: 2, stiffness_N_per_m: 2300, damping_N_s_per_m: 15, x_mm: 10, y_mm: -5}
"""))
    assert objs[0] == ContactObject(z=0.009, stiffness=4700.0)
    assert objs[1] == ContactObject(z=0.002, stiffness=2300.0, damping=15.0, x=0.01, y=-0.005)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("object: {z_mm: 9.0, stiffness_N_per_m: -1}", "environment.object.stiffness_N_per_m"),
        ("object: {z_mm: 9.0}", "environment.object.stiffness_N_per_m"),
        ("object: {z_mm: 9.0, stiffness_N_per_m: 1, stifness: 2}", "environment.object.stifness"),
        ("objects: [{z_mm: x, stiffness_N_per_m: 1}]", "environment.objects[0].z_mm"),
        ("objects: 3", "environment.objects"),
        ("thing: {}", "environment.thing"),
    ],
)
def test_environment_errors_name_the_key(text, key):
    with pytest.raises(ConfigError) as err:
        parse_environment(env(text))
    assert err.value.key == key and "exp.yaml" in str(err.value)


def test_contact_is_one_sided_and_never_pulls():
    cs = ContactSet((ContactObject(z=0.0, stiffness=1000.0, damping=100.0),), (0.0, 0.0, 0.05), 0.35)
    eye = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    assert cs.evaluate(0, 0, 0.299, eye, [0.0] * 6)[0] == 0.0  # below the surface: no force
    assert cs.evaluate(0, 0, 0.302, eye, [0.0] * 6)[0] == pytest.approx(-2.0)  # 2 mm in: K d
    assert cs.evaluate(0, 0, 0.302, eye, [0, 0, 0.01, 0, 0, 0])[0] == pytest.approx(-3.0)  # + C ddot
    assert cs.evaluate(0, 0, 0.302, eye, [0, 0, -0.05, 0, 0, 0])[0] == 0.0  # fast retreat: no pull


# --- F/T sensor ---------------------------------------------------------------------------------
def test_ft_mount_rotates_into_the_sensor_frame_and_adds_the_tool_weight():
    mount = FtMount(offset=(0, 0, 0.015), rpy=(0.0, 0.0, math.pi / 2), range_N=(1, 1, 1), range_Nm=(1, 1, 1),
                    tool_mass=0.1, tool_com=(0.0, 0.0, 0.03))  # fmt: skip
    model = FtMountModel(mount, 10.0)
    eye = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    w = model.wrench(eye, [((0.0, 0.0, 0.06), (2.0, 0.0, 0.0))])
    # sensor x is plate y (yaw 90 deg): a +x plate force appears along sensor -y
    assert w[0] == pytest.approx(0.0, abs=1e-12) and w[1] == pytest.approx(-2.0)
    assert w[2] == pytest.approx(-1.0)  # tool weight
    # moment about the sensor origin: arm 0.045 m along z, force +x plate -> +y plate moment 0.09
    assert w[3] == pytest.approx(0.09) and w[4] == pytest.approx(0.0, abs=1e-12)


def test_ft_sampler_holds_samples_between_its_rate_and_is_seeded():
    calls = []

    def source():
        calls.append(1)
        return [1.0, 2.0, 3.0, 0.1, 0.2, 0.3]

    a = FtSampler(rate_hz=1000.0, noise_std=(0.5,) * 6, bias=(0.0, 0.0, 10.0, 0, 0, 0), seed=3)
    b = FtSampler(rate_hz=1000.0, noise_std=(0.5,) * 6, bias=(0.0, 0.0, 10.0, 0, 0, 0), seed=3)
    first = list(a.update(0.0, source))
    assert list(a.update(0.0004, source)) == first and len(calls) == 1  # same internal sample
    assert a.update(0.0011, source) != first and a.sequence == 1
    b.update(0.0, source)
    assert list(b.update(0.0011, source)) == list(a.value)  # same seed, same noise
    zs = []
    for k in range(2, 3000):
        zs.append(a.update(k * 0.001, source)[2])
    assert statistics.mean(zs) == pytest.approx(13.0, abs=0.05)
    assert statistics.stdev(zs) == pytest.approx(0.5, rel=0.1)


def test_ft_sampler_saturates_at_the_range(platform):
    s = FtSampler.from_section(Section({"rate_hz": 7000}, "p.yaml", "simulation.ft_sensor"), platform.ft_sensor)
    w = s.update(0.0, lambda: [500.0, 0.0, -1000.0, 0.0, 0.0, 20.0])
    assert w[0] == platform.ft_sensor.range_N[0] and w[2] == -platform.ft_sensor.range_N[2]
    assert w[5] == platform.ft_sensor.range_Nm[2] and s.saturated


# --- configuration ------------------------------------------------------------------------------
def test_simulation_section_is_validated():
    with pytest.raises(ConfigError) as err:
        SimulationParams.from_section(Section({"physics_rate_hz": 800}, "p.yaml", "simulation"))
    assert err.value.key == "simulation.physics_rate_hz"
    with pytest.raises(ConfigError):
        SimulationParams.from_section(Section({"substeps": 5}, "p.yaml", "simulation"))


def test_plant_loads_from_the_shared_config():
    platform, sim, section = load_simulation(CONFIG)
    plant = StewartPlant(platform, sim)
    assert plant.sim.physics_rate_hz >= 5000
    assert plant.leg_lengths() == pytest.approx(list(plant.platform.inverse(plant.platform.home)))
    ft = plant.ft_sampler(section)
    assert ft.period == pytest.approx(1.0 / section.section("ft_sensor").number("rate_hz"))
    assert ft.range[2] == platform.ft_sensor.range_N[2]
    plant.step([1.0] * 6, 0.001)  # disabled amplifiers: the voltage is latched but not applied
    assert plant.voltages() == [0.0] * 6 and plant.time == pytest.approx(0.001)


# --- real time ----------------------------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns


class CountingPlant:
    def __init__(self) -> None:
        self.t = 0.0

    def advance(self, dt: float) -> None:
        self.t += dt


def test_realtime_stepper_follows_the_clock_and_drops_stalls():
    clock, plant = FakeClock(), CountingPlant()
    rt = RealtimeStepper(plant, 0.001, clock=clock, max_catch_up=5)
    assert rt.poll() == 0
    clock.ns += 3_500_000
    assert rt.poll() == 3 and plant.t == pytest.approx(0.003)
    assert rt.next_deadline_ns() == 1_000_000_000 + 4_000_000
    clock.ns += 40_000_000  # a 40 ms host stall: not replayed as 40 periods
    seen = []
    assert rt.poll(lambda: seen.append(1)) == 5 and len(seen) == 5
    assert rt.dropped_periods == 35
    clock.ns += 1_000_000
    assert rt.poll() == 1
    assert rt.sim_time == pytest.approx(0.009)


def test_bench_reports_plant_rtf():
    figures = bench(periods=200)
    assert figures["plant_rtf"] > 0 and figures["plant_period_us_p50"] > 0
