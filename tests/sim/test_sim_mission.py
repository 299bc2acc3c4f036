"""Whole simulated missions: every topic of every robot, the physics behind them, keyed scans, loop seeds,
determinism (also with sweeps cast in worker processes) and the mission's length and timing."""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
from collections import Counter
from collections.abc import Iterable

import numpy as np
import pytest
from pydantic import ValidationError

from openlamp.core import lie
from openlamp.core.messages import (
    ArtifactDetection,
    FiducialObservation,
    Imu,
    LoopSeed,
    Odometry,
    PointCloud,
    SensorMessage,
    TotalStationFix,
    UwbDrop,
    UwbRange,
)
from openlamp.errors import ConfigError
from openlamp.sim.lidar import LidarConfig
from openlamp.sim.mission import Mission, MissionConfig, simulate_mission
from openlamp.sim.odometry import OdometryConfig
from openlamp.sim.world import TunnelConfig, World, near_featureless, procedural_tunnels

SEED = 3
"""The seed of ``two_robots_240s_seeded``, the mission these tests check, and of its tunnels."""


@pytest.fixture(scope="module")
def mission(two_robots_240s_seeded: Mission) -> Mission:
    """Two robots for 240 s with an eager, error-prone place recogniser (see tests/conftest.py)."""
    assert two_robots_240s_seeded.config.seed == SEED
    return two_robots_240s_seeded


@pytest.fixture(scope="module")
def world(mission: Mission) -> World:
    return mission.world


@pytest.fixture(scope="module")
def messages(mission: Mission) -> list[SensorMessage]:
    return list(mission.messages(workers=0))


def of(messages: Iterable[SensorMessage], kind: type, robot: str) -> list:
    return [m for m in messages if isinstance(m, kind) and m.robot == robot]


def truth_at(mission: Mission, robot: str, stamps: Iterable[float]) -> np.ndarray:
    t = mission.robots[robot].trajectory
    return lie.interpolate(t.stamps, t.poses, np.asarray(list(stamps), dtype=float))


def digest(messages: Iterable[SensorMessage]) -> tuple[str, int]:
    """A hash of every field of every message, in stream order."""
    h = hashlib.sha256()
    count = 0
    for m in messages:
        count += 1
        h.update(type(m).__name__.encode())
        for f in dataclasses.fields(m):
            value = getattr(m, f.name)
            if isinstance(value, np.ndarray):
                h.update(f"{f.name}:{value.dtype.str}:{value.shape}".encode())
                h.update(np.ascontiguousarray(value).tobytes())
            else:
                h.update(f"{f.name}={value!r}".encode())
    return h.hexdigest(), count


def test_messages_come_in_time_order(messages: list[SensorMessage]) -> None:
    stamps = np.array([m.stamp for m in messages])
    assert len(stamps) > 10_000
    assert np.all(np.diff(stamps) >= 0)


def test_every_robot_has_every_topic(mission: Mission, messages: list[SensorMessage]) -> None:
    assert mission.beacons and {b.robot for b in mission.beacons} == set(mission.robots)
    beacons = {b.id: b for b in mission.beacons}
    for name, truth in mission.robots.items():
        mine = [m for m in messages if m.robot == name]
        kinds = Counter(type(m) for m in mine)
        for kind in (Imu, PointCloud, ArtifactDetection, TotalStationFix, UwbRange, UwbDrop, LoopSeed):
            assert kinds[kind] > 0, (name, kind.__name__)
        assert {m.source for m in mine if isinstance(m, Odometry)} == {"lidar", "visual", "wheel"}
        # The fiducial gate: once, at the robot's first stamp, with the calibration it was told.
        (fiducial,) = of(mine, FiducialObservation, name)
        assert fiducial.stamp == truth.trajectory.stamps[0] == min(m.stamp for m in mine)
        np.testing.assert_array_equal(fiducial.T_world_base, truth.calibration.T_world_start_reported)
        drops = of(mine, UwbDrop, name)
        assert sorted(d.beacon_id for d in drops) == sorted(b.id for b in mission.beacons if b.robot == name)
        for drop in drops:  # the drop is where the beacon lies, seen from the robot at that moment
            pose = truth_at(mission, name, [drop.stamp])[0]
            world_position = pose[:3, :3] @ drop.position_base + pose[:3, 3]
            np.testing.assert_allclose(world_position, beacons[drop.beacon_id].position, atol=1e-9)


