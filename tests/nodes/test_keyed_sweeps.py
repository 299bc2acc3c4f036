"""Keyed scans gathered from several sweeps: enough returns for a sparse lidar, one sweep for a dense one."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.messages import PointCloud
from openlamp.nodes.config import RobotConfig
from openlamp.nodes.robot import RobotLamp
from openlamp.runtime.replay import replay_robots
from openlamp.sim.lidar import lidar_model
from openlamp.sim.mission import Mission, MissionConfig, simulate_mission
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels

MID70 = lidar_model("mid70")


@pytest.fixture(scope="module")
def world() -> World:
    return procedural_tunnels(TunnelConfig(), 4)


def _mission(world: World, **options: object) -> Mission:
    return simulate_mission(MissionConfig(robots=1, seed=4, lidar=MID70, artifacts=0, **options), world)


@pytest.fixture(scope="module")
def thinned(world: World) -> Mission:
    """A Mid-70 robot for 40 s, recorded thinned: one sweep per metre, turn or idle period."""
    return _mission(world, duration_s=40)


@pytest.fixture(scope="module")
def full_rate(world: World) -> Mission:
    """The same robot for 25 s with every sweep recorded, as a real bag holds them."""
    return _mission(world, duration_s=25, full_rate=True)


@pytest.fixture(scope="module")
def gathered(full_rate: Mission) -> RobotLamp:
    """The full-rate robot replayed with the default settings (never changed by a test)."""
    return _robot(full_rate)


def _robot(mission: Mission, config: RobotConfig | None = None) -> RobotLamp:
    return replay_robots(mission.messages(workers=0), config=config)[0]["alpha"]


def _sweeps(mission: Mission) -> list[PointCloud]:
    return [m for m in mission.messages(workers=0) if isinstance(m, PointCloud)]


def _off_along_rays_m(world: World, origin: np.ndarray, points: np.ndarray) -> np.ndarray:
    """How far each world point lies from the surface seen from ``origin`` its way (m)."""
    offsets = points - origin
    ranges = np.linalg.norm(offsets, axis=1)
    hit = world.raycast(origin[None], offsets / ranges[:, None], 200.0)
    return np.abs(hit - ranges)


def _turned_deg(mission: Mission, stamps: np.ndarray, before_s: float = 0.5) -> np.ndarray:
    """How far the robot turned (true heading) in the ``before_s`` before each stamp."""
    truth = mission.robots["alpha"].trajectory
    now = lie.interpolate(truth.stamps, truth.poses, stamps)
    then = lie.interpolate(truth.stamps, truth.poses, stamps - before_s)
    return np.degrees(lie.rotation_angle(lie.inverse(then) @ now))


def _off_the_walls_m(robot: RobotLamp, mission: Mission, world: World, nodes: int = 6) -> float:
    """The median distance of keyed-scan points, placed by the true node poses, from the world's surfaces.

    At the nodes where the robot turned most while its sweeps were gathered: there a sweep left in
    the wrong frame lies off every wall (moving straight along a corridor, it would slide along it).
    """
    truth = mission.robots["alpha"].trajectory
    keys, stamps = robot.node_keys(), robot.node_trajectory()[0]
    chosen = np.argsort(_turned_deg(mission, stamps))[-nodes:]
    poses = lie.interpolate(truth.stamps, truth.poses, stamps[chosen])
    off = [
        _off_along_rays_m(world, T[:3, 3], robot.scans.points(keys[i]) @ T[:3, :3].T + T[:3, 3])
        for i, T in zip(chosen, poses, strict=True)
    ]
    return float(np.median(np.concatenate(off)))


def test_a_thinned_recording_keeps_each_node_to_its_own_sweep(thinned: Mission) -> None:
    """Sweeps a metre apart, or an idle one seconds before, are not a moment of the node's: none gathered."""
    robot = _robot(thinned)
    assert set(robot.sweeps.gathered) == {1} and len(robot.node_keys()) > 20


def test_a_sparse_lidar_gathers_its_keyed_scans_from_several_sweeps(
    full_rate: Mission, gathered: RobotLamp, world: World
) -> None:
    mission, robot = full_rate, gathered
    scans = sum(robot.sweeps.gathered.values())
    assert scans == len(robot.node_keys()) > 10
    used = sum(n * count for n, count in robot.sweeps.gathered.items())
    assert used <= len(_sweeps(mission))  # no sweep in two keyed scans
    mean = used / scans
    # Ten sweeps a metre: nearly every keyed scan reaches its returns (five Mid-70 sweeps).
    assert mean >= 4.0, robot.sweeps.gathered
    assert robot.sweeps.returns / scans >= 0.9 * RobotConfig().keyed_scan_returns
    # The earlier sweeps are moved into the node's frame: its points lie on the walls as one sweep's do.
    one = _robot(mission, RobotConfig(keyed_scan_max_sweeps=1))
    assert set(one.sweeps.gathered) == {1}
    gathered, alone = _off_the_walls_m(robot, mission, world), _off_the_walls_m(one, mission, world)
    # Within a few centimetres (the odometry between the sweeps, and coarser voxels over a wider view).
    assert gathered < 0.05 and gathered < 3.0 * alone, (gathered, alone)


def test_a_sweep_left_where_the_robot_was_would_smear_the_walls(
    full_rate: Mission, gathered: RobotLamp, world: World
) -> None:
    """The check above can fail: gathered sweeps kept in their own frames lie off the walls."""
    robot = gathered
    truth = full_rate.robots["alpha"].trajectory
    sweeps = _sweeps(full_rate)
    # Five sweeps stacked in their own frames, as if the robot had not moved between them, where it
    # turned most.
    stamps = np.array([s.stamp for s in sweeps])
    index = 4 + int(np.argmax(_turned_deg(full_rate, stamps[4:], 0.4)))
    stacked = np.vstack([np.asarray(s.points, dtype=float) for s in sweeps[index - 4 : index + 1]])
    T = lie.interpolate(truth.stamps, truth.poses, np.array([sweeps[index].stamp]))[0]
    off = _off_along_rays_m(world, T[:3, 3], stacked @ T[:3, :3].T + T[:3, 3])
    smeared, gathered = float(np.median(off)), _off_the_walls_m(robot, full_rate, world)
    assert smeared > 2 * gathered, (smeared, gathered)


def test_a_malformed_earlier_sweep_is_counted_and_the_others_are_gathered(
    full_rate: Mission, gathered: RobotLamp
) -> None:
    messages = list(full_rate.messages(workers=0))
    good = gathered
    clouds = [i for i, m in enumerate(messages) if isinstance(m, PointCloud)]
    broken = messages[clouds[len(clouds) // 2]]
    assert isinstance(broken, PointCloud)
    messages[clouds[len(clouds) // 2]] = PointCloud(
        broken.robot, broken.stamp, broken.points, broken.intensity, broken.ring, broken.time_s[:-1]
    )
    robot = replay_robots(messages)[0]["alpha"]
    assert sum(robot.counters.rejected[k] for k in robot.counters.rejected if "firing times" in k) == 1
    # One sweep lost, no node lost (it was an earlier sweep, or its node took the next sweep).
    assert abs(len(robot.node_keys()) - len(good.node_keys())) <= 1
    assert sum(robot.sweeps.gathered.values()) == len(robot.node_keys())
