"""HIL plant dynamics: equilibrium, energy, virtual work, contact, end stops, armature, amplifier."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from hil_sim.contact import ContactObject
from hil_sim.plant import SimulationParams, StewartPlant, load_simulation
from rtcontrol.core.linalg import rotation_rpy, rpy_from_rotation
from rtcontrol.model.platform import Platform

CONFIG = Path(__file__).resolve().parents[1] / "config" / "platform.yaml"
PERIOD = 0.001


@pytest.fixture(scope="module")
def loaded() -> tuple[Platform, SimulationParams]:
    """The shipped platform with its holding brakes released: these tests are about the free mechanics."""
    platform, sim, _ = load_simulation(CONFIG)
    return platform, dataclasses.replace(sim, brake_stiffness=0.0, brake_damping=0.0)


def lossless(platform: Platform) -> Platform:
    """The same platform with the motor's viscous damping removed (energy bookkeeping)."""
    act = platform.actuator
    motor = dataclasses.replace(act.motor, B=0.0)
    return Platform(platform.geometry, platform.legs, platform.moving_mass, dataclasses.replace(act, motor=motor),
                    platform.ft_sensor)  # fmt: skip


def run(plant: StewartPlant, seconds: float) -> None:
    for _ in range(round(seconds / PERIOD)):
        plant.advance(PERIOD)


# --- static equilibrium -------------------------------------------------------------------------
@pytest.mark.parametrize("offset", [[0, 0, 0, 0, 0, 0], [0.005, -0.003, 0.012, 0.03, -0.02, 0.05]])
def test_holding_voltage_balances_gravity_without_drift(loaded, offset):
    platform, sim = loaded
    plant = StewartPlant(platform, sim)
    pose0 = list(platform.home + np.array(offset, dtype=float))
    plant.set_state(pose0)
    volts = plant.holding_voltages()
    plant.set_state(pose0, currents=[v / plant.R_a for v in volts])
    plant.set_all_enabled(True)
    plant.set_voltages(volts)
    run(plant, 10.0)
    drift = np.abs(np.array(plant.pose()) - np.array(pose0))
    assert drift.max() < 1e-9, drift
    # the same run 1 % under the holding voltage sinks measurably: the test can fail
    weak = StewartPlant(platform, sim)
    weak.set_state(pose0, currents=[0.99 * v / weak.R_a for v in volts])
    weak.set_all_enabled(True)
    weak.set_voltages([0.99 * v for v in volts])
    run(weak, 1.0)
    assert weak.pose()[2] < pose0[2] - 1e-6


# --- energy bookkeeping ---------------------------------------------------------------------------
@pytest.mark.parametrize("refresh_hz", [5000.0, 1000.0])
def test_energy_is_conserved_with_inputs_and_damping_off(loaded, refresh_hz):
    """5 s of free motion (amplifiers off, no viscous friction, undamped stops and spring).

    The plate tumbles, sinks and bounces off the end stops (stiff: 1e7 N/m) and presses a spring.
    Semi-implicit Euler conserves a shadow energy: inside a stiff stop the true energy wobbles by
    O(omega h) of the stored energy, and comes back when the leg leaves it. So the drift is judged
    between impacts, the wobble during them more loosely.
    """
    platform, sim = loaded
    sim = dataclasses.replace(sim, end_stop_damping=0.0, mass_matrix_refresh_hz=refresh_hz)
    spring = ContactObject(z=0.004, stiffness=5000.0)
    plant = StewartPlant(lossless(platform), sim, [spring])  # amplifiers disabled: armature open
    plant.set_state(platform.home, [0.01, -0.008, 0.03, 0.15, -0.1, 0.2])
    e0 = plant.energy()
    free, during, kinetic = [], [], []
    impacts, was_in = 0, False
    for _ in range(5000):
        plant.advance(PERIOD)
        lengths = plant.leg_lengths()
        in_stop = min(lengths) < plant.length_min or max(lengths) > plant.length_max
        impacts += in_stop and not was_in
        was_in = in_stop
        (during if in_stop else free).append(abs(plant.energy() - e0))
        xi = np.array(plant.twist())
        kinetic.append(0.5 * xi @ np.array(plant._m) @ xi)
    scale = max(kinetic)
    assert scale > 0.5 and impacts >= 5  # energy really moved between motion, gravity and the stops
    assert max(free) < 0.005 * scale, (max(free), scale)
    assert max(during) < 0.02 * scale, (max(during), scale)


