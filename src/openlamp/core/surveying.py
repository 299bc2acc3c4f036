"""Total-station results as values: a resected station, a map calibration, converted measurements."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openlamp.core.geometry import FloatArray

DEFAULT_SIGMA_M = 0.003  # a-priori accuracy of one station coordinate when nobody says otherwise


def polar_to_xyz(range_m: FloatArray, horizontal_rad: FloatArray, vertical_rad: FloatArray) -> FloatArray:
    """Station-frame xyz of range / horizontal angle / vertical (elevation) angle measurements."""
    r = np.asarray(range_m, dtype=float)
    h = np.asarray(horizontal_rad, dtype=float)
    v = np.asarray(vertical_rad, dtype=float)
    return np.stack([r * np.cos(v) * np.cos(h), r * np.cos(v) * np.sin(h), r * np.sin(v)], axis=-1)


def sigmas_of(covariance: FloatArray) -> FloatArray:
    """Square roots of a covariance's diagonal (clipped at zero against round-off)."""
    return np.sqrt(np.clip(np.diag(covariance), 0.0, None))


def apply_transform(T: FloatArray, points: FloatArray) -> FloatArray:
    """``T`` applied to (N, 3) or (3,) points."""
    p = np.asarray(points, dtype=float)
    return np.asarray(p @ T[:3, :3].T + T[:3, 3], dtype=float)


@dataclass(frozen=True)
class Resection:
    """The station's pose in the world frame, how well the prisms fit, and its uncertainty."""

    T_world_station: FloatArray
    residuals: FloatArray  # (N, 3) world minus transformed measurement, metres
    rms_m: float
    covariance: FloatArray  # 6x6, GTSAM order (rotation, translation), right perturbation
    ids: tuple[str, ...]
    sigma_m: float = DEFAULT_SIGMA_M  # a-priori accuracy of one station coordinate, kept for conversions

    @property
    def sigmas(self) -> FloatArray:
        """Standard deviations: three rotations (rad), then three translations (m)."""
        return sigmas_of(self.covariance)

    def to_world(self, station_xyz: FloatArray) -> FloatArray:
        """Convert station-frame measurements (N, 3) or (3,) into world coordinates."""
        return apply_transform(self.T_world_station, station_xyz)


@dataclass(frozen=True)
class MapCalibration:
    """``T_world_map`` from tags of known map coordinates, how well they fit, and its uncertainty."""

    T_world_map: FloatArray
    residuals: FloatArray  # (N, 3) world position via the station minus transformed map position, metres
    rms_m: float
    covariance: FloatArray  # 6x6, GTSAM order (rotation, translation), right perturbation
    ids: tuple[str, ...]

    @property
    def sigmas(self) -> FloatArray:
        """Standard deviations: three rotations (rad), then three translations (m)."""
        return sigmas_of(self.covariance)

    def to_world(self, map_xyz: FloatArray) -> FloatArray:
        """Convert map-frame points (N, 3) or (3,) into world coordinates."""
        return apply_transform(self.T_world_map, map_xyz)


@dataclass(frozen=True)
class Conversion:
    """Station measurements in world coordinates, each with its first-order covariance."""

    world: FloatArray  # (N, 3) metres
    covariance: FloatArray  # (N, 3, 3) square metres

    @property
    def sigma_m(self) -> FloatArray:
        """Per point, the standard deviation along its worst direction (sqrt of the largest eigenvalue)."""
        if len(self.covariance) == 0:
            return np.zeros(0)
        largest = np.linalg.eigvalsh(self.covariance)[:, -1]
        return np.asarray(np.sqrt(np.clip(largest, 0.0, None)), dtype=float)
