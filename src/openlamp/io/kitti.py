"""KITTI odometry sequences: ``velodyne/NNNNNN.bin``, ``times.txt``, ``calib.txt``, ``poses.txt``.

A sequence folder holds one Velodyne sweep per file (float32 x, y, z, reflectance, in the lidar
frame), one stamp per line of ``times.txt`` (seconds from the sequence's start), ``calib.txt`` whose
``Tr:`` line is the lidar's pose in the left camera's frame (``T_cam0_velo``, 3x4 row-major), and,
for the eleven training sequences, ``poses.txt``: the left camera's pose in the first camera frame
(3x4 row-major) per sweep. openlamp's ground truth is the lidar's (the robot's base is the lidar):
``T_world_velo = Tr^-1 · P_cam · Tr``, so the truth starts at identity, as the robot's own frame does.

``KittiSequence(folder, split=N)`` cuts the sequence into N robots (``kitti0`` ... ``kitti{N-1}``),
each a consecutive stretch that runs on into the next one's start by ``overlap`` (a fraction of a
stretch), every stretch's clock shifted to start with the first one's, as the multi-robot papers
test on KITTI: the robots drive at once, each from its own unknown start, and meet only where one's
end covers the next one's start. Sweeps are read one at a time, never all at once.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.messages import PointCloud
from openlamp.core.records import GroundTruth, Trajectory
from openlamp.errors import DataError

ROBOT = "kitti"
"""The robot of a whole sequence; a split's robots are ``kitti0``, ``kitti1``, ..."""
OVERLAP = 0.1
"""How far each stretch of a split runs into the next one's, as a fraction of a stretch."""
MAX_SPLIT = 26  # one key prefix letter per robot


def is_kitti_sequence(path: str | Path) -> bool:
    """Whether ``path`` is a folder laid out as a KITTI sequence (it holds ``velodyne/``).

    What else the layout needs (``times.txt`` first) is checked on reading, with an error that says
    what is missing, rather than taking the folder for a bag."""
    return (Path(path) / "velodyne").is_dir()


def stretches(count: int, split: int, overlap: float = OVERLAP) -> list[tuple[int, int]]:
    """The sweeps ``[start, end)`` of each of ``split`` robots over ``count`` sweeps, ends overlapping."""
    bounds = np.linspace(0, count, split + 1)
    reach = overlap * count / split
    return [
        (round(bounds[i]), min(count, round(bounds[i + 1] + reach)) if i < split - 1 else count)
        for i in range(split)
    ]


def _numbers(path: Path, what: str, width: int | None) -> FloatArray:
    """The numbers of a whitespace-separated text file, one row a line; a DataError naming the line."""
    rows = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot read the {what}: {err}") from None
    for line, row in enumerate(text.splitlines(), start=1):
        if not row.strip():
            continue
        try:
            values = [float(v) for v in row.split()]
        except ValueError:
            raise DataError(f"{path}:{line}: the {what} must be numbers, got {row.strip()[:40]!r}") from None
        if width is not None and len(values) != width:
            raise DataError(f"{path}:{line}: a line of the {what} holds {width} numbers, got {len(values)}")
        if not all(np.isfinite(values)):
            raise DataError(f"{path}:{line}: the {what} must be finite numbers")
        rows.append(values)
    if not rows:
        raise DataError(f"{path}: the {what} file is empty")
    return np.array(rows, dtype=float)


def read_calib(path: Path) -> FloatArray:
    """``T_cam0_velo`` from a KITTI ``calib.txt`` (its ``Tr:`` line) as a 4x4 matrix."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot read the calibration: {err}") from None
    for line, row in enumerate(lines, start=1):
        name, _, rest = row.partition(":")
        if name.strip() != "Tr":
            continue
        try:
            values = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise DataError(f"{path}:{line}: Tr must be 12 numbers") from None
        if values.size != 12 or not np.all(np.isfinite(values)):
            raise DataError(f"{path}:{line}: Tr must be 12 finite numbers (3x4), got {values.size}")
        T = np.eye(4)
        T[:3] = values.reshape(3, 4)
        if abs(np.linalg.det(T[:3, :3]) - 1.0) > 1e-3:
            raise DataError(f"{path}:{line}: Tr's rotation is not a rotation (determinant not 1)")
        return T
    raise DataError(f"{path}: no 'Tr:' line (the lidar's pose in camera 0)")


def read_scan(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """One KITTI sweep file: (N, 3) float32 points and (N,) float32 reflectance."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise DataError(
            f"{path}: a KITTI sweep is float32 x,y,z,reflectance: {raw.size} values is not 4 per point"
        )
    points = raw.reshape(-1, 4)
    if not np.all(np.isfinite(points)):
        raise DataError(f"{path}: the sweep holds non-finite values")
    return np.ascontiguousarray(points[:, :3]), np.ascontiguousarray(points[:, 3])


