"""A robot with point clouds but no odometry gets openlamp's own lidar odometry, in a replay's stream.

Many recordings hold only the lidar and the IMU. A robot that has sent no odometry message by the
time its first sweep is ``fusion.silence_s`` old (the silence after which the fusion takes a source
for absent) is such a robot: its sweeps and IMU readings from that first sweep on also feed
``frontend.lidar_odometry``, whose ``lidar`` odometry messages join the stream (each follows its
sweep by the IMU readings of the sweep, as a live odometry lags). One log line says so. Robots with
odometry of their own pass through untouched. Should the recording's own ``lidar`` odometry start
later, openlamp's gives way to it (one more log line).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator

from openlamp.core.messages import Imu, Odometry, PointCloud, SensorMessage
from openlamp.frontend.lidar_odometry import LidarOdometryConfig, LidarOdometrySource
from openlamp.nodes.config import RobotConfig

log = logging.getLogger(__name__)


class _Robots:
    """Which robots have odometry of their own, which get openlamp's, and who is still undecided."""

    def __init__(self, config: RobotConfig, odometry: LidarOdometryConfig | None) -> None:
        self.config = config
        self.odometry = odometry
        self.decided: set[str] = set()
        self.own: dict[str, LidarOdometrySource] = {}
        self.waiting: dict[str, list[Imu | PointCloud]] = {}  # from the robot's first sweep on

    def take(self, message: SensorMessage) -> list[Odometry]:
        """Note one message; the odometry messages of openlamp's that it completes."""
        robot = message.robot
        if isinstance(message, Odometry):
            self._odometry_heard(message)
            return []
        if robot not in self.decided and isinstance(message, PointCloud | Imu):
            held = self.waiting.get(robot)
            if held is None and isinstance(message, PointCloud):
                held = self.waiting[robot] = []
            if held is not None:
                held.append(message)
                if message.stamp - held[0].stamp < self.config.fusion.silence_s:
                    return []
                return self._start(robot)
        source = self.own.get(robot)
        if source is not None and isinstance(message, Imu | PointCloud):
            return source.handle(message)
        return []

    def _odometry_heard(self, message: Odometry) -> None:
        robot = message.robot
        self.waiting.pop(robot, None)
        if robot in self.own and message.source == "lidar":
            del self.own[robot]
            log.warning(
                "%s: its recording's own lidar odometry starts at %.3f: openlamp's stops",
                robot,
                message.stamp,
            )
        self.decided.add(robot)

    def _start(self, robot: str) -> list[Odometry]:
        """The robot has no odometry of its own: start openlamp's from its first sweep."""
        self.decided.add(robot)
        held = self.waiting.pop(robot)
        source = self.own[robot] = LidarOdometrySource(
            robot, self.odometry, self.config.T_base_lidar(), self.config.R_base_imu()
        )
        log.warning("%s has point clouds but no odometry: openlamp's own lidar odometry gives it one", robot)
        out: list[Odometry] = []
        for message in held:
            out.extend(source.handle(message))
        return out

    def finish(self) -> list[Odometry]:
        """At the stream's end: start the robots still undecided, and flush every source."""
        out: list[Odometry] = []
        for robot in list(self.waiting):
            out.extend(self._start(robot))
        for source in self.own.values():
            out.extend(source.flush())
        return out


def with_own_lidar_odometry(
    messages: Iterable[SensorMessage],
    config: RobotConfig | None = None,
    odometry: LidarOdometryConfig | None = None,
) -> Iterator[SensorMessage]:
    """The messages, and for each robot with clouds but no odometry, its lidar odometry's messages."""
    robots = _Robots(config or RobotConfig(), odometry)
    for message in messages:
        yield message
        yield from robots.take(message)
    yield from robots.finish()
