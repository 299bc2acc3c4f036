"""A lidar ray-cast in a World: spinning multi-beam (Velodyne VLP-16 by default) or solid-state.

``LIDAR_MODELS`` holds spinning lidars of 16 to 128 beams with their datasheets' beam angles, ranges,
rates and range noise, and two solid-state ones with a non-repetitive pattern (a Livox Mid-70
rosette, a Livox Mid-360 dome: ``sim.solid_state``); ``lamp simulate --lidar NAME`` takes one. The
default ``LidarConfig()`` is the simulator's VLP-16 of earlier releases (its 1 cm range noise is less
than the datasheet's), kept so that missions simulated before read the same.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, checked_transform
from openlamp.core.ranges import AngleDeg
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.sim import solid_state
from openlamp.sim.world import World

ScanPattern = Literal["spinning", "rosette", "non-repetitive-360"]


class LidarConfig(BaseModel):
    """Beam pattern and noise of the lidar (VLP-16 values by default)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    channels: int = Field(16, ge=1, le=1024)
    vertical_fov_deg: tuple[AngleDeg, AngleDeg] = (-15.0, 15.0)
    azimuth_resolution_deg: float = Field(0.2, gt=0.0, le=10.0)
    min_range_m: float = Field(0.5, ge=0.0, le=10_000.0)
    max_range_m: float = Field(100.0, gt=0.0, le=10_000.0)
    range_noise_m: float = Field(0.01, ge=0.0, le=100.0)
    """Standard deviation of the range noise (about 3 cm 2-sigma for a VLP-16)."""
    dropout: float = Field(0.01, ge=0.0, lt=1.0)
    """Probability that a return is lost (dark or wet surfaces, grazing angles)."""
    rate_hz: float = Field(10.0, gt=0.0, le=1000.0)
    """Rotation rate: a sweep lasts 1 / rate_hz, and the sensor moves meanwhile."""
    beam_elevations_deg: tuple[AngleDeg, ...] | None = None
    """Each beam's elevation, lowest first, for sensors whose beams are not evenly spaced (None: evenly
    over ``vertical_fov_deg``)."""
    pattern: ScanPattern = "spinning"
    """``spinning``: ``channels`` beams turned round in ``azimuth_resolution_deg`` columns. The solid-state
    ones fire ``points_per_s`` one at a time, never twice the same way: ``rosette`` (Livox Mid-70: two
    counter-rotating prisms, a circular field of view round the x axis whose radius is
    ``vertical_fov_deg``'s top) and ``non-repetitive-360`` (Livox Mid-360: ``channels`` lines swinging
    over ``vertical_fov_deg`` while the head turns once a sweep). ``azimuth_resolution_deg`` is a
    spinning lidar's only."""
    points_per_s: float | None = Field(None, gt=0.0, le=1e9)
    """A solid-state lidar's point rate: a sweep holds ``points_per_s / rate_hz`` directions (None for a
    spinning one, whose columns and beams say it)."""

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

    @model_validator(mode="after")
    def _pattern_fits(self) -> LidarConfig:
        if self.pattern == "spinning":
            if self.points_per_s is not None:
                raise ValueError(
                    "points_per_s is for solid-state lidars: a spinning one has columns and beams"
                )
            return self
        if self.points_per_s is None:
            raise ValueError(f"a {self.pattern} lidar needs points_per_s")
        if self.beam_elevations_deg is not None:
            raise ValueError(f"a {self.pattern} lidar has no beam_elevations_deg")
        if self.points_per_s < self.rate_hz:
            raise ValueError(f"points_per_s {self.points_per_s} is less than one point a sweep")
        low, high = self.vertical_fov_deg
        if self.pattern == "rosette" and not (low == -high and 0.0 < high <= 90.0):
            raise ValueError(
                f"a rosette's field of view is a circle: vertical_fov_deg must be (-r, r) with r in (0, 90],"
                f" got {self.vertical_fov_deg}"
            )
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
    # Livox Mid-70, from its datasheet: a non-repetitive rosette (one laser, Risley prisms) looking
    # along x; its angular accuracy (< 0.1 deg) and beam divergence are not modelled.
    "mid70": LidarConfig(
        pattern="rosette",
        channels=1,  # one laser: a single line
        vertical_fov_deg=(-35.2, 35.2),  # 70.4 deg circular field of view
        points_per_s=100_000.0,  # 100,000 points/s, first or strongest return
        rate_hz=10.0,  # its driver's default 10 Hz frames (100 ms)
        min_range_m=0.05,  # minimal detection range 0.05 m
        max_range_m=90.0,  # 90 m at 10 % reflectivity (130 m at 20 %, 260 m at 80 %)
        range_noise_m=0.02,  # range precision 2 cm, 1 sigma at 20 m
    ),
    # Livox Mid-360, from its datasheet: a non-repetitive pattern over 360 deg round and -7 to +52 deg
    # up; its angular precision (< 0.15 deg) is not modelled.
    "mid360": LidarConfig(
        pattern="non-repetitive-360",
        channels=4,  # four laser lines (its driver's line 0 to 3)
        vertical_fov_deg=(-7.0, 52.0),  # vertical field of view -7 to +52 deg, horizontal 360 deg
        points_per_s=200_000.0,  # 200,000 points/s, first return
        rate_hz=10.0,  # frame rate 10 Hz, typical
        min_range_m=0.1,  # close proximity blind zone 0.1 m
        max_range_m=40.0,  # 40 m at 10 % reflectivity (70 m at 80 %)
        range_noise_m=0.02,  # range precision 2 cm, 1 sigma at 10 m (3 cm at 0.2 m)
    ),
}
"""Lidars by name, from their datasheets (``lamp simulate --lidar NAME``): spinning, then solid-state."""


