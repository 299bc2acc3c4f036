"""The incremental voxel map against a rebuild from scratch, on simulated sweeps and real KITTI scans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from openlamp.errors import DataError
from openlamp.mapping.voxel_keys import pack_voxel_keys, unpack_voxel_keys
from openlamp.mapping.voxel_map import MapInputError, VoxelMap, VoxelMapConfig, render_full
from openlamp.sim.lidar import LidarConfig, simulate_scan
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels

Scans = dict[int, tuple[str, np.ndarray]]
NODES_PER_ROBOT = 30


def pose(x: float, y: float, z: float, yaw_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """A 4x4 pose: yaw about z, then a small roll about x (the base is not always level)."""
    yaw, roll = np.radians(yaw_deg), np.radians(roll_deg)
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(roll), -np.sin(roll)], [0.0, np.sin(roll), np.cos(roll)]])
    T = np.eye(4)
    T[:3, :3] = rz @ rx
    T[:3, 3] = [x, y, z]
    return T


def nudged(T: np.ndarray, shift_m: np.ndarray, turn_deg: float) -> np.ndarray:
    """``T`` turned by ``turn_deg`` about the world's z axis, then shifted by ``shift_m`` (a loop closure's
    correction: far from the origin, a turn moves the base too)."""
    out: np.ndarray = pose(*shift_m, yaw_deg=turn_deg) @ T
    return out


def jittered(T: np.ndarray, shift_m: np.ndarray, turn_deg: float) -> np.ndarray:
    """``T`` turned by ``turn_deg`` about its own origin and shifted by ``shift_m``."""
    out = T @ pose(0.0, 0.0, 0.0, yaw_deg=turn_deg)
    out[:3, 3] += shift_m
    return out


@pytest.fixture(scope="module")
def world() -> World:
    config = TunnelConfig(grid=(2, 2), rocks=10, alcoves=1, dead_ends=0, entrance_length_m=20.0)
    return procedural_tunnels(config, seed=0)


@pytest.fixture(scope="module")
def sim_nodes(world: World) -> tuple[Scans, dict[int, np.ndarray]]:
    """Two robots' keyed scans: alpha along one corridor, bravo along the second half of it (so that
    many voxels are seen by both) and then along another corridor."""
    lidar = LidarConfig(azimuth_resolution_deg=1.5, max_range_m=25.0)
    rng = np.random.default_rng(0)
    shared, other = world.segments[2], world.segments[1]
    drives = {
        "alpha": [(shared, 0.1, 0.9, NODES_PER_ROBOT)],
        "bravo": [(shared, 0.5, 0.9, 10), (other, 0.1, 0.9, 20)],
    }
    scans: Scans = {}
    poses: dict[int, np.ndarray] = {}
    for r, (robot, legs) in enumerate(drives.items()):
        fractions = [(segment, f) for segment, lo, hi, n in legs for f in np.linspace(lo, hi, n)]
        for i, (segment, f) in enumerate(fractions):
            start, end = np.asarray(segment.start), np.asarray(segment.end)
            heading = np.degrees(np.arctan2(*(end - start)[::-1]))
            xy = start + f * (end - start) + rng.normal(0.0, 0.3, 2)
            z = float(world.floor_z(xy[None])[0]) + 0.8
            T = pose(xy[0], xy[1], z, heading + rng.normal(0.0, 5.0), rng.normal(0.0, 1.0))
            key = 1000 * r + i
            scans[key] = (robot, simulate_scan(world, T, lidar, rng).points)
            poses[key] = T
    return scans, poses


def built(scans: Scans, poses: dict[int, np.ndarray], config: VoxelMapConfig | None = None) -> VoxelMap:
    vmap = VoxelMap(config)
    for key, (robot, points) in scans.items():
        vmap.insert(key, robot, points, poses[key])
    return vmap


def assert_matches_full_render(vmap: VoxelMap, scans: Scans) -> None:
    """``points`` equals ``render_full`` of the scans in the map at the poses they were last rendered at."""
    present = {key: scan for key, scan in scans.items() if key in vmap}
    rendered = {key: vmap.rendered_pose(key) for key in present}
    xyz, owner, robots = vmap.points()
    full_xyz, full_owner, full_robots = render_full(present, rendered, vmap.config)
    assert xyz.shape == full_xyz.shape and len(vmap) == len(xyz)
    # Same voxels: the keys of the map's rows hold the reference's centroids.
    cells = unpack_voxel_keys(vmap.voxel_keys())
    assert np.all(np.floor(full_xyz / vmap.config.voxel_m + 1e-9) >= cells)
    assert np.all(np.floor(full_xyz / vmap.config.voxel_m - 1e-9) <= cells)
    np.testing.assert_allclose(xyz, full_xyz, atol=1e-6, rtol=0.0)
    assert [robots[i] for i in owner] == [full_robots[i] for i in full_owner]


def test_the_incremental_map_equals_a_full_render_after_inserts_and_repeated_partial_moves(sim_nodes) -> None:
    scans, poses = sim_nodes
    vmap = built(scans, poses)
    assert vmap.node_count == len(scans) and vmap.robots == ["alpha", "bravo"]
    assert_matches_full_render(vmap, scans)
    owner = vmap.points()[1]
    assert set(owner.tolist()) == {0, 1}  # both robots own voxels, and they share many
    alpha, bravo = ({k: s for k, s in scans.items() if s[0] == name} for name in ("alpha", "bravo"))
    assert len(vmap) < 0.9 * (len(built(alpha, poses)) + len(built(bravo, poses)))
    rng = np.random.default_rng(1)
    current = dict(poses)
    keys = sorted(scans)
    for _ in range(4):
        chosen = rng.choice(keys, size=len(keys) // 3, replace=False)
        for key in chosen:
            current[key] = nudged(current[key], rng.normal(0.0, 0.5, 3), rng.normal(0.0, 3.0))
        update = vmap.update(current)
        assert update.rendered == len(chosen) and update.skipped == len(keys) - len(chosen)
        assert update.points_changed == sum(len(scans[k][1]) for k in chosen)
        for key in chosen:
            np.testing.assert_array_equal(vmap.rendered_pose(key), current[key])
        assert_matches_full_render(vmap, scans)
    assert vmap.counters.rendered == 4 * (len(keys) // 3)


def test_nodes_that_moved_less_than_both_thresholds_stay_where_they_were_drawn(sim_nodes) -> None:
    scans, poses = sim_nodes
    vmap = built(scans, poses)
    before = vmap.points()[0]
    # A millimetre and a twentieth of a degree: the rest of the graph after a loop closure.
    jitter = {k: jittered(T, np.array([0.001, -0.001, 0.0]), 0.05) for k, T in poses.items()}
    update = vmap.update(jitter)
    assert (update.rendered, update.skipped, update.points_changed) == (0, len(poses), 0)
    assert update.voxels_touched.size == 0
    np.testing.assert_array_equal(vmap.points()[0], before)
    assert_matches_full_render(vmap, scans)  # at the poses they were rendered at, not the new ones
    at_new_poses = render_full(scans, jitter)[0]
    assert at_new_poses.shape != before.shape or not np.allclose(at_new_poses, before, atol=1e-6)


def test_small_moves_add_up_since_the_last_render_until_a_threshold_is_crossed(sim_nodes) -> None:
    scans, poses = sim_nodes
    config = VoxelMapConfig(moved_translation_m=0.05, moved_rotation_deg=0.5)
    key = next(iter(scans))
    vmap = built({key: scans[key]}, poses, config)
    T = poses[key]
    rendered = []
    for _ in range(3):  # 2 cm per update: 2, 4 (skipped), then 6 cm since the render
        T = jittered(T, np.array([0.02, 0.0, 0.0]), 0.0)
        rendered.append(vmap.update({key: T}).rendered)
    assert rendered == [0, 0, 1]
    for _ in range(2):  # 0.3 deg per update, no translation: 0.3 (skipped), then 0.6 deg
        T = jittered(T, np.zeros(3), 0.3)
        rendered.append(vmap.update({key: T}).rendered)
    assert rendered == [0, 0, 1, 0, 1]
    np.testing.assert_array_equal(vmap.rendered_pose(key), T)
    assert vmap.update({key: T}, force=True).rendered == 1
    assert_matches_full_render(vmap, {key: scans[key]})


def test_an_update_that_moves_five_percent_of_the_nodes_re_renders_only_those(sim_nodes) -> None:
    scans, poses = sim_nodes
    vmap = built(scans, poses)
    keys = sorted(scans)
    moved = keys[:: len(keys) // 3][:3]  # 3 of 60 nodes
    assert len(moved) / len(keys) == 0.05
    new = {k: nudged(T, np.array([0.4, -0.3, 0.05]), 2.0) if k in moved else T for k, T in poses.items()}
    update = vmap.update(new)
    assert (update.rendered, update.skipped, update.unknown) == (3, 57, 0)
    assert vmap.counters.rendered == 3 and vmap.counters.skipped == 57
    assert update.points_changed == sum(len(scans[k][1]) for k in moved)
    # The touched voxels are those the moved nodes left or entered, and nothing else.
    left = built({k: scans[k] for k in moved}, poses).voxel_keys()
    entered = built({k: scans[k] for k in moved}, new).voxel_keys()
    np.testing.assert_array_equal(update.voxels_touched, np.union1d(left, entered))
    assert update.voxels_touched.size < len(vmap) / 2
    # voxels() gives the published rows of exactly those voxels: centroids, or NaN where emptied.
    xyz, owner = vmap.voxels(update.voxels_touched)
    all_keys = vmap.voxel_keys()
    all_xyz, all_owner, _ = vmap.points()
    rows = np.searchsorted(all_keys, update.voxels_touched)
    occupied = np.isin(update.voxels_touched, all_keys)
    np.testing.assert_array_equal(xyz[occupied], all_xyz[rows[occupied]])
    np.testing.assert_array_equal(owner[occupied], all_owner[rows[occupied]])
    assert np.isnan(xyz[~occupied]).all() and (owner[~occupied] == -1).all() and (~occupied).any()
    assert_matches_full_render(vmap, scans)


def test_removing_a_robot_leaves_the_map_of_the_others_and_it_may_come_back(sim_nodes) -> None:
    scans, poses = sim_nodes
    vmap = built(scans, poses)
    assert vmap.remove_robot("bravo") == NODES_PER_ROBOT
    assert vmap.node_count == NODES_PER_ROBOT and vmap.counters.removed == NODES_PER_ROBOT
    assert vmap.robots == ["alpha", "bravo"]  # indices stay valid
    xyz, owner, _ = vmap.points()
    assert set(owner.tolist()) == {0}
    assert_matches_full_render(vmap, scans)
    alpha_only = {k: s for k, s in scans.items() if s[0] == "alpha"}
    np.testing.assert_allclose(xyz, render_full(alpha_only, poses)[0], atol=1e-6, rtol=0.0)
    assert vmap.remove_robot("charlie") == 0
    # The operator changes their mind: bravo's scans come back, at moved poses.
    for key, (robot, points) in scans.items():
        if robot == "bravo":
            vmap.insert(key, robot, points, nudged(poses[key], np.array([0.2, 0.0, 0.0]), 1.0))
    assert_matches_full_render(vmap, scans)
    assert vmap.remove(1000) and not vmap.remove(1000) and 1000 not in vmap
    assert_matches_full_render(vmap, scans)


def test_an_emptied_map_is_exactly_empty_and_can_be_filled_again(sim_nodes) -> None:
    scans, poses = sim_nodes
    few = dict(list(scans.items())[:6])
    vmap = built(few, poses)
    for key in few:
        assert vmap.remove(key)
    xyz, owner, _ = vmap.points()
    assert len(vmap) == 0 and xyz.shape == (0, 3) and owner.shape == (0,) and vmap.voxel_keys().size == 0
    vmap = built(few, poses)
    assert_matches_full_render(vmap, few)


def test_many_moves_back_and_forth_do_not_drift_and_do_not_grow_memory(sim_nodes) -> None:
    scans, poses = sim_nodes
    few = dict(list(scans.items())[:4])
    vmap = built(few, poses)
    start = vmap.points()[0]
    rng = np.random.default_rng(2)
    memory = []
    for i in range(60):
        # Far away and back: every move empties thousands of voxels and fills thousands of new ones.
        far = {
            k: nudged(T, np.array([50.0 * (i % 7 + 1), 0.0, 0.0]), rng.normal(0.0, 10.0))
            for k, T in poses.items()
            if k in few
        }
        vmap.update(far)
        vmap.update({k: poses[k] for k in few})
        memory.append(vmap.memory_bytes())
        if i == 9:
            rebuilds = vmap.counters.hash_rebuilds
    assert_matches_full_render(vmap, few)
    np.testing.assert_allclose(vmap.points()[0], start, atol=1e-9, rtol=0.0)
    # The hash kept its size and was rebuilt along the way: the tombstones of emptied voxels went.
    assert vmap.counters.hash_rebuilds > rebuilds
    assert max(memory[30:]) <= 1.25 * max(memory[:30])


def test_the_centroid_and_owner_of_a_voxel_follow_the_documented_rules() -> None:
    config = VoxelMapConfig(voxel_m=1.0)
    vmap = VoxelMap(config)
    # Voxel (0, 0, 0): zulu 3 points, alpha 2; voxel (1, 0, 0): zulu 2, alpha 2 (a tie).
    vmap.insert(
        1,
        "zulu",
        [[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3], [1.5, 0.5, 0.5], [1.7, 0.5, 0.5]],
        np.eye(4),
    )
    vmap.insert(2, "alpha", [[0.6, 0.6, 0.6], [0.8, 0.8, 0.8], [1.1, 0.5, 0.5], [1.3, 0.5, 0.5]], np.eye(4))
    xyz, owner, robots = vmap.points()
    assert robots == ["zulu", "alpha"] and len(vmap) == 2
    np.testing.assert_allclose(xyz, [[0.4, 0.4, 0.4], [1.4, 0.5, 0.5]], atol=1e-12)
    assert [robots[i] for i in owner] == ["zulu", "alpha"]  # most points; a tie goes to the first name
    shifted = pose(10.0, 0.0, 0.0)
    vmap.update({2: shifted})
    xyz, owner, robots = vmap.points()
    assert [robots[i] for i in owner] == ["zulu", "zulu", "alpha", "alpha"]
    np.testing.assert_array_equal(
        unpack_voxel_keys(vmap.voxel_keys()), [[0, 0, 0], [1, 0, 0], [10, 0, 0], [11, 0, 0]]
    )


def test_non_finite_points_are_dropped_and_counted(sim_nodes) -> None:
    scans, poses = sim_nodes
    key = next(iter(scans))
    robot, points = scans[key]
    dirty = points.astype(np.float64).copy()
    dirty[::50, 1] = np.nan
    dirty[7, 0] = np.inf
    bad = int(np.count_nonzero(~np.isfinite(dirty).all(axis=1)))
    vmap = VoxelMap()
    assert vmap.insert(key, robot, dirty, poses[key]) == len(points) - bad
    assert vmap.counters.dropped_points == bad
    clean = {key: (robot, dirty[np.isfinite(dirty).all(axis=1)])}
    assert_matches_full_render(vmap, clean)
    # A scan with no finite point is a node with nothing to draw; it can still be moved.
    vmap.insert(5, robot, np.full((10, 3), np.nan), poses[key])
    assert vmap.counters.dropped_points == bad + 10
    assert vmap.update({5: pose(3.0, 0.0, 0.0)}).rendered == 1
    assert_matches_full_render(vmap, {**clean, 5: (robot, np.empty((0, 3)))})


def test_the_map_keeps_its_own_copy_of_the_points() -> None:
    points = np.array([[0.1, 0.1, 0.1]], dtype=np.float32)
    vmap = VoxelMap()
    vmap.insert(1, "alpha", points, np.eye(4))
    points[:] = 50.0
    vmap.update({1: pose(1.0, 0.0, 0.0)})
    np.testing.assert_allclose(vmap.points()[0], [[1.1, 0.1, 0.1]], atol=1e-6)


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((5, 4)), "drop the intensity column"),
        (np.zeros(6), r"shape \(N, 3\)"),
        (np.zeros((2, 5, 3)), r"shape \(N, 3\)"),
        ([["a", "b", "c"]], "array of numbers"),
    ],
)
def test_a_scan_of_the_wrong_shape_is_refused_with_a_clear_message(points, message) -> None:
    vmap = VoxelMap()
    with pytest.raises(MapInputError, match=message) as err:
        vmap.insert(1, "alpha", points, np.eye(4))
    assert isinstance(err.value, ValueError) and isinstance(err.value, DataError)
    assert len(vmap) == 0 and vmap.node_count == 0 and vmap.robots == []


@pytest.mark.parametrize(
    ("T", "message"),
    [
        (np.eye(3), "must be a 4x4 matrix"),
        (np.full((4, 4), np.nan), "non-finite"),
        (np.ones((4, 4)), "not homogeneous"),
        (pose(5e6, 0.0, 0.0), "outside the voxel key range"),
    ],
)
def test_a_bad_pose_is_refused_at_insert_and_at_update_and_changes_nothing(T, message) -> None:
    vmap = VoxelMap()
    with pytest.raises(MapInputError, match=message):
        vmap.insert(1, "alpha", np.ones((4, 3)), T)
    assert 1 not in vmap
    vmap.insert(1, "alpha", np.ones((4, 3)), np.eye(4))
    vmap.insert(2, "alpha", np.zeros((4, 3)), np.eye(4))
    before = vmap.points()[0]
    with pytest.raises(MapInputError, match=message):
        vmap.update({2: pose(1.0, 0.0, 0.0), 1: T})  # node 2 is good, but no pose is applied
    np.testing.assert_array_equal(vmap.points()[0], before)
    np.testing.assert_array_equal(vmap.rendered_pose(2), np.eye(4))
    assert vmap.counters.rendered == 0


def test_a_pose_near_the_edge_of_the_key_range_is_checked_point_by_point() -> None:
    vmap = VoxelMap(VoxelMapConfig(voxel_m=0.01))  # keys reach 10 485.76 m
    vmap.insert(1, "alpha", [[0.0, 0.0, 0.0], [-100.0, 0.0, 0.0]], np.eye(4))
    # The quick bound (translation + extent) says "maybe out", but both points are inside.
    assert vmap.update({1: pose(10_450.0, 0.0, 0.0)}).rendered == 1
    with pytest.raises(MapInputError, match="outside the voxel key range"):
        vmap.update({1: pose(10_500.0, 0.0, 0.0)})
    np.testing.assert_array_equal(vmap.rendered_pose(1), pose(10_450.0, 0.0, 0.0))


def test_unknown_keys_are_ignored_and_counted() -> None:
    vmap = VoxelMap()
    vmap.insert(1, "alpha", np.ones((4, 3)), np.eye(4))
    update = vmap.update({1: pose(1.0, 0.0, 0.0), 7: np.eye(4), 8: "not a pose"})
    assert (update.rendered, update.unknown) == (1, 2)
    assert vmap.update({9: np.eye(4)}).unknown == 1
    assert vmap.counters.unknown_keys == 3
    # numpy integer keys find their nodes.
    assert vmap.update({np.int64(1): pose(2.0, 0.0, 0.0)}).rendered == 1


def test_a_key_inserted_twice_is_refused_and_the_first_scan_kept() -> None:
    vmap = VoxelMap()
    vmap.insert(1, "alpha", np.ones((4, 3)), np.eye(4))
    with pytest.raises(MapInputError, match="already in the map"):
        vmap.insert(1, "bravo", np.zeros((4, 3)), np.eye(4))
    np.testing.assert_allclose(vmap.points()[0], [[1.0, 1.0, 1.0]], atol=1e-6)
    assert vmap.robots == ["alpha"] and vmap.counters.inserted == 1
    with pytest.raises(MapInputError, match="non-empty name"):
        vmap.insert(2, "", np.ones((4, 3)), np.eye(4))
    with pytest.raises(KeyError):
        vmap.rendered_pose(3)


def test_the_configuration_is_strict() -> None:
    with pytest.raises(ValidationError):
        VoxelMapConfig(voxel_size=0.2)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        VoxelMapConfig(voxel_m=0.0)
    with pytest.raises(ValidationError):
        VoxelMapConfig(moved_translation_m=-1.0)
    config = VoxelMapConfig()
    with pytest.raises(ValidationError):
        config.voxel_m = 0.5  # type: ignore[misc]


def test_render_full_needs_a_pose_for_every_scan() -> None:
    with pytest.raises(MapInputError, match="scan 3 has no pose"):
        render_full({3: ("alpha", np.ones((2, 3)))}, {})
    xyz, owner, robots = render_full({}, {})
    assert xyz.shape == (0, 3) and owner.shape == (0,) and robots == []


def test_voxel_keys_pack_and_unpack_over_the_whole_range() -> None:
    ijk = np.array([[0, 0, 0], [-1, 2, -3], [2**20 - 1, -(2**20), 5], [-(2**20), 2**20 - 1, -(2**20)]])
    keys = pack_voxel_keys(ijk)
    assert np.all(keys >= 0) and np.unique(keys).size == 4
    np.testing.assert_array_equal(unpack_voxel_keys(keys), ijk)
    with pytest.raises(MapInputError):
        pack_voxel_keys([[2**20, 0, 0]])


def _kitti(folder: Path, frame: int) -> np.ndarray:
    # Every third point keeps the test fast and still leaves ~40 000 points per frame.
    return np.fromfile(folder / f"{frame:06d}.bin", dtype=np.float32).reshape(-1, 4)[::3, :3]


def test_real_kitti_scans_of_two_robots_match_a_full_render_through_moves_and_removal(
    shared_data: Path,
) -> None:
    folder = shared_data / "scans" / "kitti00"
    # Frames 0-5 of KITTI 00 about 0.69 m apart (registration of these frames); even frames are
    # "alpha", odd ones "bravo", so most voxels near the road are seen by both.
    scans: Scans = {f: ("alpha" if f % 2 == 0 else "bravo", _kitti(folder, f)) for f in range(6)}
    poses = {f: pose(0.69 * f, 0.0, 0.0, 0.1 * f) for f in scans}
    vmap = built(scans, poses, VoxelMapConfig(voxel_m=0.5))
    assert_matches_full_render(vmap, scans)
    owners = vmap.points()[1]
    assert 0.2 < np.mean(owners == 1) < 0.8
    current = dict(poses)
    for shift, turn in (([0.3, -0.2, 0.05], 2.0), ([-0.5, 0.1, 0.0], -1.0)):
        for f in (1, 4):
            current[f] = nudged(current[f], np.array(shift), turn)
        current = {
            f: jittered(T, np.array([0.002, 0.0, 0.0]), 0.02) if f not in (1, 4) else T
            for f, T in current.items()
        }
        update = vmap.update(current)
        assert (update.rendered, update.skipped) == (2, 4)
        assert_matches_full_render(vmap, scans)
    vmap.remove_robot("alpha")
    assert_matches_full_render(vmap, scans)