def test_energy_balance_with_leg_force_input(loaded):
    """Work of the leg force inputs = change of mechanical energy (damping off, amplifiers off)."""
    platform, sim = loaded
    plant = StewartPlant(lossless(platform), dataclasses.replace(sim, mass_matrix_refresh_hz=sim.physics_rate_hz))
    plant.set_state(platform.home)
    hold = plant.static_leg_forces(plant._gravity_wrench())
    e0, work = plant.energy(), 0.0
    for k in range(500):
        forces = [f + 20.0 * math.sin(2 * math.pi * (1.5 + 0.3 * i) * k * PERIOD) for i, f in enumerate(hold)]
        plant.set_leg_forces(forces)
        before = plant.leg_lengths()
        plant.advance(PERIOD)
        work += sum(f * (b - a) for f, a, b in zip(forces, before, plant.leg_lengths(), strict=True))
    assert abs(work) > 1e-3
    assert plant.energy() - e0 == pytest.approx(work, rel=0.01, abs=1e-5)


# --- virtual work -------------------------------------------------------------------------------
def test_virtual_work_leg_power_equals_wrench_power(loaded):
    """sum f_i ldot_i (ldot from rtcontrol's IK, numerically) = (J^T f) . twist at random states."""
    platform, sim = loaded
    plant = StewartPlant(platform, sim)
    rng = np.random.default_rng(7)
    for _ in range(25):
        pose = platform.home + rng.uniform([-0.01] * 3 + [-0.08] * 3, [0.01] * 3 + [0.08] * 3)
        twist = rng.uniform(-0.1, 0.1, 6)
        forces = rng.uniform(-50, 50, 6)
        plant.set_state(pose, twist)
        eps = 1e-6
        r = np.array(rotation_rpy(*pose[3:])).reshape(3, 3)

        def advanced(t, pose=pose, twist=twist, r=r):
            w = twist[3:] * t
            th = np.linalg.norm(w)
            k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
            rot = np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * k @ k
            return [*(pose[:3] + twist[:3] * t), *rpy_from_rotation(tuple((rot @ r).ravel()))]

        ldot = (platform.inverse(advanced(eps)) - platform.inverse(advanced(-eps))) / (2 * eps)
        np.testing.assert_allclose(plant.leg_velocities(), ldot, rtol=1e-6, atol=1e-9)
        wrench = np.array(plant.leg_wrench(forces))
        assert float(forces @ ldot) == pytest.approx(float(wrench @ twist), rel=1e-6, abs=1e-9)


# --- contact ------------------------------------------------------------------------------------
def test_pressed_spring_settles_at_stiffness_times_compression(loaded):
    platform, sim = loaded
    sponge = ContactObject(z=0.001, stiffness=4700.0, damping=3000.0)
    plant = StewartPlant(platform, sim, [sponge])
    plant.set_state(platform.home)
    weight = plant._gravity_wrench()
    push = 5.0
    # leg forces for gravity plus 5 N upward at the plate origin (= tool point axis)
    forces = plant.static_leg_forces([weight[0], weight[1], weight[2] - push, *weight[3:]])
    plant.set_leg_forces(forces)
    run(plant, 12.0)
    tool_z = plant.tool_position()[2]
    surface = platform.home[2] + platform.geometry.tool_point[2] + sponge.z
    compression = tool_z - surface
    force = -plant.contact_force()
    # settled: the legs' (now slightly re-angled) push minus the weight is what the spring carries
    balance = np.array(plant.leg_wrench(forces)) + np.array(plant._gravity_wrench())
    assert force == pytest.approx(balance[2], rel=1e-4)
    assert force == pytest.approx(push, rel=0.02)
    assert force == pytest.approx(4700.0 * compression, rel=1e-9)
    assert compression == pytest.approx(push / 4700.0, rel=0.02)
    assert max(abs(v) for v in plant.twist()) < 1e-5
    # the F/T sensor (aligned with the plate) sees the contact plus the tool's weight
    ft = plant.sensor_wrench()
    tool_w = platform.ft_sensor.tool_mass * platform.moving_mass.gravity
    assert ft[2] == pytest.approx(-push - tool_w, rel=0.01)
    assert max(abs(ft[0]), abs(ft[1]), abs(ft[3]), abs(ft[4]), abs(ft[5])) < 1e-3


