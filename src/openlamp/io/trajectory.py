"""Trajectory files: TUM (``stamp x y z qx qy qz qw``) and KITTI (a 3x4 pose matrix per line).

A trajectory is stamps (seconds; KITTI files carry none unless a times file is given) and poses as
an (N, 4, 4) array of ``T_world_body``. Numbers are written at full precision, as evo reads them.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TextIO

import numpy as np
from scipy.spatial.transform import Rotation

from openlamp.core.geometry import FloatArray, project_to_rotation
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.io.files import read_text, write_text

Source = str | Path | TextIO


# Sane physical ranges, checked where a file is read so that no metric sees numbers whose squares
# or differences overflow (one 1.7e308 coordinate made the alignment's SVD spin forever).
# 1e7 m holds every planetary frame a trajectory is given in: ECEF (Earth radius 6.4e6 m), UTM
# (northings up to 1e7 m), a local map; its square summed over millions of poses stays finite.
MAX_COORDINATE_M = 1e7
# 1e10 s is the year 2286 in Unix time; a stamp beyond it is in nanoseconds or garbage.
MAX_STAMP_S = 1e10
# A rotation matrix's entries lie in [-1, 1]; 10 leaves room for an unnormalised one.
MAX_ROTATION_ENTRY = 10.0
_KITTI_ROTATION = [0, 1, 2, 4, 5, 6, 8, 9, 10]  # the columns of a KITTI line that hold its rotation


def _rows(name: str, text: str, width: int) -> tuple[FloatArray, list[int]]:
    """The numbers of every pose line, and each line's number in the file."""
    rows, numbers = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        tokens = stripped.replace(",", " ").split()
        if len(tokens) != width:
            raise DataError(f"{name}:{number}: expected {width} numbers, got {len(tokens)}")
        try:
            values = [float(t) for t in tokens]
        except ValueError as err:
            raise DataError(f"{name}:{number}: {err}") from None
        if not np.all(np.isfinite(values)):
            raise DataError(f"{name}:{number}: non-finite number")
        rows.append(values)
        numbers.append(number)
    if not rows:
        raise DataError(f"{name}: no poses")
    return np.array(rows), numbers


def _check_range(
    name: str, numbers: list[int], values: FloatArray, limit: float, what: str, unit: str
) -> None:
    """Refuse the first line whose ``values`` (one row per line) hold a magnitude above ``limit``."""
    bad = np.abs(values) > limit
    if np.any(bad):
        row, column = np.argwhere(bad)[0]
        raise DataError(
            f"{name}:{numbers[row]}: {what} {values[row, column]:.6g}{unit} is outside the sane range "
            f"(|{what}| <= {limit:g}{unit})"
        )


def read_tum(source: Source) -> Trajectory:
    """Read a TUM trajectory (``stamp x y z qx qy qz qw`` per line)."""
    name, text = read_text(source, "trajectory")
    rows, numbers = _rows(name, text, 8)
    _check_range(name, numbers, rows[:, :1], MAX_STAMP_S, "stamp", " s")
    _check_range(name, numbers, rows[:, 1:4], MAX_COORDINATE_M, "coordinate", " m")
    if np.any(np.diff(rows[:, 0]) <= 0):
        bad = int(np.flatnonzero(np.diff(rows[:, 0]) <= 0)[0]) + 2
        raise DataError(f"{name}: stamps must increase (pose {bad} is not after the one before)")
    # Scaled by its largest component first: the norm of a quaternion of 1e308s would overflow to inf.
    largest = np.max(np.abs(rows[:, 4:8]), axis=1, keepdims=True)
    scaled = rows[:, 4:8] / np.where(largest > 0.0, largest, 1.0)
    norms = np.linalg.norm(scaled, axis=1)
    if np.any(norms * largest[:, 0] < 1e-9):
        raise DataError(f"{name}: a quaternion has zero length")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(scaled / norms[:, None]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return Trajectory(rows[:, 0].copy(), poses)


def read_kitti(source: Source, times: Source | None = None) -> Trajectory:
    """Read a KITTI trajectory (12 numbers per line); stamps from ``times`` or 0, 1, 2, ..."""
    name, text = read_text(source, "trajectory")
    rows, numbers = _rows(name, text, 12)
    _check_range(name, numbers, rows[:, [3, 7, 11]], MAX_COORDINATE_M, "coordinate", " m")
    _check_range(name, numbers, rows[:, _KITTI_ROTATION], MAX_ROTATION_ENTRY, "rotation entry", "")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    for i in range(len(poses)):
        poses[i, :3, :3] = project_to_rotation(poses[i, :3, :3])
    if times is None:
        stamps = np.arange(len(poses), dtype=float)
    else:
        times_name, times_text = read_text(times, "trajectory")
        times_rows, times_numbers = _rows(times_name, times_text, 1)
        _check_range(times_name, times_numbers, times_rows, MAX_STAMP_S, "stamp", " s")
        stamps = times_rows[:, 0]
        if len(stamps) != len(poses):
            raise DataError(f"{times_name}: {len(stamps)} stamps for {len(poses)} poses in {name}")
    return Trajectory(stamps, poses)


def write_tum(trajectory: Trajectory, target: str | Path | TextIO) -> None:
    """Write a TUM trajectory at full precision."""
    quat = Rotation.from_matrix(trajectory.poses[:, :3, :3]).as_quat()  # x y z w
    buffer = io.StringIO()
    for stamp, pose, q in zip(trajectory.stamps, trajectory.poses, quat, strict=True):
        values = [stamp, *pose[:3, 3], *q]
        buffer.write(" ".join(repr(float(v)) for v in values) + "\n")
    write_text(target, buffer.getvalue())


def write_kitti(trajectory: Trajectory, target: str | Path | TextIO) -> None:
    """Write a KITTI trajectory (the 3x4 top of each pose, row by row) at full precision."""
    buffer = io.StringIO()
    for pose in trajectory.poses:
        buffer.write(" ".join(repr(float(v)) for v in pose[:3, :].reshape(-1)) + "\n")
    write_text(target, buffer.getvalue())
