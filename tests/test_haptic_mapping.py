"""Pure teleoperation mapping: clutch, workspace clamp, rate limit, axis map, force feedback."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.haptic import HapticConfig
from drivers.haptic_mapping import HapticMapping, HapticMappingParams, matrix_to_rpy, quat_from_rpy, quat_to_matrix
from rtcontrol.core.config import Section
from rtcontrol.core.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
ID = (1.0, 0.0, 0.0, 0.0)
FAST = HapticMappingParams(rate_limit_mm_per_s=1e6, rate_limit_deg_per_s=1e6)


def run(m: HapticMapping, pos, quat=ID, buttons=1, dt=0.001, n=1) -> list[float]:  # noqa: ANN001
    for _ in range(n):
        out = m.update(pos, quat, buttons, dt)
    return list(out)


def test_rpy_quaternion_round_trip() -> None:
    for rpy in [(0.1, -0.2, 0.3), (0.0, 0.0, 0.0), (-1.0, 0.5, 2.5)]:
        got = matrix_to_rpy(quat_to_matrix(*quat_from_rpy(*rpy)))
        assert got == pytest.approx(rpy, abs=1e-12)


def test_nothing_moves_without_the_deadman() -> None:
    m = HapticMapping(FAST)
    assert run(m, (30.0, -10.0, 5.0), quat_from_rpy(0.2, 0, 0), buttons=0, n=10) == [0.0] * 6
    assert not m.engaged
    assert run(m, (30.0, -10.0, 5.0), buttons=0b10) == [0.0] * 6  # another button is not the dead-man


def test_clutching_scales_displacement_and_freezes_on_release() -> None:
    p = FAST
    m = HapticMapping(p)
    run(m, (100.0, 50.0, 0.0))  # clutch in at an arbitrary stylus pose
    ref = run(m, (110.0, 40.0, 20.0))
    assert ref[:3] == pytest.approx([p.position_scale * 10, -p.position_scale * 10, p.position_scale * 20])
    held = run(m, (-200.0, 0.0, 0.0), buttons=0, n=5)  # released: stylus moves freely
    assert held == ref
    again = run(m, (-200.0, 0.0, 0.0))  # clutch in elsewhere: no jump
    assert again == ref
    moved = run(m, (-190.0, 0.0, 0.0))
    assert moved[0] == pytest.approx(ref[0] + p.position_scale * 10)


def test_orientation_is_relative_to_the_clutch_and_scaled() -> None:
    p = FAST
    m = HapticMapping(p)
    q0 = quat_from_rpy(0.3, -0.2, 0.5)
    run(m, (0, 0, 0), q0)
    # a further 10 deg about the base z axis: q = qz(10 deg) * q0
    qz = quat_from_rpy(0, 0, math.radians(10))
    w1, x1, y1, z1 = qz
    w0, x0, y0, z0 = q0
    q = (
        w1 * w0 - x1 * x0 - y1 * y0 - z1 * z0,
        w1 * x0 + x1 * w0 + y1 * z0 - z1 * y0,
        w1 * y0 - x1 * z0 + y1 * w0 + z1 * x0,
        w1 * z0 + x1 * y0 - y1 * x0 + z1 * w0,
    )
    ref = run(m, (0, 0, 0), q)
    assert ref[3:] == pytest.approx([0.0, 0.0, p.orientation_scale * 10.0], abs=1e-9)


def test_axis_map_applies_to_position_orientation_and_force() -> None:
    p = HapticMappingParams(axis_map=(1, -3, 2), rate_limit_mm_per_s=1e6, rate_limit_deg_per_s=1e6)
    m = HapticMapping(p)
    run(m, (0, 0, 0))
    ref = run(m, (0.0, 10.0, 20.0), quat_from_rpy(0, math.radians(4), 0))  # stylus +y up, +z toward the user
    k = p.position_scale
    assert ref[:3] == pytest.approx([0.0, -20.0 * k, 10.0 * k])
    # a rotation about the stylus y axis is a rotation about the platform z axis
    assert ref[3:] == pytest.approx([0.0, 0.0, 4.0 * p.orientation_scale], abs=1e-9)
    f = m.force_feedback(0.0, 1.0, 2.0)  # platform y -> stylus -z, platform z -> stylus y
    assert f == pytest.approx([0.0, 2.0 * p.force_scale, -1.0 * p.force_scale])


def test_force_feedback_is_scaled_and_clamped_in_magnitude() -> None:
    p = HapticMappingParams()
    m = HapticMapping(p)
    assert m.force_feedback(1.0, -2.0, 3.0) == pytest.approx([p.force_scale * v for v in (1.0, -2.0, 3.0)])
    big = m.force_feedback(300.0, 0.0, 400.0)
    assert math.hypot(*big) == pytest.approx(p.force_max_N)
    assert big[0] / big[2] == pytest.approx(300.0 / 400.0)  # direction kept


def test_workspace_clamp_and_rate_limit() -> None:
    p = HapticMappingParams()
    m = HapticMapping(p)
    run(m, (0, 0, 0))
    dt = 0.001
    prev = list(m.reference)
    steps = 0
    while True:
        ref = run(m, (1e4, -1e4, 1e4), quat_from_rpy(1.0, -1.0, 1.0), dt=dt)
        assert abs(ref[0] - prev[0]) <= p.rate_limit_mm_per_s * dt + 1e-12
        assert abs(ref[3] - prev[3]) <= p.rate_limit_deg_per_s * dt + 1e-12
        prev = ref
        steps += 1
        if steps > 10000:
            break
    assert ref[0] == p.workspace_hi[0] and ref[1] == p.workspace_lo[1] and ref[2] == p.workspace_hi[2]
    assert ref[3] == p.workspace_hi[3] and ref[4] == p.workspace_lo[4] and ref[5] == p.workspace_hi[5]


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.tuples(*[st.floats(-500, 500)] * 3),
            st.tuples(*[st.floats(-math.pi, math.pi)] * 3),
            st.integers(0, 3),
        ),
        min_size=1,
        max_size=60,
    ),
    st.floats(1e-4, 0.05),
)
def test_reference_always_inside_workspace_and_rate(samples, dt: float) -> None:  # noqa: ANN001
    p = HapticMappingParams()
    m = HapticMapping(p)
    prev = list(m.reference)
    for pos, rpy, buttons in samples:
        ref = m.update(pos, quat_from_rpy(*rpy), buttons, dt)
        for i in range(6):
            assert p.workspace_lo[i] <= ref[i] <= p.workspace_hi[i]
            lim = (p.rate_limit_mm_per_s if i < 3 else p.rate_limit_deg_per_s) * dt
            assert abs(ref[i] - prev[i]) <= lim + 1e-9
            if not buttons & 1:
                assert ref[i] == prev[i]  # released: frozen
        prev = list(ref)


def test_config_from_devices_yaml_and_errors() -> None:
    cfg = HapticConfig.from_yaml(REPO / "config" / "devices.yaml")
    assert cfg.pose_timeout_ms > 0 and cfg.mapping.deadman_button == 0

    def section(**kw: object) -> Section:
        return Section(kw, "devices.yaml", "haptic")

    with pytest.raises(ConfigError, match=r"haptic\.axis_map"):
        HapticConfig.from_section(section(axis_map=["x", "x", "z"]))
    with pytest.raises(ConfigError, match=r"haptic\.axis_map"):
        HapticConfig.from_section(section(axis_map=["x", "w", "z"]))
    with pytest.raises(ConfigError, match=r"haptic\.workspace\.z_mm"):
        HapticConfig.from_section(section(workspace={"z_mm": [1.0, 5.0]}))
    with pytest.raises(ConfigError, match=r"haptic\.force_max_N"):
        HapticConfig.from_section(section(force_max_N=50.0))
    with pytest.raises(ConfigError, match="unknown key"):
        HapticConfig.from_section(section(scale=1.0))
    cfg = HapticConfig.from_section(section(axis_map=["x", "-z", "+y"], workspace={"yaw_deg": [-1, 2]}))
    assert cfg.mapping.axis_map == (1, -3, 2) and cfg.mapping.workspace_hi[5] == 2.0