def test_off_centre_contact_puts_a_moment_on_the_sensor(loaded):
    platform, sim = loaded
    obj = ContactObject(z=-0.001, stiffness=2300.0, x=0.02)  # already 1 mm pressed at home
    plant = StewartPlant(platform, sim, [obj])
    plant.set_state(platform.home)
    fz = plant.contact_force()
    assert fz == pytest.approx(-2.3, rel=1e-6)
    ft = plant.sensor_wrench()
    assert ft[4] == pytest.approx(-0.02 * fz, rel=1e-6)  # My = z_arm... = -x * Fz for a force along z
    assert ft[3] == pytest.approx(0.0, abs=1e-9)


def test_external_wrench_moves_the_plate_and_reaches_the_sensor(loaded):
    platform, sim = loaded
    plant = StewartPlant(platform, sim)
    plant.set_state(platform.home)
    forces = plant.static_leg_forces(plant._gravity_wrench())
    plant.set_leg_forces(forces)
    plant.set_external_wrench([0.0, 0.0, 30.0, 0.0, 0.0, 0.0])
    ft = plant.sensor_wrench()
    tool_w = platform.ft_sensor.tool_mass * platform.moving_mass.gravity
    assert ft[2] == pytest.approx(30.0 - tool_w)
    run(plant, 0.2)
    assert plant.pose()[2] > platform.home[2] + 1e-5


# --- end stops ----------------------------------------------------------------------------------
def test_unpowered_plate_settles_on_the_retracted_end_stops(loaded):
    platform, sim = loaded
    plant = StewartPlant(platform, sim)
    plant.set_state(platform.home)
    run(plant, 6.0)
    lengths = np.array(plant.leg_lengths())
    load = np.array(plant.static_leg_forces(plant._gravity_wrench()))  # each leg's share of the weight
    expected = plant.length_min - load / sim.end_stop_stiffness
    np.testing.assert_allclose(lengths, expected, atol=1e-8)
    assert (lengths > plant.length_min - 1e-5).all()
    assert max(abs(v) for v in plant.twist()) < 1e-6


def test_full_voltage_holds_at_the_extended_end_stops(loaded):
    platform, sim = loaded
    plant = StewartPlant(platform, sim)
    plant.set_state(platform.home)
    plant.set_all_enabled(True)
    plant.set_voltages([100.0] * 6)  # saturates at the supply
    assert plant.voltages() == [platform.actuator.supply_V] * 6
    run(plant, 3.0)
    lengths = np.array(plant.leg_lengths())
    i_lim = platform.actuator.current_limit_A
    assert plant.currents() == pytest.approx([i_lim] * 6)
    # at rest the stops take the motors' push less each leg's share of the weight
    share = np.array(plant.static_leg_forces(plant._gravity_wrench()))
    np.testing.assert_allclose(plant.leg_forces(), share, atol=1e-3)
    net = plant.force_per_amp * i_lim - share
    np.testing.assert_allclose(lengths, plant.length_max + net / sim.end_stop_stiffness, atol=1e-8)
    assert (lengths < plant.length_max + 2e-4).all()
    assert max(abs(v) for v in plant.twist()) < 1e-6


