"""ATE and RPE with evo's definitions: known answers on KITTI 00, synthetic cases, association, bad input."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.eval.metrics import (
    MetricResult,
    align,
    associate,
    ate,
    pair_indices,
    rpe,
    umeyama,
)
from openlamp.io.trajectory import read_kitti


@pytest.fixture(scope="module")
def kitti_00(shared_data: Path) -> tuple[Trajectory, Trajectory]:
    folder = shared_data / "trajectories"
    times = folder / "KITTI_00_gt_times.txt"
    return read_kitti(folder / "KITTI_00_ORB.txt", times), read_kitti(folder / "KITTI_00_gt.txt", times)


def wavy(n: int = 200, seed: int = 0) -> Trajectory:
    """A non-planar, turning 3D path at 10 Hz with varied orientations."""
    k = np.arange(n, dtype=float)
    positions = np.column_stack([10 * np.cos(0.05 * k), 6 * np.sin(0.07 * k), 0.02 * k + np.sin(0.1 * k)])
    rng = np.random.default_rng(seed)
    rotations = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, size=(n, 3)), axis=0)).as_matrix()
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rotations
    poses[:, :3, 3] = positions
    return Trajectory(100.0 + 0.1 * k, poses)


def moved(trajectory: Trajectory, transform: np.ndarray, scale: float = 1.0) -> Trajectory:
    """Return ``transform * trajectory`` with positions scaled by ``scale`` first."""
    poses = trajectory.poses.copy()
    poses[:, :3, 3] *= scale
    return Trajectory(trajectory.stamps.copy(), np.einsum("ij,njk->nik", transform, poses))


def some_transform() -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler("zyx", [40, -15, 25], degrees=True).as_matrix()
    transform[:3, 3] = [5.0, -3.0, 2.0]
    return transform


def with_stamps(trajectory: Trajectory, stamps: np.ndarray) -> Trajectory:
    return Trajectory(np.asarray(stamps, dtype=float), trajectory.poses.copy())


# --- known answers (evo's stored results for KITTI 00, ORB-SLAM2 vs ground truth) ---


def test_kitti_00_se3_aligned_ate_matches_evo(kitti_00: tuple[Trajectory, Trajectory]) -> None:
    est, ref = kitti_00
    result = ate(est, ref, align="se3")
    assert result.count == 4541
    assert f"{result.rmse:.6f}" == "1.303450"
    assert f"{result.mean:.6f}" == "1.156997"
    assert f"{result.max:.6f}" == "3.587949"


def test_kitti_00_unaligned_rpe_over_10_m_matches_evo(kitti_00: tuple[Trajectory, Trajectory]) -> None:
    est, ref = kitti_00
    result = rpe(est, ref, delta=10.0, unit="m", align="none")
    assert result.count == 353
    assert f"{result.rmse:.6f}" == "0.226261"


def test_kitti_00_rpe_is_unchanged_by_a_rigid_alignment(kitti_00: tuple[Trajectory, Trajectory]) -> None:
    # A rigid motion of the whole estimate leaves every relative pose, so every RPE, unchanged.
    est, ref = kitti_00
    assert rpe(est, ref, align="se3").rmse == pytest.approx(rpe(est, ref).rmse, rel=1e-9)


def test_kitti_00_sim3_alignment_fits_at_least_as_well_as_se3(
    kitti_00: tuple[Trajectory, Trajectory],
) -> None:
    est, ref = kitti_00
    assert ate(est, ref, align="sim3").rmse <= ate(est, ref, align="se3").rmse <= ate(est, ref, "none").rmse


# --- synthetic cases ---


@pytest.mark.parametrize("mode", ["se3", "sim3", "none", "origin"])
def test_a_trajectory_against_itself_has_zero_ate(mode: str) -> None:
    traj = wavy()
    assert ate(traj, traj, align=mode).max == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("part", ["trans", "rot"])
def test_a_trajectory_against_itself_has_zero_rpe(part: str) -> None:
    traj = wavy()
    result = rpe(traj, traj, delta=3.0, part=part)
    assert result.count > 5
    assert result.max == pytest.approx(0.0, abs=1e-6)


def test_a_rigidly_moved_copy_has_zero_ate_after_se3_but_not_without_alignment() -> None:
    ref = wavy()
    est = moved(ref, some_transform())
    assert ate(est, ref, align="se3").rmse == pytest.approx(0.0, abs=1e-9)
    assert ate(est, ref, align="origin").rmse == pytest.approx(0.0, abs=1e-9)
    assert ate(est, ref, align="none").rmse > 1.0


def test_a_scaled_copy_has_zero_ate_after_sim3_but_not_after_se3() -> None:
    ref = wavy()
    est = moved(ref, some_transform(), scale=0.37)
    assert ate(est, ref, align="sim3").rmse == pytest.approx(0.0, abs=1e-9)
    assert ate(est, ref, align="se3").rmse > 0.5


def test_umeyama_recovers_a_known_similarity_transform() -> None:
    src = wavy().positions
    transform = some_transform()
    dst = 2.5 * src @ transform[:3, :3].T + transform[:3, 3]
    rotation, translation, scale = umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(rotation, transform[:3, :3], atol=1e-10)
    np.testing.assert_allclose(translation, transform[:3, 3], atol=1e-9)
    assert scale == pytest.approx(2.5)
    _, _, unit_scale = umeyama(src, dst, with_scale=False)
    assert unit_scale == 1.0


def test_umeyama_refuses_points_whose_squares_overflow_instead_of_hanging_in_the_svd() -> None:
    points = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.7e308, 0.0, 1.0], [3.0, 2.0, 0.0]])
    raised: list[BaseException] = []

    def align() -> None:
        try:
            umeyama(points, points)
        except DataError as err:
            raised.append(err)

    # On a daemon thread: a hang in LAPACK cannot be interrupted, but it need not stop the suite.
    worker = threading.Thread(target=align, daemon=True)
    worker.start()
    worker.join(timeout=30)
    assert not worker.is_alive(), "umeyama hung on overflowing points"
    assert raised and "overflow" in str(raised[0])


def test_umeyama_returns_a_proper_rotation_for_mirrored_points() -> None:
    src = wavy().positions
    rotation, _, _ = umeyama(src, src * np.array([1.0, 1.0, -1.0]), with_scale=False)
    assert np.linalg.det(rotation) == pytest.approx(1.0)


def test_align_moves_the_estimate_onto_the_reference() -> None:
    ref = wavy()
    est = moved(ref, some_transform(), scale=3.0)
    aligned = align(est, ref, "sim3")
    np.testing.assert_allclose(aligned.poses, ref.poses, atol=1e-9)
    assert align(est, ref, "none") is est


def drifting(steps: int, step_m: float, scale: float, yaw_per_step: float) -> tuple[Trajectory, Trajectory]:
    """A straight reference at ``step_m`` per pose and an estimate with a constant scale and yaw drift."""
    ref = np.tile(np.eye(4), (steps + 1, 1, 1))
    est = np.tile(np.eye(4), (steps + 1, 1, 1))
    step_ref, step_est = np.eye(4), np.eye(4)
    step_ref[0, 3] = step_m
    step_est[:3, :3] = Rotation.from_euler("z", yaw_per_step).as_matrix()
    step_est[0, 3] = scale * step_m
    for k in range(1, steps + 1):
        ref[k] = ref[k - 1] @ step_ref
        est[k] = est[k - 1] @ step_est
    stamps = np.arange(steps + 1, dtype=float)
    return Trajectory(stamps, est), Trajectory(stamps.copy(), ref)


def test_rpe_over_a_constant_drift_matches_the_hand_computed_error() -> None:
    # Estimate steps are 1.1 m with a 0.01 rad yaw each, reference steps 1 m straight. The estimate's
    # path reaches 10 m after 10 steps (9.9 m after 9), so pairs are (10, 20), (20, 30), ..., (90, 100).
    # Over 10 steps the estimate moves 1.1 * sum_k (cos k eps, sin k eps) for k = 0..9 and turns 10 eps;
    # the reference moves (10, 0): E = [Rz(10 eps), t_est - (10, 0, 0)].
    eps = 0.01
    est, ref = drifting(100, 1.0, 1.1, eps)
    tx = 1.1 * sum(math.cos(k * eps) for k in range(10))
    ty = 1.1 * sum(math.sin(k * eps) for k in range(10))
    expected = math.hypot(tx - 10.0, ty)
    assert pair_indices(est, 10.0) == [(10 * k, 10 * k + 10) for k in range(1, 10)]
    trans = rpe(est, ref, delta=10.0, unit="m")
    assert trans.count == 9
    np.testing.assert_allclose(trans.errors, expected, rtol=1e-12)
    assert trans.rmse == pytest.approx(expected, rel=1e-12)
    assert trans.std == pytest.approx(0.0, abs=1e-12)
    rot = rpe(est, ref, delta=10.0, unit="m", part="rot")
    np.testing.assert_allclose(rot.errors, math.degrees(10 * eps), rtol=1e-9)


def test_rpe_in_frames_pairs_every_delta_poses_from_the_first() -> None:
    est, ref = drifting(100, 1.0, 1.1, 0.0)
    result = rpe(est, ref, delta=25, unit="frames")
    assert pair_indices(est, 25, "frames") == [(0, 25), (25, 50), (50, 75), (75, 100)]
    np.testing.assert_allclose(result.errors, 0.1 * 25, rtol=1e-12)


def test_path_pairs_emit_a_pose_when_the_travelled_length_reaches_delta_not_the_first_pose() -> None:
    est, _ = drifting(7, 1.0, 1.0, 0.0)
    assert pair_indices(est, 2.0) == [(2, 4), (4, 6)]
    assert pair_indices(est, 2.5) == [(3, 6)]
    assert pair_indices(est, 4.0) == []


def test_metric_result_statistics_follow_numpy() -> None:
    errors = np.array([3.0, 4.0, 0.0, 1.0])
    result = MetricResult.from_errors(errors)
    assert result.rmse == pytest.approx(math.sqrt(26 / 4))
    assert (result.mean, result.median, result.min, result.max) == (2.0, 2.0, 0.0, 4.0)
    assert result.std == pytest.approx(float(np.std(errors)))
    assert result.sse == 26.0 and result.count == 4
    data = result.to_dict()
    assert set(data) == {"rmse", "mean", "median", "std", "min", "max", "sse", "count"}
    assert result.to_dict(with_errors=True)["errors"] == [3.0, 4.0, 0.0, 1.0]


# --- timestamp association ---


def test_association_matches_jittered_stamps_and_skips_missing_poses() -> None:
    ref = wavy(100)
    rng = np.random.default_rng(3)
    keep = np.setdiff1d(np.arange(100), [0, 7, 8, 50, 99])
    jitter = rng.uniform(-0.004, 0.004, size=len(keep))
    est = Trajectory(ref.stamps[keep] + jitter, ref.poses[keep].copy())
    est_idx, ref_idx = associate(est, ref, max_diff_s=0.005)
    np.testing.assert_array_equal(est_idx, np.arange(len(keep)))
    np.testing.assert_array_equal(ref_idx, keep)
    assert ate(est, ref, max_diff_s=0.005).rmse == pytest.approx(0.0, abs=1e-9)


def test_association_drops_stamps_further_than_max_diff() -> None:
    ref = wavy(50)
    offsets = np.where(np.arange(50) % 2 == 0, 0.003, 0.02)
    est = with_stamps(ref, ref.stamps + offsets)
    est_idx, ref_idx = associate(est, ref, max_diff_s=0.01)
    np.testing.assert_array_equal(est_idx, np.arange(0, 50, 2))
    np.testing.assert_array_equal(ref_idx, np.arange(0, 50, 2))


def test_association_is_one_to_one_and_keeps_the_closest_of_competing_poses() -> None:
    ref = wavy(10)
    stamps = ref.stamps.copy()
    stamps[5] = stamps[4] + 0.004  # poses 4 and 5 of the estimate both fall nearest to reference pose 4
    stamps[4] = stamps[4] - 0.006
    est = with_stamps(ref, stamps)
    est_idx, ref_idx = associate(est, ref, max_diff_s=0.01)
    assert len(set(ref_idx.tolist())) == len(ref_idx)
    assert 4 not in est_idx.tolist() and (5, 4) in zip(est_idx.tolist(), ref_idx.tolist(), strict=True)


def test_association_walks_the_shorter_trajectory_like_evo() -> None:
    # The estimate at 100 Hz, the reference at 10 Hz: every reference pose finds its nearest estimate.
    fine = np.arange(0.0, 10.0, 0.01)
    est = Trajectory(fine, np.tile(np.eye(4), (len(fine), 1, 1)))
    ref = Trajectory(np.arange(0.0, 10.0, 0.1) + 0.002, np.tile(np.eye(4), (100, 1, 1)))
    est_idx, ref_idx = associate(est, ref, max_diff_s=0.01)
    np.testing.assert_array_equal(ref_idx, np.arange(100))
    np.testing.assert_array_equal(est_idx, np.arange(0, 1000, 10))


def test_association_by_index_needs_equal_lengths() -> None:
    traj = wavy(20)
    est_idx, ref_idx = associate(traj, traj, by_index=True)
    np.testing.assert_array_equal(est_idx, np.arange(20))
    np.testing.assert_array_equal(ref_idx, np.arange(20))
    short = Trajectory(traj.stamps[:10].copy(), traj.poses[:10].copy())
    with pytest.raises(DataError, match="as many poses"):
        associate(short, traj, by_index=True)


def test_association_without_common_stamps_says_so() -> None:
    ref = wavy(20)
    with pytest.raises(DataError, match="no timestamps in common"):
        ate(with_stamps(ref, ref.stamps + 5.0), ref)


# --- bad input ---


def test_ate_needs_two_matched_poses() -> None:
    ref = wavy(20)
    one = Trajectory(ref.stamps[:1].copy(), ref.poses[:1].copy())
    with pytest.raises(DataError, match="at least 2"):
        ate(one, ref, align="none")


def test_rpe_with_a_delta_longer_than_the_path_says_there_are_no_pairs() -> None:
    traj = wavy(20)
    with pytest.raises(DataError, match="no pose pairs"):
        rpe(traj, traj, delta=1e4)
    with pytest.raises(DataError, match="no pose pairs"):
        rpe(traj, traj, delta=50, unit="frames")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"delta": 0.0}, "delta must be"),
        ({"delta": 2.5, "unit": "frames"}, "whole number"),
        ({"unit": "seconds"}, "unknown delta unit"),
        ({"part": "full"}, "unknown part"),
        ({"align": "affine"}, "unknown alignment"),
    ],
)
def test_rpe_rejects_bad_settings(kwargs: dict[str, object], message: str) -> None:
    traj = wavy(50)
    with pytest.raises(DataError, match=message):
        rpe(traj, traj, **kwargs)  # type: ignore[arg-type]


def test_nan_poses_are_rejected() -> None:
    ref = wavy(20)
    est = Trajectory(ref.stamps.copy(), ref.poses.copy())
    est.poses[3, 0, 3] = np.nan  # a frozen Trajectory's arrays can still be written in place
    with pytest.raises(DataError, match="NaN"):
        ate(est, ref)
    with pytest.raises(DataError, match="NaN"):
        umeyama(est.positions, ref.positions)


@pytest.mark.parametrize("mode", ["se3", "sim3"])
def test_alignment_of_collinear_or_identical_points_is_degenerate(mode: str) -> None:
    est, ref = drifting(30, 1.0, 1.1, 0.0)  # both on the x axis
    with pytest.raises(DataError, match="degenerate"):
        ate(est, ref, align=mode)
    still = Trajectory(ref.stamps.copy(), np.tile(np.eye(4), (len(ref), 1, 1)))
    with pytest.raises(DataError, match="degenerate"):
        ate(still, ref, align=mode)
    # Without alignment a straight path is fine.
    assert ate(est, ref, align="none").max == pytest.approx(3.0)


def test_umeyama_rejects_mismatched_point_sets() -> None:
    with pytest.raises(DataError, match="equal"):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))


def test_segment_drift_is_the_share_of_the_distance_the_estimate_is_off() -> None:
    from openlamp.eval.metrics import segment_drift_percent

    ref = np.tile(np.eye(4), (101, 1, 1))
    ref[:, 0, 3] = np.arange(101.0)  # 100 m straight, one pose a metre
    est = ref.copy()
    est[:, 0, 3] *= 1.02  # 2 % too long everywhere
    assert segment_drift_percent(ref, ref, (10.0, 50.0)) == pytest.approx(0.0)
    assert segment_drift_percent(est, ref, (10.0, 50.0)) == pytest.approx(2.0)
    assert np.isnan(segment_drift_percent(est, ref, (200.0,)))
