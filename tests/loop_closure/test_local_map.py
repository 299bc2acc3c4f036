"""Where a closure's fit against the target's keyed scan fails, it is tried against the target's local
map: its robot's keyed scans within ``gicp.local_map_m`` of travel, placed by the estimate; the overlap
is then the source's share only, and must reach the robot's median."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.keys import key_index, make_key
from openlamp.eval.truth_scores import truth_at
from openlamp.loop_closure.store import ScanStore
from openlamp.loop_closure.verify import GicpConfig, Verification, match_quality, prepare_scan
from openlamp.nodes.config import BaseConfig, RobotConfig
from openlamp.runtime.replay import replay_robots
from openlamp.sim.lidar import lidar_model
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.world import TunnelConfig
from openlamp.sim.world_loader import load_world


def _at(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    a = np.radians(yaw_deg)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[0, 3] = x
    return T


def _store(
    count: int, missing: set[int] = frozenset()
) -> tuple[ScanStore, dict[int, float], dict[int, np.ndarray]]:
    """Robot a's nodes a0.. a metre apart along x (each turned a little), scans of a few points each."""
    store = ScanStore(GicpConfig(local_map_m=4.0))
    travel, poses = {}, {}
    rng = np.random.default_rng(0)
    for i in range(count):
        key = make_key("a", i)
        travel[key], poses[key] = float(i), _at(float(i), 3.0 * i)
        if i not in missing:
            store.add_unprepared(key, rng.normal(size=(40, 3)))
    store.add_unprepared(make_key("b", 5), rng.normal(size=(40, 3)))  # another robot: never in a's map
    travel[make_key("b", 5)], poses[make_key("b", 5)] = 5.0, _at(5.0)
    return store, travel, poses


def test_the_local_map_holds_the_robots_scans_within_its_travel_placed_by_the_estimate() -> None:
    store, travel, poses = _store(20)
    target = make_key("a", 10)
    around = store.around(target, travel.get, poses.__getitem__)
    assert sorted(key_index(k) for k, _ in around) == [6, 7, 8, 9, 11, 12, 13, 14]
    for key, T in around:
        np.testing.assert_allclose(T, np.linalg.inv(poses[target]) @ poses[key], atol=1e-12)
    points = store.local_map(target, around)
    assert points.dtype == np.float32 and len(points) == 9 * 40
    # each neighbour's points land where the estimate puts them, in the target's frame
    key, T = around[0]
    moved = store.points(key) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(points[40:80], moved, atol=1e-5)


def test_the_local_map_steps_over_a_few_missing_scans_and_stops_at_a_longer_gap() -> None:
    store, travel, poses = _store(20, missing={12})
    target = make_key("a", 10)
    near = sorted(key_index(k) for k, _ in store.around(target, travel.get, poses.__getitem__))
    assert near == [6, 7, 8, 9, 11, 13, 14]
    store, travel, poses = _store(20, missing={11, 12, 13, 14})
    far = sorted(key_index(k) for k, _ in store.around(target, travel.get, poses.__getitem__))
    assert far == [6, 7, 8, 9]


def test_without_a_span_there_is_no_local_map_and_the_target_scan_stands_alone() -> None:
    store, travel, poses = _store(5)
    alone = ScanStore(GicpConfig(local_map_m=None))
    alone.add_unprepared(make_key("a", 0), store.points(make_key("a", 0)))
    alone.add_unprepared(make_key("a", 1), store.points(make_key("a", 1)))
    assert alone.around(make_key("a", 0), travel.get, poses.__getitem__) == []
    assert store.around(make_key("a", 3), lambda key: None, poses.__getitem__) == []


