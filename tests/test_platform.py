"""Kinematics of the Stewart platform: joint layout (eq 1-6), IK (eq 7), Jacobian (eq 8-9), FK."""

import math
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.core.errors import ConfigError, KinematicsError
from rtcontrol.model.platform import Platform, joint_angles

CONFIG = Path(__file__).resolve().parents[1] / "config" / "platform.yaml"


@pytest.fixture(scope="module")
def platform() -> Platform:
    return Platform.from_yaml(CONFIG)


def random_poses(platform: Platform, n: int, seed: int = 1) -> np.ndarray:
    """Poses inside the workspace: +-30 mm, +-25 mm in z, +-8 deg, with legs inside their stroke."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        d = rng.uniform(-1, 1, 6) * np.array([0.03, 0.03, 0.025, *np.radians([8, 8, 8])])
        pose = platform.home + d
        lengths = platform.inverse(pose)
        if np.all(lengths > platform.legs.length_min) and np.all(lengths < platform.legs.length_max):
            out.append(pose)
    return np.array(out)


def test_joint_layout_matches_eq_1_to_6(platform: Platform) -> None:
    g = platform.geometry
    lam = joint_angles(g.theta_t)
    # eq 2-3: odd joints at i*pi/3 - theta/2, even ones theta further on
    for i in (1, 3, 5):
        assert lam[i - 1] == pytest.approx(i * math.pi / 3 - g.theta_t / 2)
        assert lam[i] == pytest.approx(lam[i - 1] + g.theta_t)
    top, base = platform.top_joints, platform.base_joints
    np.testing.assert_allclose(np.linalg.norm(top, axis=1), g.r_t)
    np.testing.assert_allclose(np.linalg.norm(base, axis=1), g.r_b)
    np.testing.assert_allclose(top[:, 2], 0.0)
    nu = joint_angles(g.theta_b)
    np.testing.assert_allclose(base[:, 0], g.r_b * np.cos(nu))
    np.testing.assert_allclose(base[:, 1], g.r_b * np.sin(nu))
    # the pair spacing is theta on each plate
    assert math.atan2(top[1, 1], top[1, 0]) - math.atan2(top[0, 1], top[0, 0]) == pytest.approx(g.theta_t)


def test_home_is_symmetric_and_mid_stroke(platform: Platform) -> None:
    lengths = platform.inverse(platform.home)
    np.testing.assert_allclose(lengths, lengths[0])
    mid = 0.5 * (platform.legs.length_min + platform.legs.length_max)
    assert abs(lengths[0] - mid) < 0.01


def test_inverse_matches_eq_7_with_numpy(platform: Platform) -> None:
    pose = platform.home + np.array([0.01, -0.02, 0.005, 0.1, -0.05, 0.2])
    r, p, y = pose[3:]
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    rot = rz @ ry @ rx
    legs = (rot @ platform.top_joints.T).T + pose[:3] - platform.base_joints
    np.testing.assert_allclose(platform.inverse(pose), np.linalg.norm(legs, axis=1), rtol=0, atol=1e-15)


def test_ik_fk_round_trip_1000_poses(platform: Platform) -> None:
    poses = random_poses(platform, 1000)
    worst_pos = worst_rot = 0.0
    for pose in poses:
        got = platform.forward(platform.inverse(pose))  # cold start from home
        worst_pos = max(worst_pos, float(np.max(np.abs(got[:3] - pose[:3]))))
        worst_rot = max(worst_rot, float(np.max(np.abs(got[3:] - pose[3:]))))
    assert worst_pos < 1e-9
    assert worst_rot < 1e-9


def test_fk_warm_start_converges_in_few_iterations(platform: Platform) -> None:
    pose = platform.home + np.array([0.01, 0.0, 0.01, 0.02, 0.0, 0.0])
    lengths = platform.inverse(pose)
    platform.forward(lengths, guess=pose + 1e-5)
    assert platform.last_iterations <= 3


def test_jacobian_against_finite_differences(platform: Platform) -> None:
    """Eq 8 maps the twist [v, omega] (base-frame angular velocity) to leg rates."""
    h = 1e-7
    for pose in random_poses(platform, 20, seed=7):
        jac = platform.jacobian(pose)
        fd = np.zeros((6, 6))
        r0 = _rot(pose[3:])
        for k in range(6):
            dp = np.zeros(3)
            w = np.zeros(3)
            if k < 3:
                dp[k] = h
            else:
                w[k - 3] = h
            rot = _rot_vec(w) @ r0  # small rotation about a base axis
            plus = _ik(platform, pose[:3] + dp, rot)
            rot_m = _rot_vec(-w) @ r0
            minus = _ik(platform, pose[:3] - dp, rot_m)
            fd[:, k] = (plus - minus) / (2 * h)
        np.testing.assert_allclose(jac, fd, atol=1e-7)
        # the pose-coordinate Jacobian is the derivative of inverse() itself
        jr = platform.jacobian_rpy(pose)
        fd2 = np.zeros((6, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            fd2[:, k] = (platform.inverse(pose + e) - platform.inverse(pose - e)) / (2 * h)
        np.testing.assert_allclose(jr, fd2, atol=1e-7)


def test_jacobian_transpose_maps_leg_forces_to_wrench(platform: Platform) -> None:
    """Eq 9 / virtual work: f . ldot == (J^T f) . twist."""
    rng = np.random.default_rng(3)
    pose = random_poses(platform, 1, seed=11)[0]
    jac = platform.jacobian(pose)
    for _ in range(10):
        f = rng.normal(size=6)
        twist = rng.normal(size=6)
        assert f @ (jac @ twist) == pytest.approx((jac.T @ f) @ twist)


def test_fk_reports_non_convergence(platform: Platform) -> None:
    with pytest.raises(KinematicsError):
        platform.forward([0.05] * 6)  # far too short to be assembled: no real solution
    strict = Platform(platform.geometry, fk_max_iterations=1)
    pose = platform.home + np.array([0.03, 0.02, 0.02, 0.1, 0.1, 0.1])
    with pytest.raises(KinematicsError) as err:
        strict.forward(strict.inverse(pose))
    assert err.value.iterations == 1


def test_config_errors_name_file_key_and_value(tmp_path: Path) -> None:
    bad = tmp_path / "p.yaml"
    bad.write_text(CONFIG.read_text().replace("r_t_m: 0.120", "r_t_m: -0.1"))
    with pytest.raises(ConfigError) as err:
        Platform.from_yaml(bad)
    msg = str(err.value)
    assert "p.yaml" in msg and "geometry.r_t_m" in msg and "-0.1" in msg
    bad.write_text(CONFIG.read_text().replace("r_b_m:", "r_bb_m:"))
    with pytest.raises(ConfigError, match="geometry.r_bb_m"):
        Platform.from_yaml(bad)
    bad.write_text(CONFIG.read_text().replace("home_height_m: 0.310", "home_height_m: tall"))
    with pytest.raises(ConfigError, match="home_height_m.*finite number.*tall"):
        Platform.from_yaml(bad)


def _rot(rpy: np.ndarray) -> np.ndarray:
    from rtcontrol.core.linalg import rotation_rpy

    return np.array(rotation_rpy(*rpy)).reshape(3, 3)


def _rot_vec(w: np.ndarray) -> np.ndarray:
    from rtcontrol.control.discretize import expm

    wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    return expm(wx)


def _ik(platform: Platform, p: np.ndarray, rot: np.ndarray) -> np.ndarray:
    legs = (rot @ platform.top_joints.T).T + p - platform.base_joints
    return np.linalg.norm(legs, axis=1)


def test_forward_tracker_follows_a_trajectory_to_tolerance(platform: Platform) -> None:
    from rtcontrol.lab.model_bench import trajectory
    from rtcontrol.model.platform import ForwardTracker

    poses = trajectory(platform, 2000)
    tracker = ForwardTracker(platform, poses[0])
    iterations = []
    for pose in poses[1:]:
        got = tracker.update(platform.inverse_list(pose))
        iterations.append(tracker.iterations)
        np.testing.assert_allclose(got, pose, atol=1e-9)
    assert np.mean(iterations) < 3  # warm: pose predictor + reused factorisation
    same = tracker.update(platform.inverse_list(poses[-1]))
    assert tracker.iterations == 0 and same == tracker.pose  # unchanged encoders cost nothing
    with pytest.raises(KinematicsError):
        tracker.update([0.05] * 6)
