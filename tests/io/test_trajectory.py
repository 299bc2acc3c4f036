"""TUM and KITTI trajectory files: real KITTI 00 files, round trips and malformed input."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.io.trajectory import read_kitti, read_tum, write_kitti, write_tum


def test_the_kitti_00_ground_truth_reads_with_its_times(shared_data: Path) -> None:
    folder = shared_data / "trajectories"
    gt = read_kitti(folder / "KITTI_00_gt.txt", folder / "KITTI_00_gt_times.txt")
    assert len(gt) == 4541
    assert gt.stamps[1] == pytest.approx(0.1037359)
    # Rotations are re-orthonormalised from the file's 7 digits.
    rot = gt.poses[:, :3, :3]
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9
    )
    np.testing.assert_allclose(gt.positions[1], [-0.04690294, -0.02839928, 0.8586941], atol=1e-7)
    length = float(np.sum(np.linalg.norm(np.diff(gt.positions, axis=0), axis=1)))
    assert length == pytest.approx(3724, rel=0.01)  # KITTI sequence 00 is about 3.7 km


def test_tum_and_kitti_round_trips_keep_every_pose(shared_data: Path) -> None:
    folder = shared_data / "trajectories"
    gt = read_kitti(folder / "KITTI_00_ORB.txt", folder / "KITTI_00_gt_times.txt")
    tum, kitti = io.StringIO(), io.StringIO()
    write_tum(gt, tum)
    write_kitti(gt, kitti)
    back_tum = read_tum(io.StringIO(tum.getvalue()))
    back_kitti = read_kitti(io.StringIO(kitti.getvalue()))
    np.testing.assert_array_equal(back_tum.stamps, gt.stamps)
    np.testing.assert_allclose(back_tum.poses, gt.poses, atol=1e-12)
    np.testing.assert_allclose(back_kitti.poses, gt.poses, atol=1e-12)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "no poses"),
        ("0 1 2 3 0 0 0\n", "expected 8 numbers"),
        ("0 1 2 3 0 0 0 one\n", r"bad\.txt:1"),
        ("0 1 2 3 0 0 0 nan\n", "non-finite"),
        ("0 1 2 3 0 0 0 1\n0 1 2 3 0 0 0 1\n", "stamps must increase"),
        ("0 1 2 3 0 0 0 0\n", "zero length"),
        ("0 1 2 3 0 0 0 1\n1 1 -2e7 3 0 0 0 1\n", r"bad\.txt:2: coordinate -2e\+07 m .*1e\+07 m"),
        ("1.7e18 1 2 3 0 0 0 1\n", r"bad\.txt:1: stamp 1\.7e\+18 s .*1e\+10 s"),
    ],
)
def test_malformed_tum_files_are_data_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(DataError, match=message):
        read_tum(path)


def test_kitti_times_must_match_the_poses(tmp_path: Path) -> None:
    poses, times = tmp_path / "p.txt", tmp_path / "t.txt"
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n")
    times.write_text("0.0\n")
    with pytest.raises(DataError, match="1 stamps for 2 poses"):
        read_kitti(poses, times)
    with pytest.raises(DataError, match="cannot read trajectory"):
        read_kitti(tmp_path / "missing.txt")


def test_a_trajectory_rejects_mismatched_or_non_finite_arrays() -> None:
    with pytest.raises(DataError, match="needs N stamps"):
        Trajectory(np.zeros(2), np.tile(np.eye(4), (3, 1, 1)))
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, 0, 3] = np.inf
    with pytest.raises(DataError, match="non-finite"):
        Trajectory(np.zeros(2), poses)


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("1 0 0 3e7 0 1 0 0 0 0 1 0", r"kitti\.txt:1: coordinate 3e\+07 m"),
        ("1e300 0 0 0 0 1 0 0 0 0 1 0", r"kitti\.txt:1: rotation entry 1e\+300 "),
    ],
)
def test_absurd_kitti_numbers_are_refused_with_the_line(tmp_path: Path, row: str, message: str) -> None:
    path = tmp_path / "kitti.txt"
    path.write_text(row + "\n")
    with pytest.raises(DataError, match=message):
        read_kitti(path)
