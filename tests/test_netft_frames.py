"""Sensor-to-plate transform, tool gravity compensation (absolute and tare-relative), base-z force.

The reference is independent: scipy's Rotation ('xyz' extrinsic = Rz Ry Rx) and numpy cross products.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from drivers.netft.frames import WrenchFrames
from rtcontrol.model.platform_params import FtMount

G = 9.81
angle = st.floats(-1.2, 1.2)
small = st.floats(-0.1, 0.1)
load = st.floats(-50.0, 50.0)


def rot(rpy) -> np.ndarray:
    return Rotation.from_euler("xyz", rpy).as_matrix()


def mount(offset=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), mass=0.0, com=(0.0, 0.0, 0.0)) -> FtMount:
    return FtMount(tuple(offset), tuple(rpy), (1.0,) * 3, (1.0,) * 3, mass, tuple(com))


def tool_reading(m: FtMount, pose_rpy) -> np.ndarray:
    """What the sensor reads from the hanging tool alone at this platform orientation."""
    r_sb = rot(pose_rpy) @ rot(m.rpy)
    f = r_sb.T @ np.array([0.0, 0.0, -m.tool_mass * G])
    return np.concatenate([f, np.cross(m.tool_com, f)])


def expected_plate(m: FtMount, contact: np.ndarray) -> np.ndarray:
    r = rot(m.rpy)
    f = r @ contact[:3]
    t = r @ contact[3:] + np.cross(m.offset, f)
    return np.concatenate([f, t])


@settings(max_examples=200)
@given(st.tuples(small, small, small), st.tuples(angle, angle, angle), st.lists(load, min_size=6, max_size=6))
def test_transform_matches_reference(offset, rpy, w):
    m = mount(offset, rpy)
    fr = WrenchFrames(m, G)
    out = [0.0] * 6
    fr.apply(w, out)
    np.testing.assert_allclose(out, expected_plate(m, np.array(w)), atol=1e-9)


def test_transform_known_case_offset_shifts_torque():
    # Sensor 0.1 m above the plate origin, yawed 90 deg: sensor x is plate y.
    fr = WrenchFrames(mount((0.0, 0.0, 0.1), (0.0, 0.0, math.pi / 2)), G)
    out = [0.0] * 6
    fr.apply([10.0, 0.0, 0.0, 0.0, 0.0, 0.0], out)
    np.testing.assert_allclose(out, [0.0, 10.0, 0.0, -1.0, 0.0, 0.0], atol=1e-12)


@settings(max_examples=200)
@given(
    st.tuples(small, small, small),
    st.tuples(angle, angle, angle),
    st.tuples(small, small, small),
    st.tuples(angle, angle, angle),
    st.lists(load, min_size=6, max_size=6),
)
def test_gravity_compensation_absolute(offset, mrpy, com, pose, contact):
    m = mount(offset, mrpy, 0.5, com)
    fr = WrenchFrames(m, G)
    fr.set_orientation(*pose)
    reading = np.array(contact) + tool_reading(m, pose)
    out = [0.0] * 6
    fr.apply(reading, out)
    np.testing.assert_allclose(out, expected_plate(m, np.array(contact)), atol=1e-9)


@settings(max_examples=200)
@given(
    st.tuples(angle, angle, angle),
    st.tuples(small, small, small),
    st.tuples(angle, angle, angle),
    st.tuples(angle, angle, angle),
    st.lists(load, min_size=6, max_size=6),
)
def test_gravity_compensation_relative_to_tare_orientation(mrpy, com, tare_pose, pose, contact):
    m = mount((0.0, 0.0, 0.015), mrpy, 0.12, com)
    fr = WrenchFrames(m, G)
    offset = np.array([3.0, -2.0, 5.0, 0.1, -0.2, 0.05])  # the sensor's own zero offset
    # Tare at tare_pose: the zero now holds offset + tool weight there.
    fr.set_orientation(*tare_pose)
    zero = offset + tool_reading(m, tare_pose)
    fr.set_tare_reference()
    fr.set_orientation(*pose)
    biased = offset + tool_reading(m, pose) + np.array(contact) - zero
    out = [0.0] * 6
    fr.apply(biased, out)
    np.testing.assert_allclose(out, expected_plate(m, np.array(contact)), atol=1e-9)


def test_tool_gravity_at_level_pose_is_its_weight_down():
    fr = WrenchFrames(mount(mass=0.12, com=(0.01, 0.0, 0.03)), G)
    g = fr.tool_gravity()
    assert g[:3] == pytest.approx((0.0, 0.0, -0.12 * G))
    assert g[3:] == pytest.approx((0.0, 0.01 * 0.12 * G, 0.0))


@given(st.tuples(angle, angle, angle), st.lists(load, min_size=3, max_size=3))
def test_force_along_base_z(pose, f):
    fr = WrenchFrames(None, G)
    fr.set_orientation(*pose)
    assert fr.force_along_base_z(f) == pytest.approx((rot(pose) @ np.array(f))[2], abs=1e-9)
