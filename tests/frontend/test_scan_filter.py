"""Scan filtering on the real scan and on synthetic clouds; deskewing of simulated moving sweeps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from pydantic import ValidationError
from scipy.spatial import cKDTree

from openlamp.core import lie
from openlamp.core.messages import PointCloud
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.frontend.scan_filter import (
    ScanFilterConfig,
    angular_spacing,
    deskew,
    filter_scan,
    remove_isolated,
    surely_supported,
    unique_times,
    voxel_count,
    voxel_downsample,
)
from openlamp.io.pointcloud import read_ply, xyz
from openlamp.sim.lidar import LidarConfig, simulate_scan, sweep_poses
from openlamp.sim.world import World

# A closed box room, long enough to look like a corridor, short enough that its end walls are seen.
LENGTH, WIDTH, HEIGHT = 40.0, 4.0, 3.0
START_S = 1.7e9 + 0.35


@pytest.fixture(scope="module")
def real_scan(shared_data: Path) -> np.ndarray:
    return xyz(read_ply(shared_data / "scans" / "target.ply"))


def _cropped(points: np.ndarray, config: ScanFilterConfig) -> np.ndarray:
    points = points[np.all(np.isfinite(points), axis=1)]
    distance = np.linalg.norm(points, axis=1)
    far = np.inf if config.max_range_m is None else config.max_range_m
    return points[(distance >= config.min_range_m) & (distance <= far)]


def test_the_real_scan_keeps_about_3000_points_over_the_same_extent(real_scan: np.ndarray) -> None:
    config = ScanFilterConfig()
    out = filter_scan(real_scan, config)
    assert out.dtype == np.float64 and out.shape[1] == 3
    assert abs(len(out) - 3000) <= 0.15 * 3000
    # The reference extent is that of the cropped scan without its isolated returns, counted here
    # independently of the filter (a ball count, the point itself included).
    cropped = _cropped(real_scan, config)
    count = cKDTree(cropped).query_ball_point(cropped, config.outlier_radius_m, return_length=True)
    reference = cropped[count >= config.outlier_neighbours + 1]
    # About 3000 points of this scan need a voxel of about 0.45 m: two voxels is 0.9 m.
    np.testing.assert_allclose(out.min(axis=0), reference.min(axis=0), atol=1.0)
    np.testing.assert_allclose(out.max(axis=0), reference.max(axis=0), atol=1.0)
    # The raw scan holds returns at the origin (no echo) and points beyond 60 m.
    assert np.linalg.norm(real_scan, axis=1).min() < 0.5 and np.linalg.norm(real_scan, axis=1).max() > 60.0
    distance = np.linalg.norm(out, axis=1)
    assert distance.min() >= 0.5 - 1e-9 and distance.max() <= 60.0 + 1e-9


def test_no_output_point_of_the_real_scan_is_isolated(real_scan: np.ndarray) -> None:
    config = ScanFilterConfig()
    out = filter_scan(real_scan, config)
    support = cKDTree(_cropped(real_scan, config)).query_ball_point(
        out, config.outlier_radius_m, return_length=True
    )
    assert support.min() >= config.outlier_neighbours


def test_isolated_returns_added_to_the_real_scan_do_not_survive(real_scan: np.ndarray) -> None:
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(40, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    tree = cKDTree(real_scan)
    dust = directions * rng.uniform(2.0, 50.0, (40, 1))
    dust = dust[tree.query(dust)[0] > 3.0]  # only points truly away from every surface
    assert len(dust) >= 10
    out = filter_scan(np.vstack([real_scan, dust]))
    assert cKDTree(out).query(dust)[0].min() > 1.0


def test_the_real_scan_filters_deterministically(real_scan: np.ndarray) -> None:
    first = filter_scan(real_scan)
    second = filter_scan(real_scan.copy())
    np.testing.assert_array_equal(first, second)


def _plane_samples(rng: np.random.Generator, n: int, half_m: float = 10.0) -> np.ndarray:
    """Points spread uniformly over a square floor around the sensor, 1.5 m below it."""
    xy = rng.uniform(-half_m, half_m, (n, 2))
    return np.column_stack([xy, np.full(n, -1.5)])


def test_far_random_outliers_are_removed_and_the_target_is_met() -> None:
    rng = np.random.default_rng(0)
    floor = _plane_samples(rng, 40_000)
    outliers = rng.uniform(-30.0, 30.0, (6, 3))
    outliers[:, 2] = rng.uniform(5.0, 20.0, 6)  # well above the floor, far from one another
    out = filter_scan(np.vstack([floor, outliers]))
    assert abs(len(out) - 3000) <= 0.15 * 3000
    assert np.all(np.abs(out[:, 2] + 1.5) < 1e-9)


def test_a_sparse_far_wall_is_kept_and_dust_beside_it_is_not() -> None:
    # A lidar with 1 deg between returns: a wall 60 m out has its points 1 m apart, so none has 8
    # neighbours within a fixed 1 m; within five of its own spacings times the range (5.2 m) they do.
    rng = np.random.default_rng(3)
    step = np.radians(1.0)
    azimuth, elevation = np.meshgrid(np.arange(-0.4, 0.4, step), np.arange(-0.15, 0.15, step))
    near = np.column_stack(
        [np.full(azimuth.size, 8.0), 8.0 * np.tan(azimuth.ravel()), 8.0 * np.tan(elevation.ravel())]
    )
    wall = 60.0 * np.column_stack([np.ones(azimuth.size), np.tan(azimuth.ravel()), np.tan(elevation.ravel())])
    ground = np.column_stack([rng.uniform(2, 10, 2000), rng.uniform(-5, 5, 2000), np.full(2000, -1.5)])
    dust = np.column_stack([rng.uniform(20, 50, 5), rng.uniform(-30, 30, 5), rng.uniform(5, 15, 5)])
    cloud = np.vstack([ground, near, wall, dust])
    assert abs(angular_spacing(np.vstack([near, wall])) - step) < 0.1 * step  # the scan's own spacing
    out = filter_scan(cloud, ScanFilterConfig(target_points=10_000))
    kept = {tuple(p) for p in out.tolist()}
    assert all(tuple(p) in kept for p in wall.tolist())
    assert not any(tuple(p) in kept for p in dust.tolist())
    fixed = filter_scan(cloud, ScanFilterConfig(target_points=10_000, outlier_spacings=None))
    assert len(fixed) == len(cloud) - len(wall) - len(dust)  # a fixed radius loses the wall


def test_non_finite_points_are_dropped() -> None:
    rng = np.random.default_rng(1)
    floor = _plane_samples(rng, 2000, half_m=5.0)  # 20 points per m2: none is isolated
    bad = floor.copy()
    bad[::7, 0] = np.nan
    bad[3::11, 2] = np.inf
    out = filter_scan(bad)
    assert np.all(np.isfinite(out))
    finite = bad[np.all(np.isfinite(bad), axis=1)]
    np.testing.assert_array_equal(out, finite)


def test_a_scan_already_smaller_than_the_target_is_kept_whole() -> None:
    rng = np.random.default_rng(2)
    floor = _plane_samples(rng, 2500, half_m=5.0)
    out = filter_scan(floor)
    np.testing.assert_array_equal(out, floor)


def test_a_scan_slightly_above_the_target_loses_no_more_than_it_must() -> None:
    rng = np.random.default_rng(4)
    # 4000 well-spread points: the starting voxel (0.2 m) keeps almost all, and the search must not
    # overshoot to a much coarser voxel.
    floor = _plane_samples(rng, 4000)
    out = filter_scan(floor)
    assert abs(len(out) - 3000) <= 0.15 * 3000


def test_a_dense_small_scan_is_not_starved_by_the_starting_voxel() -> None:
    rng = np.random.default_rng(5)
    # 8000 points in a 2 m square: 0.2 m voxels would leave 100 points, so the voxel must shrink.
    patch = np.column_stack([rng.uniform(-1.0, 1.0, (8000, 2)) + np.array([3.0, 0.0]), np.zeros(8000)])
    out = filter_scan(patch)
    assert abs(len(out) - 3000) <= 0.15 * 3000


def test_voxel_downsampling_keeps_one_centroid_per_occupied_voxel() -> None:
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.1, 0.1], [1.5, 0.2, 0.2], [-0.4, 0.0, 0.0]])
    out = voxel_downsample(points, 1.0)
    np.testing.assert_allclose(out, [[-0.4, 0.0, 0.0], [0.2, 0.1, 0.1], [1.5, 0.2, 0.2]])
    # A cloud too wide for one integer per cell takes the slower path, with the same answer.
    wide = np.vstack([points, [[-2e7, 0.0, 0.0], [2e7, 3e6, 1e6]]])
    np.testing.assert_allclose(voxel_downsample(wide, 1e-3)[1:-1], points[[3, 0, 1, 2]])


def test_bad_input_is_a_data_error() -> None:
    with pytest.raises(DataError, match=r"\(N, 3\)"):
        filter_scan(np.zeros((10, 2)))
    with pytest.raises(ValidationError):
        ScanFilterConfig(min_range_m=10.0, max_range_m=5.0)
    with pytest.raises(ValidationError):
        ScanFilterConfig(voxel=0.3)  # type: ignore[call-arg]
    assert filter_scan(np.empty((0, 3))).shape == (0, 3)


# --- deskewing -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def room() -> World:
    box = trimesh.creation.box(extents=[LENGTH, WIDTH, HEIGHT])
    box.apply_translation([0.0, 0.0, HEIGHT / 2])
    box.invert()
    return World(box)


def _wall_distance(points_world: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest face of the box room (points lie on or near a face)."""
    lo = np.array([-LENGTH / 2, -WIDTH / 2, 0.0])
    hi = np.array([LENGTH / 2, WIDTH / 2, HEIGHT])
    return np.minimum(np.abs(points_world - lo), np.abs(points_world - hi)).min(axis=1)


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _trajectory(velocity: np.ndarray, yaw_rate: float) -> Trajectory:
    """A sensor moving at constant velocity and yaw rate, sampled finely (interpolation is exact)."""
    stamps = START_S - 0.35 + np.linspace(0.0, 1.0, 201)
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    for k, t in enumerate(stamps - stamps[0]):
        poses[k, :3, :3] = _yaw(0.3 + yaw_rate * t)
        poses[k, :3, 3] = np.array([-3.0, -0.6, 1.4]) + velocity * t
    return Trajectory(stamps, poses)


