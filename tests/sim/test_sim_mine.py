"""The real mine as a world: its derived floor plan, the join to a procedural network, the simulator in it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely
from scipy.sparse.csgraph import connected_components, shortest_path
from scipy.spatial import cKDTree
from shapely.geometry import box
from shapely.ops import unary_union

from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.io.pointcloud import read_pcd, xyz
from openlamp.sim.artifact_placement import place_artifacts
from openlamp.sim.instruments import TotalStationConfig, station_position
from openlamp.sim.lidar import LidarConfig, simulate_scan
from openlamp.sim.mine import corridor_skeleton, mine_world
from openlamp.sim.routes import RouteConfig, network_graph, plan_routes, route_trajectory
from openlamp.sim.uwb import UwbConfig, drop_beacons
from openlamp.sim.world import Segment, World

CONFIG = RouteConfig(rate_hz=10.0)
HORIZONTAL = np.array([[np.cos(a), np.sin(a), 0.0] for a in np.arange(8) * np.pi / 4])
DOWN = np.array([0.0, 0.0, -1.0])


# --- helpers ---------------------------------------------------------------------------------------


def graph_of(segments: tuple[Segment, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Node positions, node degrees and the all-pairs shortest path lengths of a corridor layout."""
    points, adjacency = network_graph(World(None, segments[0].start, segments))
    weights = np.zeros((len(points), len(points)))
    for i, neighbours in adjacency.items():
        for j, length in neighbours:
            weights[i, j] = weights[j, i] = length
    degree = np.array([len(adjacency[i]) for i in range(len(points))])
    return points, degree, shortest_path(weights, directed=False)


def box_corridors(rects: list[tuple[float, float, float, float]], height: float = 3.0) -> np.ndarray:
    """Points on the floor, roof and walls of a union of axis-aligned box corridors."""
    step = 0.15
    plan = unary_union([box(*r) for r in rects])
    x0, y0, x1, y1 = plan.bounds
    gx, gy = (g.ravel() for g in np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step)))
    inside = shapely.contains_xy(plan, gx, gy)
    floor = np.c_[gx[inside], gy[inside], np.zeros(int(inside.sum()))]
    ring = plan.exterior
    xy = np.array([ring.interpolate(s).coords[0] for s in np.arange(0.0, ring.length, step)])
    zs = np.arange(0.0, height, step)
    walls = np.c_[np.repeat(xy, len(zs), axis=0), np.tile(zs, len(xy))]
    roof = floor + np.array([0.0, 0.0, height])
    return np.vstack([floor, roof, walls])


def mine_part(world: World, xy: np.ndarray) -> np.ndarray:
    """Which points are in the real mine (nearer its corridors than the procedural ones)."""
    procedural = next(k for k, s in enumerate(world.segments) if s.featureless)

    def distance(segments: tuple[Segment, ...]) -> np.ndarray:
        best = np.full(len(xy), np.inf)
        for s in segments:
            a, b = np.asarray(s.start), np.asarray(s.end)
            t = np.clip(((xy - a) @ (b - a)) / float((b - a) @ (b - a)), 0.0, 1.0)
            best = np.minimum(best, np.linalg.norm(xy - (a + t[:, None] * (b - a)), axis=1))
        return best

    return distance(world.segments[:procedural]) < distance(world.segments[procedural:])


# --- synthetic corridors: no shared data needed ---------------------------------------------------