def test_uwb_ranges_go_to_dropped_beacons_and_are_never_much_short(
    mission: Mission, messages: list[SensorMessage]
) -> None:
    config = mission.config
    beacons = {b.id: b for b in mission.beacons}
    sigma = config.uwb.range_noise_m
    for name in mission.robots:
        ranges = of(messages, UwbRange, name)
        assert all(r.stamp >= beacons[r.beacon_id].stamp for r in ranges)
        positions = truth_at(mission, name, [r.stamp for r in ranges])[:, :3, 3]
        true = np.array(
            [
                np.linalg.norm(beacons[r.beacon_id].position - p)
                for r, p in zip(ranges, positions, strict=True)
            ]
        )
        error = np.array([r.range_m for r in ranges]) - true
        assert true.max() <= config.uwb.radio_range_m
        assert error.min() > -6 * sigma  # non-line-of-sight only makes a range longer
        assert np.median(np.abs(error)) < 3 * sigma  # most are in line of sight
        assert all(r.sigma_m == sigma for r in ranges)


def test_total_station_fixes_are_the_prism_near_the_entrance(
    mission: Mission, world: World, messages: list[SensorMessage]
) -> None:
    config = mission.config
    station = config.total_station
    for name in mission.robots:
        fixes = of(messages, TotalStationFix, name)
        assert len(fixes) > 20
        poses = truth_at(mission, name, [f.stamp for f in fixes])
        prisms = poses[:, :3, 3] + poses[:, :3, 2] * station.prism_height_m
        positions = np.array([f.position for f in fixes])
        assert np.max(np.linalg.norm(positions - prisms, axis=1)) < 6 * station.noise_m
        assert all(world.line_of_sight(mission.station, p) for p in prisms)
        # Only the straight entrance corridor (and the junction it ends in) is in sight of the station.
        assert positions[:, 0].max() < config.tunnels.entrance_length_m + config.tunnels.jitter_m + 15.0
        # ... and the robots do go out of sight (a fix every second would be 1 Hz all the way).
        stamps = mission.robots[name].trajectory.stamps
        assert len(fixes) < 0.9 * (stamps[-1] - stamps[0]) * station.rate_hz
        assert np.mean(near_featureless(positions[:, :2], world.segments)) > 0.7


def test_the_imu_runs_at_100_hz(mission: Mission, messages: list[SensorMessage]) -> None:
    for name, truth in mission.robots.items():
        stamps = np.array([m.stamp for m in of(messages, Imu, name)])
        np.testing.assert_allclose(np.diff(stamps), 0.01, atol=1e-6)
        span = truth.trajectory.stamps[-1] - truth.trajectory.stamps[0]
        assert abs(len(stamps) - 100 * span) <= 2


def test_the_imu_sees_no_more_than_a_few_g_when_a_robot_leaves_the_gate(
    mission: Mission, messages: list[SensorMessage]
) -> None:
    config = mission.config
    for name, truth in mission.robots.items():
        leave = truth.trajectory.stamps[0] + config.dwell_s
        imu = [m for m in of(messages, Imu, name) if leave - 0.5 <= m.stamp <= leave + 0.5]
        assert len(imu) > 90
        assert max(np.linalg.norm(m.accel) for m in imu) < 3 * 9.81, name


def test_the_gyro_stays_within_an_imu_range(mission: Mission, messages: list[SensorMessage]) -> None:
    for name in mission.robots:
        gyro = np.array([m.gyro for m in of(messages, Imu, name)])
        assert np.linalg.norm(gyro, axis=1).max() < np.radians(2000.0), name