def _sweep(
    room: World, trajectory: Trajectory, config: LidarConfig, seed: int
) -> tuple[PointCloud, np.ndarray]:
    poses = sweep_poses(trajectory, START_S, np.eye(4), config)
    scan = simulate_scan(room, poses, config, np.random.default_rng(seed))
    cloud = PointCloud("a", START_S, scan.points, scan.intensity, scan.ring, scan.time_s)
    return cloud, poses[0]


def _true_motion(trajectory: Trajectory, T_world_start: np.ndarray):  # type: ignore[no-untyped-def]
    def T_start_at(times: np.ndarray) -> np.ndarray:
        poses = lie.interpolate(trajectory.stamps, trajectory.poses, times)
        return np.asarray(lie.inverse(T_world_start) @ poses)

    return T_start_at


def _to_world(T_world_start: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float64) @ T_world_start[:3, :3].T + T_world_start[:3, 3]


def test_deskewing_a_translating_sweep_undoes_speed_times_time(room: World) -> None:
    config = LidarConfig(range_noise_m=0.01, dropout=0.0)
    velocity = np.array([1.5, 1.2, 0.4])  # m/s, with a component towards every pair of faces
    trajectory = _trajectory(velocity, yaw_rate=0.0)
    cloud, T_world_start = _sweep(room, trajectory, config, seed=0)
    fixed = _to_world(T_world_start, deskew(cloud, _true_motion(trajectory, T_world_start)))
    raw = _to_world(T_world_start, cloud.points)
    static = simulate_scan(room, T_world_start, config, np.random.default_rng(1))
    noise = _wall_distance(_to_world(T_world_start, static.points)).mean()
    assert noise == pytest.approx(0.008, abs=0.003)  # mean |N(0, 1 cm)| plus float32 rounding
    assert _wall_distance(fixed).mean() == pytest.approx(noise, abs=0.002)
    # Without deskewing, every point is off by exactly speed x firing time.
    t = cloud.time_s.astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(fixed - raw, axis=1), np.linalg.norm(velocity) * t, atol=2e-5)
    assert _wall_distance(raw).mean() > 4 * noise
    assert np.abs(t.max() - 0.1) < 1e-3  # the whole sweep was used


