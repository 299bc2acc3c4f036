"""A run's artifact list (``artifacts.csv``) read back."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError
from openlamp.io.files import read_text


def read_artifacts(source: str | Path) -> list[tuple[str, str, FloatArray, float]]:
    """Read a run's artifacts.csv: (id, class, xyz, sigma_m) per artifact; DataError on a bad row."""
    name, text = read_text(source, "artifact list")
    reader = csv.DictReader(io.StringIO(text))
    needed = ("id", "class", "x", "y", "z", "sigma_m")
    missing = [c for c in needed if c not in (reader.fieldnames or [])]
    if missing:
        raise DataError(f"{name}: no column {', '.join(missing)}")
    out = []
    for line, row in enumerate(reader, start=2):
        try:
            xyz = np.array([float(row[c]) for c in ("x", "y", "z")])
            sigma = float(row["sigma_m"])
        except (TypeError, ValueError) as err:
            raise DataError(
                f"{name}:{line}: a coordinate or sigma is missing or not a number ({err})"
            ) from None
        if not (np.all(np.isfinite(xyz)) and np.isfinite(sigma)):
            raise DataError(f"{name}:{line}: NaN or infinite value")
        out.append((str(row["id"]), str(row["class"]), xyz, sigma))
    return out
