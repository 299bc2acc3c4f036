"""RobotLamp replayed over a small simulated mission: nodes, handlers, loop closures, accuracy."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from openlamp.core.graph import EdgeKind
from openlamp.core.keys import Robot
from openlamp.core.messages import (
    ArtifactDetection,
    FiducialObservation,
    Imu,
    Odometry,
    PointCloud,
    SensorMessage,
    TotalStationFix,
    UwbDrop,
    UwbRange,
)
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.io.ros import BagWriter, read_bag
from openlamp.loop_closure.search import SearchConfig
from openlamp.nodes.config import RobotConfig
from openlamp.nodes.robot import RobotLamp
from openlamp.runtime.replay import replay_robots
from openlamp.sim.mission import Mission


@pytest.fixture(scope="module")
def mission(one_robot_150s: Mission) -> Mission:
    """One robot for 150 s in the procedural tunnels (seed 2)."""
    return one_robot_150s


@pytest.fixture(scope="module")
def bag(one_robot_150s_bag: Path) -> Path:
    """That mission's bag."""
    return one_robot_150s_bag


@pytest.fixture(scope="module")
def replayed(bag: Path) -> RobotLamp:
    nodes, report = replay_robots(read_bag(bag))
    assert list(nodes) == ["alpha"] and report.realtime_factor > 0
    return nodes["alpha"]


def _truth_at(mission: Mission, stamps: np.ndarray) -> np.ndarray:
    from openlamp.core import lie

    t = mission.robots["alpha"].trajectory
    return lie.interpolate(t.stamps, t.poses, stamps)


def test_nodes_come_about_one_spacing_apart_with_odometry_between_them(replayed: RobotLamp, mission) -> None:
    stamps, _ = replayed.node_trajectory()
    truth = _truth_at(mission, stamps)
    steps = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)
    moving = steps > 0.2
    assert moving.sum() > 100
    assert 0.6 < np.median(steps[moving]) < 1.6
    odometry = replayed.graph.edge_ids(EdgeKind.ODOMETRY)
    assert len(odometry) == len(stamps) - 1
    for edge_id in odometry[:20]:
        information = replayed.graph.edge(edge_id).information
        assert np.all(np.linalg.eigvalsh(information) > 0)


def test_the_gate_calibration_is_a_prior_on_the_first_node(replayed: RobotLamp) -> None:
    priors = replayed.graph.edge_ids(EdgeKind.PRIOR)
    assert len(priors) == 1
    assert replayed.graph.edge(priors[0]).keys == (replayed.robot.pose_key(0),)


def test_every_kind_of_handler_added_edges(replayed: RobotLamp) -> None:
    kinds = {e.kind for e in replayed.graph.edges}
    assert {EdgeKind.ODOMETRY, EdgeKind.PRIOR, EdgeKind.LANDMARK, EdgeKind.POSITION_FIX} <= kinds
    assert EdgeKind.ATTITUDE in kinds  # the robot stood still at the gate


def test_each_candidate_is_registered_against_its_targets_local_map(bag: Path, monkeypatch) -> None:
    from openlamp.loop_closure.store import ScanStore

    seen: list[tuple[int, int, list[int]]] = []
    original = ScanStore.verify

    def spy(self, target, source, guess, max_closure_sigma_m=None, around=()):  # type: ignore[no-untyped-def]
        seen.append((target, source, [k for k, _ in around]))
        return original(self, target, source, guess, max_closure_sigma_m, around)

    monkeypatch.setattr(ScanStore, "verify", spy)
    robot = replay_robots(read_bag(bag))[0]["alpha"]
    assert len(seen) == len(robot.loop_closures) > 0
    span = robot.config.gicp.local_map_m
    for target, source, around in seen:
        assert around
        travel = robot.search.travelled
        assert all(abs(travel(k) - travel(target)) <= span for k in around)
        # the map stays as far from the source as it reaches: no odometry neighbour of it in there
        assert all(abs(travel(k) - travel(source)) >= span for k in around)


def test_accepted_loop_closures_are_true(replayed: RobotLamp, mission: Mission) -> None:
    from openlamp.core import lie
    from openlamp.core.geometry import pose_to_matrix

    stamps = {n.key: n.stamp for n in replayed.graph.nodes()}
    accepted = [r for r in replayed.loop_closures if r.accepted]
    for record in accepted:
        edge = replayed.graph.edge(record.edge_id)
        a, b = edge.keys
        truth = _truth_at(mission, np.array([stamps[a], stamps[b]]))
        true_rel = lie.inverse(truth[:1])[0] @ truth[1]
        error = lie.inverse(true_rel[None])[0] @ pose_to_matrix(edge.measurement)
        assert np.linalg.norm(error[:3, 3]) < 1.0
        assert np.degrees(lie.rotation_angle(error[None])[0]) < 5.0


