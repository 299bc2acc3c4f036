"""A mission's ground-truth folder read back: true trajectories (TUM) and artifacts (CSV)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from openlamp.core.records import GroundTruth, Trajectory
from openlamp.errors import DataError
from openlamp.io.files import read_text
from openlamp.io.trajectory import read_tum


def _truth_folder(folder: str | Path) -> Path:
    folder = Path(folder)
    return folder / "ground_truth" if (folder / "ground_truth").is_dir() else folder


def read_true_trajectories(folder: str | Path) -> dict[str, Trajectory]:
    """Every ``<robot>.tum`` of a ground-truth folder (or of a mission folder's ``ground_truth``)."""
    folder = _truth_folder(folder)
    tums = sorted(folder.glob("*.tum"))
    if not tums:
        raise DataError(f"{folder} holds no ground-truth trajectories (*.tum)")
    return {p.stem: read_tum(p) for p in tums}


def read_ground_truth(folder: str | Path) -> GroundTruth:
    """Read the trajectories and artifacts of a mission folder's ground truth."""
    trajectories = read_true_trajectories(folder)
    folder = _truth_folder(folder)
    name, text = read_text(folder / "artifacts.csv", "artifact truth")
    artifacts = []
    reader = csv.DictReader(io.StringIO(text))
    counted = "detections" in (reader.fieldnames or [])
    sightings: dict[str, int] = {}
    for line, row in enumerate(reader, start=2):
        try:
            xyz = np.array([float(row["x"]), float(row["y"]), float(row["z"])])
            if not np.all(np.isfinite(xyz)):
                raise ValueError
            artifacts.append((row["id"], row["class"], xyz))
            if counted:
                count = int(row["detections"])
                if count < 0:
                    raise ValueError
                sightings[row["id"]] = count
        except (KeyError, TypeError, ValueError):
            raise DataError(f"{name}:{line}: expected id,class,x,y,z[,detections]") from None
    return GroundTruth(trajectories, artifacts, sightings if counted else None)
