"""A spinning multi-beam lidar ray-cast in a World (Velodyne VLP-16 by default, other models by name).

``LIDAR_MODELS`` holds spinning lidars of 16 to 128 beams with their datasheets' beam angles, ranges,
rates and range noise; ``lamp simulate --lidar NAME`` takes one. The default ``LidarConfig()`` is the
simulator's VLP-16 of earlier releases (its 1 cm range noise is less than the datasheet's), kept so
that missions simulated before read the same.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, checked_transform
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.sim.world import World


class LidarConfig(BaseModel):
    """Beam pattern and noise of the lidar (VLP-16 values by default)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    channels: int = Field(16, ge=1)
    vertical_fov_deg: tuple[float, float] = (-15.0, 15.0)
    azimuth_resolution_deg: float = Field(0.2, gt=0.0, le=10.0)
    min_range_m: float = Field(0.5, ge=0.0)
    max_range_m: float = Field(100.0, gt=0.0)
    range_noise_m: float = Field(0.01, ge=0.0)
    """Standard deviation of the range noise (about 3 cm 2-sigma for a VLP-16)."""
    dropout: float = Field(0.01, ge=0.0, lt=1.0)
    """Probability that a return is lost (dark or wet surfaces, grazing angles)."""
    rate_hz: float = Field(10.0, gt=0.0)
    """Rotation rate: a sweep lasts 1 / rate_hz, and the sensor moves meanwhile."""
    beam_elevations_deg: tuple[float, ...] | None = None
    """Each beam's elevation, lowest first, for sensors whose beams are not evenly spaced (None: evenly
    over ``vertical_fov_deg``)."""

    @model_validator(mode="after")
    def _elevations_fit(self) -> LidarConfig:
        beams = self.beam_elevations_deg
        if beams is None:
            return self
        if len(beams) != self.channels:
            raise ValueError(f"beam_elevations_deg has {len(beams)} angles for {self.channels} channels")
        if any(not -90.0 <= b <= 90.0 for b in beams) or any(b >= c for b, c in itertools.pairwise(beams)):
            raise ValueError("beam_elevations_deg must rise strictly, within -90 to 90 deg")
        if (beams[0], beams[-1]) != tuple(self.vertical_fov_deg):
            raise ValueError(f"beam_elevations_deg spans {beams[0]} to {beams[-1]} deg, not vertical_fov_deg")
        return self


# Velodyne VLP-32C beam elevations (its user manual's laser table, sorted): dense around the horizon.
_VLP32C_ELEVATIONS_DEG = (
    -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0,
    -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333, 1.667,
    2.333, 3.333, 4.667, 7.0, 10.333, 15.0,
)  # fmt: skip

LIDAR_MODELS: dict[str, LidarConfig] = {
    # 16 beams over +-15 deg, 0.2 deg at 10 Hz, 100 m, +-3 cm typical (taken as 2 sigma).
    "vlp16": LidarConfig(range_noise_m=0.015),
    # 32 beams from -25 to +15 deg, densest at the horizon; 0.2 deg at 10 Hz, 200 m, +-3 cm.
    "vlp32c": LidarConfig(
        channels=32,
        vertical_fov_deg=(-25.0, 15.0),
        beam_elevations_deg=_VLP32C_ELEVATIONS_DEG,
        max_range_m=200.0,
        range_noise_m=0.015,
    ),
    # Ouster OS1-64 (first generation, as in the Newer College recordings): 64 even beams over 33.2 deg,
    # 1024 columns at 10 Hz, 120 m, 0.5 m minimum, +-3 cm.
    "os1-64": LidarConfig(
        channels=64,
        vertical_fov_deg=(-16.6, 16.6),
        azimuth_resolution_deg=360.0 / 1024,
        min_range_m=0.5,
        max_range_m=120.0,
        range_noise_m=0.015,
    ),
    # Ouster OS0-128: 128 even beams over 90 deg, 1024 columns at 10 Hz, 50 m, 0.3 m minimum, +-3 cm.
    "os0-128": LidarConfig(
        channels=128,
        vertical_fov_deg=(-45.0, 45.0),
        azimuth_resolution_deg=360.0 / 1024,
        min_range_m=0.3,
        max_range_m=50.0,
        range_noise_m=0.015,
    ),
}
"""Spinning lidars by name, from their datasheets (``lamp simulate --lidar NAME``)."""


def lidar_model(name: str) -> LidarConfig:
    """The lidar called ``name`` in ``LIDAR_MODELS``; a DataError naming the models for another name."""
    model = LIDAR_MODELS.get(name.lower())
    if model is None:
        raise DataError(f"unknown lidar {name!r}: the models are {', '.join(LIDAR_MODELS)}")
    return model


