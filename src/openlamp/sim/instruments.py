"""The fiducial gate and the total station: how robots and the survey learn the world frame.

At the gate each robot calibrates its start pose against fiducials; the calibration is off by a
small rotation and translation (about 2 deg and 0.1 m by default, 8 deg for the miscalibration test),
and what the robot is told is the calibrated pose with its covariance. A deliberate calibration
error can be set per robot on top of the random one (``GateConfig.yaw_offsets_deg`` and
``translation_offsets_m``: "bravo's calibration is 8 deg off in yaw"); the robot is not told, so
its covariance stays that of the random error. A total station surveyed near the entrance measures
a prism on each robot while it is in line of sight and in reach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial.transform import Rotation

from openlamp.core.geometry import FloatArray, checked_transform
from openlamp.core.noise import pose_covariance
from openlamp.core.ranges import OffsetM
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.sim.world import World


class GateConfig(BaseModel):
    """Error of the fiducial-gate calibration: random (one standard deviation per axis) and per robot."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rotation_error_deg: float = Field(2.0, ge=0.0, le=360.0)
    translation_error_m: float = Field(0.1, ge=0.0, le=1000.0)
    yaw_offsets_deg: tuple[float, ...] = ()
    """Robot i's reported heading is turned by entry i (degrees, counter-clockwise about the world's
    z through its reported start position) on top of the random error; missing entries are 0."""
    translation_offsets_m: tuple[tuple[float, float, float], ...] = ()
    """Robot i's reported start position is shifted by entry i (world frame, metres) on top of the
    random error; missing entries are 0."""

    @model_validator(mode="after")
    def _finite_offsets(self) -> GateConfig:
        """Refuse NaN or infinite offsets (they would poison every pose of the robot's map)."""
        values = [*self.yaw_offsets_deg, *(v for t in self.translation_offsets_m for v in t)]
        if not np.all(np.isfinite(values)):
            raise ValueError("gate calibration offsets must be finite")
        return self

    def offset(self, robot: int) -> FloatArray:
        """Robot ``robot``'s (0-based) deliberate calibration error: a turn about z and a shift, as a 4x4.

        ``calibrate_at_gate`` turns the reported pose about its own position, so a yaw offset alone
        never moves the reported start; it turns the robot's whole map about its start.
        """
        out = np.eye(4)
        if robot < len(self.yaw_offsets_deg):
            out[:3, :3] = Rotation.from_euler("z", self.yaw_offsets_deg[robot], degrees=True).as_matrix()
        if robot < len(self.translation_offsets_m):
            out[:3, 3] = self.translation_offsets_m[robot]
        return out


@dataclass(frozen=True)
class GateCalibration:
    """A robot's true start pose, the calibrated one it is told, and the calibration's covariance."""

    T_world_start_true: FloatArray
    T_world_start_reported: FloatArray
    covariance: FloatArray  # 6x6, GTSAM order


def calibrate_at_gate(
    T_world_start: FloatArray, config: GateConfig, rng: np.random.Generator, robot: int = 0
) -> GateCalibration:
    """Return the fiducial calibration of robot number ``robot`` (0-based) that starts at ``T_world_start``.

    The reported pose is the true one with the random error, then turned by the robot's yaw offset
    about its own position and shifted by its translation offset (``GateConfig``). With no random
    error the reported heading is the true one turned by the offset and the reported position the
    true one plus the shift. The offsets use no random numbers: the random error is drawn the same.
    """
    true = checked_transform(T_world_start, "T_world_start")
    sigma_r = np.radians(config.rotation_error_deg)
    error = np.eye(4)
    error[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, sigma_r, 3)).as_matrix()
    error[:3, 3] = rng.normal(0.0, config.translation_error_m, 3)
    reported = true @ error
    if robot < len(config.yaw_offsets_deg) or robot < len(config.translation_offsets_m):
        # Only then: without offsets the pose stays bit for bit what it was (x + 0.0 turns -0.0 to 0.0).
        offset = config.offset(robot)
        reported = reported.copy()
        reported[:3, :3] = offset[:3, :3] @ reported[:3, :3]
        reported[:3, 3] = reported[:3, 3] + offset[:3, 3]
    covariance = pose_covariance(3, max(sigma_r, 1e-6), max(config.translation_error_m, 1e-6))
    return GateCalibration(true, reported, covariance)


class TotalStationConfig(BaseModel):
    """Where the station stands and how well it measures a prism."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    offset_from_gate_m: tuple[OffsetM, OffsetM] = (0.5, 0.0)
    """Where it stands, from the gate, inside the entrance (x along the corridor)."""
    height_m: float = Field(1.5, gt=0.0, le=1000.0)
    max_range_m: float = Field(150.0, gt=0.0, le=100_000.0)
    noise_m: float = Field(0.005, ge=0.0, le=1000.0)
    rate_hz: float = Field(1.0, gt=0.0, le=10_000.0)
    prism_height_m: float = Field(0.4, ge=0.0, le=1000.0)
    """Prism above the robot's base frame."""


def station_position(world: World, config: TotalStationConfig) -> FloatArray:
    """Return the surveyed position of the total station in the world frame."""
    if world.floor_z is None:
        raise DataError("the total station stands in a procedural world (it needs the gate and a floor)")
    xy = np.asarray(world.gate_xy) + np.asarray(config.offset_from_gate_m)
    return np.array([xy[0], xy[1], float(world.floor_z(xy[None])[0]) + config.height_m])


@dataclass(frozen=True)
class PrismFix:
    """A total-station measurement of a robot's prism in the world frame."""

    robot: str
    stamp: float
    position: FloatArray


def total_station_fixes(
    world: World, robot: str, route: Trajectory, config: TotalStationConfig, rng: np.random.Generator
) -> list[PrismFix]:
    """Return the fixes of ``robot``'s prism while it is in line of sight of the station."""
    station = station_position(world, config)
    period = 1.0 / config.rate_hz
    fixes = []
    next_time = route.stamps[0]
    for stamp, pose in zip(route.stamps, route.poses, strict=True):
        if stamp < next_time:
            continue
        next_time = stamp + period
        prism = pose[:3, 3] + pose[:3, 2] * config.prism_height_m
        offset = prism - station
        distance = float(np.linalg.norm(offset))
        if distance > config.max_range_m or distance < 1e-6:
            continue
        if not world.line_of_sight(station, prism):
            continue
        fixes.append(PrismFix(robot, float(stamp), prism + rng.normal(0.0, config.noise_m, 3)))
    return fixes