@dataclass(frozen=True)
class KittiSequence:
    """A KITTI sequence folder as the robots of a run: one, or ``split`` stretches (see the module)."""

    folder: Path
    split: int = 1
    overlap: float = OVERLAP

    def __post_init__(self) -> None:
        if not 1 <= self.split <= MAX_SPLIT:
            raise DataError(f"--split must be 1 to {MAX_SPLIT} robots, got {self.split}")
        if not 0.0 <= self.overlap < 1.0:
            raise DataError(f"a split's overlap is a fraction of a stretch in [0, 1), got {self.overlap}")

    @property
    def robots(self) -> list[str]:
        """The robots' names, in stretch order."""
        return [ROBOT] if self.split == 1 else [f"{ROBOT}{i}" for i in range(self.split)]

    @cached_property
    def scans(self) -> list[Path]:
        """The sweep files, in frame order."""
        scans = sorted((self.folder / "velodyne").glob("*.bin"))
        if not scans:
            raise DataError(f"{self.folder}: velodyne/ holds no sweep (NNNNNN.bin)")
        return scans

    @cached_property
    def times(self) -> FloatArray:
        """Each sweep's stamp (seconds), checked against the sweeps and increasing."""
        path = self.folder / "times.txt"
        if not path.is_file():
            raise DataError(f"{self.folder}: no times.txt (one stamp per sweep)")
        times = _numbers(path, "stamps", 1)[:, 0]
        if len(times) != len(self.scans):
            raise DataError(f"{path}: {len(times)} stamps for {len(self.scans)} sweeps in velodyne/")
        if np.any(np.diff(times) <= 0):
            raise DataError(f"{path}: the stamps must increase")
        if len(self.scans) < 2 * self.split:
            raise DataError(f"{self.folder}: {len(self.scans)} sweeps are too few for {self.split} robots")
        return times

    def check(self) -> None:
        """Check everything but the sweeps' values (a DataError at the first fault), before any replay."""
        _ = self.times
        for scan in self.scans:  # a size is a stat, not a read: a sweep cut short is found here
            size = scan.stat().st_size
            if size % 16:
                raise DataError(
                    f"{scan}: a KITTI sweep is float32 x,y,z,reflectance: {size} bytes is not 16 a point"
                )
        self.ground_truth()

    def pieces(self) -> list[tuple[str, int, int, float]]:
        """Each robot: its name, its sweeps ``[start, end)``, the shift that starts its clock."""
        times = self.times
        return [
            (name, start, end, float(times[start] - times[0]))
            for name, (start, end) in zip(
                self.robots, stretches(len(times), self.split, self.overlap), strict=True
            )
        ]

    def messages(self, robots: Iterable[str] | None = None) -> Iterator[PointCloud]:
        """The sweeps of ``robots`` (default: all), in stamp order, read one file at a time."""
        wanted = None if robots is None else set(robots)
        streams = [
            self._sweeps(name, start, end, shift)
            for name, start, end, shift in self.pieces()
            if wanted is None or name in wanted
        ]
        return heapq.merge(*streams, key=lambda m: m.stamp)

    def _sweeps(self, robot: str, start: int, end: int, shift: float) -> Iterator[PointCloud]:
        for index in range(start, end):
            points, reflectance = read_scan(self.scans[index])
            count = len(points)
            # KITTI keeps no firing time per point: the sweep is taken as one instant.
            yield PointCloud(
                robot,
                float(self.times[index]) - shift,
                points,
                reflectance,
                np.zeros(count, np.uint16),
                np.zeros(count, np.float32),
            )

    def ground_truth(self) -> GroundTruth | None:
        """The lidar's true trajectory of each robot from ``poses.txt`` (None without one)."""
        path = self.folder / "poses.txt"
        if not path.is_file():
            return None
        calib = self.folder / "calib.txt"
        if not calib.is_file():
            raise DataError(f"{self.folder}: poses.txt needs calib.txt (its Tr: the lidar in camera 0)")
        T_cam_velo = read_calib(calib)
        rows = _numbers(path, "poses", 12)
        if len(rows) != len(self.times):
            raise DataError(f"{path}: {len(rows)} poses for {len(self.times)} sweeps")
        P = np.tile(np.eye(4), (len(rows), 1, 1))
        P[:, :3] = rows.reshape(-1, 3, 4)
        T_world_velo = np.linalg.inv(T_cam_velo) @ P @ T_cam_velo
        trajectories = {
            name: Trajectory(self.times[start:end] - shift, T_world_velo[start:end])
            for name, start, end, shift in self.pieces()
        }
        return GroundTruth(trajectories, [])