def test_odometry_runs_at_its_rate_and_starts_at_identity_in_its_own_frame(
    mission: Mission, messages: list[SensorMessage]
) -> None:
    rates = {"lidar": 10.0, "visual": 20.0, "wheel": 50.0}
    for name in mission.robots:
        for source, rate in rates.items():
            stream = [m for m in of(messages, Odometry, name) if m.source == source]
            np.testing.assert_allclose(np.diff([m.stamp for m in stream]), 1.0 / rate, atol=1e-6)
            np.testing.assert_allclose(stream[0].T_odom_base, np.eye(4), atol=1e-12)
            assert stream[0].stamp == mission.robots[name].trajectory.stamps[0]
            # ... and then it is not the world pose: the first true pose is not the identity.
            assert np.linalg.norm(mission.robots[name].trajectory.poses[0][:3, 3]) > 1.0


def test_noise_free_odometry_composes_back_to_the_ground_truth(mission: Mission, world: World) -> None:
    quiet = {"translation_noise": 0.0, "rotation_noise": 0.0}
    config = mission.config.model_copy(
        update={
            "lidar": LidarConfig(azimuth_resolution_deg=10.0),
            "lidar_odometry": OdometryConfig(kind="lidar", rate_hz=10.0, slip_fraction=(0.0, 0.0), **quiet),
            "visual_odometry": OdometryConfig(
                kind="visual", rate_hz=20.0, loss_per_100m=0.0, scale_drift=0.0, jump_m=0.0, **quiet
            ),
            "wheel_odometry": OdometryConfig(
                kind="wheel", rate_hz=50.0, slip_events_per_100m=0.0, vertical_noise=0.0, **quiet
            ),
        }
    )
    noise_free = simulate_mission(config, world)
    odometry = [m for m in noise_free.messages(workers=0) if isinstance(m, Odometry)]
    checked = 0
    for name, truth in noise_free.robots.items():
        for source in ("lidar", "visual", "wheel"):
            stream = [m for m in odometry if m.robot == name and m.source == source]
            poses = np.array([m.T_odom_base for m in stream])
            # The matrix inverse, not the transpose: the poses are orthonormal to 1e-14 only, and over
            # thousands of steps the transpose's error would add up to 1e-8.
            increments = np.linalg.inv(poses[:-1]) @ poses[1:]
            composed = [truth.trajectory.poses[0]]
            for step in increments:
                composed.append(composed[-1] @ step)
            expected = truth_at(noise_free, name, [m.stamp for m in stream])
            np.testing.assert_allclose(np.array(composed), expected, atol=1e-9)
            checked += len(stream)
        # Only the lidar "fails" (the corridor), and without slip that costs nothing here.
        assert truth.failures["visual"] == [] and truth.failures["wheel"] == []
    assert checked > 15_000


def test_lidar_odometry_slips_in_the_featureless_corridor_and_says_so(
    mission: Mission, world: World, messages: list[SensorMessage]
) -> None:
    for name in mission.robots:
        stream = [m for m in of(messages, Odometry, name) if m.source == "lidar"]
        measured = np.array([m.T_odom_base for m in stream])
        true = truth_at(mission, name, [m.stamp for m in stream])
        inc_measured = lie.inverse(measured[:-1]) @ measured[1:]
        inc_true = lie.inverse(true[:-1]) @ true[1:]
        error = np.linalg.norm(inc_measured[:, :3, 3] - inc_true[:, :3, 3], axis=1)
        dist = np.linalg.norm(inc_true[:, :3, 3], axis=1)
        inside = near_featureless(true[:-1, :2, 3], world.segments)
        moving = dist > 0.05
        assert (inside & moving).sum() > 100 and (~inside & moving).sum() > 100
        per_metre_inside = error[inside].sum() / dist[inside].sum()
        per_metre_outside = error[~inside].sum() / dist[~inside].sum()
        assert per_metre_inside >= 3.0 * per_metre_outside
        # The reported covariance of an increment (GTSAM order: x is index 3) grows along the corridor.
        along = np.array([m.covariance[3, 3] for m in stream[1:]])
        assert np.median(along[inside & moving]) > 10 * np.median(along[~inside & moving])