def test_against_a_local_map_the_overlap_is_the_sources_share_alone() -> None:
    rng = np.random.default_rng(1)
    wall = np.c_[rng.uniform(0, 40, 4000), np.full(4000, 2.0), rng.uniform(0, 3, 4000)]
    floor = np.c_[rng.uniform(0, 40, 4000), rng.uniform(-2, 2, 4000), np.zeros(4000)]
    world = np.vstack([wall, floor])
    source_points = world[world[:, 0] < 10.0]  # what one scan saw: a quarter of the map
    config = GicpConfig()
    source = prepare_scan(source_points, config)
    as_scan = prepare_scan(world, config)
    as_map = prepare_scan(world, config, local_map=True)
    scan_quality, ratio, _ = match_quality(as_scan, source, np.eye(4), config)
    map_quality, map_ratio, _ = match_quality(as_map, source, np.eye(4), config)
    assert ratio > 0.95 and map_ratio == ratio
    assert scan_quality.overlap < 0.35  # the target's way: most of it lies beyond the source
    assert map_quality.overlap == pytest.approx(ratio)


@pytest.mark.parametrize("section", [RobotConfig, BaseConfig])
def test_a_local_map_reaching_the_odometry_neighbours_is_refused(section: type) -> None:
    with pytest.raises(
        ValueError, match=r"gicp.local_map_m \(12\) must be at most half of search.skip_recent_m \(20\)"
    ):
        section.model_validate({"gicp": {"local_map_m": 12.0}})
    assert section.model_validate({"gicp": {"local_map_m": None}}).gicp.local_map_m is None


class _Scans:
    """Two Mid-70 robots' keyed scans in the real mine, in one store, with their true poses and travel."""

    def __init__(self) -> None:
        world = load_world("mine", TunnelConfig(), 0)
        config = MissionConfig(robots=2, seed=0, lidar=lidar_model("mid70"), artifacts=0, duration_s=120)
        mission = simulate_mission(config, world)
        robots, _ = replay_robots(mission.messages(workers=0))
        self.store = ScanStore(RobotConfig().gicp)
        self.poses: dict[int, np.ndarray] = {}
        self.travel: dict[int, float] = {}
        self.keys: dict[str, list[int]] = {}
        for name, robot in robots.items():
            stamps = {node.key: node.stamp for node in robot.graph.nodes()}
            keys = sorted(robot.scans.keys(), key=key_index)
            poses = truth_at(mission.robots[name].trajectory, np.array([stamps[k] for k in keys]))
            steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
            for key, T, travel in zip(keys, poses, np.r_[0.0, np.cumsum(steps)], strict=True):
                self.store.add_unprepared(key, robot.scans.points(key))
                self.poses[key], self.travel[key] = T, float(travel)
            self.store.references.update(robot.scans.references)  # each robot's own, as the base holds them
            self.keys[name] = keys

    def verify(self, target: int, source: int, guess: np.ndarray, local_map: bool) -> Verification:
        """The verdict on a pair, against the target's scan alone or its local map (placed by the truth)."""
        around = self.store.around(target, self.travel.get, self.poses.__getitem__) if local_map else []
        return self.store.verify(target, source, guess, RobotConfig().max_closure_sigma_m, around)


@pytest.fixture(scope="module")
def mine_scans() -> _Scans:
    return _Scans()