# --- armature and amplifier -----------------------------------------------------------------------
@pytest.mark.parametrize("rate", [5000.0, 20000.0])
def test_armature_current_follows_the_exact_first_order_response(loaded, rate):
    platform, sim = loaded
    # legs made immovable (huge rotor inertia): no back EMF, the armature is a pure R-L circuit
    act = platform.actuator
    act = dataclasses.replace(act, motor=dataclasses.replace(act.motor, J=1e9))
    platform = Platform(platform.geometry, platform.legs, platform.moving_mass, act, platform.ft_sensor)
    plant = StewartPlant(platform, dataclasses.replace(sim, physics_rate_hz=rate))
    plant.set_state(platform.home)
    plant.set_all_enabled(True)
    plant.set_voltages([1.0] * 6)
    tau = plant.L_a / plant.R_a
    for k in range(1, 8):
        plant.advance(tau / 2)
        expected = 1.0 / plant.R_a * (1.0 - math.exp(-k / 2))
        # exact at any step length (the pole is integrated exactly, not approximated)
        assert plant.currents()[0] == pytest.approx(expected, rel=1e-9)


def test_disabling_an_amplifier_opens_the_armature(loaded):
    platform, sim = loaded
    plant = StewartPlant(platform, sim)
    plant.set_state(platform.home)
    plant.set_all_enabled(True)
    plant.set_voltages([2.0] * 6)
    run(plant, 0.01)
    assert min(plant.currents()) > 0.5
    plant.set_amplifier_enabled(2, False)
    run(plant, 0.001)
    assert plant.currents()[2] == 0.0 and plant.voltages()[2] == 0.0
    assert plant.currents()[1] > 0.5


def test_back_emf_limits_the_no_load_speed(loaded):
    """A leg driven at the supply voltage against the current limit reaches V / Kb' at most."""
    platform, sim = loaded
    plant = StewartPlant(platform, sim)
    plant.set_state(platform.home)
    plant.set_all_enabled(True)
    plant.set_voltages([6.0] * 6)
    run(plant, 0.15)
    speed = max(plant.leg_velocities())
    assert 0.0 < speed < 6.0 / plant.emf_per_speed


def test_advance_matches_finer_physics(loaded):
    """The default step (5 kHz, M/J held for 1 ms) tracks a 4x finer, every-step-refreshed run."""
    platform, sim = loaded
    fine = dataclasses.replace(sim, physics_rate_hz=20000.0, mass_matrix_refresh_hz=20000.0)
    plants = [StewartPlant(platform, sim), StewartPlant(platform, fine)]
    for plant in plants:
        plant.set_state(platform.home, [0.0, 0.0, 0.0, 0.1, 0.0, 0.0])
        plant.set_all_enabled(True)
    for k in range(400):
        volts = [2.0 * math.sin(2 * math.pi * 3.0 * k * PERIOD + i) for i in range(6)]
        for plant in plants:
            plant.set_voltages(volts)
            plant.advance(PERIOD)
    a, b = (np.array(p.pose()) for p in plants)
    motion = np.abs(b - platform.home).max()
    assert motion > 1e-3
    assert np.abs(a - b).max() < 0.01 * motion


