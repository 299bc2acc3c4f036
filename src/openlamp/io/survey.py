"""Survey files: total-station measurements (CSV), the resected station and map-to-world poses (YAML).

Every CSV names each row by ``id`` and gives the station's measurement either as ``sx,sy,sz``
(station frame) or as ``range_m,horizontal_deg,vertical_deg``; when both are present, the polar
columns are used. Prisms add ``x,y,z`` (surveyed, world), map tags ``mx,my,mz`` (known, map frame).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from openlamp.core.geometry import FloatArray, pose_yaml
from openlamp.core.surveying import DEFAULT_SIGMA_M, Conversion, MapCalibration, Resection, polar_to_xyz
from openlamp.errors import DataError
from openlamp.io.files import read_text, write_text

XYZ_COLUMNS = ("sx", "sy", "sz")
POLAR_COLUMNS = ("range_m", "horizontal_deg", "vertical_deg")
MAX_RANGE_M = 10_000.0
"""The longest total-station range read (m): a prism is a few kilometres away at the very most."""
CARRIED_COLUMNS = ("stamp", "robot")  # copied unchanged from the measurements to the converted file
_STATION_HINT = "either sx,sy,sz or range_m,horizontal_deg,vertical_deg"


@dataclass(frozen=True)
class Measurements:
    """Station measurements to convert: ids, station-frame xyz and the carried-through columns."""

    ids: tuple[str, ...]
    station_xyz: FloatArray  # (N, 3) metres
    carried: dict[str, tuple[str, ...]]  # column name -> its values, as read


def _read_rows(
    source: str | Path, what: str, known: tuple[str, ...], unique: bool
) -> tuple[str, list[str], list[tuple[int, dict[str, Any]]], bool]:
    """Name, columns, numbered rows and polar-or-not of a survey CSV; DataError on a wrong layout."""
    name, text = read_text(source, what)
    reader = csv.DictReader(io.StringIO(text))
    fields = list(reader.fieldnames or ())
    columns = set(fields)
    polar = set(POLAR_COLUMNS) <= columns
    if not {"id", *known} <= columns or not (polar or set(XYZ_COLUMNS) <= columns):
        expected = ",".join(("id", *known))
        raise DataError(f"{name}: expected columns {expected} and {_STATION_HINT}; got {','.join(fields)}")
    rows = list(enumerate(reader, start=2))
    if not rows:
        raise DataError(f"{name}: no rows under the header")
    ids = []
    for line, row in rows:
        if not row["id"]:
            raise DataError(f"{name}:{line}: the id is empty")
        ids.append(row["id"])
    if unique and len(set(ids)) != len(ids):
        twice = sorted({i for i in ids if ids.count(i) > 1})
        raise DataError(f"{name}: the id(s) {', '.join(twice)} appear more than once")
    return name, fields, rows, polar


def _numbers(name: str, line: int, row: Mapping[str, Any], columns: tuple[str, ...]) -> list[float]:
    """The finite numbers in ``columns`` of one row; DataError naming the line otherwise."""
    try:
        values = [float(row[c]) for c in columns]
    except (TypeError, ValueError):
        raise DataError(f"{name}:{line}: a coordinate or angle is missing or not a number") from None
    if not all(math.isfinite(v) for v in values):
        raise DataError(f"{name}:{line}: a coordinate or angle is NaN or infinite")
    return values


def _station_xyz(name: str, line: int, row: Mapping[str, Any], polar: bool) -> list[float]:
    """One row's station-frame measurement in metres."""
    if not polar:
        return _numbers(name, line, row, XYZ_COLUMNS)
    r, h, v = _numbers(name, line, row, POLAR_COLUMNS)
    if not 0.0 <= r <= MAX_RANGE_M:
        raise DataError(f"{name}:{line}: range_m = {r:g} m is out of range (allowed: 0 to {MAX_RANGE_M:g} m)")
    for column, angle in (("horizontal_deg", h), ("vertical_deg", v)):
        if abs(angle) > 360.0:
            raise DataError(
                f"{name}:{line}: {column} = {angle:g} deg is out of range (allowed: -360 to 360 deg)"
            )
    xyz: list[float] = polar_to_xyz(np.array(r), np.radians(np.array(h)), np.radians(np.array(v))).tolist()
    return xyz


def _read_known(
    source: str | Path, what: str, known: tuple[str, str, str]
) -> tuple[tuple[str, ...], FloatArray, FloatArray]:
    """Ids, station measurements and known coordinates of a prism or map tag file."""
    name, _, rows, polar = _read_rows(source, what, known, unique=True)
    station = [_station_xyz(name, line, row, polar) for line, row in rows]
    points = [_numbers(name, line, row, known) for line, row in rows]
    return (
        tuple(row["id"] for _, row in rows),
        np.array(station, dtype=float).reshape(-1, 3),
        np.array(points, dtype=float).reshape(-1, 3),
    )


def read_prisms(source: str | Path) -> tuple[tuple[str, ...], FloatArray, FloatArray]:
    """Read ``id,x,y,z`` (surveyed, world) plus ``sx,sy,sz`` or ``range_m,horizontal_deg,vertical_deg``.

    Returns the ids, the station-frame measurements and the world positions.
    """
    return _read_known(source, "prism file", ("x", "y", "z"))


def read_map_tags(source: str | Path) -> tuple[tuple[str, ...], FloatArray, FloatArray]:
    """Read ``id,mx,my,mz`` (known, map frame) plus the station measurement columns.

    Returns the ids, the station-frame measurements and the map positions.
    """
    return _read_known(source, "map tag file", ("mx", "my", "mz"))