def _yaw(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


def _pairs_in_view(scans: _Scans) -> list[tuple[int, int]]:
    """The two robots' pairs of nodes within 6 m facing within 30 deg of each other (in the 70 deg window)."""
    return [
        (a, b)
        for a in scans.keys["alpha"]
        for b in scans.keys["bravo"]
        if np.linalg.norm(scans.poses[a][:3, 3] - scans.poses[b][:3, 3]) < 6.0
        and abs((_yaw(scans.poses[a]) - _yaw(scans.poses[b]) + np.pi) % (2 * np.pi) - np.pi) < np.radians(30)
    ]


def test_a_local_map_closes_the_narrow_lidars_revisits_a_single_scan_cannot(mine_scans: _Scans) -> None:
    # Both robots leave the mine's entrance the same way: pairs of their nodes within 6 m that face
    # within 30 deg of each other (in the Mid-70's 70 deg window), from guesses 1.2 m off.
    scans, rng = mine_scans, np.random.default_rng(0)
    pairs = _pairs_in_view(scans)
    assert len(pairs) > 100
    chosen = [pairs[i] for i in rng.choice(len(pairs), 40, replace=False)]
    accepted = {False: 0, True: 0}
    rescued = 0
    for a, b in chosen:
        T = np.linalg.inv(scans.poses[a]) @ scans.poses[b]
        guess = T.copy()
        guess[:3, 3] += rng.uniform(-1.2, 1.2, 3) * [1.0, 1.0, 0.2]
        for local_map in (False, True):
            verdict = scans.verify(a, b, guess, local_map)
            rescued += verdict.local_map
            if verdict.accepted:
                accepted[local_map] += 1
                error = np.linalg.inv(T) @ verdict.T_target_source
                assert np.linalg.norm(error[:3, 3]) < 0.5, (local_map, verdict.reason)
    # One Mid-70 sweep covers part of its window, two passes different parts of it: the scans alone
    # fail a third of these pairs for overlap or convergence; against the map nearly all pass.
    assert accepted[True] >= 33, accepted
    assert accepted[True] >= accepted[False] + 5, accepted
    assert rescued == accepted[True] - accepted[False]  # the scan's own verdict first, the map's after


def test_a_local_map_refuses_places_far_apart_laid_over_each_other(mine_scans: _Scans) -> None:
    scans, rng = mine_scans, np.random.default_rng(1)
    keys = [k for name in ("alpha", "bravo") for k in scans.keys[name]]
    tried = accepted = 0
    while tried < 40:
        a, b = (keys[i] for i in rng.choice(len(keys), 2, replace=False))
        if np.linalg.norm(scans.poses[a][:3, 3] - scans.poses[b][:3, 3]) < 25.0:
            continue
        tried += 1
        guess = np.eye(4)  # within 2 m and 15 deg of each other, where the truth is 25 m or more
        guess[:3, :3] = _at(0.0, rng.uniform(-15.0, 15.0))[:3, :3]
        guess[:3, 3] = rng.uniform(-2.0, 2.0, 3) * [1.0, 1.0, 0.1]
        accepted += scans.verify(a, b, guess, local_map=True).accepted
    assert accepted == 0


def test_a_narrow_lidars_closures_keep_the_roll_its_scans_do_not_hold(mine_scans: _Scans) -> None:
    # The Mid-70's 70 deg cone looks along the drift: its scans hold the roll about the view axis
    # with a few hundredths of the lever arms, and GICP wanders about it. The verifier keeps the
    # guess's rotation there and says so in the closure's covariance (``observability``).
    scans, rng = mine_scans, np.random.default_rng(0)
    pairs = _pairs_in_view(scans)
    chosen = [pairs[i] for i in rng.choice(len(pairs), 40, replace=False)]
    offsets = rng.uniform(-1.2, 1.2, (len(chosen), 3)) * [1.0, 1.0, 0.2]
    default = RobotConfig().gicp
    errors: dict[bool, list[float]] = {True: [], False: []}
    beyond_3_sigma = {True: 0, False: 0}
    for per_axis in (True, False):
        scans.store.gicp = default.model_copy(
            update={"rotation_keeps_guess": per_axis, "rotation_floor_by_axis": per_axis}
        )
        for (a, b), offset in zip(chosen, offsets, strict=True):
            T = np.linalg.inv(scans.poses[a]) @ scans.poses[b]
            guess = T.copy()
            guess[:3, 3] += offset
            verdict = scans.verify(a, b, guess, local_map=True)
            if not verdict.accepted:
                continue
            turn = lie.so3_log((np.linalg.inv(T) @ verdict.T_target_source)[None, :3, :3])[0]
            errors[per_axis].append(float(np.degrees(np.linalg.norm(turn))))
            sigmas = float(np.sqrt(turn @ np.linalg.solve(verdict.covariance[:3, :3], turn)))
            beyond_3_sigma[per_axis] += sigmas > 3.0
    scans.store.gicp = default
    assert len(errors[True]) >= 30 and len(errors[False]) >= 30
    assert np.median(errors[True]) < 0.8 * np.median(errors[False]), errors
    assert max(errors[True]) < 5.0, errors  # a false closure by the benchmarks' measure
    assert beyond_3_sigma[True] <= beyond_3_sigma[False] / 2, beyond_3_sigma