def test_generated_block_matches_the_reference_sub_steps(loaded):
    """advance() runs generated straight-line code; it must compute what the readable loop does."""
    from hil_sim.plant import _block

    platform, sim = loaded
    objects = [ContactObject(z=-0.0005, stiffness=4700.0, damping=50.0, x=0.01)]
    plants = [StewartPlant(platform, sim, objects) for _ in range(2)]
    for plant in plants:
        plant.set_state(platform.home, [0.01, 0.0, 0.02, 0.1, 0.05, 0.0])
        plant.set_all_enabled(True)
        plant.set_amplifier_enabled(4, False)
        plant.set_voltages([v + 0.3 * (i - 2) for i, v in enumerate(plant.holding_voltages())])
        plant.set_leg_forces([0.0, 0.0, 0.0, 0.0, 3.0, 0.0])
        plant.set_external_wrench([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    a, b = plants
    for _ in range(50):
        a._substeps_reference(2e-4, 0.48, 5)
        a._refresh()
        _block(b, 2e-4, 0.48, 5)
        b._refresh()
    np.testing.assert_allclose(a.pose(), b.pose(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.currents(), b.currents(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(a.leg_forces(), b.leg_forces(), rtol=1e-12, atol=1e-12)
    assert np.abs(np.array(a.pose()) - platform.home).max() > 1e-4  # they did move


def test_holding_brakes_keep_a_disarmed_platform_where_it_was() -> None:
    """With the shipped brakes a disabled leg holds: 10 s unpowered, the plate moves < 1 um."""
    platform, sim, _ = load_simulation(CONFIG)
    assert sim.brake_stiffness > 0
    plant = StewartPlant(platform, sim)
    start = plant.pose()
    for _ in range(10000):
        plant.advance(PERIOD)
    assert max(abs(a - b) for a, b in zip(plant.pose()[:3], start[:3], strict=True)) < 1e-6
    # a leg enabled and driven, then disabled, is held where it was let go
    plant.set_all_enabled(True)
    plant.set_voltages([3.0] * 6)
    for _ in range(50):
        plant.advance(PERIOD)
    plant.set_all_enabled(False)
    held = plant.leg_lengths()
    for _ in range(2000):
        plant.advance(PERIOD)
    assert max(abs(a - b) for a, b in zip(plant.leg_lengths(), held, strict=True)) < 2e-5


_STATE = ("_p", "_R", "_xi", "_i", "_lengths", "_ldot", "_forces", "_rows", "_ldl", "_wconst", "_m", "_arms",
          "_refreshes")


@pytest.mark.parametrize("brakes", [False, True])
def test_compiled_plant_is_bit_identical_to_python(monkeypatch: pytest.MonkeyPatch, brakes: bool) -> None:
    """hil_sim.plant_kernel (numba) against the pure-Python plant: every state variable equal, bit for bit,
    through contact with two objects (one off-centre), an external wrench, a disabled leg on its brake,
    an end stop and set_state (the Python refresh handing its terms to the compiled state)."""
    pytest.importorskip("numba")
    platform, sim, _ = load_simulation(CONFIG)
    if not brakes:
        sim = dataclasses.replace(sim, brake_stiffness=0.0, brake_damping=0.0)
    objects = [ContactObject(z=-0.0005, stiffness=4700.0, damping=50.0), ContactObject(0.001, 2000.0, 10.0, x=0.01)]
    fast = StewartPlant(platform, sim, objects)
    monkeypatch.setenv("HIL_SIM_PLANT", "python")
    slow = StewartPlant(platform, sim, objects)
    assert fast.compiled and not slow.compiled
    hold = fast.holding_voltages()
    for p in (fast, slow):
        p.set_all_enabled(True)
    for k in range(700):
        volts = [hold[i] + 0.8 * math.sin(0.02 * k + i) for i in range(6)]
        for p in (fast, slow):
            if k == 250:
                p.set_amplifier_enabled(2, False)
                p.set_external_wrench([1.0, -2.0, 3.0, 0.1, -0.2, 0.05])
            if k == 400:
                p.set_state(platform.home, [0.0, 0.0, 0.02, 0.0, 0.01, 0.0])
            if k == 500:
                p.set_leg_forces([0.0, 0.0, 0.0, -4000.0, 0.0, 0.0])  # drives leg 4 into its end stop
            p.set_voltages(volts)
            p.advance(PERIOD)
        if k % 50 == 0 or k > 690:
            for name in _STATE:
                assert getattr(fast, name) == getattr(slow, name), (k, name)
    assert fast.pose() == slow.pose() and fast.sensor_wrench() == slow.sensor_wrench()
    assert fast.energy() == slow.energy()