def test_artifact_detections_need_line_of_sight_and_false_ones_are_rare(
    mission: Mission, world: World, messages: list[SensorMessage]
) -> None:
    config = mission.config
    positions = np.array([a.position for a in mission.artifacts])
    matched = unmatched = right_class = 0
    for name in mission.robots:
        detections = of(messages, ArtifactDetection, name)
        poses = truth_at(mission, name, [d.stamp for d in detections])
        for detection, pose in zip(detections, poses, strict=True):
            seen = pose[:3, :3] @ detection.position_base + pose[:3, 3]
            gaps = np.linalg.norm(positions - seen, axis=1)
            close = np.flatnonzero(gaps <= 1.5)
            if len(close) == 0:
                unmatched += 1
                continue
            matched += 1
            # Artifacts near the routes can lie close together: the noisy position may be nearer to
            # another one than to the artifact seen, but one of those close by must be seeable.
            seeable = [
                int(i)
                for i in close
                if world.line_of_sight(pose[:3, 3], positions[i])
                and np.linalg.norm(positions[i] - pose[:3, 3]) <= config.detector.max_range_m
            ]
            assert seeable, (name, detection.stamp, [mission.artifacts[i].id for i in close])
            artifact = mission.artifacts[min(seeable, key=lambda i: gaps[i])]
            right_class += detection.label == artifact.cls
            np.testing.assert_allclose(detection.covariance, detection.covariance.T)
            assert np.all(np.linalg.eigvalsh(detection.covariance) > 0)
    assert matched > 50
    assert unmatched < 0.1 * matched
    assert right_class > 0.85 * matched


def test_the_time_field_undoes_the_motion_during_a_sweep(
    mission: Mission, world: World, messages: list[SensorMessage]
) -> None:
    config = mission.config
    name = "alpha"
    trajectory = mission.robots[name].trajectory
    period = 1.0 / config.lidar.rate_hz
    sweeps = of(messages, PointCloud, name)
    ends = truth_at(mission, name, [s.stamp + period for s in sweeps])
    starts = truth_at(mission, name, [s.stamp for s in sweeps])
    speed = np.linalg.norm(ends[:, :3, 3] - starts[:, :3, 3], axis=1) / period
    turn = np.degrees(lie.rotation_angle(lie.inverse(starts) @ ends))
    fast = np.flatnonzero((speed > 1.0) & (speed < 2.1) & (turn < 1.0))
    assert len(fast) > 50
    k = int(fast[np.argmin(np.abs(fast - len(sweeps) / 2))])  # a fast sweep in the middle of the route
    cloud, v = sweeps[k], float(speed[k])
    assert cloud.time_s.min() >= 0.0 and cloud.time_s.max() < period
    points = cloud.points.astype(float)
    ranges = np.linalg.norm(points, axis=1)
    rays = points / ranges[:, None]
    # Each point with the pose of its own firing time lands on the walls (range noise only) ...
    columns = lie.interpolate(trajectory.stamps, trajectory.poses, cloud.stamp + cloud.time_s.astype(float))
    world_rays = np.einsum("nij,nj->ni", columns[:, :3, :3], rays)
    residual = ranges - world.raycast(columns[:, :3, 3], world_rays, 200.0)
    sigma = config.lidar.range_noise_m
    assert np.median(np.abs(residual)) < sigma and np.percentile(np.abs(residual), 99) < 4 * sigma
    # ... while one pose for the whole sweep puts the later points off by the distance driven meanwhile.
    start = starts[k]
    corrected = np.einsum("nij,nj->ni", columns[:, :3, :3], points) + columns[:, :3, 3]
    naive = points @ start[:3, :3].T + start[:3, 3]
    offset = np.linalg.norm(naive - corrected, axis=1)
    np.testing.assert_allclose(offset, v * cloud.time_s, atol=0.01)
    late = cloud.time_s > 0.05
    assert np.median(offset[late]) > 5 * sigma
    naive_residual = ranges - world.raycast(
        np.broadcast_to(start[:3, 3], rays.shape), rays @ start[:3, :3].T, 200.0
    )
    middle = (cloud.time_s > 0.025) & (cloud.time_s < 0.075)  # beams to the side and behind
    assert np.median(np.abs(naive_residual[middle])) > 1.5 * np.median(np.abs(residual[middle]))


