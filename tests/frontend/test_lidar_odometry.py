"""openlamp's lidar odometry on sweeps cast in small synthetic worlds with a known trajectory.

The worlds are boxes (a room with pillars, a smooth corridor) ray-cast by the simulator's lidar, so a
test knows the truth of every firing. Each stream is short (a few seconds of sweeps) to keep the
tests fast.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.messages import Imu, Odometry, PointCloud
from openlamp.core.records import Trajectory
from openlamp.frontend.fusion import OdometryFusion
from openlamp.frontend.lidar_odometry import (
    LidarOdometry,
    LidarOdometryConfig,
    LidarOdometrySource,
    deskew_constant_twist,
    lidar_odometry_messages,
    voxel_means,
)
from openlamp.sim.lidar import LidarConfig, simulate_scan, sweep_poses
from openlamp.sim.world import World

LIDAR = LidarConfig(channels=16, azimuth_resolution_deg=0.8, range_noise_m=0.01, dropout=0.0)
RATE_HZ = 200.0  # IMU and trajectory samples


def _boxes(boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]]) -> World:
    """A world of an outer box seen from inside (faces turned in) and solid boxes within it."""
    import trimesh

    (outer_lo, outer_hi), *inner = boxes
    shell = trimesh.creation.box(bounds=np.array([outer_lo, outer_hi]))
    shell.invert()
    parts = [shell] + [trimesh.creation.box(bounds=np.array([lo, hi])) for lo, hi in inner]
    return World(trimesh.util.concatenate(parts))


def _room() -> World:
    """A 30 x 20 x 5 m hall with pillars and blocks of several sizes: every direction constrained."""
    rng = np.random.default_rng(7)
    boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = [
        ((-15.0, -10.0, -1.0), (15.0, 10.0, 4.0))
    ]
    for _ in range(14):
        x, y = rng.uniform(-13, 13), rng.uniform(-8, 8)
        if abs(y) < 2.5:  # keep the robot's lane free
            continue
        sx, sy, sz = rng.uniform(0.3, 1.5, 3)
        boxes.append(((x - sx, y - sy, -1.0), (x + sx, y + sy, -1.0 + 2 * sz)))
    return _boxes(boxes)


def _corridor() -> World:
    """A straight smooth corridor 4 m wide, 3 m high and 400 m long: nothing fixes motion along it."""
    return _boxes([((-200.0, -2.0, -1.0), (200.0, 2.0, 2.0))])


def _trajectory(
    duration_s: float, speed: Callable[[float], float], yaw_rate: Callable[[float], float], x0: float = -8.0
) -> Trajectory:
    """Planar motion from (x0, 0) at the given speed and yaw rate (functions of time), 0.2 m up."""
    t = np.arange(0.0, duration_s + 0.5, 1.0 / RATE_HZ)
    v = np.array([speed(s) for s in t])
    w = np.array([yaw_rate(s) for s in t])
    yaw = np.r_[0.0, np.cumsum(w[:-1]) / RATE_HZ]
    x = x0 + np.r_[0.0, np.cumsum(v[:-1] * np.cos(yaw[:-1])) / RATE_HZ]
    y = np.r_[0.0, np.cumsum(v[:-1] * np.sin(yaw[:-1])) / RATE_HZ]
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, 0, 0], poses[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    poses[:, 1, 0], poses[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = x, y, 0.2
    return Trajectory(t + 1000.0, poses)


def _stream(world: World, truth: Trajectory, duration_s: float, seed: int = 0) -> list[Imu | PointCloud]:
    """Sweeps cast with the motion during each sweep, and a noise-free gyro, in time order."""
    rng = np.random.default_rng(seed)
    out: list[Imu | PointCloud] = []
    start = float(truth.stamps[0])
    for k in range(int(duration_s * LIDAR.rate_hz)):
        stamp = start + k / LIDAR.rate_hz
        scan = simulate_scan(world, sweep_poses(truth, stamp, np.eye(4), LIDAR), LIDAR, rng)
        out.append(PointCloud("r", stamp, scan.points, scan.intensity, scan.ring, scan.time_s))
    relative = np.einsum("nji,njk->nik", truth.poses[:-1, :3, :3], truth.poses[1:, :3, :3])
    gyro = lie.so3_log(relative) * RATE_HZ
    out.extend(
        Imu("r", float(s), g, np.array([0.0, 0.0, 9.81])) for s, g in zip(truth.stamps, gyro, strict=False)
    )
    return sorted(out, key=lambda m: m.stamp)


def _run(messages: list[Imu | PointCloud], config: LidarOdometryConfig | None = None) -> LidarOdometrySource:
    source = LidarOdometrySource("r", config)
    for message in messages:
        source.handle(message)
    source.flush()
    return source


def _errors(source: LidarOdometrySource, truth: Trajectory) -> tuple[float, float, float]:
    """End-point translation error (m), end heading error (deg) and distance travelled (m)."""
    stamps = np.array([e.stamp for e in source.estimates])
    ref = lie.interpolate(truth.stamps, truth.poses, stamps)
    ref = lie.inverse(ref[:1]) @ ref
    est = np.array([e.T_odom_lidar for e in source.estimates])
    error = lie.inverse(ref[-1:])[0] @ est[-1]
    travelled = float(np.sum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)))
    return (
        float(np.linalg.norm(error[:3, 3])),
        math.degrees(float(lie.rotation_angle(error[None])[0])),
        travelled,
    )


@pytest.fixture(scope="module")
def room() -> World:
    return _room()


@pytest.fixture(scope="module")
def drive(room: World) -> tuple[Trajectory, list[Imu | PointCloud]]:
    """4 s along the hall at 2 m/s with a gentle weave: motion during every sweep."""
    truth = _trajectory(4.0, lambda s: 2.0, lambda s: 0.4 * math.sin(1.5 * s))
    return truth, _stream(room, truth, 4.0)


def test_drift_stays_within_what_lidar_odometries_reach(
    drive: tuple[Trajectory, list[Imu | PointCloud]],
) -> None:
    # 1 % of the distance is the translation drift that LOAM-class lidar odometries reach on KITTI
    # (KISS-ICP and LOAM about 0.5 to 0.6 %); on top, one sweep voxel: the resolution at which the
    # odometry sees the surfaces at all.
    truth, messages = drive
    source = _run(messages)
    error_m, heading_deg, travelled = _errors(source, truth)
    assert travelled > 7.0
    assert source.odometry.voxel_m is not None
    assert error_m < 0.01 * travelled + source.odometry.voxel_m, (error_m, travelled)
    assert heading_deg < 1.0
    assert not source.odometry.rejected


def test_the_fine_map_alone_holds_a_steady_drive_and_a_jolt_within_its_reach(
    room: World, drive: tuple[Trajectory, list[Imu | PointCloud]]
) -> None:
    # On a steady drive the prediction is good: the fine map alone registers almost every sweep.
    _, messages = drive
    steady = _run(messages)
    assert steady.odometry.coarse_registrations <= 2, steady.odometry.coarse_registrations
    # A robot at rest that jumps forward (a jolt) by 0.8 of the fine map's reach (three sweep voxels)
    # in a sweep: the constant-velocity guess is off by all of it, and the track must hold.
    assert steady.odometry.voxel_m is not None
    speed = 0.8 * 3.0 * steady.odometry.voxel_m * LIDAR.rate_hz
    jolt = _trajectory(2.0, lambda s: speed * float(1.0 <= s < 1.2), lambda s: 0.0, x0=-10.0)
    source = _run(_stream(room, jolt, 2.0, seed=3))
    error_m, heading_deg, travelled = _errors(source, jolt)
    assert travelled > 1.5
    assert error_m < 0.01 * travelled + source.odometry.voxel_m, (error_m, travelled)
    assert heading_deg < 1.0


def test_deskewing_measurably_helps_on_sweeps_with_motion(room: World) -> None:
    # Fast and turning (3 m/s, 60 deg/s): each sweep's end is 0.3 m and 6 deg from its start. The
    # robot starts at rest (the first sweep, the map's first, has no motion to undo) and speeds up.
    truth = _trajectory(
        3.0, lambda s: min(3.0, max(0.0, 6.0 * (s - 0.3))), lambda s: math.radians(60.0) * float(s > 1.0)
    )
    messages = _stream(room, truth, 3.0, seed=1)
    with_deskew = _errors(_run(messages), truth)
    without = _errors(_run(messages, LidarOdometryConfig(deskew=False)), truth)
    assert with_deskew[0] < 0.5 * without[0], (with_deskew, without)
    assert with_deskew[1] < 0.5 * without[1], (with_deskew, without)


def test_imu_prediction_helps_on_a_fast_turn(room: World) -> None:
    # A turn in place that starts at once at 180 deg/s: the constant-velocity guess is 18 deg off on
    # the first sweep of it, the gyro's is not.
    truth = _trajectory(2.0, lambda s: 0.0, lambda s: math.radians(180.0) * float(s > 0.5), x0=0.0)
    messages = _stream(room, truth, 2.0, seed=2)
    with_imu = _run(messages)
    without = _run(messages, LidarOdometryConfig(use_imu=False))
    heading_with, heading_without = _errors(with_imu, truth)[1], _errors(without, truth)[1]
    assert heading_with < 0.5 * heading_without, (heading_with, heading_without)
    # The gyro's prediction is closer: smaller model errors, so a tighter correspondence distance.
    errors_with, errors_without = with_imu.odometry.model_errors, without.odometry.model_errors
    assert np.mean(errors_with) < 0.5 * np.mean(errors_without)
    assert max(e.threshold_m for e in with_imu.estimates) < max(e.threshold_m for e in without.estimates)


def test_covariance_is_positive_definite_and_grows_in_a_smooth_corridor(
    drive: tuple[Trajectory, list[Imu | PointCloud]],
) -> None:
    _, messages = drive
    in_room = _run(messages[: len(messages) // 2]).estimates[1:]
    corridor = _corridor()
    truth = _trajectory(1.5, lambda s: 1.0, lambda s: 0.0, x0=0.0)
    corridor_source = _run(_stream(corridor, truth, 1.5))
    in_corridor = corridor_source.estimates[1:]
    for estimate in in_room + in_corridor:
        assert np.all(np.linalg.eigvalsh(estimate.covariance) > 0.0)
    # Along x (the corridor's axis), against across it (y): scale-free, so the two scenes' residual
    # levels and point counts drop out.
    room = np.median([math.sqrt(e.covariance[3, 3] / e.covariance[4, 4]) for e in in_room])
    corridor = np.median([math.sqrt(e.covariance[3, 3] / e.covariance[4, 4]) for e in in_corridor])
    assert corridor > 3.0 * room, (corridor, room)
    # And the corridor's axis is reported as degenerate, the room's directions are not.
    assert all(len(e.weak_directions) == 0 for e in in_room)
    weak = [e.weak_directions for e in in_corridor if len(e.weak_directions)]
    assert len(weak) > len(in_corridor) // 2
    assert all(abs(w[0][0]) > 0.9 for w in weak)
    # A sweep after a degenerate one is registered to the coarse map first: its larger voxels hold more
    # of the corridor's ends and bends than the fine map's.
    after_weak = sum(len(e.weak_directions) > 0 for e in corridor_source.estimates[1:-1])
    assert corridor_source.odometry.coarse_registrations >= after_weak


def test_bad_input_is_a_counted_rejection(drive: tuple[Trajectory, list[Imu | PointCloud]]) -> None:
    _, messages = drive
    sweeps = [m for m in messages if isinstance(m, PointCloud)][:3]
    odometry = LidarOdometry()
    assert odometry.add_cloud(sweeps[0]) is not None
    empty = PointCloud(
        "r", sweeps[1].stamp, np.zeros((0, 3), np.float32), *(np.zeros(0, d) for d in ("f4", "u2", "f4"))
    )
    assert odometry.add_cloud(empty) is None
    nan = PointCloud(
        "r", sweeps[1].stamp, np.full_like(sweeps[1].points, np.nan), sweeps[1].intensity, sweeps[1].ring,
        sweeps[1].time_s,
    )  # fmt: skip
    assert odometry.add_cloud(nan) is None
    assert odometry.add_cloud(sweeps[1]) is not None
    assert odometry.add_cloud(sweeps[0]) is None  # out of order
    assert odometry.add_imu(Imu("r", 1.0, np.array([np.nan, 0.0, 0.0]), np.zeros(3))) is False
    assert odometry.rejected == {
        "cloud: too few valid points": 2,
        "cloud: stamp not after the previous sweep": 1,
        "imu: non-finite reading": 1,
    }
    # Some NaN points in a good sweep are dropped, not the sweep.
    points = np.array(sweeps[2].points)
    points[::7] = np.nan
    partly = PointCloud("r", sweeps[2].stamp, points, sweeps[2].intensity, sweeps[2].ring, sweeps[2].time_s)
    assert odometry.add_cloud(partly) is not None


def test_odometry_messages_enter_the_fusion_as_a_lidar_source(
    drive: tuple[Trajectory, list[Imu | PointCloud]],
) -> None:
    truth, messages = drive
    odometry = list(lidar_odometry_messages(messages))
    assert odometry and all(
        isinstance(o, Odometry) and o.source == "lidar" and o.robot == "r" for o in odometry
    )
    fusion = OdometryFusion()
    assert all(fusion.add_odometry(o) for o in odometry)
    for imu in (m for m in messages if isinstance(m, Imu)):
        fusion.add_imu(imu)
    increments = fusion.advance(odometry[-1].stamp)
    assert increments and not fusion.rejected
    # Only the first message (no increment yet) has a zero covariance, modelled by the fusion.
    assert fusion.modelled == {"lidar": 1}
    moved = np.eye(4)
    for increment in increments:
        moved = moved @ increment.T
    end = lie.interpolate(truth.stamps, truth.poses, np.array([odometry[-1].stamp]))[0]
    true_motion = float(np.linalg.norm(np.asarray(truth.poses[0, :3, 3]) - end[:3, 3]))
    assert np.linalg.norm(moved[:3, 3]) == pytest.approx(true_motion, rel=0.05)


def test_a_mounted_lidar_gives_base_poses(drive: tuple[Trajectory, list[Imu | PointCloud]]) -> None:
    # The same sweeps seen by a lidar mounted 0.5 m ahead and turned 90 deg about z: base motion the same.
    _, messages = drive
    T_base_lidar = np.eye(4)
    T_base_lidar[:3, :3] = lie.so3_exp(np.array([0.0, 0.0, math.pi / 2]))
    T_base_lidar[:3, 3] = 0.5, 0.0, 0.0
    T_lidar_base = lie.inverse(T_base_lidar[None])[0]
    moved = [
        PointCloud(
            m.robot,
            m.stamp,
            (np.asarray(m.points, float) @ T_lidar_base[:3, :3].T + T_lidar_base[:3, 3]).astype(np.float32),
            m.intensity,
            m.ring,
            m.time_s,
        )
        if isinstance(m, PointCloud)
        else m
        for m in messages[: len(messages) // 2]
    ]
    # Wrong by the mount's lever arm for a turning base: a sweep point's motion during the sweep differs,
    # but the base poses agree to well within a voxel.
    plain = list(lidar_odometry_messages(messages[: len(messages) // 2]))
    mounted = list(lidar_odometry_messages(moved, T_base_lidar=T_base_lidar))
    assert len(plain) == len(mounted)
    assert np.linalg.norm(plain[-1].T_odom_base[:3, 3] - mounted[-1].T_odom_base[:3, 3]) < 0.05


def test_constant_twist_deskew_undoes_a_known_motion() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-10, 10, (500, 3))
    times = rng.uniform(0.0, 0.1, 500)
    twist = np.array([0.0, 0.0, 1.0, 2.0, 0.0, 0.0])
    # Each point seen from the sensor at its time: T_start_t^-1 applied to the point at the start.
    rotations = lie.so3_exp(times[:, None] * twist[None, :3])
    seen = np.einsum("nji,nj->ni", rotations, points - times[:, None] * twist[None, 3:])
    np.testing.assert_allclose(deskew_constant_twist(seen, times, twist), points, atol=1e-9)


def test_voxel_means_are_each_voxels_mean_point_and_time() -> None:
    rng = np.random.default_rng(3)
    points = rng.uniform(-3.0, 3.0, (400, 3))
    times = rng.uniform(0.0, 0.1, 400)
    means, mean_times = voxel_means(points, times, 1.0)
    # Each voxel by itself: its points' mean and their times' mean, one row per occupied voxel.
    cells = {tuple(c) for c in np.floor(points).astype(int)}
    assert len(means) == len(cells)
    expected = {}
    for cell in cells:
        inside = np.all(np.floor(points).astype(int) == cell, axis=1)
        expected[cell] = (points[inside].mean(axis=0), times[inside].mean())
    for mean, mean_time in zip(means, mean_times, strict=True):
        point, time = expected[tuple(np.floor(mean).astype(int))]
        np.testing.assert_allclose(mean, point, atol=1e-12)
        assert mean_time == pytest.approx(time, abs=1e-12)


def _rigid_fit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation and translation that best map the points ``a`` onto ``b`` (same order)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rotation = vt.T @ d @ u.T
    return rotation, cb - rotation @ ca


@pytest.mark.parametrize("sweep", [0, 1, 2])
def test_the_deskew_model_explains_a_real_deskewed_ouster_sweep(shared_data: Path, sweep: int) -> None:
    # The Newer College OS1-64 sweeps come raw, with each point's time, and deskewed by the dataset's
    # own pipeline (in another sensor frame). The three are not consecutive (30 to 40 deg apart), so
    # no velocity can be taken from a neighbour: what this checks is the deskew itself, its reading of
    # the times (seconds from the sweep's start) and of the twist. One constant twist (fitted, with the
    # frame change, on a sample of 1000 points) must bring the whole raw sweep onto the deskewed one,
    # where no rigid motion alone can.
    from scipy.optimize import least_squares

    folder = shared_data / "real_sensors" / "newer_college06"
    raw = np.fromfile(folder / f"raw_{sweep:02d}.bin", np.float32).reshape(-1, 3).astype(float)
    given = np.fromfile(folder / f"deskewed_{sweep:02d}.bin", np.float32).reshape(-1, 3).astype(float)
    times = np.fromfile(folder / f"times_{sweep:02d}.bin", np.float32).astype(float)
    assert times.min() >= 0.0 and times.max() < 0.11
    rotation, translation = _rigid_fit(raw, given)
    rigid = float(np.median(np.linalg.norm(raw @ rotation.T + translation - given, axis=1)))
    sample = np.linspace(0, len(raw) - 1, 1000).astype(np.intp)

    def placed(x: np.ndarray, index: np.ndarray) -> np.ndarray:
        moved = deskew_constant_twist(raw[index], times[index], x[6:])
        return np.asarray(moved @ lie.so3_exp(x[:3][None])[0].T + x[3:6])

    start = np.r_[lie.so3_log(rotation[None])[0], translation, np.zeros(6)]
    fit = least_squares(
        lambda x: (placed(x, sample) - given[sample]).ravel(), start, loss="soft_l1", f_scale=0.1
    )
    everything = np.arange(len(raw))
    deskewed = float(np.median(np.linalg.norm(placed(fit.x, everything) - given, axis=1)))
    assert rigid > 0.2  # the sweep is skewed: a handheld turn of up to 100 deg/s
    assert deskewed < 0.25 * rigid, (deskewed, rigid)
    assert deskewed < 0.05