def horizontal_fov_deg(config: LidarConfig) -> float:
    """How wide round the vertical the lidar sees (deg): a rosette's cone, 360 for every other pattern."""
    if config.pattern == "rosette":
        return 2.0 * max(abs(a) for a in config.vertical_fov_deg)
    return 360.0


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
    """Return unit beam directions in the sensor frame (x forward, z up), with ring and azimuth index.

    A solid-state lidar's are those of its first sweep, with its line and sample index (every sweep
    differs: ``solid_state.pattern`` gives any other).
    """
    if config.pattern != "spinning":
        return solid_state.pattern(config, 0)[:3]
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
    world: World, T_world_sensor: FloatArray, config: LidarConfig, rng: np.random.Generator, sweep: int = 0
) -> LidarScan:
    """Cast one sweep and return the noisy returns, each in the sensor frame at its firing time.

    ``T_world_sensor`` is one 4x4 pose (a sensor at rest) or one pose per firing time, for a sensor
    that moves during the sweep (see ``sweep_poses``): per azimuth column of a spinning lidar, shape
    (columns, 4, 4), per point of a solid-state one, (points, 4, 4). ``sweep``, the sweeps since the
    sensor started, places a solid-state lidar's sweep in its non-repetitive pattern (a spinning one
    fires the same directions every sweep).
    """
    if config.pattern != "spinning":
        return _solid_state_scan(world, T_world_sensor, config, rng, sweep)
    dirs, ring, azimuth = _beams(config)
    columns = int(azimuth.max()) + 1
    poses = _checked_poses(T_world_sensor, columns)
    # Rays are stored ring by ring, each ring one azimuth column after the other.
    grid = dirs.reshape(config.channels, columns, 3)
    world_dirs = np.matmul(poses[None, :, :3, :3], grid[..., None])[..., 0].reshape(-1, 3)
    origins = np.broadcast_to(poses[None, :, :3, 3], grid.shape).reshape(-1, 3)
    keep, points, intensity = _returns(world, origins, world_dirs, dirs, config, rng)
    time_s = (azimuth[keep] / (columns * config.rate_hz)).astype(np.float32)
    return LidarScan(points, ring[keep], azimuth[keep], time_s, intensity)


def _solid_state_scan(
    world: World, T_world_sensor: FloatArray, config: LidarConfig, rng: np.random.Generator, sweep: int
) -> LidarScan:
    """One sweep of a solid-state lidar: each point cast from the sensor's pose at its own firing time."""
    dirs, line, index, times = solid_state.pattern(config, sweep)
    poses = _checked_poses(T_world_sensor, len(dirs))
    world_dirs = np.matmul(poses[:, :3, :3], dirs[..., None])[..., 0]
    keep, points, intensity = _returns(world, poses[:, :3, 3], world_dirs, dirs, config, rng)
    return LidarScan(points, line[keep], index[keep], times[keep].astype(np.float32), intensity)


def _checked_poses(T_world_sensor: FloatArray, count: int) -> FloatArray:
    """One finite pose per firing time: ``count`` of them, or one for all (a sensor at rest)."""
    poses = np.asarray(T_world_sensor, dtype=float)
    if poses.shape == (4, 4):
        return np.broadcast_to(checked_transform(poses, "T_world_sensor"), (count, 4, 4))
    if poses.shape != (count, 4, 4):
        raise DataError(f"T_world_sensor must be 4x4 or ({count}, 4, 4), got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise DataError("T_world_sensor holds non-finite values")
    return poses


def _returns(
    world: World,
    origins: FloatArray,
    world_dirs: FloatArray,
    dirs: FloatArray,
    config: LidarConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast the rays; return which returned, their noisy points in the sensor frame, and intensities."""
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
    return keep, points, intensity


def sweep_poses(
    trajectory: Trajectory, start_s: float, T_base_sensor: FloatArray, config: LidarConfig
) -> FloatArray:
    """Return the sensor pose at each firing time of the sweep that starts at ``start_s``.

    One pose per azimuth column of a spinning lidar, one per point of a solid-state one.
    """
    if config.pattern == "spinning":
        columns = np.arange(0.0, 360.0, config.azimuth_resolution_deg).size
        times = start_s + np.arange(columns) / (columns * config.rate_hz)
    else:
        times = start_s + solid_state.firing_times(config)
    base = lie.interpolate(trajectory.stamps, trajectory.poses, times)
    return np.asarray(base @ np.asarray(T_base_sensor, dtype=float), dtype=float)
