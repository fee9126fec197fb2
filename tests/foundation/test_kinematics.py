"""Forward kinematics: hand-derived poses, batching, round trips, and the pose distances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policies.kinematics import (
    euler_from_matrix,
    fk,
    frame_positions,
    matrix_from_euler,
    pose_distance,
    pose_distance_raw_euler,
    pose_errors,
    pose_from_transform,
    transform_from_pose,
)
from policies.robot import load_robot

ARM7 = load_robot("arm7")
ARM4 = load_robot("arm4")


def test_arm7_home_is_straight_up() -> None:
    # All D-H offsets are along z at q = 0 and the alphas cancel: tool on the base axis at
    # 0.2039 + 0.2912 + 0.3236 + 0.0606 + 0.1006 = 0.9799 m, orientation identity.
    T = fk(ARM7, np.zeros(7))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 0.9799], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_arm4_zero_is_stretched_flat() -> None:
    # q = 0: the arm lies along base x at the shoulder height 0.0445 m, reach
    # 0.0025 + 0.081 + 0.0775 + 0.126 = 0.287 m; frame 2 is Rx(90) so the tool z is -y.
    T = fk(ARM4, np.zeros(4))
    np.testing.assert_allclose(T[:3, 3], [0.287, 0.0, 0.0445], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(pose_from_transform(T), [0.287, 0, 0.0445, 0, 0, math.pi / 2],
                               atol=1e-12)


@pytest.mark.parametrize("q1", [-1.2, 0.3, 2.0])
def test_arm4_base_joint_turns_about_z(q1: float) -> None:
    T = fk(ARM4, [q1, 0, 0, 0])
    np.testing.assert_allclose(T[:3, 3], [0.287 * math.cos(q1), 0.287 * math.sin(q1), 0.0445],
                               atol=1e-12)
    assert pose_from_transform(T)[3] == pytest.approx(q1)


@pytest.mark.parametrize("q2", [-0.4, 0.5, 1.5])
def test_arm4_shoulder_lifts_the_arm(q2: float) -> None:
    # Joint 2 turns about -y of the base (z2 = Rx(90) z), so positive q2 raises the arm;
    # the segment beyond the 2.5 mm shoulder offset has length 0.2845 m.
    T = fk(ARM4, [0, q2, 0, 0])
    r = 0.081 + 0.0775 + 0.126
    np.testing.assert_allclose(T[:3, 3], [0.0025 + r * math.cos(q2), 0, 0.0445 + r * math.sin(q2)],
                               atol=1e-12)
    # pitch is the tool x axis below horizontal: -q2
    assert pose_from_transform(T)[4] == pytest.approx(-q2)


def test_arm7_elbow_bend() -> None:
    # q4 = +90 deg bends the forearm: the part after joint 4 (0.3236 + 0.0606 + 0.1006 m)
    # turns about the joint-4 axis, which at q = 0 is -y of the base (alpha_3 = +90);
    # +90 deg about -y takes +z to -x.
    L = 0.3236 + 0.0606 + 0.1006
    T = fk(ARM7, [0, 0, 0, math.pi / 2, 0, 0, 0])
    np.testing.assert_allclose(T[:3, 3], [-L, 0, 0.2039 + 0.2912], atol=1e-12)


@pytest.mark.parametrize("shape", [(), (1,), (5,), (3, 4), (2, 1, 3)])
def test_batching_shapes_match_single_calls(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(ARM7.lower, ARM7.upper, size=(*shape, 7))
    T = fk(ARM7, q)
    assert T.shape == (*shape, 4, 4)
    flat_q = q.reshape(-1, 7)
    flat_T = T.reshape(-1, 4, 4)
    for qi, Ti in zip(flat_q, flat_T, strict=True):
        np.testing.assert_allclose(fk(ARM7, qi), Ti, atol=1e-14)


def test_wrong_joint_count_is_an_error() -> None:
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        fk(ARM4, np.zeros(7))


def test_frame_positions_end_at_tool() -> None:
    rng = np.random.default_rng(2)
    q = rng.uniform(ARM4.lower, ARM4.upper, size=(20, 4))
    pts = frame_positions(ARM4, q)
    assert pts.shape == (20, 5, 3)
    np.testing.assert_allclose(pts[:, -1], fk(ARM4, q)[:, :3, 3], atol=1e-12)


def test_pose_round_trip_random() -> None:
    rng = np.random.default_rng(3)
    q = rng.uniform(ARM7.lower, ARM7.upper, size=(500, 7))
    T = fk(ARM7, q)
    np.testing.assert_allclose(transform_from_pose(pose_from_transform(T)), T, atol=1e-10)
    hpr = rng.uniform([-math.pi, -1.5, -math.pi], [math.pi, 1.5, math.pi], size=(500, 3))
    np.testing.assert_allclose(euler_from_matrix(matrix_from_euler(hpr)), hpr, atol=1e-10)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_gimbal_lock_convention(pitch: float) -> None:
    # Only heading -/+ roll is defined; we return roll = 0 and the same rotation.
    R = matrix_from_euler([0.7, pitch, 0.3])
    h, p, r = euler_from_matrix(R)
    assert p == pytest.approx(pitch)
    assert r == 0.0
    np.testing.assert_allclose(matrix_from_euler([h, p, r]), R, atol=1e-12)


def test_robust_distance_is_continuous_across_gimbal_lock_raw_is_not() -> None:
    # Sweep a tool rotation smoothly through pitch = 90 deg and compare consecutive poses.
    goal = np.array([0.4, 0.0, 0.2, 0.0, 0.0, 0.0])
    angles = np.linspace(math.pi / 2 - 0.02, math.pi / 2 + 0.02, 401)
    R = np.stack([matrix_from_euler([0.5, 0.0, 0.0]) @ np.array(
        [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]) for a in angles])
    T = np.tile(np.eye(4), (len(angles), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = [0.4, 0.0, 0.2]
    poses = pose_from_transform(T)
    robust = pose_distance(poses, goal)
    raw = pose_distance_raw_euler(poses, goal)
    step = angles[1] - angles[0]
    assert np.max(np.abs(np.diff(robust))) < 2 * 0.1 * step  # Lipschitz in the rotation angle
    assert np.max(np.abs(np.diff(raw))) > 1.0  # heading and roll jump by pi


def test_pose_errors_split_position_and_rotation() -> None:
    a = np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])
    b = np.array([0.1, 0.2, 0.33, 0.0, 0.0, 0.2])
    pos, rot = pose_errors(a, b)
    assert pos == pytest.approx(0.03)
    assert rot == pytest.approx(0.2)
    assert pose_distance(a, b, rot_weight=0.5) == pytest.approx(0.03 + 0.1)
    # a rotation by pi about any axis is pi, and the wrap at +-pi costs nothing
    assert pose_errors(a, [0.1, 0.2, 0.3, math.pi, 0, 0])[1] == pytest.approx(math.pi)
    assert pose_errors([0, 0, 0, math.pi - 1e-3, 0, 0], [0, 0, 0, -math.pi + 1e-3, 0, 0])[1] \
        == pytest.approx(2e-3)


@pytest.mark.parametrize("name", ["arm4", "arm7", "so101"])
def test_large_batch_path_equals_matrix_chain(name: str) -> None:
    from policies.kinematics import _chain, link_transforms

    model = load_robot(name)
    q = np.random.default_rng(8).uniform(model.lower, model.upper, size=(2, 700, model.n_joints))
    np.testing.assert_allclose(fk(model, q), _chain(link_transforms(model, q)), atol=1e-13)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 6e-9, 1e-4, 1.0, 3.0, math.pi - 1e-7, math.pi])
def test_rotation_vector_round_trip_over_the_whole_range(angle: float) -> None:
    from policies.kinematics import rotation_vector_from_matrix

    rng = np.random.default_rng(9)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    # Rodrigues' formula by hand, so the check does not lean on OpenCV
    K = np.zeros((50, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axes[:, 2], axes[:, 1], -axes[:, 0]
    K -= np.swapaxes(K, 1, 2)
    R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    v = rotation_vector_from_matrix(R)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), angle, atol=1e-9)
    if 0 < angle < math.pi - 1e-6:
        np.testing.assert_allclose(v, axes * angle, atol=1e-9, rtol=1e-7)
    # The exp map is the log map's inverse over the same range, against the same matrices.
    from policies.kinematics import matrix_from_rotation_vector

    np.testing.assert_allclose(matrix_from_rotation_vector(axes * angle), R, atol=1e-12)