def test_deskewing_a_turning_sweep_agrees_with_a_static_one(room: World) -> None:
    config = LidarConfig(range_noise_m=0.01, dropout=0.0)
    trajectory = _trajectory(np.array([2.0, 0.3, 0.0]), yaw_rate=1.5)  # a fast turn: 8.6 deg per sweep
    cloud, T_world_start = _sweep(room, trajectory, config, seed=2)
    fixed = _to_world(T_world_start, deskew(cloud, _true_motion(trajectory, T_world_start)))
    raw = _to_world(T_world_start, cloud.points)
    static = simulate_scan(room, T_world_start, config, np.random.default_rng(3))
    noise = _wall_distance(_to_world(T_world_start, static.points)).mean()
    assert _wall_distance(fixed).mean() == pytest.approx(noise, abs=0.002)
    assert _wall_distance(raw).mean() > 10 * noise


def test_deskewing_asks_for_one_pose_per_distinct_firing_time(room: World) -> None:
    config = LidarConfig(dropout=0.0)
    trajectory = _trajectory(np.array([1.0, 0.0, 0.0]), yaw_rate=0.0)
    cloud, T_world_start = _sweep(room, trajectory, config, seed=4)
    motion = _true_motion(trajectory, T_world_start)
    asked: list[np.ndarray] = []

    def spy(times: np.ndarray) -> np.ndarray:
        asked.append(times)
        return motion(times)

    deskew(cloud, spy)
    assert len(asked) == 1
    assert len(asked[0]) == len(np.unique(cloud.time_s)) <= 1800 < len(cloud.points)
    assert asked[0][0] == pytest.approx(START_S, abs=1e-6) and np.all(np.diff(asked[0]) > 0)


