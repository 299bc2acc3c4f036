"""A replay of robots with point clouds but no odometry topic: openlamp's own lidar odometry drives them."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from openlamp.core.messages import Imu, Odometry, PointCloud, SensorMessage
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.runtime.own_odometry import with_own_lidar_odometry
from openlamp.runtime.replay import MissionReplay, replay_mission
from openlamp.sim.lidar import LidarConfig
from openlamp.sim.mission import Mission, MissionConfig, simulate_mission
from openlamp.sim.world import TunnelConfig, procedural_tunnels

# Two robots from one gate for 80 s, every sweep recorded (a real bag's lidar topic), no odometry.
FULL_RATE = MissionConfig(
    robots=2,
    duration_s=80,
    seed=4,
    lidar=LidarConfig(azimuth_resolution_deg=0.5),
    full_rate=True,
    artifacts=0,
)


@pytest.fixture(scope="module")
def mission() -> Mission:
    return simulate_mission(FULL_RATE, procedural_tunnels(TunnelConfig(), FULL_RATE.seed))


@pytest.fixture(scope="module")
def without_odometry(mission: Mission) -> list[SensorMessage]:
    return [m for m in mission.messages(workers=0) if not isinstance(m, Odometry)]


@pytest.fixture(scope="module")
def replayed(without_odometry: list[SensorMessage]) -> MissionReplay:
    return replay_mission(without_odometry)


def test_robots_with_odometry_pass_through_untouched() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-5, 5, (200, 3)).astype(np.float32)
    cloud = PointCloud(
        "a", 1.0, points, np.zeros(200, np.float32), np.zeros(200, np.uint16), np.zeros(200, np.float32)
    )
    odometry = Odometry("a", 0.9, "wheel", np.eye(4), np.zeros((6, 6)))
    imu = Imu("a", 1.6, np.zeros(3), np.array([0.0, 0.0, 9.81]))
    stream: list[SensorMessage] = [odometry, cloud, imu]
    assert list(with_own_lidar_odometry(stream)) == stream


@pytest.mark.slow
def test_a_mission_without_odometry_topics_gives_a_map(mission: Mission, replayed: MissionReplay) -> None:
    # Closures are not asserted: on this full-rate mission the base station accepts none with the
    # simulator's own odometry either (every candidate is refused by its registration checks).
    base = replayed.base
    assert base.map.node_count > 50
    for name, robot in replayed.robots.items():
        truth = Trajectory(mission.robots[name].trajectory.stamps, mission.robots[name].trajectory.poses)
        fused = ate(Trajectory(*base.trajectory(name)), truth, align="none", max_diff_s=0.06).rmse
        own = ate(Trajectory(*robot.odometry_trajectory()), truth, align="none", max_diff_s=0.06).rmse
        travelled = float(np.sum(np.linalg.norm(np.diff(truth.positions, axis=0), axis=1)))
        # The closures do not make it worse, and it stays within 2 % of the distance: twice the 1 %
        # that lidar odometries reach on KITTI (the test of frontend.lidar_odometry), for the gate
        # calibration and the smooth entrance corridor both robots drive.
        assert fused <= own + 0.05, (name, fused, own)
        assert fused < 0.02 * travelled, (name, fused, travelled)


def test_the_replay_says_so_in_one_line_per_robot(
    without_odometry: list[SensorMessage], caplog: pytest.LogCaptureFixture
) -> None:
    first_seconds = [m for m in without_odometry if m.stamp < without_odometry[0].stamp + 2.0]
    with caplog.at_level(logging.WARNING, logger="openlamp.runtime.own_odometry"):
        out = list(with_own_lidar_odometry(first_seconds))
    lines = [r.getMessage() for r in caplog.records if r.name == "openlamp.runtime.own_odometry"]
    assert lines == ["alpha has point clouds but no odometry: openlamp's own lidar odometry gives it one"]
    produced = [m for m in out if isinstance(m, Odometry)]
    assert produced and all(m.source == "lidar" and m.robot == "alpha" for m in produced)
