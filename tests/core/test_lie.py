"""Tests of openlamp.core.lie: batched SE(2)/SE(3) log, adjoint, inverse and norms against GTSAM.

GTSAM is the reference, but it is not exact everywhere; where its own formula loses digits the
tolerance says so (and a round trip through GTSAM's exponential map checks openlamp tightly instead):

* ``Pose2.Logmap`` for ``1e-10 < |theta| < ~1e-6`` subtracts two nearly equal vectors, so its error
  grows like ``eps * |t| / |theta|`` (about 1e-6 at ``theta = 1e-9``);
* ``Pose3.Logmap`` close to (not at) pi switches to a near-pi branch whose translation part is off by
  about 1e-6 at ``pi - 1e-3``.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from openlamp.core import lie

EPS = np.finfo(float).eps
NEAR_IDENTITY_3D = [0.0, 1e-12, 1e-9, 1e-7, 5e-7, 9.9e-7]
NEAR_PI = [np.pi - 1e-3, np.pi - 1e-5, np.pi - 1e-7, np.pi - 1e-9]


def random_axis(rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    return axis / np.linalg.norm(axis)


def random_pose3(rng: np.random.Generator, angle: float | None = None) -> gtsam.Pose3:
    """Return a Pose3 with a random axis, the given rotation angle (random if None) and translation."""
    theta = rng.uniform(0.01, np.pi - 0.01) if angle is None else angle
    rot = gtsam.Rot3.Expmap(random_axis(rng) * theta)
    return gtsam.Pose3(rot, rng.normal(scale=5.0, size=3))


def random_pose2(rng: np.random.Generator, angle: float | None = None) -> gtsam.Pose2:
    """Return a Pose2 with the given angle (random sign) or a random one, and a random translation."""
    theta = rng.uniform(-np.pi, np.pi) if angle is None else angle * rng.choice([-1.0, 1.0])
    x, y = rng.normal(scale=5.0, size=2)
    return gtsam.Pose2(float(x), float(y), float(theta))


def stack(poses: list[gtsam.Pose2] | list[gtsam.Pose3]) -> np.ndarray:
    return np.stack([np.asarray(p.matrix(), dtype=float) for p in poses])


def poses3(seed: int, angle: float | None = None, n: int = 50) -> list[gtsam.Pose3]:
    rng = np.random.default_rng(seed)
    return [random_pose3(rng, angle) for _ in range(n)]


def poses2(seed: int, angle: float | None = None, n: int = 50) -> list[gtsam.Pose2]:
    rng = np.random.default_rng(seed)
    return [random_pose2(rng, angle) for _ in range(n)]


# ---- log ------------------------------------------------------------------------------------------


def test_log_of_random_se3_poses_matches_gtsam_pose3_logmap() -> None:
    poses = poses3(seed=0, n=200)
    expected = np.stack([gtsam.Pose3.Logmap(p) for p in poses])
    np.testing.assert_allclose(lie.log(stack(poses)), expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("angle", NEAR_IDENTITY_3D)
def test_log_of_se3_poses_near_identity_matches_gtsam(angle: float) -> None:
    poses = poses3(seed=1, angle=angle)
    expected = np.stack([gtsam.Pose3.Logmap(p) for p in poses])
    np.testing.assert_allclose(lie.log(stack(poses)), expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("angle", NEAR_PI)
def test_log_of_se3_poses_near_pi_matches_gtsam_and_round_trips_through_expmap(angle: float) -> None:
    poses = poses3(seed=2, angle=angle)
    got = lie.log(stack(poses))
    expected = np.stack([gtsam.Pose3.Logmap(p) for p in poses])
    # GTSAM's near-pi branch is itself ~1e-6 off at pi - 1e-3 (see the module docstring).
    np.testing.assert_allclose(got[:, :3], expected[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got[:, 3:], expected[:, 3:], rtol=0, atol=5e-6)
    back = np.stack([gtsam.Pose3.Expmap(xi).matrix() for xi in got])
    np.testing.assert_allclose(back, stack(poses), rtol=0, atol=1e-12)


@pytest.mark.parametrize("angle", [2e-6, 1e-5, 1e-4])
def test_log_of_se3_poses_just_above_the_small_angle_branch_matches_gtsam(angle: float) -> None:
    poses = poses3(seed=3, angle=angle, n=20)
    expected = np.stack([gtsam.Pose3.Logmap(p) for p in poses])
    np.testing.assert_allclose(lie.log(stack(poses)), expected, rtol=0, atol=1e-9)


def test_log_of_random_se2_poses_matches_gtsam_pose2_logmap() -> None:
    poses = poses2(seed=4, n=200)
    expected = np.stack([gtsam.Pose2.Logmap(p) for p in poses])
    np.testing.assert_allclose(lie.log(stack(poses)), expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-7, 5e-7, 2e-6, 1e-5])
def test_log_of_se2_poses_near_identity_matches_gtsam_within_its_own_conditioning(angle: float) -> None:
    poses = poses2(seed=5, angle=angle)
    expected = np.stack([gtsam.Pose2.Logmap(p) for p in poses])
    # GTSAM's Pose2.Logmap loses digits like eps * |t| / |theta| (|t| < 25 here), see the docstring.
    atol = 1e-10 + (25.0 * EPS / angle if angle > 0 else 0.0)
    got = lie.log(stack(poses))
    np.testing.assert_allclose(got, expected, rtol=0, atol=atol)
    np.testing.assert_array_equal(got[:, 2], [p.theta() for p in poses])


@pytest.mark.parametrize("angle", [np.pi - 1e-3, np.pi - 1e-7, np.pi])
def test_log_of_se2_poses_near_pi_matches_gtsam(angle: float) -> None:
    poses = poses2(seed=6, angle=angle)
    expected = np.stack([gtsam.Pose2.Logmap(p) for p in poses])
    np.testing.assert_allclose(lie.log(stack(poses)), expected, rtol=0, atol=1e-10)


def test_log_keeps_leading_batch_dimensions() -> None:
    batch3 = stack(poses3(seed=7, n=6)).reshape(2, 3, 4, 4)
    batch2 = stack(poses2(seed=7, n=6)).reshape(3, 2, 3, 3)
    assert lie.log(batch3).shape == (2, 3, 6)
    assert lie.log(batch2).shape == (3, 2, 3)
    np.testing.assert_array_equal(lie.log(batch3).reshape(6, 6), lie.log(batch3.reshape(6, 4, 4)))
    np.testing.assert_array_equal(lie.log(batch2).reshape(6, 3), lie.log(batch2.reshape(6, 3, 3)))


# ---- adjoint --------------------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [None, 0.0, 1e-9, np.pi - 1e-7], ids=["random", "0", "1e-9", "pi-1e-7"])
def test_adjoint_of_se3_poses_matches_gtsam_pose3_adjointmap(angle: float | None) -> None:
    poses = poses3(seed=8, angle=angle)
    expected = np.stack([p.AdjointMap() for p in poses])
    np.testing.assert_allclose(lie.adjoint(stack(poses)), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("angle", [None, 0.0, 1e-9, np.pi], ids=["random", "0", "1e-9", "pi"])
def test_adjoint_of_se2_poses_matches_gtsam_pose2_adjointmap(angle: float | None) -> None:
    poses = poses2(seed=9, angle=angle)
    expected = np.stack([p.AdjointMap() for p in poses])
    np.testing.assert_allclose(lie.adjoint(stack(poses)), expected, rtol=0, atol=1e-12)


def test_adjoint_maps_tangent_vectors_like_conjugation_in_gtsam() -> None:
    rng = np.random.default_rng(10)
    for pose in poses3(seed=10, n=20):
        xi = rng.normal(size=6)
        conjugated = pose.compose(gtsam.Pose3.Expmap(xi)).compose(pose.inverse())
        np.testing.assert_allclose(
            lie.adjoint(pose.matrix()[None])[0] @ xi, gtsam.Pose3.Logmap(conjugated), atol=1e-9
        )


# ---- inverse, translation norm, rotation angle ----------------------------------------------------


@pytest.mark.parametrize("angle", [None, 0.0, np.pi - 1e-9], ids=["random", "0", "pi-1e-9"])
def test_inverse_matches_gtsam_inverse_in_se3_and_se2(angle: float | None) -> None:
    p3, p2 = poses3(seed=11, angle=angle), poses2(seed=11, angle=angle)
    np.testing.assert_allclose(lie.inverse(stack(p3)), stack([p.inverse() for p in p3]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(lie.inverse(stack(p2)), stack([p.inverse() for p in p2]), rtol=0, atol=1e-12)


def test_inverse_composed_with_the_pose_is_the_identity() -> None:
    t = stack(poses3(seed=12))
    np.testing.assert_allclose(lie.inverse(t) @ t, np.broadcast_to(np.eye(4), t.shape), atol=1e-12)


def test_translation_norm_matches_the_norm_of_gtsam_translations() -> None:
    p3, p2 = poses3(seed=13), poses2(seed=13)
    np.testing.assert_allclose(
        lie.translation_norm(stack(p3)), [np.linalg.norm(p.translation()) for p in p3], rtol=1e-14
    )
    np.testing.assert_allclose(
        lie.translation_norm(stack(p2)), [np.hypot(p.x(), p.y()) for p in p2], rtol=1e-14
    )


def test_rotation_angle_of_random_se3_poses_matches_the_norm_of_gtsam_rot3_logmap() -> None:
    poses = poses3(seed=14, n=200)
    expected = [np.linalg.norm(gtsam.Rot3.Logmap(p.rotation())) for p in poses]
    np.testing.assert_allclose(lie.rotation_angle(stack(poses)), expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("angle", [*NEAR_IDENTITY_3D, *NEAR_PI, np.pi])
def test_rotation_angle_of_se3_poses_near_identity_and_pi_matches_gtsam_to_arccos_precision(
    angle: float,
) -> None:
    poses = poses3(seed=15, angle=angle)
    expected = [np.linalg.norm(gtsam.Rot3.Logmap(p.rotation())) for p in poses]
    # arccos of the trace resolves angles near 0 and pi only to ~sqrt(eps) = 1.5e-8.
    np.testing.assert_allclose(lie.rotation_angle(stack(poses)), expected, rtol=0, atol=5e-8)


@pytest.mark.parametrize("angle", [None, 0.0, 1e-12, np.pi - 1e-9, np.pi], ids=str)
def test_rotation_angle_of_se2_poses_is_the_absolute_gtsam_theta(angle: float | None) -> None:
    poses = poses2(seed=16, angle=angle)
    np.testing.assert_allclose(
        lie.rotation_angle(stack(poses)), [abs(p.theta()) for p in poses], rtol=0, atol=1e-15
    )


def test_tangent_size_is_three_for_se2_and_six_for_se3() -> None:
    assert lie.tangent_size(stack(poses2(seed=17, n=2))) == 3
    assert lie.tangent_size(stack(poses3(seed=17, n=2))) == 6


# ---- SO(3) log and exp, quaternions --------------------------------------------------------------


def random_rotvecs(seed: int, n: int = 500) -> np.ndarray:
    """Rotation vectors with random axes and angles from 0 to just below pi, many of them tiny."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate(
        [rng.uniform(0.0, np.pi - 1e-6, n - n // 2), 10.0 ** rng.uniform(-12, -2, n // 2)]
    )
    return axes * angles[:, None]


def test_so3_log_matches_scipy_rotvec_from_the_identity_to_pi() -> None:
    rotvecs = random_rotvecs(seed=20)
    matrices = Rotation.from_rotvec(rotvecs).as_matrix()
    np.testing.assert_allclose(lie.so3_log(matrices), Rotation.from_matrix(matrices).as_rotvec(), atol=1e-14)
    np.testing.assert_allclose(lie.so3_log(matrices), rotvecs, atol=1e-12)
    assert lie.so3_log(np.eye(3)[None]).tolist() == [[0.0, 0.0, 0.0]]


@pytest.mark.parametrize("angle", NEAR_PI)
def test_so3_log_near_pi_matches_scipy(angle: float) -> None:
    matrices = stack(poses3(seed=21, angle=angle))[:, :3, :3]
    np.testing.assert_allclose(lie.so3_log(matrices), Rotation.from_matrix(matrices).as_rotvec(), atol=1e-9)


def test_so3_log_at_exactly_pi_takes_scipy_sign() -> None:
    # w == 0 exactly: the axis sign is free, and scipy makes its first non-zero component positive.
    matrices = np.array(
        [
            np.diag([1.0, -1.0, -1.0]),
            np.diag([-1.0, 1.0, -1.0]),
            np.diag([-1.0, -1.0, 1.0]),
            2.0 * np.outer([0.0, 0.6, -0.8], [0.0, 0.6, -0.8]) - np.eye(3),
        ]
    )
    np.testing.assert_allclose(lie.so3_log(matrices), Rotation.from_matrix(matrices).as_rotvec(), atol=1e-15)


def test_so3_exp_matches_scipy_and_inverts_so3_log() -> None:
    rotvecs = np.vstack([random_rotvecs(seed=22), np.zeros((1, 3))])
    matrices = lie.so3_exp(rotvecs)
    np.testing.assert_allclose(matrices, Rotation.from_rotvec(rotvecs).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(lie.so3_log(matrices), rotvecs, atol=1e-12)
    assert lie.so3_exp(rotvecs.reshape(-1, 1, 3)).shape == (len(rotvecs), 1, 3, 3)


def test_quaternions_round_trip_and_match_scipy_up_to_scale_and_sign() -> None:
    matrices = Rotation.from_rotvec(random_rotvecs(seed=23)).as_matrix()
    q = lie.rotation_to_quaternion(matrices)
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    expected = Rotation.from_matrix(matrices).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(unit * expected, axis=1)), 1.0, atol=1e-14)
    np.testing.assert_allclose(lie.quaternion_to_rotation(unit), matrices, atol=1e-14)


