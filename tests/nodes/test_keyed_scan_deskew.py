"""A keyed scan is deskewed over its whole sweep: the robot waits for odometry past its last firing."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.messages import PointCloud
from openlamp.frontend.scan_filter import filter_scan
from openlamp.nodes.robot import RobotLamp
from openlamp.runtime.replay import replay_robots
from openlamp.runtime.untimed_sweeps import with_sweep_times
from openlamp.sim.lidar import lidar_model
from openlamp.sim.mission import Mission, MissionConfig, simulate_mission
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels


@pytest.fixture(scope="module")
def world() -> World:
    return procedural_tunnels(TunnelConfig(), 4)


@pytest.fixture(scope="module")
def mission(world: World) -> Mission:
    """A VLP-16 robot for 60 s through the tunnels' turns, one sweep a node."""
    return simulate_mission(
        MissionConfig(robots=1, seed=4, lidar=lidar_model("vlp16"), artifacts=0, duration_s=60), world
    )


def _turn_during_sweep_deg(mission: Mission, sweep: PointCloud) -> float:
    """How far the robot truly turned between the sweep's first and last firing."""
    truth = mission.robots["alpha"].trajectory
    ends = np.array([sweep.stamp, sweep.stamp + float(np.max(sweep.time_s))])
    start, end = lie.interpolate(truth.stamps, truth.poses, ends)
    return float(np.degrees(lie.rotation_angle((lie.inverse(start[None])[0] @ end)[None])[0]))


def _off_the_walls_m(world: World, origin: np.ndarray, points: np.ndarray) -> np.ndarray:
    """How far each world point lies from the surface seen from ``origin`` its way (m)."""
    offsets = points - origin
    ranges = np.linalg.norm(offsets, axis=1)
    hit = world.raycast(origin[None], offsets / ranges[:, None], 200.0)
    return np.asarray(np.abs(hit - ranges))


def _off_walls(mission: Mission, world: World, robot: RobotLamp) -> tuple[float, float]:
    """How far the keyed scans of the five nodes whose sweep turned most lie off the walls (median, m),
    and the same sweeps filtered as a keyed scan is but not deskewed."""
    sweeps = {m.stamp: m for m in mission.messages(workers=0) if isinstance(m, PointCloud)}
    keys, stamps = robot.node_keys(), robot.node_trajectory()[0]
    turns = np.array([_turn_during_sweep_deg(mission, sweeps[s]) for s in stamps])
    truth = mission.robots["alpha"].trajectory
    # The nodes whose sweep turned most: left in the frame of the sweep's start, their last
    # firings would be a turn's worth off, and lie off the walls by that angle times their range.
    chosen = np.argsort(turns)[-5:]
    assert turns[chosen].min() > 2.0, turns[chosen]  # the check needs turns to see them
    poses = lie.interpolate(truth.stamps, truth.poses, stamps[chosen])
    off, raw_off = [], []
    for i, T in zip(chosen, poses, strict=True):
        keyed = robot.scans.points(keys[i]) @ T[:3, :3].T + T[:3, 3]
        # The node's sweep as it was measured, filtered as a keyed scan is, not deskewed.
        measured = filter_scan(np.asarray(sweeps[stamps[i]].points, dtype=float), robot.config.scan_filter)
        raw = measured @ T[:3, :3].T + T[:3, 3]
        off.append(_off_the_walls_m(world, T[:3, 3], keyed))
        raw_off.append(_off_the_walls_m(world, T[:3, 3], raw))
    return float(np.median(np.concatenate(off))), float(np.median(np.concatenate(raw_off)))


def test_a_keyed_scan_taken_while_turning_lies_on_the_walls(mission: Mission, world: World) -> None:
    robot: RobotLamp = replay_robots(mission.messages(workers=0))[0]["alpha"]
    keyed_m, raw_m = _off_walls(mission, world, robot)
    # The same sweeps not deskewed are the measure: a keyed scan deskewed over its whole sweep lies
    # far closer (a sweep deskewed only up to its first firing is that sweep, and does not).
    assert keyed_m < 0.2 * raw_m, (keyed_m, raw_m)


def test_sweeps_without_point_times_are_deskewed_by_their_azimuth(mission: Mission, world: World) -> None:
    # As a driver without a time field gives them; the mission keeps one sweep a node, so its clouds'
    # rate is not the sweep's: the duration is set, as a user of such a bag sets it.
    untimed = (
        replace(m, time_s=np.zeros_like(m.time_s)) if isinstance(m, PointCloud) else m
        for m in mission.messages(workers=0)
    )
    robot: RobotLamp = replay_robots(with_sweep_times(untimed, 0.1))[0]["alpha"]
    keyed_m, raw_m = _off_walls(mission, world, robot)
    assert keyed_m < 0.2 * raw_m, (keyed_m, raw_m)
