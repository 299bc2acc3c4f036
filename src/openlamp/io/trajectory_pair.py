"""An estimated and a reference trajectory read together, each as TUM or KITTI (told or guessed)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.io.files import read_text
from openlamp.io.trajectory import read_kitti, read_tum

TRAJECTORY_FORMATS = ("auto", "tum", "kitti")


def trajectory_format(path: Path, fmt: str, times: Path | None) -> str:
    """Return tum or kitti for ``path``: as given, else by suffix, times file or column count."""
    if fmt != "auto":
        return fmt
    if path.suffix.lower() == ".tum":
        return "tum"
    if path.suffix.lower() == ".kitti" or times is not None:
        return "kitti"
    name, text = read_text(path, "trajectory")
    for line in text.splitlines():
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            columns = len(stripped.replace(",", " ").split())
            if columns == 8:
                return "tum"
            if columns == 12:
                return "kitti"
            raise DataError(
                f"{name}: cannot tell the format from {columns} columns (TUM has 8, KITTI 12); use --format"
            )
    raise DataError(f"{name}: no poses")


@dataclass(frozen=True)
class TrajectoryPair:
    """Both trajectories, their formats, and whether their poses are matched by index (no stamps)."""

    est: Trajectory
    ref: Trajectory
    by_index: bool
    formats: dict[str, str]


def read_trajectory_pair(
    est_path: Path, ref_path: Path, fmt: str, est_times: Path | None, ref_times: Path | None
) -> TrajectoryPair:
    """Read both trajectories; a KITTI file takes its stamps from a times file, one stamp a line."""
    loaded = []
    formats: dict[str, str] = {}
    untimed: list[str] = []
    for role, path, times in (("est", est_path, est_times), ("ref", ref_path, ref_times)):
        kind = trajectory_format(path, fmt, times)
        if kind == "tum":
            if times is not None:
                raise DataError(f"--{role}-times is for KITTI files, but {path} is TUM (it has stamps)")
            loaded.append(read_tum(path))
        else:
            loaded.append(read_kitti(path, times))
            if times is None:
                untimed.append(role)
        formats[role] = kind
    if len(untimed) == 1:
        # Index-based stamps of one file cannot be compared with real stamps of the other.
        raise DataError(
            f"the {untimed[0]} KITTI file has no times: give --{untimed[0]}-times (or times for neither)"
        )
    return TrajectoryPair(loaded[0], loaded[1], len(untimed) == 2, formats)