# ---- interpolation --------------------------------------------------------------------------------


def _slerp_reference(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """scipy's Slerp for the rotation and np.interp for the translation, both clamped at the ends."""
    q = np.clip(query, stamps[0], stamps[-1])
    out = np.tile(np.eye(4), (len(q), 1, 1))
    out[:, :3, :3] = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))(q).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(q, stamps, poses[:, k, 3])
    return out


def random_track(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Increasing stamps and poses whose steps turn by up to 2.5 rad (scipy's Slerp goes the short way)."""
    rng = np.random.default_rng(seed)
    stamps = 1.7e9 + np.cumsum(rng.uniform(0.01, 0.2, n))
    steps = rng.normal(size=(n, 3))
    steps *= (rng.uniform(0.0, 2.5, n) / np.linalg.norm(steps, axis=1))[:, None]
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(steps).as_matrix()
    for k in range(1, n):
        poses[k, :3, :3] = poses[k - 1, :3, :3] @ poses[k, :3, :3]
    poses[:, :3, 3] = rng.normal(scale=50.0, size=(n, 3))
    return stamps, poses


@pytest.mark.parametrize(("n", "queries"), [(2, 1), (4, 2), (7, 2), (5, 40), (300, 100), (50, 2000)])
def test_interpolate_matches_scipy_slerp_on_random_poses(n: int, queries: int) -> None:
    stamps, poses = random_track(seed=24 + n, n=n)
    rng = np.random.default_rng(n)
    # Inside, at the stamps themselves, and beyond both ends (clamped).
    query = np.concatenate(
        [
            rng.uniform(stamps[0] - 0.5, stamps[-1] + 0.5, queries),
            stamps[rng.integers(0, n, 3)],
            [stamps[0] - 1.0, stamps[-1] + 1.0],
        ]
    )
    got = lie.interpolate(stamps, poses, query)
    np.testing.assert_allclose(got, _slerp_reference(stamps, poses, query), rtol=0, atol=1e-9)
    assert got.shape == (len(query), 4, 4) and np.array_equal(
        got[:, 3], np.tile([0.0, 0, 0, 1], (len(query), 1))
    )


def test_interpolate_takes_the_same_path_for_few_and_many_queries() -> None:
    # Few queries: a relative rotation per query; many: one per segment, gathered. Same numbers.
    stamps, poses = random_track(seed=30, n=6)
    query = np.random.default_rng(30).uniform(stamps[0], stamps[-1], 50)
    one_by_one = np.concatenate([lie.interpolate(stamps, poses, [t]) for t in query])
    np.testing.assert_allclose(lie.interpolate(stamps, poses, query), one_by_one, rtol=0, atol=1e-13)


def test_interpolate_between_is_interpolate_on_each_pair() -> None:
    _, poses = random_track(seed=31, n=9)
    fraction = np.random.default_rng(31).uniform(0.0, 1.0, 8)
    # Unit segments from 0: the query k + f gives back the fraction f exactly.
    expected = lie.interpolate(np.arange(9.0), poses, np.arange(8.0) + fraction)
    np.testing.assert_allclose(lie.interpolate_between(poses[:-1], poses[1:], fraction), expected, atol=1e-13)


def test_interpolate_handles_repeated_stamps_and_single_poses() -> None:
    stamps, poses = random_track(seed=32, n=3)
    stamps[2] = stamps[1]  # a repeated last stamp: the query there takes the first of the two
    np.testing.assert_allclose(lie.interpolate(stamps, poses, [stamps[2] + 1.0])[0], poses[1], atol=1e-12)
    np.testing.assert_array_equal(lie.interpolate(stamps[:1], poses[:1], [0.0, 5.0]), poses[[0, 0]])
