"""The IMU at rest: an attitude factor (gravity in the body frame) on the node the robot stands at.

An IMU cannot tell rest from constant velocity, so the fusion decides that the robot stands
still (gyro and odometry agree). Once it has stood for a second (``min_ticks`` fused ticks)
without moving off its last node, the mean specific force over that second is the world's "up"
in the body frame; its negation is the measured "down". One such factor per node.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import Edge, EdgeKind
from openlamp.handlers.handler import FactorData, HandlerContext


@dataclass(frozen=True, eq=False)
class StandingStill:
    """The fusion's verdict that the robot stands still at ``stamp`` (made by the robot node)."""

    robot: str
    stamp: float
    key: int
    """The pose node the robot stands at (its last one)."""
    moved_m: float
    """Fused travel since that node."""
    still_ticks: int
    """Consecutive stationary fusion ticks up to ``stamp``."""
    accelerations: FloatArray
    """(N, 3) specific force readings of the last second, base frame."""


class GravityHandler:
    """Turns a StandingStill into an attitude factor on its node (once per node)."""

    def __init__(
        self,
        min_ticks: int = 10,
        min_readings: int = 10,
        max_motion_m: float = 0.01,
        sigma_deg: float = 1.0,
    ) -> None:
        """Require ``min_ticks`` still ticks, ``min_readings`` readings, under ``max_motion_m`` of travel."""
        self.min_ticks = min_ticks
        self.min_readings = min_readings
        self.max_motion_m = max_motion_m
        self.sigma_deg = sigma_deg

    def handle(self, message: StandingStill, context: HandlerContext) -> FactorData:
        """Return the attitude factor, nothing while it is not due, or why the readings were refused."""
        if not context.has_key(message.key):
            return FactorData.reject("unknown node")
        if context.has_edge(EdgeKind.ATTITUDE, (message.key,)):
            return FactorData()  # once per node: the robot stands still for many ticks
        if not message.moved_m <= self.max_motion_m or message.still_ticks < self.min_ticks:
            return FactorData()
        readings = np.asarray(message.accelerations, dtype=float)
        if readings.size == 0:
            return FactorData()
        if readings.ndim != 2 or readings.shape[1] != 3:
            return FactorData.reject("accelerations are not (N, 3)")
        if len(readings) < self.min_readings:
            return FactorData()
        if not np.all(np.isfinite(readings)):
            return FactorData.reject("non-finite specific force")
        down = -np.mean(readings, axis=0)
        norm = float(np.linalg.norm(down))
        if norm < 1e-3:
            return FactorData.reject("no specific force (free fall?)")
        info = np.eye(2) / np.radians(self.sigma_deg) ** 2
        edge = Edge(EdgeKind.ATTITUDE, (message.key,), down / norm, info, stamp=message.stamp, source="imu")
        return FactorData((), (edge,))