def test_the_optimised_graph_is_no_worse_than_the_fused_odometry(
    replayed: RobotLamp, mission: Mission
) -> None:
    truth = mission.robots["alpha"].trajectory
    stamps, poses = replayed.node_trajectory()
    odometry = Trajectory(*replayed.odometry_trajectory())
    optimised = ate(Trajectory(stamps, poses), truth, align="none", max_diff_s=0.06).rmse
    fused = ate(odometry, truth, align="none", max_diff_s=0.06).rmse
    assert optimised <= fused * 1.1 + 0.05
    assert optimised < 3.0


def test_artifacts_are_landmarks_near_the_true_ones(replayed: RobotLamp, mission: Mission) -> None:
    found = replayed.artifacts()
    assert found
    truth = np.array([a.position for a in mission.artifacts])
    well_seen = [a for a in found if a[3] >= 3]
    assert well_seen
    close = [np.min(np.linalg.norm(truth - a[2], axis=1)) for a in well_seen]
    assert np.median(close) < 2.0


def test_bad_messages_are_counted_and_change_nothing(mission: Mission) -> None:
    # The first 30 s (the stream is in time order: the later sweeps are never cast).
    end = mission.start_s + 30
    clean: list[SensorMessage] = list(
        itertools.takewhile(lambda m: m.stamp < end, mission.messages(workers=0))
    )

    def run(messages: list[SensorMessage]) -> RobotLamp:
        robot = RobotLamp(Robot("alpha", "a", "A"))
        for m in messages:
            robot.handle(m)
            robot.step(m.stamp)
        robot.finish()
        return robot

    good = run(clean)
    bad = list(clean)
    first = next(m for m in clean if isinstance(m, Odometry))
    bad.insert(100, Odometry("alpha", first.stamp + 5.0, "lidar", np.full((4, 4), np.nan), first.covariance))
    bad.insert(200, Odometry("bravo", first.stamp + 6.0, "lidar", first.T_odom_base, first.covariance))
    bad.insert(
        300, ArtifactDetection("alpha", first.stamp + 7.0, "drill", np.array([np.nan, 0, 0]), np.eye(3))
    )
    # One bad message for every handler, well after the first node.
    t = first.stamp + 20.0
    bad += [
        ArtifactDetection("alpha", t, "drill", np.ones(3), -np.eye(3)),
        UwbDrop("alpha", t + 0.1, "beacon_9", np.array([0.0, np.inf, 0.0])),
        UwbRange("alpha", t + 0.2, "beacon_77", 4.0, 0.1),
        TotalStationFix("alpha", t + 0.3, np.array([1.0, np.nan, 0.0])),
        FiducialObservation("alpha", t + 0.4, np.full((4, 4), np.nan), np.eye(6)),
    ]
    bad.sort(key=lambda m: m.stamp)
    noisy = run(bad)
    reasons = " ".join(noisy.counters.rejected)
    assert "robot 'bravo'" in reasons and "non-finite" in reasons
    rejected = noisy.counters.rejected
    for reason in (
        "ArtifactDetection: non-finite position or covariance",
        "ArtifactDetection: covariance is not symmetric positive semi-definite",
        "UwbDrop: non-finite position",
        "UwbRange: beacon not dropped (yet) in this graph",
        "TotalStationFix: non-finite position",
        "FiducialObservation: non-finite pose or covariance",
    ):
        assert rejected[reason] == good.counters.rejected[reason] + 1, reason
    assert len(noisy.graph) == len(good.graph)
    a, b = noisy.node_trajectory()[1], good.node_trajectory()[1]
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_a_robot_can_refuse_degenerate_registrations_like_the_base_station(
    replayed: RobotLamp, bag: Path
) -> None:
    def widest(robot: RobotLamp) -> float:
        """The largest translation sigma of any accepted closure edge."""
        sigmas = [0.0]
        for record in robot.loop_closures:
            if record.accepted and record.edge_id is not None:
                covariance = np.linalg.inv(robot.graph.edge(record.edge_id).information)
                sigmas.append(float(np.sqrt(np.linalg.eigvalsh(covariance[3:, 3:]).max())))
        return max(sigmas)

    nodes, _ = replay_robots(read_bag(bag), config=RobotConfig(max_closure_sigma_m=0.5))
    strict = nodes["alpha"]
    permissive = replay_robots(read_bag(bag), config=RobotConfig(max_closure_sigma_m=None))[0]["alpha"]
    assert widest(strict) <= 0.5 < widest(permissive)  # with no refusal a stretchy corridor closure stays
    assert widest(replayed) <= RobotConfig().max_closure_sigma_m  # the default: 0.5 m, as the base
    assert any("degenerate" in r.reason for r in strict.loop_closures if not r.accepted)

    # With degenerate refusals settling the place, the robot waits as after a closure.
    config = RobotConfig(max_closure_sigma_m=0.5, search=SearchConfig(degenerate_settles=True))
    settled = replay_robots(read_bag(bag), config=config)[0]["alpha"]
    assert widest(settled) <= 0.5
    travel = {n.key: n.travelled_m for n in settled._nodes}
    radius = [r for r in settled.loop_closures if r.proposed_by == "radius"]
    settling = [r for r in radius if r.accepted or "degenerate" in r.reason]
    assert any("degenerate" in r.reason for r in settling)
    for record in settling:
        wait = [
            r for r in radius if 0.0 < travel[r.key] - travel[record.key] <= config.search.reclose_distance_m
        ]
        assert not wait, (record, wait[:3])
    assert len(radius) < len([r for r in strict.loop_closures if r.proposed_by == "radius"])