@dataclass(frozen=True)
class LidarScan:
    """One sweep: points in the sensor frame at their own firing time, ring, azimuth index, firing time
    after the sweep's start, and intensity (higher for surfaces seen head-on and near)."""

    points: np.ndarray  # (N, 3) float32, as a PointCloud2 carries them
    ring: np.ndarray  # (N,) uint16
    azimuth_index: np.ndarray  # (N,) uint32
    time_s: np.ndarray  # (N,) float32
    intensity: np.ndarray  # (N,) float32


def beam_directions(config: LidarConfig) -> tuple[FloatArray, np.ndarray, np.ndarray]:
    """Return unit beam directions in the sensor frame (x forward, z up), with ring and azimuth index."""
    low, high = config.vertical_fov_deg
    if high < low:
        raise DataError(f"vertical field of view {config.vertical_fov_deg} is upside down")
    if config.beam_elevations_deg is not None:
        elevation = np.radians(np.asarray(config.beam_elevations_deg, dtype=float))
    elif config.channels > 1:
        elevation = np.radians(np.linspace(low, high, config.channels))
    else:
        elevation = np.radians([low])
    azimuths = np.radians(np.arange(0.0, 360.0, config.azimuth_resolution_deg))
    el, az = np.meshgrid(elevation, azimuths, indexing="ij")
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(config.channels, dtype=np.uint16), azimuths.size)
    azimuth_index = np.tile(np.arange(azimuths.size, dtype=np.uint32), config.channels)
    return dirs, ring, azimuth_index


@lru_cache(maxsize=8)
def _beams(config: LidarConfig) -> tuple[FloatArray, np.ndarray, np.ndarray]:
    """The beam pattern, computed once per configuration (it is the same for every sweep)."""
    return beam_directions(config)


def simulate_scan(
    world: World, T_world_sensor: FloatArray, config: LidarConfig, rng: np.random.Generator
) -> LidarScan:
    """Cast one sweep and return the noisy returns, each in the sensor frame at its firing time.

    ``T_world_sensor`` is one 4x4 pose (a sensor at rest) or one pose per azimuth column, shape
    (columns, 4, 4), for a sensor that moves during the sweep (see ``sweep_poses``).
    """
    dirs, ring, azimuth = _beams(config)
    columns = int(azimuth.max()) + 1
    poses = np.asarray(T_world_sensor, dtype=float)
    if poses.shape == (4, 4):
        poses = np.broadcast_to(checked_transform(poses, "T_world_sensor"), (columns, 4, 4))
    elif poses.shape == (columns, 4, 4):
        if not np.all(np.isfinite(poses)):
            raise DataError("T_world_sensor holds non-finite values")
    else:
        raise DataError(f"T_world_sensor must be 4x4 or ({columns}, 4, 4), got shape {poses.shape}")
    # Rays are stored ring by ring, each ring one azimuth column after the other.
    grid = dirs.reshape(config.channels, columns, 3)
    world_dirs = np.matmul(poses[None, :, :3, :3], grid[..., None])[..., 0].reshape(-1, 3)
    origins = np.broadcast_to(poses[None, :, :3, 3], grid.shape).reshape(-1, 3)
    ranges, faces = world.raycast_faces(origins, world_dirs, config.max_range_m)
    keep = np.isfinite(ranges) & (ranges >= config.min_range_m)
    if config.dropout > 0:
        keep &= rng.random(ranges.size) >= config.dropout
    noisy = (
        ranges[keep] + rng.normal(0.0, config.range_noise_m, int(keep.sum()))
        if config.range_noise_m
        else ranges[keep]
    )
    points = (dirs[keep] * noisy[:, None]).astype(np.float32)
    normals = np.asarray(world.mesh.face_normals)[faces[keep]]
    incidence = np.abs(np.einsum("ij,ij->i", normals, world_dirs[keep]))
    intensity = (100.0 * incidence / (1.0 + ranges[keep] / 20.0)).astype(np.float32)
    time_s = (azimuth[keep] / (columns * config.rate_hz)).astype(np.float32)
    return LidarScan(points, ring[keep], azimuth[keep], time_s, intensity)


def sweep_poses(
    trajectory: Trajectory, start_s: float, T_base_sensor: FloatArray, config: LidarConfig
) -> FloatArray:
    """Return the sensor pose at each azimuth column of the sweep that starts at ``start_s``."""
    columns = np.arange(0.0, 360.0, config.azimuth_resolution_deg).size
    times = start_s + np.arange(columns) / (columns * config.rate_hz)
    base = lie.interpolate(trajectory.stamps, trajectory.poses, times)
    return np.asarray(base @ np.asarray(T_base_sensor, dtype=float), dtype=float)