@pytest.mark.parametrize(
    ("rects", "ends"),
    [
        ([(0.0, -2.0, 40.0, 2.0), (18.0, -2.0, 22.0, 20.0)], [(0.0, 0.0), (40.0, 0.0), (20.0, 20.0)]),
        (
            [(0.0, -2.0, 40.0, 2.0), (18.0, -20.0, 22.0, 20.0)],
            [(0.0, 0.0), (40.0, 0.0), (20.0, 20.0), (20.0, -20.0)],
        ),
    ],
    ids=["T", "plus"],
)
def test_the_skeleton_of_box_corridors_has_one_junction_and_an_end_per_arm(
    rects: list[tuple[float, float, float, float]], ends: list[tuple[float, float]]
) -> None:
    segments, floor = corridor_skeleton(box_corridors(rects))
    points, degree, _ = graph_of(segments)
    assert np.sum(degree >= 3) == 1
    assert np.sum(degree == 1) == len(ends)
    junction = points[degree >= 3][0]
    assert np.linalg.norm(junction - [20.0, 0.0]) < 1.5
    found = points[degree == 1]
    for end in ends:
        # An end of the skeleton sits about half a corridor width inside the corridor's end.
        assert np.min(np.linalg.norm(found - end, axis=1)) < 3.0
    assert np.asarray(segments[0].start) in found  # segment 0 leaves from an end: the gate
    for s in segments:
        d = np.subtract(s.end, s.start)
        angle = np.degrees(np.arctan2(abs(d[1]), abs(d[0])))
        assert min(angle, 90.0 - angle) < 5.0  # along x or along y, as the corridors are
        assert 3.0 < s.width_m < 5.0  # 4 m corridors
        assert not s.featureless
    np.testing.assert_allclose(floor(np.array([[10.0, 0.0], [20.0, 10.0], [-50.0, 3.0]])), 0.0, atol=0.05)


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((0, 3)), "finite points"),
        (np.full((100, 3), np.nan), "finite points"),
        (np.zeros((100, 2)), r"\(N, 3\) points, got shape \(100, 2\)"),
        (np.zeros(30), r"\(N, 3\) points"),
    ],
    ids=["empty", "nan", "two-columns", "flat"],
)
def test_bad_point_clouds_are_data_errors(points: np.ndarray, message: str) -> None:
    with pytest.raises(DataError, match=message):
        corridor_skeleton(points)
    with pytest.raises(DataError, match=message):
        mine_world(points)


def test_a_network_joined_to_closed_box_corridors_is_reached_through_their_far_end() -> None:
    points = box_corridors([(0.0, -2.0, 40.0, 2.0), (18.0, -2.0, 22.0, 20.0)])
    world = mine_world(points, seed=1)
    entrance = next(s for s in world.segments if s.featureless)
    direction = np.subtract(entrance.end, entrance.start)
    direction /= np.linalg.norm(direction)
    back = np.asarray(entrance.start) - 5.0 * direction
    origin = np.r_[back, world.floor_z(back[None])[0] + 1.2][None]
    ray = np.r_[direction, 0.0][None]
    assert world.raycast(origin, ray, 500.0)[0] > 40.0  # through the cut end wall, down the entrance
    assert mine_world(points, join=False).raycast(origin, ray, 500.0)[0] < 8.0  # the end wall
    for route in plan_routes(world, 3, CONFIG, seed=1):
        poses = route_trajectory(world, route, CONFIG).positions[::20]
        assert np.all(world.raycast(poses, np.tile(DOWN, (len(poses), 1)), 5.0) < 1.5)


def test_the_network_turns_away_when_straight_on_would_run_into_the_mine() -> None:
    # A hook: its far end points south, back at its own first drift 12 m away.
    hook = [
        (0.0, -2.0, 62.0, 2.0),
        (58.0, -2.0, 62.0, 42.0),
        (8.0, 38.0, 62.0, 42.0),
        (8.0, 12.0, 12.0, 42.0),
    ]
    world = mine_world(box_corridors(hook), seed=0)
    first = next(k for k, s in enumerate(world.segments) if s.featureless)
    entrance = world.segments[first]
    assert np.linalg.norm(np.subtract(entrance.start, (10.0, 14.0))) < 3.0
    heading = np.degrees(np.arctan2(*np.subtract(entrance.end, entrance.start)[::-1]))
    assert abs(heading - -90.0) >= 15.0 - 1e-6
    mine_xy = np.array([p for s in world.segments[:first] for p in (s.start, s.end)])
    for s in world.segments[first + 1 :]:
        for p in (s.start, s.end):
            assert np.min(np.linalg.norm(mine_xy - p, axis=1)) > 10.0


def test_clutter_over_a_scanned_floor_goes_and_an_obstacle_that_hides_the_floor_stays() -> None:
    points = box_corridors([(0.0, -4.0, 40.0, 4.0)])
    # A pillar at x = 12 hides the floor under it; a scanner's operator at x = 28 does not.
    pillar = np.array(
        [
            (12.0 + dx, dy, z)
            for dx in np.arange(-0.5, 0.55, 0.1)
            for dy in (-0.5, 0.5)
            for z in np.arange(0.0, 3.0, 0.1)
        ]
    )
    pillar = np.vstack([pillar, pillar[:, [1, 0, 2]] + [12.0, -12.0, 0.0]])
    under = (np.abs(points[:, 0] - 12.0) < 0.5) & (np.abs(points[:, 1]) < 0.5) & (points[:, 2] < 0.1)
    operator = np.array(
        [(28.0 + dx, dy, z) for dx in (-0.2, 0.2) for dy in (-0.2, 0.2) for z in np.arange(0.4, 1.8, 0.1)]
    )
    world = mine_world(np.vstack([points[~under], pillar, operator]), join=False)
    along = np.array([[1.0, 0.0, 0.0]])
    assert world.raycast(np.array([[5.0, 0.0, 1.0]]), along, 100.0)[0] == pytest.approx(6.5, abs=0.35)
    assert world.raycast(np.array([[20.0, 0.0, 1.0]]), along, 100.0)[0] > 15.0


