"""A spinning multi-beam lidar ray-cast in a World (Velodyne VLP-16 by default)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core.geometry import FloatArray, checked_transform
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


@dataclass(frozen=True)
class LidarScan:
    """One sweep: points in the sensor frame, their ring (channel) and azimuth index."""

    points: np.ndarray  # (N, 3) float32, as a PointCloud2 carries them
    ring: np.ndarray  # (N,) uint16
    azimuth_index: np.ndarray  # (N,) uint32


def beam_directions(config: LidarConfig) -> tuple[FloatArray, np.ndarray, np.ndarray]:
    """Return unit beam directions in the sensor frame (x forward, z up), with ring and azimuth index."""
    low, high = config.vertical_fov_deg
    if high < low:
        raise DataError(f"vertical field of view {config.vertical_fov_deg} is upside down")
    elevation = (
        np.radians(np.linspace(low, high, config.channels)) if config.channels > 1 else np.radians([low])
    )
    azimuths = np.radians(np.arange(0.0, 360.0, config.azimuth_resolution_deg))
    el, az = np.meshgrid(elevation, azimuths, indexing="ij")
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(config.channels, dtype=np.uint16), azimuths.size)
    azimuth_index = np.tile(np.arange(azimuths.size, dtype=np.uint32), config.channels)
    return dirs, ring, azimuth_index


def simulate_scan(
    world: World, T_world_sensor: FloatArray, config: LidarConfig, rng: np.random.Generator
) -> LidarScan:
    """Cast one sweep from ``T_world_sensor`` (4x4) and return the noisy returns in the sensor frame."""
    pose = checked_transform(T_world_sensor, "T_world_sensor")
    dirs, ring, azimuth = beam_directions(config)
    world_dirs = dirs @ pose[:3, :3].T
    ranges = world.raycast(pose[:3, 3][None, :], world_dirs, config.max_range_m)
    keep = np.isfinite(ranges) & (ranges >= config.min_range_m)
    if config.dropout > 0:
        keep &= rng.random(ranges.size) >= config.dropout
    noisy = (
        ranges[keep] + rng.normal(0.0, config.range_noise_m, int(keep.sum()))
        if config.range_noise_m
        else ranges[keep]
    )
    points = (dirs[keep] * noisy[:, None]).astype(np.float32)
    return LidarScan(points, ring[keep], azimuth[keep])
