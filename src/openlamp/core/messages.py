"""The messages that flow into and out of the LAMP nodes: one definition per kind.

Every sensor message names its robot and carries its stamp in seconds. Poses are 4x4 matrices
named ``T_target_source``; covariances are in GTSAM's tangent order (rotation first, then
translation). The ROS codec in ``openlamp.io.ros`` is the only place that knows how these map to
ROS messages (whose pose covariances put translation first), so bags, the simulator and recorded
sessions all speak these types.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import IncrementalGraph
from openlamp.errors import DataError

OdometrySource = Literal["lidar", "visual", "wheel"]
ODOMETRY_SOURCES: tuple[OdometrySource, ...] = ("lidar", "visual", "wheel")


@dataclass(frozen=True, eq=False)
class Odometry:
    """A pose of the robot's base in one odometry source's own frame, with its reported covariance."""

    robot: str
    stamp: float
    source: OdometrySource
    T_odom_base: FloatArray  # 4x4
    covariance: FloatArray  # 6x6 of the pose increment since the previous message, GTSAM order


@dataclass(frozen=True, eq=False)
class Imu:
    """One IMU reading: angular rate (rad/s) and specific force (m/s^2), in the base frame (or in the
    IMU's, which ``RobotConfig.imu_mount`` turns into the base frame)."""

    robot: str
    stamp: float
    gyro: FloatArray  # (3,)
    accel: FloatArray  # (3,)


@dataclass(frozen=True, eq=False)
class PointCloud:
    """One lidar sweep in the sensor frame, as the driver gives it (not motion-compensated).

    ``time_s`` is each point's firing time after ``stamp`` (the start of the sweep), so a front-end
    can undo the motion during the sweep.
    """

    robot: str
    stamp: float
    points: np.ndarray  # (N, 3) float32
    intensity: np.ndarray  # (N,) float32
    ring: np.ndarray  # (N,) uint16
    time_s: np.ndarray  # (N,) float32


@dataclass(frozen=True, eq=False)
class ArtifactDetection:
    """An object of a DARPA class seen at ``position_base`` (metres, base frame); no true identity."""

    robot: str
    stamp: float
    label: str
    position_base: FloatArray  # (3,)
    covariance: FloatArray  # 3x3
    confidence: float = 1.0


@dataclass(frozen=True, eq=False)
class UwbRange:
    """A range from the robot's UWB antenna to a beacon."""

    robot: str
    stamp: float
    beacon_id: str
    range_m: float
    sigma_m: float


@dataclass(frozen=True, eq=False)
class UwbDrop:
    """The robot dropped a beacon; it lies at ``position_base`` in the base frame at ``stamp``."""

    robot: str
    stamp: float
    beacon_id: str
    position_base: FloatArray  # (3,)


@dataclass(frozen=True, eq=False)
class FiducialObservation:
    """The fiducial-gate calibration: the base's pose in the world frame and its covariance."""

    robot: str
    stamp: float
    T_world_base: FloatArray  # 4x4
    covariance: FloatArray  # 6x6, GTSAM order


@dataclass(frozen=True, eq=False)
class TotalStationFix:
    """A total-station measurement of the robot's prism, in the world frame."""

    robot: str
    stamp: float
    position: FloatArray  # (3,)


@dataclass(frozen=True, eq=False)
class LoopSeed:
    """A place recogniser's claim: ``robot`` at ``stamp`` is where ``other_robot`` was at ``other_stamp``."""

    robot: str
    stamp: float
    other_robot: str
    other_stamp: float
    score: float = 1.0


SensorMessage = (
    Odometry
    | Imu
    | PointCloud
    | ArtifactDetection
    | UwbRange
    | UwbDrop
    | FiducialObservation
    | TotalStationFix
    | LoopSeed
)


# ---- out of the robot -------------------------------------------------------------------------
@dataclass(frozen=True)
class MatchQuality:
    """How well two registered scans fit: overlap (both ways, the smaller) and residual share.

    See ``openlamp.loop_closure.match_reference``."""

    overlap: float
    residual: float
    inlier_m: float

    def __post_init__(self) -> None:
        """Refuse numbers outside their range (a share is in [0, 1], a distance positive)."""
        if not (0.0 <= self.overlap <= 1.0 and 0.0 <= self.residual <= 1.0):
            raise DataError(
                f"a match's overlap and residual must be in [0, 1], got {self.overlap}, {self.residual}"
            )
        if not (math.isfinite(self.inlier_m) and self.inlier_m > 0.0):
            raise DataError(f"a match's inlier distance must be positive, got {self.inlier_m}")


@dataclass(frozen=True)
class KeyedScan:
    """A keyed scan: the filtered sweep of one pose node, in that node's base frame."""

    robot: str
    key: int
    stamp: float
    points: FloatArray  # (N, 3)
    match: MatchQuality | None = None
    """How this scan fitted the robot's previous keyed scan (None: not registered): a true pair, from
    which the base station learns what the robot's true matches look like."""


@dataclass(frozen=True)
class RobotPose:
    """The robot's current pose in the map frame, and the map-to-odom correction."""

    robot: str
    stamp: float
    T_map_base: FloatArray
    T_map_odom: FloatArray


# ---- into the base station --------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class GraphUpdate:
    """A robot's incremental graph: what it added between versions ``since`` and ``version``.

    The two versions are the sequence numbers of the link: the base station merges updates in
    order, ignores repeats, and holds an update that starts past what it has until the gap is filled.
    """

    robot: str
    stamp: float
    increment: IncrementalGraph


@dataclass(frozen=True, eq=False)
class ManualLoopClosure:
    """An operator's claim that two pose nodes are the same place (optionally with their relative pose)."""

    stamp: float
    key: int
    other_key: int
    T_other_key: FloatArray | None = None  # 4x4; None: registration finds it


OperatorAction = Literal["reject", "restore", "ignore_robot", "restore_robot"]


@dataclass(frozen=True, eq=False)
class OperatorCommand:
    """An operator's override: reject or restore the loop closure between two keys, ignore a robot."""

    stamp: float
    action: OperatorAction
    key: int | None = None
    other_key: int | None = None
    robot: str | None = None


# ---- out of the base station ------------------------------------------------------------------
@dataclass(frozen=True)
class Ack:
    """The base station's acknowledgement to ``robot``: it has durably logged every item 1..``upto``
    of that robot's sequenced stream, so the robot may drop them from its outbox."""

    robot: str
    upto: int


BaseMessage = GraphUpdate | ManualLoopClosure | OperatorCommand