def test_deskewing_at_rest_changes_nothing_and_bad_poses_are_data_errors() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    times = rng.uniform(0.0, 0.1, 50).astype(np.float32)
    cloud = PointCloud("a", 10.0, pts, np.zeros(50, np.float32), np.zeros(50, np.uint16), times)
    same = deskew(cloud, lambda t: np.tile(np.eye(4), (len(t), 1, 1)))
    np.testing.assert_array_equal(same, pts.astype(np.float64))
    with pytest.raises(DataError, match="T_start_at returned shape"):
        deskew(cloud, lambda t: np.eye(4))
    with pytest.raises(DataError, match="non-finite"):
        deskew(cloud, lambda t: np.full((len(t), 4, 4), np.nan))
    short = PointCloud("a", 10.0, pts, np.zeros(50, np.float32), np.zeros(50, np.uint16), times[:10])
    with pytest.raises(DataError, match="firing times"):
        deskew(short, lambda t: np.tile(np.eye(4), (len(t), 1, 1)))


# --- equivalence with the straightforward algorithms ---------------------------------------------


def _isolated_brute_force(points: np.ndarray, neighbours: int, radius_m: float) -> np.ndarray:
    """Keep a point when at least ``neighbours`` others are closer than ``radius_m`` (all pairs)."""
    distance = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    return points[(distance < radius_m).sum(axis=1) - 1 >= neighbours]


