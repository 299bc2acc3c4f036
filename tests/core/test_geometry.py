"""Tests of openlamp.core.geometry: pose <-> array and matrix conversions, rotation projection."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from openlamp.core.geometry import (
    identity_like,
    pose2_from_xyt,
    pose2_to_xyt,
    pose3_from_xyz_quat,
    pose3_to_xyz_quat,
    pose_from_matrix,
    pose_is_finite,
    pose_to_matrix,
    poses_equal,
    project_to_rotation,
    rotation_angle,
    tangent_dim,
    translation_of,
)
from openlamp.errors import DataError


def _random_xyz_quat(rng: np.random.Generator, n: int) -> np.ndarray:
    """Return ``n`` rows of (x, y, z, qw, qx, qy, qz) with unit quaternions and qw >= 0."""
    xyz = rng.uniform(-50.0, 50.0, size=(n, 3))
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    quat[quat[:, 0] < 0] *= -1.0
    return np.hstack([xyz, quat])


def _random_pose3(rng: np.random.Generator) -> gtsam.Pose3:
    return pose3_from_xyz_quat(_random_xyz_quat(rng, 1)[0])


def _random_pose2(rng: np.random.Generator) -> gtsam.Pose2:
    x, y = rng.uniform(-50.0, 50.0, size=2)
    return gtsam.Pose2(float(x), float(y), float(rng.uniform(-np.pi, np.pi)))


# ---- Pose3 <-> (x, y, z, qw, qx, qy, qz) ----------------------------------------------------------


def test_pose3_round_trips_through_xyz_quat_for_seeded_random_poses() -> None:
    rng = np.random.default_rng(0)
    for row in _random_xyz_quat(rng, 200):
        pose = pose3_from_xyz_quat(row)
        back = pose3_to_xyz_quat(pose)
        np.testing.assert_allclose(back, row, rtol=0.0, atol=1e-12)
        assert poses_equal(pose3_from_xyz_quat(back), pose, tol=1e-12)


def test_pose3_from_xyz_quat_builds_the_expected_rotation_and_translation() -> None:
    half = np.sqrt(0.5)
    pose = pose3_from_xyz_quat([1.0, 2.0, 3.0, half, 0.0, 0.0, half])  # 90 degrees about z
    np.testing.assert_allclose(pose.rotation().matrix(), gtsam.Rot3.Rz(np.pi / 2).matrix(), atol=1e-15)
    np.testing.assert_array_equal(pose.translation(), [1.0, 2.0, 3.0])


def test_pose3_from_xyz_quat_normalises_the_quaternion() -> None:
    rng = np.random.default_rng(0)
    for row in _random_xyz_quat(rng, 50):
        scaled = row.copy()
        scaled[3:] *= rng.uniform(0.01, 100.0)
        assert poses_equal(pose3_from_xyz_quat(scaled), pose3_from_xyz_quat(row), tol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(pose3_to_xyz_quat(pose3_from_xyz_quat(scaled))[3:]), 1.0)


def test_pose3_to_xyz_quat_returns_a_non_negative_qw_for_a_negated_quaternion() -> None:
    rng = np.random.default_rng(0)
    for row in _random_xyz_quat(rng, 50):
        negated = row.copy()
        negated[3:] *= -1.0
        out = pose3_to_xyz_quat(pose3_from_xyz_quat(negated))
        assert out[3] >= 0.0
        np.testing.assert_allclose(out, row, atol=1e-12)


def test_pose3_from_xyz_quat_rejects_a_zero_quaternion() -> None:
    with pytest.raises(DataError, match="has zero length"):
        pose3_from_xyz_quat([1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("position", [0, 2, 3, 6])
def test_pose3_from_xyz_quat_rejects_non_finite_values(bad: float, position: int) -> None:
    values = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    values[position] = bad
    with pytest.raises(DataError, match="has non-finite values"):
        pose3_from_xyz_quat(values)


@pytest.mark.parametrize("size", [0, 6, 8])
def test_pose3_from_xyz_quat_rejects_the_wrong_number_of_values(size: int) -> None:
    with pytest.raises(DataError, match=f"needs 7 numbers, got {size}"):
        pose3_from_xyz_quat(np.ones(size))


# ---- Pose2 helpers --------------------------------------------------------------------------------


def test_pose2_round_trips_through_xyt_for_seeded_random_poses() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        xyt = np.array([*rng.uniform(-50.0, 50.0, size=2), rng.uniform(-np.pi, np.pi)])
        pose = pose2_from_xyt(xyt)
        assert isinstance(pose, gtsam.Pose2)
        np.testing.assert_allclose(pose2_to_xyt(pose), xyt, rtol=0.0, atol=1e-12)


def test_pose2_to_xyt_wraps_the_angle_into_minus_pi_pi() -> None:
    np.testing.assert_allclose(
        pose2_to_xyt(pose2_from_xyt([1.0, 2.0, 3 * np.pi / 2])), [1.0, 2.0, -np.pi / 2]
    )


@pytest.mark.parametrize("values", [[0.0, np.nan, 0.0], [np.inf, 0.0, 0.0], [0.0, 0.0, -np.inf]])
def test_pose2_from_xyt_rejects_non_finite_values(values: list[float]) -> None:
    with pytest.raises(DataError, match="has non-finite values"):
        pose2_from_xyt(values)


def test_pose2_from_xyt_rejects_the_wrong_number_of_values() -> None:
    with pytest.raises(DataError, match="needs 3 numbers, got 2"):
        pose2_from_xyt([1.0, 2.0])


# ---- matrices -------------------------------------------------------------------------------------


def test_pose3_round_trips_through_its_4x4_matrix() -> None:
    rng = np.random.default_rng(0)
    for _ in range(100):
        pose = _random_pose3(rng)
        matrix = pose_to_matrix(pose)
        assert matrix.shape == (4, 4)
        np.testing.assert_array_equal(matrix[3], [0.0, 0.0, 0.0, 1.0])
        back = pose_from_matrix(matrix)
        assert isinstance(back, gtsam.Pose3)
        assert poses_equal(back, pose, tol=1e-12)


def test_pose2_round_trips_through_its_3x3_matrix() -> None:
    rng = np.random.default_rng(0)
    for _ in range(100):
        pose = _random_pose2(rng)
        matrix = pose_to_matrix(pose)
        assert matrix.shape == (3, 3)
        back = pose_from_matrix(matrix)
        assert isinstance(back, gtsam.Pose2)
        assert poses_equal(back, pose, tol=1e-12)


def test_pose_from_matrix_reorthonormalises_a_noisy_rotation() -> None:
    rng = np.random.default_rng(0)
    pose = _random_pose3(rng)
    noisy = pose_to_matrix(pose)
    noisy[:3, :3] += 1e-6 * rng.normal(size=(3, 3))
    rot = pose_from_matrix(noisy).rotation().matrix()
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rot, pose.rotation().matrix(), atol=1e-5)


@pytest.mark.parametrize("shape", [(2, 2), (3, 4), (5, 5), (16,)])
def test_pose_from_matrix_rejects_a_wrong_shape(shape: tuple[int, ...]) -> None:
    with pytest.raises(DataError, match="expected a finite 3x3 or 4x4 homogeneous matrix"):
        pose_from_matrix(np.zeros(shape))


def test_pose_from_matrix_rejects_nan() -> None:
    matrix = np.eye(4)
    matrix[0, 3] = np.nan
    with pytest.raises(DataError, match="expected a finite 3x3 or 4x4"):
        pose_from_matrix(matrix)


def test_project_to_rotation_gives_an_orthonormal_matrix_with_determinant_plus_one() -> None:
    rng = np.random.default_rng(0)
    for _ in range(100):
        for n in (2, 3):
            rot = project_to_rotation(rng.normal(size=(n, n)))
            np.testing.assert_allclose(rot.T @ rot, np.eye(n), atol=1e-12)
            assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12)


def test_project_to_rotation_turns_a_reflection_into_a_rotation() -> None:
    reflection = np.diag([1.0, 1.0, -1.0])
    rot = project_to_rotation(reflection)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)


def test_project_to_rotation_leaves_a_rotation_unchanged() -> None:
    rng = np.random.default_rng(0)
    rot = _random_pose3(rng).rotation().matrix()
    np.testing.assert_allclose(project_to_rotation(rot), rot, atol=1e-14)


def test_project_to_rotation_finds_the_nearest_rotation_of_a_scaled_rotation() -> None:
    rot = gtsam.Rot3.RzRyRx(0.3, -0.2, 1.1).matrix()
    np.testing.assert_allclose(project_to_rotation(2.5 * rot), rot, atol=1e-14)


# ---- small helpers --------------------------------------------------------------------------------


def test_tangent_dim_and_identity_like_follow_the_pose_group() -> None:
    assert tangent_dim(gtsam.Pose2(1.0, 2.0, 0.3)) == 3
    assert tangent_dim(gtsam.Pose3()) == 6
    assert isinstance(identity_like(gtsam.Pose2(1.0, 2.0, 0.3)), gtsam.Pose2)
    assert isinstance(identity_like(gtsam.Pose3()), gtsam.Pose3)
    assert poses_equal(identity_like(gtsam.Pose2(1.0, 2.0, 0.3)), gtsam.Pose2())


def test_translation_of_gives_a_3_vector_with_zero_z_for_pose2() -> None:
    np.testing.assert_array_equal(translation_of(gtsam.Pose2(1.0, 2.0, 0.3)), [1.0, 2.0, 0.0])
    np.testing.assert_array_equal(
        translation_of(gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 2.0, 3.0]))), [1, 2, 3]
    )


def test_rotation_angle_is_in_zero_pi_for_both_groups() -> None:
    assert rotation_angle(gtsam.Pose2(0.0, 0.0, -0.5)) == pytest.approx(0.5)
    assert rotation_angle(gtsam.Pose2(0.0, 0.0, 3.0)) == pytest.approx(3.0)
    assert rotation_angle(gtsam.Pose3(gtsam.Rot3.Rx(-0.7), np.zeros(3))) == pytest.approx(0.7)


def test_poses_equal_needs_the_same_group_and_close_matrices() -> None:
    assert poses_equal(gtsam.Pose2(1.0, 0.0, 0.0), gtsam.Pose2(1.0 + 1e-12, 0.0, 0.0))
    assert not poses_equal(gtsam.Pose2(1.0, 0.0, 0.0), gtsam.Pose2(1.1, 0.0, 0.0))
    assert not poses_equal(gtsam.Pose2(), gtsam.Pose3())


def test_pose_is_finite_detects_nan() -> None:
    assert pose_is_finite(gtsam.Pose3())
    assert not pose_is_finite(gtsam.Pose3(gtsam.Rot3(), np.array([np.nan, 0.0, 0.0])))
    assert not pose_is_finite(gtsam.Pose2(np.nan, 0.0, 0.0))