MOUNT = (0.35, -0.12, 0.45, 2.0, -3.0, 90.0)
"""A lidar mounted 35 cm ahead, 45 cm up and turned a quarter turn (a slight roll and pitch too)."""


@pytest.fixture(scope="module")
def mounted_bag(bag: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The mission's bag with every sweep in the frame of a lidar at ``MOUNT`` (as a real robot's)."""
    T = RobotConfig(lidar_mount=MOUNT).T_base_lidar()
    R, t = T[:3, :3], T[:3, 3]
    out = tmp_path_factory.mktemp("mounted") / "bag"
    with BagWriter(out) as writer:
        for message in read_bag(bag):
            if isinstance(message, PointCloud):
                lidar = (np.asarray(message.points, dtype=np.float64) - t) @ R  # R.T @ (p - t), row-wise
                message = dataclasses.replace(message, points=lidar.astype(np.float32))
            writer.write(message)
    return out


def test_a_mounted_lidar_gives_the_same_robot_once_its_mount_is_set(
    replayed: RobotLamp, mounted_bag: Path, mission: Mission
) -> None:
    nodes, _ = replay_robots(read_bag(mounted_bag), config=RobotConfig(lidar_mount=MOUNT))
    mounted = nodes["alpha"]
    assert mounted.node_keys() == replayed.node_keys()
    # The keyed scans are in the base frame again (to float32 rounding and the voxel grid's choices)
    # and the trajectory is the same to the centimetre.
    for key in replayed.node_keys()[:: max(1, len(replayed.node_keys()) // 10)]:
        want, got = replayed.scans.points(key), mounted.scans.points(key)
        distance, _ = cKDTree(want).query(got)
        assert np.median(distance) < 0.01, key
    _, want = replayed.node_trajectory()
    _, got = mounted.node_trajectory()
    assert np.max(np.linalg.norm(got[:, :3, 3] - want[:, :3, 3], axis=1)) < 0.05
    # Without the mount the scans stay turned a quarter turn from the base: the map and the
    # registrations would be in the wrong frame (the first half of the mission shows it).
    half = 0.5 * (mission.start_s + mission.end_s)
    nodes, _ = replay_robots(itertools.takewhile(lambda m: m.stamp < half, read_bag(mounted_bag)))
    unmounted = nodes["alpha"]
    key = unmounted.node_keys()[len(unmounted.node_keys()) // 2]
    distance, _ = cKDTree(replayed.scans.points(key)).query(unmounted.scans.points(key))
    assert np.median(distance) > 0.2


def test_the_lidar_mount_is_a_rigid_transform_of_finite_numbers() -> None:
    T = RobotConfig(lidar_mount=(1.0, 2.0, 3.0, 0.0, 0.0, 90.0)).T_base_lidar()
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(T[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)  # yaw: x to y
    pitch = RobotConfig(lidar_mount=(0, 0, 0, 0, 90, 0)).T_base_lidar()
    np.testing.assert_allclose(pitch[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_array_equal(RobotConfig().T_base_lidar(), np.eye(4))
    with pytest.raises(ValueError, match="lidar_mount"):
        RobotConfig(lidar_mount=(0, 0, float("nan"), 0, 0, 0))


IMU_MOUNT = (180.0, 0.0, 30.0)
"""An IMU mounted upside down and turned 30 deg."""


def test_an_imu_mounted_upside_down_gives_the_same_robot_once_its_mount_is_set(
    replayed: RobotLamp, bag: Path, tmp_path: Path
) -> None:
    R = RobotConfig(imu_mount=IMU_MOUNT).R_base_imu()
    upside_down = tmp_path / "bag"
    with BagWriter(upside_down) as writer:
        for message in read_bag(bag):
            if isinstance(message, Imu):  # the readings in the IMU's frame: R.T @ v, row-wise
                message = dataclasses.replace(message, gyro=message.gyro @ R, accel=message.accel @ R)
            writer.write(message)
    nodes, _ = replay_robots(read_bag(upside_down), config=RobotConfig(imu_mount=IMU_MOUNT))
    mounted = nodes["alpha"]
    _, want = replayed.node_trajectory()
    _, got = mounted.node_trajectory()
    assert mounted.node_keys() == replayed.node_keys()
    assert np.max(np.linalg.norm(got[:, :3, 3] - want[:, :3, 3], axis=1)) < 1e-3  # rounding only
    assert mounted.fusion.failing_ticks == replayed.fusion.failing_ticks
    # Unmounted, the gyro turns the wrong way and gravity points up: the fusion flags the healthy
    # sources in every turn, and the robot's graph is another one.
    nodes, _ = replay_robots(read_bag(upside_down))
    wrong = nodes["alpha"]
    assert sum(wrong.fusion.failing_ticks.values()) > 2 * sum(replayed.fusion.failing_ticks.values())
