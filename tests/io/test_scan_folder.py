"""A folder of scans named by stamp and a TUM trajectory, read as one robot's sweeps and lidar odometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openlamp.core.messages import Odometry, PointCloud
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.io.pointcloud import write_pcd
from openlamp.io.scan_folder import ScanFolder, is_scan_folder, scan_stamp
from openlamp.io.trajectory import write_tum


def _folder(tmp_path: Path, count: int = 4) -> Path:
    folder = tmp_path / "Garage Run"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(count):
        points = rng.uniform(-10, 10, (20, 4)).astype(np.float32)
        np.save(folder / f"{100 + 0.5 * i:.2f}.npy", points)
    poses = np.tile(np.eye(4), (2 * count, 1, 1))
    poses[:, 0, 3] = 0.25 * np.arange(2 * count)
    write_tum(Trajectory(100 + 0.25 * np.arange(2 * count), poses), folder / "other_slam.tum")
    return folder


def test_scans_and_trajectory_are_one_robots_sweeps_and_odometry(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    assert is_scan_folder(folder)
    source = ScanFolder(folder)
    source.check()
    assert source.robots == ["garage_run"]
    messages = list(source.messages())
    stamps = [m.stamp for m in messages]
    assert stamps == sorted(stamps)
    clouds = [m for m in messages if isinstance(m, PointCloud)]
    odometry = [m for m in messages if isinstance(m, Odometry)]
    assert [c.stamp for c in clouds] == [100.0, 100.5, 101.0, 101.5]
    raw = np.load(folder / "100.50.npy")
    np.testing.assert_allclose(clouds[1].points, raw[:, :3])
    np.testing.assert_allclose(clouds[1].intensity, raw[:, 3])
    assert len(odometry) == 8 and {o.source for o in odometry} == {"lidar"}
    assert odometry[3].T_odom_base[0, 3] == pytest.approx(0.75)
    assert source.ground_truth() is None
    assert list(source.messages(["someone_else"])) == []


def test_a_stamp_in_nanoseconds_and_other_file_kinds(tmp_path: Path) -> None:
    assert scan_stamp(Path("1610000000250000000.pcd")) == pytest.approx(1610000000.25)
    assert scan_stamp(Path("1610000000.25.ply")) == pytest.approx(1610000000.25)
    assert scan_stamp(Path("100750000000.pcd")) == 100750000000.0  # 12 digits: seconds
    assert scan_stamp(Path("scan_01.pcd")) is None and scan_stamp(Path("nan.pcd")) is None
    folder = _folder(tmp_path, 2)
    cloud = {k: np.arange(5, dtype=np.float32) for k in ("x", "y", "z")}
    write_pcd(cloud, folder / "100.75.pcd")
    clouds = [m for m in ScanFolder(folder).messages() if isinstance(m, PointCloud)]
    assert [c.stamp for c in clouds] == [100.0, 100.5, 100.75]
    np.testing.assert_array_equal(clouds[2].intensity, np.zeros(5))  # a PCD without intensity
    write_tum(Trajectory(np.array([200.0, 201.0]), np.tile(np.eye(4), (2, 1, 1))), folder / "other_slam.tum")
    with pytest.raises(DataError, match="miss the scans"):
        ScanFolder(folder).check()


def test_a_scan_folder_is_not_taken_for_anything_else(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    (folder / "other_slam.tum").unlink()
    assert not is_scan_folder(folder)  # scans alone: no odometry to give the robot
    (folder / "a.tum").write_text("")
    (folder / "b.tum").write_text("")
    with pytest.raises(DataError, match="needs one TUM trajectory"):
        ScanFolder(folder).check()
    (folder / "b.tum").unlink()
    np.save(folder / "100.500.npy", np.zeros((3, 3)))
    with pytest.raises(DataError, match="name one stamp"):
        ScanFolder(folder).check()