def test_a_blob_without_corridors_is_a_data_error() -> None:
    blob = np.random.default_rng(0).normal(0.0, 0.05, (200, 3))
    with pytest.raises(DataError, match=r"corridors|floor"):
        corridor_skeleton(blob)


def test_floor_lookups_need_xy_rows() -> None:
    _, floor = corridor_skeleton(box_corridors([(0.0, -2.0, 40.0, 2.0)]))
    assert floor(np.array([5.0, 0.0])).shape == (1,)
    with pytest.raises(DataError, match=r"\(N, 2\)"):
        floor(np.zeros((3, 1)))


# --- the real mine ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def points(shared_data: Path) -> np.ndarray:
    return xyz(read_pcd(shared_data / "worlds" / "mine_jinchuan_a.pcd"))


@pytest.fixture(scope="module")
def world(points: np.ndarray) -> World:
    return mine_world(points, seed=0)


@pytest.fixture(scope="module")
def trajectories(world: World) -> list[Trajectory]:
    return [route_trajectory(world, route, CONFIG) for route in plan_routes(world, 3, CONFIG, seed=0)]


def test_the_mines_skeleton_is_one_network_of_drifts_and_cross_cuts(points: np.ndarray) -> None:
    segments, _ = corridor_skeleton(points)
    _, degree, distance = graph_of(segments)
    assert connected_components(np.isfinite(distance), directed=False)[0] == 1
    assert np.isfinite(distance).all()
    assert np.sum(degree >= 3) >= 3
    assert distance.max() > 80.0  # the main drift, end to end
    assert distance[0].max() == pytest.approx(distance.max())  # the gate is an end of the diameter
    for s in segments:
        assert 1.0 <= s.width_m <= 10.0
        assert not s.featureless
    # Ends are shared exactly: two ends are the same point or clearly apart (the planner merges < 1 m).
    ends = np.array([p for s in segments for p in (s.start, s.end)])
    gaps = np.linalg.norm(ends[:, None] - ends[None], axis=2)
    assert np.all((gaps == 0.0) | (gaps > 1.0))


def test_the_floor_under_route_poses_is_the_lowest_map_points_there(
    points: np.ndarray, world: World, trajectories: list[Trajectory]
) -> None:
    tree = cKDTree(points[:, :2])
    poses = np.vstack([t.positions[::20] for t in trajectories])
    poses = poses[mine_part(world, poses[:, :2])]
    assert len(poses) > 50
    errors = []
    for p in poses:
        near = points[tree.query_ball_point(p[:2], 1.0), 2]
        if len(near) >= 10:
            errors.append(world.floor_z(p[None, :2])[0] - np.percentile(near, 2))
    assert len(errors) > 0.9 * len(poses)
    assert np.mean(np.abs(errors) < 0.5) > 0.95


def test_the_procedural_network_carries_on_from_the_mines_far_end(world: World) -> None:
    first = next(k for k, s in enumerate(world.segments) if s.featureless)
    mine, network = world.segments[:first], world.segments[first:]
    entrance = network[0]
    _, _, distance = graph_of(world.segments)
    assert np.isfinite(distance).all()  # one network: the join is a shared node
    assert world.gate_xy == mine[0].start
    # The join is where the mine's longest route from the gate ends.
    mine_nodes, _, mine_distance = graph_of(mine)
    far = mine_nodes[int(np.argmax(mine_distance[0]))]
    assert np.linalg.norm(np.asarray(entrance.start) - far) < 1.0
    # No procedural corridor runs through the mine.
    mine_xy = np.array([p for s in mine for p in (s.start, s.end)])
    for s in network[1:]:
        for p in (s.start, s.end):
            assert np.min(np.linalg.norm(mine_xy - p, axis=1)) > 10.0