def read_measurements(source: str | Path) -> Measurements:
    """Read ``id`` plus the station measurement columns, and ``stamp`` / ``robot`` when present.

    An id may appear more than once (the same point measured again later); rows stay in order.
    """
    name, fields, rows, polar = _read_rows(source, "measurement file", (), unique=False)
    station = [_station_xyz(name, line, row, polar) for line, row in rows]
    carried = {c: tuple(str(row[c] or "") for _, row in rows) for c in fields if c in CARRIED_COLUMNS}
    return Measurements(
        tuple(row["id"] for _, row in rows), np.array(station, dtype=float).reshape(-1, 3), carried
    )


def write_converted(measurements: Measurements, conversion: Conversion, target: str | Path) -> None:
    """Write ``id``, the carried columns, world ``x,y,z`` and ``sigma_m`` of each measurement as CSV."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["id", *measurements.carried, "x", "y", "z", "sigma_m"])
    for i, (name, xyz, sigma) in enumerate(
        zip(measurements.ids, conversion.world, conversion.sigma_m, strict=True)
    ):
        carried = [values[i] for values in measurements.carried.values()]
        writer.writerow([name, *carried, *(repr(float(v)) for v in xyz), repr(float(sigma))])
    write_text(target, out.getvalue())


def _pose_data(
    key: str,
    T: FloatArray,
    covariance: FloatArray,
    sigmas: FloatArray,
    rms_m: float,
    ids: tuple[str, ...],
    residuals: FloatArray,
) -> dict[str, Any]:
    """The YAML mapping of a fitted pose: the pose, its sigmas and covariance, rms and residuals."""
    return {
        key: {**pose_yaml(T), "matrix": [[float(v) for v in row] for row in T]},
        "sigma_rotation_deg": [float(np.degrees(s)) for s in sigmas[:3]],
        "sigma_translation_m": [float(s) for s in sigmas[3:]],
        "rms_m": float(rms_m),
        "residuals_m": {i: [float(v) for v in r] for i, r in zip(ids, residuals, strict=True)},
        # The full matrix, for conversions later; GTSAM order (rotation, translation), right perturbation.
        "covariance": [[float(v) for v in row] for row in covariance],
    }


def write_station(resection: Resection, target: str | Path) -> None:
    """Write the station pose, its uncertainty and every prism's residual as YAML."""
    r = resection
    data = _pose_data(
        "T_world_station", r.T_world_station, r.covariance, r.sigmas, r.rms_m, r.ids, r.residuals
    )
    data["sigma_m"] = float(r.sigma_m)
    header = "# total-station resection (lamp resection): world = T_world_station * station\n"
    write_text(target, header + str(yaml.safe_dump(data, sort_keys=False)))


def write_map_calibration(calibration: MapCalibration, target: str | Path) -> None:
    """Write the map-to-world pose, its uncertainty and every tag's residual as YAML."""
    c = calibration
    data = _pose_data("T_world_map", c.T_world_map, c.covariance, c.sigmas, c.rms_m, c.ids, c.residuals)
    header = "# map calibration (lamp resection --map-tags): world = T_world_map * map\n"
    write_text(target, header + str(yaml.safe_dump(data, sort_keys=False)))


def _array(name: str, value: Any, shape: tuple[int, ...], what: str) -> FloatArray:
    """``value`` as a finite float array of ``shape``; DataError naming ``what`` otherwise."""
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        array = np.zeros(0)
    if array.shape != shape or not np.all(np.isfinite(array)):
        raise DataError(f"{name}: {what} must be {' x '.join(map(str, shape))} finite numbers")
    return array


def read_station(source: str | Path) -> Resection:
    """Read a station file written by ``write_station`` (``lamp resection -o``) back into a Resection.

    Files without ``covariance`` (older ones) get a diagonal one from their sigmas, and without
    ``sigma_m`` the default accuracy.
    """
    name, text = read_text(source, "station file")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        raise DataError(f"{name}: not a YAML file") from None
    pose = data.get("T_world_station") if isinstance(data, dict) else None
    if not isinstance(pose, dict) or "matrix" not in pose:
        raise DataError(
            f"{name}: not a station file (no T_world_station matrix); write one with lamp resection"
        )
    T = _array(name, pose["matrix"], (4, 4), "T_world_station.matrix")
    R = T[:3, :3]
    if (
        not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
        or np.linalg.det(R) < 0
        or not np.allclose(T[3], [0, 0, 0, 1])
    ):
        raise DataError(f"{name}: T_world_station.matrix is not a rigid transform")
    if "covariance" in data:
        covariance = _array(name, data["covariance"], (6, 6), "covariance")
    else:
        rotation = np.radians(_array(name, data.get("sigma_rotation_deg"), (3,), "sigma_rotation_deg"))
        translation = _array(name, data.get("sigma_translation_m"), (3,), "sigma_translation_m")
        covariance = np.diag(np.concatenate([rotation, translation]) ** 2)
    if not np.allclose(covariance, covariance.T, atol=1e-12) or np.any(np.diag(covariance) < 0):
        raise DataError(f"{name}: covariance is not a symmetric covariance matrix")
    residuals = data.get("residuals_m") or {}
    if not isinstance(residuals, dict):
        raise DataError(f"{name}: residuals_m must map each prism id to its 3 residuals")
    ids = tuple(str(i) for i in residuals)
    values = _array(name, list(residuals.values()), (len(ids), 3), "residuals_m") if ids else np.zeros((0, 3))
    rms = float(_array(name, data.get("rms_m", 0.0), (), "rms_m"))
    sigma = float(_array(name, data.get("sigma_m", DEFAULT_SIGMA_M), (), "sigma_m"))
    if sigma <= 0:
        raise DataError(f"{name}: sigma_m must be positive, got {sigma}")
    return Resection(T, values, rms, covariance, ids, sigma)
