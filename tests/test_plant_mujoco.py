"""Cross-check of the plant against MuJoCo: same geometry and masses, same open-loop leg forces.

The MuJoCo model is built independently from the same config: a free plate body (mass, COM,
inertia about the COM), and per leg a cylinder on a universal joint (two hinges) at B_i carrying a
rod on a slide joint along the leg, whose tip is tied to the plate's top joint T_i by a `connect`
equality (a ball joint). The rotor's reflected inertia and the leg's moving mass are the slide
joint's `armature` (both move with the leg extension only, as in the plant), the motor's viscous
friction is the slide's `damping`, and the legs' weight (which the plant lumps at the top joints)
is applied to the plate as an external force at T_i. The leg forces drive the slides through
`motor` actuators; the armatures are off (force input), no end stop or contact is touched.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from hil_sim.plant import StewartPlant, load_simulation
from rtcontrol.core.linalg import rpy_from_rotation

mujoco = pytest.importorskip("mujoco")

CONFIG = Path(__file__).resolve().parents[1] / "config" / "platform.yaml"
PERIOD = 0.001
MJ_STEP = 5e-5


def build_mjcf(plant: StewartPlant) -> str:
    platform = plant.platform
    mm = platform.moving_mass
    home = platform.home
    top = platform.top_joints
    base = platform.base_joints
    tiny_mass, tiny_inertia = 1e-6, 1e-9
    legs, equalities, actuators = [], [], []
    for i in range(6):
        b = base[i]
        t_world = top[i] + home[:3]
        u = t_world - b
        l0 = float(np.linalg.norm(u))
        u /= l0
        a1 = np.cross(u, [0.0, 0.0, 1.0])
        a1 /= np.linalg.norm(a1)
        a2 = np.cross(u, a1)
        legs.append(f"""
    <body name="cyl{i}" pos="{b[0]} {b[1]} {b[2]}">
      <joint name="u{i}a" type="hinge" axis="{a1[0]} {a1[1]} {a1[2]}" armature="1e-7"/>
      <joint name="u{i}b" type="hinge" axis="{a2[0]} {a2[1]} {a2[2]}" armature="1e-7"/>
      <inertial pos="0 0 0" mass="{tiny_mass}" diaginertia="{tiny_inertia} {tiny_inertia} {tiny_inertia}"/>
      <body name="rod{i}">
        <joint name="s{i}" type="slide" axis="{u[0]} {u[1]} {u[2]}" armature="{plant.leg_mass}"
               damping="{plant.leg_damping}"/>
        <inertial pos="0 0 0" mass="{tiny_mass}" diaginertia="{tiny_inertia} {tiny_inertia} {tiny_inertia}"/>
        <site name="tip{i}" pos="{l0 * u[0]} {l0 * u[1]} {l0 * u[2]}"/>
      </body>
    </body>""")
        equalities.append(
            f'<connect body1="rod{i}" body2="plate" anchor="{l0 * u[0]} {l0 * u[1]} {l0 * u[2]}" '
            f'solref="0.0005 1" solimp="0.9999 0.9999 0.001"/>'
        )
        actuators.append(f'<motor joint="s{i}" gear="1"/>')
    cx, cy, cz = mm.com
    ix, iy, iz = mm.inertia
    tsites = "\n".join(f'      <site name="top{i}" pos="{top[i][0]} {top[i][1]} {top[i][2]}"/>' for i in range(6))
    return f"""
<mujoco model="stewart-crosscheck">
  <option timestep="{MJ_STEP}" gravity="0 0 {-mm.gravity}" integrator="RK4">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="plate" pos="{home[0]} {home[1]} {home[2]}">
      <freejoint/>
      <inertial pos="{cx} {cy} {cz}" mass="{mm.mass}" diaginertia="{ix} {iy} {iz}"/>
{tsites}
    </body>
    {"".join(legs)}
  </worldbody>
  <equality>
    {" ".join(equalities)}
  </equality>
  <actuator>
    {" ".join(actuators)}
  </actuator>
</mujoco>"""


def leg_forces(hold: list[float], t: float) -> list[float]:
    """Open-loop test input: the holding forces plus leg-wise sinusoids (rich in all six DOF)."""
    return [h + 120.0 * math.sin(2 * math.pi * (2.0 + 0.7 * i) * t + 1.1 * i) for i, h in enumerate(hold)]


def test_plant_matches_mujoco_over_half_a_second():
    platform, sim, _ = load_simulation(CONFIG)
    sim = dataclasses.replace(sim, brake_stiffness=0.0, brake_damping=0.0)  # brakes released: free legs
    plant = StewartPlant(platform, sim)  # amplifiers disabled: leg forces are the only input
    plant.set_state(platform.home)
    hold = plant.static_leg_forces(plant._gravity_wrench())

    model = mujoco.MjModel.from_xml_string(build_mjcf(plant))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    plate = model.body("plate").id
    top_sites = [model.site(f"top{i}").id for i in range(6)]
    leg_weight = np.array([0.0, 0.0, -plant.leg_weight])
    sub = round(PERIOD / MJ_STEP)

    ours, theirs = [], []
    for k in range(500):
        forces = leg_forces(hold, k * PERIOD)
        plant.set_leg_forces(forces)
        plant.advance(PERIOD)
        data.ctrl[:] = forces
        for _ in range(sub):
            com = data.xipos[plate]
            torque = sum(np.cross(data.site_xpos[s] - com, leg_weight) for s in top_sites)
            data.xfrc_applied[plate, :3] = 6 * leg_weight
            data.xfrc_applied[plate, 3:] = torque
            mujoco.mj_step(model, data)
        ours.append(plant.pose())
        rpy = rpy_from_rotation(tuple(data.xmat[plate]))
        theirs.append([*data.xpos[plate], *rpy])
    ours_a, theirs_a = np.array(ours), np.array(theirs)
    for part in (slice(0, 3), slice(3, 6)):  # positions (m) and angles (rad) separately
        motion = np.abs(theirs_a[:, part] - platform.home[part]).max()
        error = np.abs(ours_a[:, part] - theirs_a[:, part]).max()
        assert motion > (1e-3 if part.start == 0 else 5e-3), motion  # the input really moves the plate
        print(f"{'position' if part.start == 0 else 'orientation'}: motion {motion:.3e}, max error {error:.3e}")
        assert error < 0.01 * motion, (part, error, motion)
    # and the closed chains stayed closed in MuJoCo (its constraints are soft)
    assert model.neq == 6
    assert np.abs(data.efc_pos[:18]).max() < 1e-5