def test_keyed_scans_come_every_metre_turn_or_idle_period(
    mission: Mission, messages: list[SensorMessage]
) -> None:
    config = mission.config
    period = 1.0 / config.lidar.rate_hz
    for name, truth in mission.robots.items():
        stamps = truth.scan_stamps
        assert [c.stamp for c in of(messages, PointCloud, name)] == list(stamps)
        poses = truth_at(mission, name, stamps)
        before = truth_at(mission, name, stamps[1:] - period)  # the sweep before each keyed one
        travelled = np.linalg.norm(np.diff(truth.trajectory.positions, axis=0), axis=1).sum()
        assert 0.9 * travelled < len(stamps) < travelled + 30
        for k in range(1, len(stamps)):
            last = poses[k - 1]
            moved = np.linalg.norm(poses[k, :3, 3] - last[:3, 3])
            turned = np.degrees(lie.rotation_angle(lie.inverse(last[None]) @ poses[k][None])[0])
            gap = stamps[k] - stamps[k - 1]
            assert (
                moved >= config.scan_spacing_m or turned >= config.scan_turn_deg or gap >= config.scan_idle_s
            )
            if gap > 1.5 * period:  # and not earlier: the sweep before was not due yet
                moved = np.linalg.norm(before[k - 1, :3, 3] - last[:3, 3])
                turned = np.degrees(lie.rotation_angle(lie.inverse(last[None]) @ before[k - 1][None])[0])
                assert moved < config.scan_spacing_m + 1e-6
                assert turned < config.scan_turn_deg + 1e-6
                assert gap - period < config.scan_idle_s + 1e-6


def test_full_rate_casts_every_sweep(world: World) -> None:
    config = MissionConfig(
        robots=1, duration_s=30, seed=SEED, full_rate=True, lidar=LidarConfig(azimuth_resolution_deg=5.0)
    )
    mission = simulate_mission(config, world)
    stamps = mission.robots["alpha"].scan_stamps
    np.testing.assert_allclose(np.diff(stamps), 0.1, atol=1e-6)  # a float near 1.7e9 s holds 0.2 us
    assert stamps[0] == mission.start_s and len(stamps) >= 290
    clouds = [m.stamp for m in mission.messages(workers=0) if isinstance(m, PointCloud)]
    assert clouds == list(stamps)


def test_loop_seeds_true_and_false_are_what_they_claim(
    mission: Mission, messages: list[SensorMessage]
) -> None:
    config = mission.config
    seeds = config.seeds
    assert sum(s.true for s in mission.seeds) >= 5 and sum(not s.true for s in mission.seeds) >= 5
    for truth in mission.seeds:
        seed = truth.seed
        assert seed.other_robot in mission.robots
        assert seed.other_stamp < seed.stamp - seeds.min_gap_s
        here = truth_at(mission, seed.robot, [seed.stamp])[0, :3, 3]
        there = truth_at(mission, seed.other_robot, [seed.other_stamp])[0, :3, 3]
        distance = float(np.linalg.norm(here - there))
        assert distance == pytest.approx(truth.distance_m, abs=1e-6)
        if truth.true:
            assert distance < seeds.revisit_radius_m
        else:
            assert distance > 20.0
    streamed = [
        (m.robot, m.stamp, m.other_robot, m.other_stamp, m.score) for m in messages if isinstance(m, LoopSeed)
    ]
    expected = sorted(
        (s.seed.robot, s.seed.stamp, s.seed.other_robot, s.seed.other_stamp, s.seed.score)
        for s in mission.seeds
    )
    assert sorted(streamed) == expected


