"""KITTI odometry sequences read as robots: sweeps in time order, the lidar's truth, splits, bad folders."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from openlamp.core.lie import so3_exp
from openlamp.errors import DataError
from openlamp.io.kitti import KittiSequence, is_kitti_sequence, stretches


def _poses(count: int) -> np.ndarray:
    """A drive of ``count`` lidar poses: forward a metre a sweep, turning a little, not from identity."""
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = so3_exp(np.array([[0.01, 0.0, 0.05 * i + 0.3] for i in range(count)]))
    poses[:, :3, 3] = [[float(i) + 2.0, 0.2 * i, 0.1] for i in range(count)]
    return poses


@pytest.fixture()
def sequence(tmp_path: Path, kitti_sequence: Callable[..., Path]) -> Path:
    rng = np.random.default_rng(0)
    sweeps = [rng.uniform(-20, 20, (50 + i, 4)) for i in range(10)]
    return kitti_sequence(tmp_path / "00", sweeps, 0.1 * np.arange(10) + 0.5, _poses(10))


def test_a_sequence_is_one_robot_with_the_lidar_truth_from_the_camera_poses(sequence: Path) -> None:
    assert is_kitti_sequence(sequence) and not is_kitti_sequence(sequence / "velodyne")
    kitti = KittiSequence(sequence)
    clouds = list(kitti.messages())
    assert [c.robot for c in clouds] == ["kitti"] * 10
    assert [len(c.points) for c in clouds] == [50 + i for i in range(10)]
    raw = np.fromfile(sequence / "velodyne" / "000003.bin", np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(clouds[3].points, raw[:, :3])
    np.testing.assert_array_equal(clouds[3].intensity, raw[:, 3])
    np.testing.assert_allclose([c.stamp for c in clouds], 0.1 * np.arange(10) + 0.5)
    truth = kitti.ground_truth()
    assert truth is not None and list(truth.trajectories) == ["kitti"] and truth.artifacts == []
    poses = _poses(10)
    expected = np.linalg.inv(poses[0]) @ poses  # KITTI's truth starts at identity, as the robot does
    np.testing.assert_allclose(truth.trajectories["kitti"].poses, expected, atol=1e-6)


def test_stretches_run_into_the_next_by_the_overlap() -> None:
    assert stretches(100, 1) == [(0, 100)]
    assert stretches(100, 2, 0.1) == [(0, 55), (50, 100)]
    assert stretches(90, 3, 0.1) == [(0, 33), (30, 63), (60, 90)]
    assert stretches(90, 3, 0.0) == [(0, 30), (30, 60), (60, 90)]


def test_a_split_starts_every_robot_together_each_with_its_stretch_of_truth(sequence: Path) -> None:
    kitti = KittiSequence(sequence, split=2, overlap=0.2)
    assert kitti.robots == ["kitti0", "kitti1"]
    clouds = list(kitti.messages())
    stamps = [c.stamp for c in clouds]
    assert stamps == sorted(stamps)
    first = {r: min(c.stamp for c in clouds if c.robot == r) for r in kitti.robots}
    assert first == {"kitti0": pytest.approx(0.5), "kitti1": pytest.approx(0.5)}
    assert sum(c.robot == "kitti0" for c in clouds) == 6 and sum(c.robot == "kitti1" for c in clouds) == 5
    truth = kitti.ground_truth()
    assert truth is not None
    whole = KittiSequence(sequence).ground_truth()
    assert whole is not None
    # Both in the sequence's frame: the second robot's truth is the drive's second half, on its clock.
    np.testing.assert_allclose(truth.trajectories["kitti1"].poses, whole.trajectories["kitti"].poses[5:])
    np.testing.assert_allclose(truth.trajectories["kitti1"].stamps, 0.1 * np.arange(5) + 0.5)
    only = list(kitti.messages(["kitti1"]))
    assert {c.robot for c in only} == {"kitti1"} and len(only) == 5


def test_no_poses_no_truth(sequence: Path) -> None:
    (sequence / "poses.txt").unlink()
    (sequence / "calib.txt").unlink()  # the truth alone needs the calibration
    kitti = KittiSequence(sequence)
    kitti.check()
    assert kitti.ground_truth() is None


@pytest.mark.parametrize(
    ("spoil", "message"),
    [
        (lambda s: (s / "times.txt").write_text("0.0\n0.1\n"), "2 stamps for 10 sweeps"),
        (lambda s: (s / "times.txt").write_text("0.0\nx\n"), "times.txt:2: the stamps must be numbers"),
        (
            lambda s: (s / "times.txt").write_text("".join(f"{t}\n" for t in [0, 1, 1, 2, 3, 4, 5, 6, 7, 8])),
            "increase",
        ),
        (lambda s: (s / "calib.txt").write_text("P0: 1 2 3\n"), "no 'Tr:' line"),
        (lambda s: (s / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0\n"), "Tr must be 12 finite numbers"),
        (lambda s: (s / "calib.txt").write_text("Tr: 2 0 0 0 0 2 0 0 0 0 2 0\n"), "not a rotation"),
        (lambda s: (s / "calib.txt").unlink(), "poses.txt needs calib.txt"),
        (lambda s: (s / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n"), "1 poses for 10 sweeps"),
        (
            lambda s: (s / "poses.txt").write_text("1 0 0 nan 0 1 0 0 0 0 1 0\n" * 10),
            "poses.txt:1: the poses must be finite",
        ),
        (
            lambda s: (s / "poses.txt").write_text("1 0 0 0\n" * 10),
            "poses.txt:1: a line of the poses holds 12",
        ),
    ],
)
def test_a_malformed_sequence_is_one_data_error(
    sequence: Path, spoil: Callable[[Path], object], message: str
) -> None:
    spoil(sequence)
    with pytest.raises(DataError, match=message):
        KittiSequence(sequence).check()


def test_a_bad_sweep_file_is_a_data_error(sequence: Path) -> None:
    np.zeros(7, np.float32).tofile(sequence / "velodyne" / "000002.bin")
    with pytest.raises(DataError, match=r"000002\.bin: a KITTI sweep is float32 x,y,z,reflectance"):
        list(KittiSequence(sequence).messages())
    np.full((4, 4), np.nan, np.float32).tofile(sequence / "velodyne" / "000002.bin")
    with pytest.raises(DataError, match=r"000002\.bin: the sweep holds non-finite values"):
        list(KittiSequence(sequence).messages())


def test_a_split_needs_two_sweeps_a_robot(sequence: Path) -> None:
    with pytest.raises(DataError, match="10 sweeps are too few for 6 robots"):
        KittiSequence(sequence, split=6).check()
    with pytest.raises(DataError, match="--split must be 1 to 26"):
        KittiSequence(sequence, split=27)