def test_a_ray_along_the_join_passes_from_the_mine_into_the_network(points: np.ndarray, world: World) -> None:
    entrance = next(s for s in world.segments if s.featureless)
    join = np.asarray(entrance.start)
    direction = np.subtract(entrance.end, entrance.start)
    direction /= np.linalg.norm(direction)
    back = join - 6.0 * direction  # inside the mine's far drift
    origin = np.r_[back, world.floor_z(back[None])[0] + 1.2]
    ray = np.r_[direction, 0.0][None]
    assert world.raycast(origin[None], ray, 500.0)[0] > 6.0 + 15.0
    # Without the join, the mine's far end is closed there.
    alone = mine_world(points, join=False)
    assert alone.raycast(origin[None], ray, 500.0)[0] < 12.0


def test_a_robot_drives_through_the_mine_into_the_network(world: World) -> None:
    first = next(k for k, s in enumerate(world.segments) if s.featureless)
    mine_nodes = {p for s in world.segments[:first] for p in (s.start, s.end)}
    network_nodes = {p for s in world.segments[first:] for p in (s.start, s.end)} - mine_nodes
    routes = plan_routes(world, 3, CONFIG, seed=0)
    visits = [
        (any(tuple(p) in mine_nodes for p in r[1:-1]), any(tuple(p) in network_nodes for p in r))
        for r in routes
    ]
    assert any(m and n for m, n in visits)


def test_the_routes_stay_inside_the_world(world: World, trajectories: list[Trajectory]) -> None:
    gate = np.asarray(world.gate_xy)
    for trajectory in trajectories:
        assert np.linalg.norm(trajectory.positions[0, :2] - gate) < 1.0
        poses = trajectory.positions[::20]
        down = world.raycast(poses, np.tile(DOWN, (len(poses), 1)), 50.0)
        assert np.mean(down < 1.5) > 0.98
        ranges = np.stack([world.raycast(poses, np.tile(d, (len(poses), 1)), 300.0) for d in HORIZONTAL], 1)
        assert np.mean(np.isfinite(ranges).all(axis=1)) > 0.95  # walled in all round
        assert np.mean((ranges < 30.0).sum(axis=1) >= 6) > 0.9
        assert np.mean(ranges.min(axis=1) > 0.3) > 0.95  # not inside a wall or clutter


def test_artifacts_beacons_and_the_total_station_stand_inside(
    world: World, trajectories: list[Trajectory]
) -> None:
    artifacts = place_artifacts(world, 10, seed=0)
    assert len(artifacts) == 10
    in_mine = [a for a in artifacts if mine_part(world, a.position[None, :2])[0]]
    assert in_mine
    for artifact in in_mine:
        origin = artifact.position[None]
        assert world.raycast(origin, DOWN[None], 5.0)[0] < 1.0
        ranges = world.raycast(np.tile(origin, (8, 1)), HORIZONTAL, 300.0)
        assert np.isfinite(ranges).all()
        assert ranges.min() < 3.0  # by a wall
    beacons = drop_beacons(world, {f"robot_{k}": t for k, t in enumerate(trajectories)}, UwbConfig())
    assert beacons
    for beacon in beacons:
        assert world.raycast(beacon.position[None], DOWN[None], 5.0)[0] < 1.0
    station = station_position(world, TotalStationConfig())
    assert world.raycast(station[None], DOWN[None], 5.0)[0] < 2.0
    assert np.isfinite(world.raycast(np.tile(station, (8, 1)), HORIZONTAL, 300.0)).all()


def test_a_lidar_scan_in_the_mine_sees_its_walls(world: World, trajectories: list[Trajectory]) -> None:
    trajectory = trajectories[0]
    inside = np.flatnonzero(mine_part(world, trajectory.positions[:, :2]))
    pose = trajectory.poses[inside[len(inside) // 3]]
    config = LidarConfig()
    scan = simulate_scan(world, pose, config, np.random.default_rng(0))
    beams = config.channels * round(360.0 / config.azimuth_resolution_deg)
    assert len(scan.points) > 0.9 * beams
    ranges = np.linalg.norm(scan.points, axis=1)
    assert np.mean(ranges < 40.0) > 0.9


def test_the_same_seed_builds_the_same_world(points: np.ndarray, world: World) -> None:
    again = mine_world(points, seed=0)
    assert again.mesh.vertices.tobytes() == world.mesh.vertices.tobytes()
    assert again.mesh.faces.tobytes() == world.mesh.faces.tobytes()
    assert again.segments == world.segments