def test_the_same_config_gives_the_same_stream_also_from_worker_processes(
    mission: Mission, messages: list[SensorMessage]
) -> None:
    world = procedural_tunnels(TunnelConfig(), SEED)  # built again: nothing is shared with the fixture
    again = simulate_mission(mission.config, world)
    assert digest(again.messages(workers=2)) == digest(messages)


def test_another_seed_gives_another_stream(
    mission: Mission, world: World, messages: list[SensorMessage]
) -> None:
    other = simulate_mission(mission.config.model_copy(update={"seed": SEED + 1}), world)
    # Streams that differ in their first messages differ: only those first sweeps are cast.
    first = 2000
    assert digest(itertools.islice(other.messages(workers=0), first))[0] != digest(messages[:first])[0]


def test_robots_start_in_turn_dwell_at_the_gate_and_stop_at_the_end(
    mission: Mission, messages: list[SensorMessage]
) -> None:
    config = mission.config
    end = config.epoch_s + config.duration_s
    assert max(m.stamp for m in messages) <= end
    assert max(c.stamp + float(c.time_s.max()) for c in messages if isinstance(c, PointCloud)) <= end
    for index, truth in enumerate(mission.robots.values()):
        t = truth.trajectory
        assert t.stamps[0] == pytest.approx(config.epoch_s + index * config.start_interval_s, abs=1e-6)
        assert end - 15.0 < t.stamps[-1] <= end
        dwell = t.stamps < t.stamps[0] + config.dwell_s - 1e-6
        assert dwell.sum() == pytest.approx(config.dwell_s * config.route.rate_hz, abs=1)
        np.testing.assert_array_equal(t.poses[dwell], np.broadcast_to(t.poses[0], t.poses[dwell].shape))
        # It then accelerates at the route's limit: after 3 s it has covered about a * t^2 / 2.
        after = lie.interpolate(t.stamps, t.poses, np.array([t.stamps[0] + config.dwell_s + 3.0]))[0]
        moved = np.linalg.norm(after[:3, 3] - t.poses[0][:3, 3])
        assert 0.5 < moved <= 0.5 * config.route.max_accel_m_s2 * 3.0**2 + 0.05


def test_a_mission_too_short_to_move_is_a_config_error(world: World) -> None:
    with pytest.raises(ConfigError, match="robot 1 no time to move"):
        simulate_mission(MissionConfig(robots=1, duration_s=15), world)
    with pytest.raises(ConfigError, match="robot 2 no time to move"):
        simulate_mission(MissionConfig(robots=2, duration_s=30, start_interval_s=20), world)
    with pytest.raises(ValidationError, match="give a duration_s or a distance_m"):
        MissionConfig(duration_s=None, distance_m=None)
    with pytest.raises(ValidationError, match="lidar_odometry has kind 'visual'"):
        MissionConfig(lidar_odometry=OdometryConfig(kind="visual"))


def test_distance_mode_gives_routes_of_about_that_length(world: World) -> None:
    config = MissionConfig(robots=2, distance_m=300.0, duration_s=None, seed=SEED)
    mission = simulate_mission(config, world)
    for truth in mission.robots.values():
        length = np.linalg.norm(np.diff(truth.trajectory.positions, axis=0), axis=1).sum()
        assert 0.85 * 300.0 < length <= 1.02 * 300.0
        # At 0.5 to 2 m/s plus the dwell.
        span = truth.trajectory.stamps[-1] - truth.trajectory.stamps[0]
        assert length / 2.0 < span - config.dwell_s < length / 0.5


def test_every_artifact_lies_near_a_route_and_is_seen(mission: Mission) -> None:
    config = mission.config
    # The default places artifacts where the robots drive: each one is seen by some camera.
    route = np.vstack([truth.trajectory.poses[:, :2, 3] for truth in mission.robots.values()])
    assert config.artifact_reach_m is not None
    for artifact in mission.artifacts:
        assert np.min(np.linalg.norm(route - artifact.position[:2], axis=1)) <= config.artifact_reach_m
    assert mission.sightings and min(mission.sightings.values()) > 0, mission.sightings
