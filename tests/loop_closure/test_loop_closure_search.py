"""Loop-closure candidate search: out-and-back routes, reclosing, several robots, the grid, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from openlamp.core.keys import key_index, make_key
from openlamp.errors import DataError
from openlamp.loop_closure.search import CandidateSearch, ReclosingMatrix, SearchConfig, View


def out_and_back(prefix: str = "a") -> list[tuple[int, np.ndarray, float]]:
    """A robot drives 50 m along x, steps 1 m to the side and drives back: a node every metre."""
    nodes = []
    for i in range(51):  # out: x = 0 .. 50 at y = 0, travel = x
        nodes.append((make_key(prefix, i), np.array([float(i), 0.0, 0.0]), float(i)))
    for m in range(51):  # back: x = 50 .. 0 at y = 1, travel = 51 + m
        nodes.append((make_key(prefix, 51 + m), np.array([50.0 - m, 1.0, 0.0]), 51.0 + m))
    return nodes


def test_a_node_on_the_way_back_finds_the_node_on_the_way_out_at_the_same_x_first() -> None:
    search = CandidateSearch()
    nodes = out_and_back()
    for key, position, travel in nodes[:-1]:
        search.add_node(key, position, travel)
    back = 51 + 30  # x = 20 on the way back
    key, position, travel = nodes[back]
    candidates = search.query(key, position, travel)
    assert [key_index(c.other_key) for c in candidates] == [20, 16, 24]
    first = candidates[0]
    assert first.key == key and first.distance_m == pytest.approx(1.0)
    assert first.travel_gap_m == pytest.approx(81.0 - 20.0)
    # Spread along the out path by more than 3 m; all within the radius; nearest first.
    assert [c.distance_m for c in candidates] == sorted(c.distance_m for c in candidates)
    assert all(c.distance_m <= 7.5 for c in candidates)


def test_recent_nodes_of_the_same_robot_are_not_candidates() -> None:
    search = CandidateSearch(SearchConfig(max_candidates=100, min_separation_m=0.0))
    nodes = out_and_back()
    for key, position, travel in nodes:
        search.add_node(key, position, travel)
    # Just after the turn (x = 49, travel 52) the nodes within 7.5 m are the out nodes x >= 42
    # (travel <= 50) and the first back nodes: all within 20 m of travel, odometry neighbours.
    key, position, travel = nodes[52]
    assert search.query(key, position, travel) == []
    everything = CandidateSearch(SearchConfig(max_candidates=100, min_separation_m=0.0, skip_recent_m=0.0))
    for node in nodes:
        everything.add_node(*node)
    near = {key_index(c.other_key) for c in everything.query(key, position, travel)}
    assert near == set(range(42, 51)) | (set(range(51, 60)) - {52})
    # Further back (x = 20, travel 81) only the way out is far enough along the path.
    key, position, travel = nodes[81]
    candidates = search.query(key, position, travel)
    assert candidates and all(c.travel_gap_m >= 20.0 and key_index(c.other_key) <= 50 for c in candidates)
    # A robot that never left the first 20 m has no candidates at all.
    alone = CandidateSearch()
    for key, position, travel in nodes[:20]:
        alone.add_node(key, position, travel)
    assert alone.query(*nodes[19]) == []


def test_after_a_closure_the_robot_travels_the_reclose_distance_before_the_next() -> None:
    search = CandidateSearch()
    closures = []
    for key, position, travel in out_and_back():
        found = search.query(key, position, travel)
        search.add_node(key, position, travel)
        if found:
            closures.append(travel)
            search.record_closure(key, found[0].other_key)
    assert len(closures) >= 3
    # Strictly more than 15 m of travel between closures, and a node every metre: exactly 16 m.
    np.testing.assert_allclose(np.diff(closures), 16.0)
    assert search.reclosing.as_dict() == {"a": {"a": closures[-1]}}


def test_reclosing_matrix_keeps_one_entry_per_ordered_pair() -> None:
    matrix = ReclosingMatrix(15.0)
    assert matrix.allows("a", "b", 0.0)
    matrix.record("a", "b", 100.0, 40.0)
    assert not matrix.allows("a", "b", 115.0) and matrix.allows("a", "b", 115.5)
    assert not matrix.allows("b", "a", 55.0) and matrix.allows("b", "a", 55.5)
    assert matrix.allows("a", "c", 101.0) and matrix.allows("a", "a", 101.0)
    matrix.record("a", "b", 90.0, 30.0)  # an older closure found late does not move P back
    assert matrix.as_dict() == {"a": {"b": 100.0}, "b": {"a": 40.0}}
    matrix.record("a", "a", 120.0, 60.0)
    assert matrix.get("a", "a") == 120.0 and matrix.get("c", "a") is None
    with pytest.raises(DataError, match="travelled_i"):
        matrix.record("a", "b", float("nan"), 1.0)


def crossing_robots() -> tuple[CandidateSearch, dict[str, list[tuple[int, np.ndarray, float]]]]:
    """Robots a (along x), b (along y) and c (diagonal) whose paths all cross at (30, 0, 0)."""
    search = CandidateSearch()
    routes: dict[str, list[tuple[int, np.ndarray, float]]] = {}
    directions = {"a": [1.0, 0.0, 0.0], "b": [0.0, 1.0, 0.0], "c": [np.sqrt(0.5), np.sqrt(0.5), 0.0]}
    for robot, direction in directions.items():
        route = []
        for i in range(61):
            position = np.array([30.0, 0.0, 0.0]) + (i - 30.0) * np.array(direction)
            route.append((make_key(robot, i), position, float(i)))
        routes[robot] = route
    for robot in "ab":
        for node in routes[robot]:
            search.add_node(*node)
    return search, routes


def test_two_robots_crossing_get_candidates_from_each_other() -> None:
    search, routes = crossing_robots()
    key, position, travel = routes["b"][30]  # b at the crossing
    candidates = search.query(key, position, travel)
    assert candidates and all(c.other_key >> 56 == ord("a") for c in candidates)
    assert key_index(candidates[0].other_key) == 30 and candidates[0].distance_m == pytest.approx(0.0)
    # b's own nodes near the crossing are its odometry neighbours.
    assert search.query(key, position, travel, robots=["b"]) == []
    assert [c.other_key for c in search.query(key, position, travel, robots=["a", "z"])] == [
        c.other_key for c in candidates
    ]


def test_each_pair_of_robots_has_its_own_reclosing_entry() -> None:
    search, routes = crossing_robots()
    for node in routes["c"]:
        search.add_node(*node)
    b_key, b_pos, b_travel = routes["b"][30]
    a_key, a_pos, a_travel = routes["a"][30]
    search.record_closure(b_key, a_key)
    assert search.reclosing.as_dict() == {"a": {"b": 30.0}, "b": {"a": 30.0}}
    from_b = search.query(b_key, b_pos, b_travel)
    assert from_b and {c.other_key >> 56 for c in from_b} == {ord("c")}
    from_a = search.query(a_key, a_pos, a_travel)
    assert from_a and {c.other_key >> 56 for c in from_a} == {ord("c")}
    # c never closed with anyone: it sees both.
    c_key, c_pos, c_travel = routes["c"][30]
    assert {c.other_key >> 56 for c in search.query(c_key, c_pos, c_travel)} == {ord("a"), ord("b")}
    # After 15 m more of its own travel, b may close with a again (an a node near b's later position).
    search.add_node(make_key("a", 1000), np.array([30.0, 16.0, 0.0]), 500.0)
    later_key, later_pos, later_travel = routes["b"][46]
    again = search.query(later_key, later_pos, later_travel, robots=["a"])
    assert [key_index(c.other_key) for c in again] == [1000]
    assert search.query(*routes["b"][45], robots=["a"]) == []


def test_update_positions_moves_nodes_between_cells() -> None:
    search = CandidateSearch()
    near, far = make_key("a", 0), make_key("a", 1)
    search.add_node(near, [0.0, 0.0, 0.0], 0.0)
    search.add_node(far, [500.0, 0.0, 0.0], 100.0)
    query = (make_key("a", 2), np.array([1.0, 1.0, 0.0]), 200.0)
    assert [c.other_key for c in search.query(*query)] == [near]
    search.update_positions({near: [-400.0, 3.0, 0.0], far: [2.0, 0.5, 0.0]})
    assert [c.other_key for c in search.query(*query)] == [far]
    np.testing.assert_allclose(search.position(far), [2.0, 0.5, 0.0])
    assert search.query(make_key("a", 3), [-400.0, 0.0, 0.0], 300.0)[0].other_key == near
    # A small move inside a cell, then a move across a cell border (at x = -7.5) by 2 cm.
    search.update_positions({far: [2.1, 0.5, 0.0]})
    search.update_positions({near: [-7.49, 0.0, 0.0]})
    search.update_positions({near: [-7.51, 0.0, 0.0]})
    assert [c.other_key for c in search.query(make_key("a", 4), [0.0, 0.0, 0.0], 300.0)] == [far]
    found = search.query(make_key("a", 5), [-0.02, 0.0, 0.0], 300.0)  # 7.49 m from near
    assert [c.other_key for c in found] == [far, near]
    assert found[1].distance_m == pytest.approx(7.49)


def brute_force(
    positions: np.ndarray, travel: np.ndarray, robots: list[str], q: int, radius: float, skip: float
) -> set[int]:
    distance = np.linalg.norm(positions - positions[q], axis=1)
    ok = distance <= radius
    same = np.array([r == robots[q] for r in robots])
    ok &= ~(same & (np.abs(travel - travel[q]) < skip))
    ok[q] = False
    return set(np.flatnonzero(ok).tolist())


def random_graph(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, list[str], list[int]]:
    """Three robots on random walks with 1 m steps in a 2-D-ish mine of a few hundred metres."""
    rng = np.random.default_rng(seed)
    robots = [("a", "b", "c")[i % 3] for i in range(n)]
    positions = np.empty((n, 3))
    travel = np.empty(n)
    state = {r: (rng.uniform(-100, 100, 3) * [1, 1, 0.05], 0.0, rng.uniform(0, 2 * np.pi)) for r in "abc"}
    for i, robot in enumerate(robots):
        position, odometer, heading = state[robot]
        heading += rng.normal(0.0, 0.3)
        position = position + np.array([np.cos(heading), np.sin(heading), rng.normal(0.0, 0.05)])
        position = np.clip(position, [-300, -300, -10], [300, 300, 10])
        state[robot] = (position, odometer + 1.0, heading)
        positions[i], travel[i] = position, odometer + 1.0
    keys = []
    counters = {"a": 0, "b": 0, "c": 0}
    for robot in robots:
        keys.append(make_key(robot, counters[robot]))
        counters[robot] += 1
    return positions, travel, robots, keys


def test_the_grid_finds_exactly_what_a_full_scan_finds() -> None:
    positions, travel, robots, keys = random_graph(3000, seed=1)
    config = SearchConfig(max_candidates=10_000, min_separation_m=0.0)
    search = CandidateSearch(config)
    for key, position, odometer in zip(keys, positions, travel, strict=True):
        search.add_node(key, position, odometer)
    index = {key: i for i, key in enumerate(keys)}
    for q in np.random.default_rng(2).choice(len(keys), 200, replace=False):
        found = search.query(keys[q], positions[q], travel[q])
        expected = brute_force(positions, travel, robots, q, config.search_radius_m, config.skip_recent_m)
        assert {index[c.other_key] for c in found} == expected
        assert [c.distance_m for c in found] == sorted(c.distance_m for c in found)


def test_a_query_touches_only_a_small_fraction_of_20000_nodes() -> None:
    positions, travel, _, keys = random_graph(20_000, seed=3)
    search = CandidateSearch()
    for key, position, odometer in zip(keys, positions, travel, strict=True):
        search.add_node(key, position, odometer)
    assert len(search) == 20_000 and search.robots == ["a", "b", "c"]
    queries = np.random.default_rng(4).choice(len(keys), 100, replace=False)
    found = 0
    for q in queries:
        found += len(search.query(keys[q], positions[q], travel[q]))
    assert found > 0  # the walks do cross themselves and each other
    assert search.distance_evaluations / (len(queries) * len(keys)) < 0.02


def test_candidates_are_spread_along_the_other_path_and_ordered_by_key_on_ties() -> None:
    search = CandidateSearch(SearchConfig(max_candidates=10, min_separation_m=3.0))
    # Nodes of b every 0.5 m along x; a's query sits above x = 0: symmetric pairs tie in distance.
    for i in range(-10, 11):
        search.add_node(make_key("b", i + 10), [0.5 * i, 0.0, 0.0], 0.5 * (i + 10))
    found = search.query(make_key("a", 0), [0.0, 2.0, 0.0], 0.0)
    along = [search.travelled(c.other_key) for c in found]
    assert along[0] == 5.0
    assert all(abs(x - y) > 3.0 for i, x in enumerate(along) for y in along[:i])
    assert [key_index(c.other_key) for c in found] == [10, 3, 17]
    again = search.query(make_key("a", 0), [0.0, 2.0, 0.0], 0.0)
    assert again == found


def test_bad_input_is_a_data_error_with_a_clear_message() -> None:
    search = CandidateSearch()
    search.add_node(make_key("a", 0), [0.0, 0.0, 0.0], 0.0)
    with pytest.raises(DataError, match=r"node a1 .* not finite"):
        search.add_node(make_key("a", 1), [0.0, np.nan, 0.0], 1.0)
    with pytest.raises(DataError, match=r"a0 is already in"):
        search.add_node(make_key("a", 0), [1.0, 0.0, 0.0], 1.0)
    with pytest.raises(DataError, match=r"3 numbers"):
        search.add_node(make_key("a", 2), [1.0, 0.0], 1.0)
    with pytest.raises(DataError, match=r"travel of node a3"):
        search.add_node(make_key("a", 3), [1.0, 0.0, 0.0], -1.0)
    with pytest.raises(DataError, match=r"cannot move node b7: it is not in"):
        search.update_positions({make_key("a", 0): [5.0, 0.0, 0.0], make_key("b", 7): [0.0, 0.0, 0.0]})
    np.testing.assert_array_equal(search.position(make_key("a", 0)), [0.0, 0.0, 0.0])  # nothing moved
    with pytest.raises(DataError, match=r"new position of node a0 is not finite"):
        search.update_positions({make_key("a", 0): [np.inf, 0.0, 0.0]})
    with pytest.raises(DataError, match=r"position of node a9 is not finite"):
        search.query(make_key("a", 9), [np.nan, 0.0, 0.0], 50.0)
    with pytest.raises(DataError, match=r"not in the loop-closure search"):
        search.travelled(make_key("c", 1))
    assert len(search) == 1 and make_key("a", 0) in search
    with pytest.raises(ValidationError):
        SearchConfig(search_radius_m=0.0)
    with pytest.raises(ValidationError):
        SearchConfig(radius=3.0)  # type: ignore[call-arg]


# ------------------------------------------------------------------ views
def _corridor_scan(lidar: str, yaw_deg: float, x: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A simulated lidar's sweep in a 60 x 4 m corridor, facing ``yaw_deg``, with its pose."""
    import trimesh

    from openlamp.sim.lidar import LIDAR_MODELS, simulate_scan
    from openlamp.sim.world import World

    box = trimesh.creation.box(extents=[60.0, 4.0, 3.0])
    box.apply_translation([0.0, 0.0, 1.5])
    box.invert()
    yaw = np.radians(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = [x, 0.0, 0.8]
    scan = simulate_scan(World(box), T, LIDAR_MODELS[lidar], np.random.default_rng(3))
    return scan.points, T


@pytest.fixture(scope="module")
def corridor_views() -> dict[tuple[str, int], View]:
    """Views of a 360 deg lidar and a 70 deg one facing either way along a corridor."""
    return {
        (lidar, yaw): View.of(*_corridor_scan(lidar, yaw))
        for lidar in ("vlp16", "mid70")
        for yaw in (0, 180, 20)
    }


def test_a_view_is_measured_from_the_scan_a_window_lidar_sees_a_window(
    corridor_views: dict[tuple[str, int], View],
) -> None:
    spinning, window = corridor_views[("vlp16", 0)], corridor_views[("mid70", 0)]
    # 70 deg of 360: 7 or 8 of the 36 sectors (one may be cut by the edge of the window).
    assert 7 <= int(window.seen.sum()) <= 9
    assert int(spinning.seen.sum()) >= 30
    # The window is ahead of the sensor: sectors around azimuth 0 (bins 17 and 18 of -180..180).
    assert window.seen[17] and window.seen[18] and not window.seen[0]
    # Turned 180 deg, it sees what the other way saw, in the common frame.
    turned = corridor_views[("mid70", 180)]
    assert not (turned.in_common_frame() & window.in_common_frame()).any()
    assert (turned.in_common_frame(0.0) == turned.seen).all()


def test_a_window_lidar_is_proposed_only_the_nodes_that_looked_the_same_way(
    corridor_views: dict[tuple[str, int], View],
) -> None:
    for lidar, expected in (("mid70", [0, 2]), ("vlp16", [0, 1, 2])):
        search = CandidateSearch(SearchConfig(min_separation_m=0.0))
        for index, yaw in enumerate((0, 180, 20)):
            view = corridor_views[(lidar, yaw)]
            search.add_node(make_key("a", index), [float(index), 0.0, 0.0], 10.0 * index, view)
        query = corridor_views[(lidar, 0)]
        found = search.query(make_key("b", 0), [0.5, 0.0, 0.0], 0.0, view=query)
        assert sorted(key_index(c.other_key) for c in found) == expected, lidar
        # Without a view (a caller that has none), every direction counts as seen.
        assert len(search.query(make_key("b", 0), [0.5, 0.0, 0.0], 0.0)) == 3
        # A node the optimiser turned round is proposed again; its position is moved too.
        T = np.eye(4)
        T[:3, 3] = [1.0, 0.0, 0.0]
        search.update_poses({make_key("a", 1): T})
        found = search.query(make_key("b", 0), [0.5, 0.0, 0.0], 0.0, view=query)
        assert sorted(key_index(c.other_key) for c in found) == [0, 1, 2], lidar


def test_a_view_rule_of_zero_proposes_every_way_and_bad_poses_are_refused(
    corridor_views: dict[tuple[str, int], View],
) -> None:
    search = CandidateSearch(SearchConfig(min_view_overlap=0.0))
    search.add_node(make_key("a", 0), [0.0, 0.0, 0.0], 0.0, corridor_views[("mid70", 180)])
    query = corridor_views[("mid70", 0)]
    assert len(search.query(make_key("b", 0), [0.0, 0.0, 0.0], 0.0, view=query)) == 1
    with pytest.raises(DataError, match="4 x 4"):
        search.update_poses({make_key("a", 0): np.zeros(3)})
    with pytest.raises(DataError, match="not in the loop-closure search"):
        search.update_poses({make_key("a", 7): np.eye(4)})
    # An empty scan says nothing about its view: it is not held back.
    empty = View.of(np.zeros((0, 3)), np.eye(4))
    assert not empty.seen.any()
    assert len(search.query(make_key("b", 0), [0.0, 0.0, 0.0], 0.0, view=empty)) == 1