def _clustered_cloud(seed: int, n: int) -> np.ndarray:
    """Dense blobs, thin lines (a lidar ring far away), a plane, lone points and exact duplicates."""
    rng = np.random.default_rng(seed)
    blobs = (
        rng.normal(scale=0.4, size=(n // 3, 3)) + rng.uniform(-8.0, 8.0, (4, 3))[rng.integers(0, 4, n // 3)]
    )
    t = rng.uniform(-6.0, 6.0, n // 4)
    line = np.column_stack([t, 0.35 * t + 1.0, np.full_like(t, 2.0)]) + rng.normal(
        scale=0.02, size=(len(t), 3)
    )
    plane = np.column_stack([rng.uniform(-5.0, 5.0, (n // 4, 2)), np.full(n // 4, -1.5)])
    lone = rng.uniform(-20.0, 20.0, (n // 10, 3))
    cloud = np.vstack([blobs, line, plane, lone])
    return np.vstack([cloud, cloud[rng.integers(0, len(cloud), 20)]])


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(("neighbours", "radius_m"), [(8, 1.0), (3, 0.3), (1, 2.0), (20, 1.5)])
def test_isolated_point_removal_keeps_exactly_the_brute_force_set(
    seed: int, neighbours: int, radius_m: float
) -> None:
    cloud = _clustered_cloud(seed, 1500)
    np.testing.assert_array_equal(
        remove_isolated(cloud, neighbours, radius_m), _isolated_brute_force(cloud, neighbours, radius_m)
    )


def test_the_grid_only_ever_vouches_for_truly_supported_points() -> None:
    # The cheap part of remove_isolated may leave a supported point to the exact test, never the
    # reverse: every point it keeps on its own has the neighbours.
    cloud = _clustered_cloud(7, 2000)
    for radius_m in (0.2, 0.7, 1.0, 3.0):
        sure = surely_supported(cloud, 9, radius_m)
        distance = np.linalg.norm(cloud[sure][:, None, :] - cloud[None, :, :], axis=2)
        assert sure.any() and np.all((distance < radius_m).sum(axis=1) >= 9)


def test_isolated_point_removal_far_from_the_origin_and_on_float32_input() -> None:
    cloud = _clustered_cloud(8, 800)
    far = cloud + 1e7  # big coordinates for the grid: its margin must still hold
    np.testing.assert_array_equal(remove_isolated(far, 8, 1.0), _isolated_brute_force(far, 8, 1.0))
    small = cloud.astype(np.float32)
    got = remove_isolated(small, 8, 1.0)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, _isolated_brute_force(small.astype(np.float64), 8, 1.0))


def _voxel_reference(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Centroids per voxel, in voxel order, with np.unique on the rows of cell indices."""
    cells = np.floor(points / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.stack([np.bincount(inverse, weights=points[:, k]) for k in range(3)], axis=1)
    return sums / counts[:, None]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("voxel_m", [0.05, 0.3, 2.0, 1e-4, 3e-6])
def test_voxel_downsampling_matches_the_unique_rows_reference(voxel_m: float, dtype: type) -> None:
    # 1e-4 m over a 50 m cloud needs 64-bit voxel keys, 3e-6 m more cells than one integer holds (the
    # rows path); the others fit 32 bits. float32 points are divided in float32, as in the reference.
    cloud = _clustered_cloud(9, 3000).astype(dtype)
    np.testing.assert_array_equal(voxel_downsample(cloud, voxel_m), _voxel_reference(cloud, voxel_m))
    assert voxel_count(cloud, np.ascontiguousarray(cloud.T), voxel_m) == len(_voxel_reference(cloud, voxel_m))


def test_voxel_indices_beyond_float32_integers_are_still_exact() -> None:
    # 5e7 micrometre cells along x: more than float32 counts exactly, fine for 64-bit keys.
    rng = np.random.default_rng(12)
    line = np.column_stack([rng.uniform(0.0, 50.0, 2000), rng.uniform(0.0, 1e-5, (2000, 2))]).astype(
        np.float32
    )
    np.testing.assert_array_equal(voxel_downsample(line, 1e-6), _voxel_reference(line, 1e-6))


def test_sweep_times_are_made_unique_as_np_unique_does() -> None:
    rng = np.random.default_rng(10)
    rings = np.tile(np.sort(rng.uniform(0.0, 0.1, 300)).astype(np.float32), 16).astype(np.float64)
    for times in (rings, rng.permutation(rings), np.array([0.05]), np.zeros(7)):
        unique, inverse = unique_times(times)
        expected_unique, expected_inverse = np.unique(times, return_inverse=True)
        np.testing.assert_array_equal(unique, expected_unique)
        np.testing.assert_array_equal(inverse, expected_inverse)


def test_deskewing_moves_each_point_with_the_pose_of_its_firing_time() -> None:
    rng = np.random.default_rng(11)
    n = 400
    pts = rng.normal(scale=10.0, size=(n, 3)).astype(np.float32)
    times = np.repeat(np.sort(rng.uniform(0.0, 0.1, n // 4)), 4).astype(np.float32)
    cloud = PointCloud(
        "a", 10.0, pts, np.zeros(n, np.float32), np.zeros(n, np.uint16), rng.permutation(times)
    )

    def T_start_at(t: np.ndarray) -> np.ndarray:
        poses = np.tile(np.eye(4), (len(t), 1, 1))
        poses[:, :3, :3] = lie.so3_exp(np.outer(t - 10.0, [0.3, -2.0, 1.0]))
        poses[:, :3, 3] = np.outer(t - 10.0, [2.0, 0.5, -0.1])
        return poses

    expected = np.array(
        [
            T_start_at(np.array([10.0 + float(t)]))[0] @ np.r_[p.astype(np.float64), 1.0]
            for p, t in zip(pts, cloud.time_s, strict=True)
        ]
    )[:, :3]
    np.testing.assert_allclose(deskew(cloud, T_start_at), expected, rtol=0, atol=1e-12)


def _filter_reference(points: np.ndarray, config: ScanFilterConfig) -> np.ndarray:
    """The filter written plainly: crop, fine grid, k-th neighbour test on every point, and a voxel
    search that downsamples at every step instead of only counting voxels."""
    pts = _cropped(np.asarray(points, dtype=np.float64), config)
    spread = 0.0
    if config.outlier_spacings is not None and len(pts) > 1:
        # the scan's angular spacing: median nearest-neighbour distance over range, 1000 points
        sample = pts[np.unique(np.linspace(0, len(pts) - 1, min(len(pts), 1000)).astype(int))]
        nearest = cKDTree(pts).query(sample, k=2)[0][:, 1]
        spread = config.outlier_spacings * float(np.median(nearest / np.linalg.norm(sample, axis=1)))
    if len(pts) > 4 * config.target_points:
        pts = _voxel_reference(pts, 0.5 * config.voxel_m)
    if len(pts) > config.outlier_neighbours:
        radius = np.maximum(config.outlier_radius_m, spread * np.linalg.norm(pts, axis=1))
        far, _ = cKDTree(pts).query(pts, k=[config.outlier_neighbours + 1])
        pts = pts[far[:, 0] < radius]
    else:
        pts = pts[:0]
    target = config.target_points
    if len(pts) <= target * 1.08:
        return pts
    low, high = target * 0.92, target * 1.08
    too_fine = too_coarse = None
    best = None
    voxel = max(config.voxel_m, 1e-3)
    for _ in range(16):
        sampled = _voxel_reference(pts, voxel)
        n, b = len(sampled), None if best is None else len(best)
        if b is None or abs(n - target) < abs(b - target) or (abs(n - target) == abs(b - target) and n > b):
            best = sampled
        if low <= n <= high:
            return sampled
        if n > high:
            too_fine = voxel
        else:
            too_coarse = voxel
        if too_fine is not None and too_coarse is not None:
            voxel = float(np.sqrt(too_fine * too_coarse))
        elif too_fine is not None:
            voxel = too_fine * 2.0
        else:
            voxel = too_coarse / 2.0
            if voxel < 1e-3:
                break
    return best


def test_filter_scan_gives_the_points_of_the_plain_algorithm_on_simulated_sweeps(room: World) -> None:
    config = LidarConfig(azimuth_resolution_deg=0.2)
    trajectory = _trajectory(np.array([1.0, 0.2, 0.0]), yaw_rate=0.4)
    for seed in range(3):
        cloud, _ = _sweep(room, trajectory, config, seed=seed)
        points = cloud.points.astype(np.float64)
        for filter_config in (ScanFilterConfig(), ScanFilterConfig(target_points=800, outlier_radius_m=0.5)):
            np.testing.assert_array_equal(
                filter_scan(points, filter_config), _filter_reference(points, filter_config)
            )


def test_filter_scan_gives_the_points_of_the_plain_algorithm_on_the_real_scan(real_scan: np.ndarray) -> None:
    np.testing.assert_array_equal(filter_scan(real_scan), _filter_reference(real_scan, ScanFilterConfig()))
