"""A folder of scans and a trajectory: one robot whose lidar odometry another SLAM computed.

The folder holds one point cloud per sweep (``.pcd``, ``.ply`` or ``.npy``, read by
``io.pointcloud.read_scan``), each named by its stamp (``1610000000.25.pcd`` in seconds, or a whole
number of nanoseconds, ``1610000000250000000.pcd``), and one TUM trajectory (``*.tum``:
``stamp x y z qx qy qz qw`` per line) of the lidar, from whatever SLAM or odometry ran on the scans.
The scans become the robot's sweeps (in the lidar frame, as one instant each: no per-point time),
and the trajectory its ``lidar`` odometry (with no covariance: the fusion's motion model gives the
sigmas). The robot is named after the folder. Scans are read one at a time.
"""

from __future__ import annotations

import heapq
import itertools
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from openlamp.core.messages import Odometry, PointCloud, SensorMessage
from openlamp.core.records import GroundTruth, Trajectory
from openlamp.errors import DataError
from openlamp.io.pointcloud import read_scan, xyz
from openlamp.io.trajectory import read_tum

SCAN_SUFFIXES = (".pcd", ".ply", ".npy")
_NANOSECONDS = re.compile(r"\d{16,}")  # a whole number this long is nanoseconds (seconds are 10 digits)


def scan_stamp(path: Path) -> float | None:
    """The stamp (seconds) a scan file is named by, or None when its name is not a stamp."""
    stem = path.stem
    try:
        value = float(stem)
    except ValueError:
        return None
    if not np.isfinite(value):
        return None
    return int(stem) * 1e-9 if _NANOSECONDS.fullmatch(stem) else value


def is_scan_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder of scans named by stamp beside a TUM trajectory (see the module)."""
    path = Path(path)
    if not path.is_dir() or (path / "metadata.yaml").exists():
        return False
    names = list(path.iterdir())
    has_scan = any(p.suffix.lower() in SCAN_SUFFIXES and scan_stamp(p) is not None for p in names)
    return has_scan and any(p.suffix.lower() == ".tum" for p in names)


def _robot_name(folder: Path) -> str:
    """The robot's name: the folder's, lower case, letters, digits and underscores only."""
    name = re.sub(r"[^a-z0-9_]+", "_", folder.resolve().name.lower()).strip("_")
    return name if name and name[0].isalpha() else f"robot_{name}".rstrip("_")


@dataclass(frozen=True)
class ScanFolder:
    """A folder of stamped scans and a TUM trajectory as one robot's messages."""

    folder: Path

    @property
    def robots(self) -> list[str]:
        """The one robot, named after the folder."""
        return [_robot_name(self.folder)]

    @cached_property
    def scans(self) -> list[tuple[float, Path]]:
        """The scan files by stamp; a DataError for two with one stamp."""
        scans = sorted(
            (stamp, p)
            for p in self.folder.iterdir()
            if p.suffix.lower() in SCAN_SUFFIXES and (stamp := scan_stamp(p)) is not None
        )
        if not scans:
            raise DataError(f"{self.folder}: no scan named by its stamp (.pcd, .ply or .npy)")
        for (a, first), (b, second) in itertools.pairwise(scans):
            if a == b:
                raise DataError(f"{self.folder}: {first.name} and {second.name} name one stamp")
        return scans

    @cached_property
    def trajectory(self) -> Trajectory:
        """The folder's one TUM trajectory, checked to cover its scans' time."""
        tums = sorted(p for p in self.folder.iterdir() if p.suffix.lower() == ".tum")
        if len(tums) != 1:
            found = ", ".join(p.name for p in tums) or "none"
            raise DataError(f"{self.folder}: a scan folder needs one TUM trajectory (*.tum), found {found}")
        trajectory = read_tum(tums[0])
        first, last = self.scans[0][0], self.scans[-1][0]
        if trajectory.stamps[-1] < first or trajectory.stamps[0] > last:
            raise DataError(
                f"{tums[0]}: its stamps ({trajectory.stamps[0]:.3f} to {trajectory.stamps[-1]:.3f} s) "
                f"miss the scans' ({first:.3f} to {last:.3f} s)"
            )
        return trajectory

    def check(self) -> None:
        """Check the scans' names and the trajectory before any replay (a DataError at the first fault)."""
        _ = self.scans
        _ = self.trajectory

    def messages(self, robots: Iterable[str] | None = None) -> Iterator[SensorMessage]:
        """The robot's scans and odometry in stamp order (nothing for other robots)."""
        robot = self.robots[0]
        if robots is not None and robot not in set(robots):
            return iter(())
        return heapq.merge(self._clouds(robot), self._odometry(robot), key=lambda m: m.stamp)

    def _clouds(self, robot: str) -> Iterator[PointCloud]:
        for stamp, path in self.scans:
            cloud = read_scan(path)
            points = xyz(cloud)
            keep = np.all(np.isfinite(points), axis=1)
            count = int(keep.sum())
            intensity = cloud.get("intensity")
            yield PointCloud(
                robot,
                stamp,
                points[keep].astype(np.float32),
                np.zeros(count, np.float32) if intensity is None else intensity[keep].astype(np.float32),
                np.zeros(count, np.uint16),
                np.zeros(count, np.float32),
            )

    def _odometry(self, robot: str) -> Iterator[Odometry]:
        trajectory = self.trajectory
        for stamp, pose in zip(trajectory.stamps, trajectory.poses, strict=True):
            yield Odometry(robot, float(stamp), "lidar", pose, np.zeros((6, 6)))

    def ground_truth(self) -> GroundTruth | None:
        """None: the trajectory is another SLAM's estimate, not a truth (``--ground-truth`` gives one)."""
        return None
