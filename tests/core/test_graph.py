"""Tests of openlamp.core.graph.PoseGraph: building, versions, diffs, merge and estimate updates."""

from __future__ import annotations

import itertools

import gtsam
import numpy as np
import pytest

from openlamp.backend.factors import edge_factor
from openlamp.core.geometry import poses_equal
from openlamp.core.graph import (
    Edge,
    EdgeKind,
    IncrementalGraph,
    PoseGraph,
    is_consecutive,
    measurement_dim,
)
from openlamp.core.keys import key_index, make_key
from openlamp.errors import DataError, GraphError

I3 = np.eye(3)
I6 = np.eye(6)


def a(i: int) -> int:
    return make_key("a", i)


def b(i: int) -> int:
    return make_key("b", i)


def odom2(k0: int, k1: int, dx: float = 1.0, index: int = 0) -> Edge:
    return Edge(EdgeKind.ODOMETRY, (k0, k1), gtsam.Pose2(dx, 0.0, 0.1), I3, index=index)


def se2_chain(keys: list[int], rng: np.random.Generator | None = None) -> PoseGraph:
    """Return an SE(2) graph of odometry along ``keys``, with random estimates when ``rng`` is given."""
    graph = PoseGraph()
    for i, key in enumerate(keys):
        if rng is None:
            pose = gtsam.Pose2(float(i), 0.0, 0.0)
        else:
            x, y, t = rng.uniform(-5.0, 5.0, size=3)
            pose = gtsam.Pose2(float(x), float(y), float(t))
        graph.add_node(key, pose, stamp=float(i))
    for k0, k1 in itertools.pairwise(keys):
        graph.add_edge(odom2(k0, k1))
    return graph


def sample_graph() -> PoseGraph:
    """Return a small SE(3) graph with odometry, a loop closure, a prior and a landmark."""
    rng = np.random.default_rng(0)
    graph = PoseGraph()
    for i in range(5):
        rot = gtsam.Rot3.Expmap(rng.normal(scale=0.1, size=3))
        graph.add_node(a(i), gtsam.Pose3(rot, rng.normal(size=3)), stamp=10.0 + i)
    for i in range(4):
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (a(i), a(i + 1)), gtsam.Pose3(gtsam.Rot3(), [1.0, 0, 0]), I6))
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(4), a(0)), gtsam.Pose3(gtsam.Rot3(), [-4.0, 0, 0]), 2 * I6))
    graph.add_edge(Edge(EdgeKind.PRIOR, (a(0),), gtsam.Pose3(), 100 * I6))
    graph.add_node(make_key("A", 0), np.array([1.0, 2.0, 3.0]))
    graph.add_edge(Edge(EdgeKind.LANDMARK, (a(2), make_key("A", 0)), np.array([0.5, 0.5, 0.5]), I3))
    return graph


def assert_same_graph(left: PoseGraph, right: PoseGraph) -> None:
    assert left.keys() == right.keys()
    assert left.pose_dim == right.pose_dim
    for x in left.nodes():
        y = right.node(x.key)
        assert x.stamp == y.stamp
        if isinstance(x.estimate, gtsam.Pose2 | gtsam.Pose3):
            assert poses_equal(x.estimate, y.estimate, tol=0.0)
        else:
            assert np.array_equal(x.estimate, y.estimate)
    assert len(left.edges) == len(right.edges)
    for e, f in zip(left.edges, right.edges, strict=True):
        assert e.identity == f.identity
        assert e.same_as(f, tol=0.0)


# ---- adding nodes and edges -----------------------------------------------------------------------


def test_add_node_stores_key_estimate_and_stamp() -> None:
    graph = PoseGraph()
    assert graph.add_node(a(0), gtsam.Pose2(1.0, 2.0, 0.3), stamp=5)
    assert a(0) in graph
    assert len(graph) == 1
    node = graph.node(a(0))
    assert node.stamp == 5.0
    assert isinstance(node.stamp, float)
    assert poses_equal(graph.estimate(a(0)), gtsam.Pose2(1.0, 2.0, 0.3))
    assert graph.pose_dim == 2
    assert repr(node) == "Node(a0, stamp=5.0)"


def test_add_node_keeps_insertion_order() -> None:
    graph = PoseGraph()
    for key in (b(3), a(0), 7):
        graph.add_node(key, gtsam.Pose3())
    assert graph.keys() == [b(3), a(0), 7]
    assert [n.key for n in graph.nodes()] == [b(3), a(0), 7]
    assert graph.pose_dim == 3


def test_add_node_accepts_2d_and_3d_points() -> None:
    graph = PoseGraph()
    assert graph.add_node(make_key("A", 0), [1.0, 2.0, 3.0])
    assert graph.add_node(make_key("B", 0), (1.0, 2.0))
    assert graph.pose_dim is None
    np.testing.assert_array_equal(graph.estimate(make_key("A", 0)), [1.0, 2.0, 3.0])


def test_add_edge_returns_consecutive_ids() -> None:
    graph = se2_chain([a(0), a(1), a(2)])
    assert len(graph.edges) == 2
    assert graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(2), a(0)), gtsam.Pose2(), I3)) == 2
    assert graph.edge(2).kind == EdgeKind.LOOP_CLOSURE
    assert graph.find_edge(EdgeKind.ODOMETRY, (a(1), a(2))) == 1
    assert graph.find_edge(EdgeKind.ODOMETRY, (a(2), a(1))) is None
    assert graph.edge_ids(EdgeKind.ODOMETRY) == [0, 1]
    assert graph.edge_ids(EdgeKind.LOOP_CLOSURE) == [2]
    assert graph.edge_ids() == [0, 1, 2]
    assert repr(graph.edge(2)) == "Edge(loop_closure a2-a0#0)"


def test_parallel_edges_are_told_apart_by_index() -> None:
    graph = se2_chain([a(0), a(1)])
    keys = (a(0), a(1))
    assert graph.next_parallel_index(EdgeKind.ODOMETRY, keys) == 1
    assert graph.add_edge(odom2(*keys, dx=1.5, index=1)) == 1
    assert graph.next_parallel_index(EdgeKind.ODOMETRY, keys) == 2
    assert graph.next_parallel_index(EdgeKind.LOOP_CLOSURE, keys) == 0


def test_a_repeated_node_is_ignored_and_returns_false() -> None:
    graph = PoseGraph()
    assert graph.add_node(a(0), gtsam.Pose2(), stamp=1.0)
    version = graph.version
    assert graph.add_node(a(0), gtsam.Pose2(), stamp=1.0) is False
    assert graph.version == version
    assert len(graph) == 1


def test_a_repeated_edge_is_ignored_and_returns_none() -> None:
    graph = se2_chain([a(0), a(1)])
    version = graph.version
    assert graph.add_edge(odom2(a(0), a(1))) is None
    assert graph.version == version
    assert len(graph.edges) == 1


def test_a_node_with_a_different_stamp_conflicts() -> None:
    graph = PoseGraph()
    graph.add_node(a(0), gtsam.Pose2(), stamp=1.0)
    with pytest.raises(GraphError, match=r"node a0 conflicts with the existing one \(stamp 1.0 vs 2.0"):
        graph.add_node(a(0), gtsam.Pose2(), stamp=2.0)
    with pytest.raises(GraphError, match="node a0 conflicts"):
        graph.add_node(a(0), gtsam.Pose2())


def test_a_node_with_a_different_estimate_type_conflicts() -> None:
    graph = PoseGraph()
    graph.add_node(a(0), gtsam.Pose2())
    with pytest.raises(GraphError, match="Pose2 vs Point3"):
        graph.add_node(a(0), np.zeros(3))


def test_an_edge_with_a_different_measurement_conflicts() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(GraphError, match="conflicts with the existing edge of the same identity"):
        graph.add_edge(odom2(a(0), a(1), dx=2.0))
    with pytest.raises(GraphError, match="conflicts with the existing edge"):
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (a(0), a(1)), gtsam.Pose2(1.0, 0.0, 0.1), 2 * I3))


@pytest.mark.parametrize(
    "pose",
    [
        gtsam.Pose2(np.nan, 0.0, 0.0),
        gtsam.Pose2(0.0, 0.0, np.inf),
        gtsam.Pose3(gtsam.Rot3(), np.array([0.0, np.nan, 0.0])),
    ],
    ids=["pose2-x", "pose2-theta", "pose3-y"],
)
def test_a_nan_pose_raises_data_error(pose: gtsam.Pose2 | gtsam.Pose3) -> None:
    graph = PoseGraph()
    with pytest.raises(DataError, match="node a0 has a non-finite pose estimate"):
        graph.add_node(a(0), pose)
    assert len(graph) == 0
    assert graph.version == 0


@pytest.mark.parametrize("point", [[np.nan, 0.0, 0.0], [1.0], [1.0, 2.0, 3.0, 4.0]])
def test_a_bad_point_raises_data_error(point: list[float]) -> None:
    with pytest.raises(DataError, match="needs a finite pose or 2D/3D point"):
        PoseGraph().add_node(make_key("A", 0), point)


def test_a_non_finite_stamp_raises_data_error() -> None:
    graph = PoseGraph()
    with pytest.raises(DataError, match="non-finite stamp"):
        graph.add_node(a(0), gtsam.Pose2(), stamp=float("nan"))
    assert len(graph) == 0


def test_a_nan_measurement_raises_data_error() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(DataError, match="has a non-finite measurement"):
        graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(0), a(1)), gtsam.Pose2(np.nan, 0.0, 0.0), I3))
    graph.add_node(make_key("A", 0), np.zeros(3))
    with pytest.raises(DataError, match="has a non-finite measurement"):
        graph.add_edge(Edge(EdgeKind.LANDMARK, (a(0), make_key("A", 0)), np.array([0.0, np.nan, 0.0]), I3))


def test_an_edge_to_an_unknown_node_raises() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(GraphError, match="refers to unknown node a7"):
        graph.add_edge(odom2(a(1), a(7)))
    with pytest.raises(GraphError, match="refers to unknown node b0"):
        graph.add_edge(Edge(EdgeKind.PRIOR, (b(0),), gtsam.Pose2(), I3))


def test_a_self_loop_raises() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(GraphError, match="connects a node to itself"):
        graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(1), a(1)), gtsam.Pose2(), I3))


@pytest.mark.parametrize(
    ("kind", "keys"), [(EdgeKind.PRIOR, 2), (EdgeKind.ODOMETRY, 1), (EdgeKind.LOOP_CLOSURE, 3)]
)
def test_an_edge_with_the_wrong_number_of_keys_raises(kind: EdgeKind, keys: int) -> None:
    graph = se2_chain([a(0), a(1), a(2)])
    with pytest.raises(GraphError, match=r"edge needs \d key\(s\), got"):
        graph.add_edge(Edge(kind, tuple(a(i) for i in range(keys)), gtsam.Pose2(), I3))


def test_mixing_se2_and_se3_nodes_raises() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(GraphError, match=r"node a2 is SE\(3\) but the graph is SE\(2\)"):
        graph.add_node(a(2), gtsam.Pose3())
    assert a(2) not in graph
    graph3 = PoseGraph()
    graph3.add_node(a(0), gtsam.Pose3())
    with pytest.raises(GraphError, match=r"is SE\(2\) but the graph is SE\(3\)"):
        graph3.add_node(a(1), gtsam.Pose2())


def test_an_se3_measurement_in_an_se2_graph_raises() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(GraphError, match=r"is SE\(3\) but the graph is SE\(2\)"):
        graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(0), a(1)), gtsam.Pose3(), I6))


@pytest.mark.parametrize(
    ("measurement", "information"),
    [(gtsam.Pose2(), I6), (gtsam.Pose3(), I3), (gtsam.Pose2(), np.eye(2)), (gtsam.Pose3(), np.eye(7))],
)
def test_an_information_matrix_of_the_wrong_size_raises(
    measurement: gtsam.Pose2 | gtsam.Pose3, information: np.ndarray
) -> None:
    graph = PoseGraph()
    pose = gtsam.Pose2() if isinstance(measurement, gtsam.Pose2) else gtsam.Pose3()
    graph.add_node(a(0), pose)
    graph.add_node(a(1), pose)
    with pytest.raises(DataError, match=r"information of Edge\(odometry a0-a1#0\) must be \dx\d"):
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (a(0), a(1)), measurement, information))
    assert len(graph.edges) == 0


def test_an_indefinite_or_nan_information_matrix_raises() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(DataError, match="is not positive semi-definite"):
        graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(0), a(1)), gtsam.Pose2(), -I3))
    with pytest.raises(DataError, match="has non-finite entries"):
        graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(0), a(1)), gtsam.Pose2(), np.full((3, 3), np.nan)))


def test_measurement_dim_follows_the_edge_kind() -> None:
    assert measurement_dim(EdgeKind.ODOMETRY, gtsam.Pose2()) == 3
    assert measurement_dim(EdgeKind.LOOP_CLOSURE, gtsam.Pose3()) == 6
    assert measurement_dim(EdgeKind.UWB_RANGE, 4.2) == 1
    assert measurement_dim(EdgeKind.ATTITUDE, np.array([0.0, 0.0, -1.0])) == 2
    assert measurement_dim(EdgeKind.LANDMARK, np.zeros(3)) == 3
    assert measurement_dim(EdgeKind.POSITION_FIX, np.zeros(2)) == 2


def test_unknown_nodes_and_edge_ids_raise_graph_error() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(GraphError, match="unknown node a9"):
        graph.node(a(9))
    with pytest.raises(GraphError, match="unknown node a9"):
        graph.estimate(a(9))
    with pytest.raises(GraphError, match="unknown edge id 1"):
        graph.edge(1)
    with pytest.raises(GraphError, match="unknown edge id -1"):
        graph.edge(-1)


def test_is_consecutive_needs_the_same_pose_prefix_and_adjacent_indices() -> None:
    assert is_consecutive(a(3), a(4))
    assert is_consecutive(a(4), a(3))
    assert is_consecutive(3, 4)
    assert not is_consecutive(a(3), a(5))
    assert not is_consecutive(a(3), b(4))
    assert not is_consecutive(make_key("A", 3), make_key("A", 4))


# ---- versions and diffs ---------------------------------------------------------------------------


def test_version_advances_once_per_node_or_edge_added() -> None:
    graph = PoseGraph()
    assert graph.version == 0
    graph.add_node(a(0), gtsam.Pose2())
    assert graph.version == 1
    graph.add_node(a(1), gtsam.Pose2())
    graph.add_edge(odom2(a(0), a(1)))
    assert graph.version == 3
    graph.add_node(a(1), gtsam.Pose2())  # repeat
    graph.add_edge(odom2(a(0), a(1)))  # repeat
    with pytest.raises(GraphError):
        graph.add_edge(odom2(a(0), a(1), dx=9.0))  # conflict
    graph.update_estimates({a(0): gtsam.Pose2(3.0, 0.0, 0.0)})  # not structural
    assert graph.version == 3


def test_diff_since_zero_holds_the_whole_graph() -> None:
    graph = sample_graph()
    inc = graph.diff(0)
    assert isinstance(inc, IncrementalGraph)
    assert inc.since == 0
    assert inc.version == graph.version
    assert [n.key for n in inc.nodes] == graph.keys()
    assert inc.edges == graph.edges
    assert len(inc) == len(graph) + len(graph.edges)


def test_diff_since_a_version_returns_only_the_new_nodes_and_edges() -> None:
    graph = se2_chain([a(0), a(1), a(2)])
    since = graph.version
    assert len(graph.diff(since)) == 0
    graph.add_node(a(3), gtsam.Pose2(3.0, 0.0, 0.0))
    graph.add_edge(odom2(a(2), a(3)))
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(3), a(0)), gtsam.Pose2(), I3))
    inc = graph.diff(since)
    assert inc.since == since
    assert inc.version == graph.version == since + 3
    assert [n.key for n in inc.nodes] == [a(3)]
    assert [e.identity for e in inc.edges] == [
        (EdgeKind.ODOMETRY, (a(2), a(3)), 0),
        (EdgeKind.LOOP_CLOSURE, (a(3), a(0)), 0),
    ]
    # An edge added between two old nodes after the cut is new too.
    cut = graph.version
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(2), a(0)), gtsam.Pose2(), I3))
    later = graph.diff(cut)
    assert later.nodes == ()
    assert [e.keys for e in later.edges] == [(a(2), a(0))]


def test_diff_at_every_version_holds_exactly_what_came_after_it() -> None:
    graph = sample_graph()
    total = len(graph) + len(graph.edges)
    for since in range(graph.version + 1):
        assert len(graph.diff(since)) == total - since


# ---- merge ----------------------------------------------------------------------------------------


def test_merge_into_an_empty_graph_reproduces_the_graph() -> None:
    graph = sample_graph()
    copy = PoseGraph()
    report = copy.merge(graph.diff(0))
    assert report.nodes_added == len(graph)
    assert report.edges_added == len(graph.edges)
    assert report.duplicates == 0
    assert report.rejected == []
    assert_same_graph(copy, graph)
    assert copy.version == graph.version


def test_merge_accepts_a_pose_graph_directly() -> None:
    graph = sample_graph()
    copy = PoseGraph()
    copy.merge(graph)
    assert_same_graph(copy, graph)


def test_merge_is_idempotent_and_counts_duplicates() -> None:
    graph = sample_graph()
    base = PoseGraph()
    first = base.merge(graph)
    version = base.version
    second = base.merge(graph)
    assert first.nodes_added == len(graph)
    assert second.nodes_added == 0
    assert second.edges_added == 0
    assert second.duplicates == len(graph) + len(graph.edges)
    assert second.rejected == []
    assert base.version == version
    assert sum(base.rejections.values()) == 0
    assert_same_graph(base, graph)


def test_merging_increments_one_after_another_rebuilds_the_graph() -> None:
    robot = se2_chain([a(0), a(1), a(2)])
    base = PoseGraph()
    base.merge(robot.diff(0))
    since = robot.version
    robot.add_node(a(3), gtsam.Pose2(3.0, 0.0, 0.0), stamp=3.0)
    robot.add_edge(odom2(a(2), a(3)))
    report = base.merge(robot.diff(since))
    assert (report.nodes_added, report.edges_added, report.duplicates) == (1, 1, 0)
    assert_same_graph(base, robot)


def conflicting_copy(graph: PoseGraph) -> PoseGraph:
    """Return a graph with ``graph``'s nodes and, for its first edge, one of the same identity but
    another measurement."""
    other = PoseGraph()
    for node in graph.nodes():
        other.add_node(node.key, node.estimate, node.stamp)
    first = graph.edge(0)
    other.add_edge(Edge(first.kind, first.keys, gtsam.Pose2(5.0, 0.0, 0.0), first.information, first.index))
    return other


def test_merge_rejects_a_conflicting_edge_counts_it_and_keeps_the_accepted_data() -> None:
    base = se2_chain([a(0), a(1)])
    kept = base.edge(0)
    other = conflicting_copy(base)
    other.add_node(a(2), gtsam.Pose2(2.0, 0.0, 0.0), stamp=2.0)
    other.add_edge(odom2(a(1), a(2)))
    report = base.merge(other)
    assert report.nodes_added == 1
    assert report.edges_added == 1
    assert report.duplicates == 2
    assert len(report.rejected) == 1
    assert "Edge(odometry a0-a1#0) conflicts with the existing edge" in report.rejected[0]
    assert base.rejections["edge"] == 1
    assert base.rejections["node"] == 0
    assert base.edge(0) is kept
    assert poses_equal(base.edge(0).measurement, gtsam.Pose2(1.0, 0.0, 0.1))
    assert base.find_edge(EdgeKind.ODOMETRY, (a(1), a(2))) == 1
    assert a(2) in base


def test_merge_rejects_a_conflicting_node_and_the_edges_that_need_it_stay_consistent() -> None:
    base = PoseGraph()
    base.add_node(a(0), gtsam.Pose2(), stamp=1.0)
    other = PoseGraph()
    other.add_node(a(0), gtsam.Pose2(), stamp=9.0)
    other.add_node(a(1), gtsam.Pose2(), stamp=2.0)
    other.add_edge(odom2(a(0), a(1)))
    report = base.merge(other)
    assert base.rejections["node"] == 1
    assert len(report.rejected) == 1
    assert "conflicts with the existing one" in report.rejected[0]
    assert base.node(a(0)).stamp == 1.0
    assert report.nodes_added == 1
    assert report.edges_added == 1


def test_merge_rejections_accumulate_over_merges() -> None:
    base = se2_chain([a(0), a(1)])
    other = conflicting_copy(base)
    base.merge(other)
    report = base.merge(other)
    assert base.rejections["edge"] == 2
    assert len(report.rejected) == 1
    assert report.duplicates == 2


def test_merge_of_an_se3_graph_into_an_se2_graph_rejects_everything() -> None:
    base = se2_chain([a(0), a(1)])
    other = PoseGraph()
    other.add_node(b(0), gtsam.Pose3())
    other.add_node(b(1), gtsam.Pose3())
    other.add_edge(Edge(EdgeKind.ODOMETRY, (b(0), b(1)), gtsam.Pose3(), I6))
    report = base.merge(other)
    assert report.nodes_added == 0
    assert report.edges_added == 0
    assert len(report.rejected) == 3
    assert base.rejections == {"node": 2, "edge": 1}
    assert base.keys() == [a(0), a(1)]


# ---- estimates ------------------------------------------------------------------------------------


def test_values_hold_every_estimate() -> None:
    graph = sample_graph()
    values = graph.values()
    assert values.size() == len(graph)
    assert poses_equal(values.atPose3(a(3)), graph.estimate(a(3)), tol=0.0)
    np.testing.assert_array_equal(values.atPoint3(make_key("A", 0)), [1.0, 2.0, 3.0])
    assert graph.values([a(1), a(2)]).size() == 2


def test_update_estimates_from_gtsam_values() -> None:
    graph = sample_graph()
    values = gtsam.Values()
    new_pose = gtsam.Pose3(gtsam.Rot3.Rz(0.5), np.array([7.0, 8.0, 9.0]))
    values.insert(a(2), new_pose)
    values.insert(make_key("A", 0), np.array([4.0, 5.0, 6.0]))
    old = graph.estimate(a(1))
    assert graph.update_estimates(values) == 2
    assert poses_equal(graph.estimate(a(2)), new_pose, tol=0.0)
    np.testing.assert_array_equal(graph.estimate(make_key("A", 0)), [4.0, 5.0, 6.0])
    assert graph.estimate(a(1)) is old
    assert graph.node(a(2)).stamp == 12.0


def test_update_estimates_from_all_values_of_a_copy() -> None:
    graph = se2_chain([a(0), a(1), a(2)])
    moved = se2_chain([a(0), a(1), a(2)], rng=np.random.default_rng(0))
    assert graph.update_estimates(moved.values()) == 3
    for node in graph.nodes():
        assert poses_equal(node.estimate, moved.estimate(node.key), tol=0.0)


def test_update_estimates_from_a_dict() -> None:
    graph = se2_chain([a(0), a(1)])
    assert graph.update_estimates({a(1): gtsam.Pose2(5.0, 6.0, 0.7)}) == 1
    assert poses_equal(graph.estimate(a(1)), gtsam.Pose2(5.0, 6.0, 0.7), tol=0.0)
    assert graph.node(a(1)).stamp == 1.0
    assert graph.update_estimates({}) == 0


def test_update_estimates_with_an_unknown_key_raises_and_changes_nothing() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(GraphError, match="solver result holds unknown node b4"):
        graph.update_estimates({a(0): gtsam.Pose2(9.0, 9.0, 0.0), b(4): gtsam.Pose2()})
    assert poses_equal(graph.estimate(a(0)), gtsam.Pose2())
    values = gtsam.Values()
    values.insert(a(0), gtsam.Pose2(9.0, 9.0, 0.0))
    values.insert(b(4), gtsam.Pose2())
    with pytest.raises(GraphError, match="solver result holds unknown node b4"):
        graph.update_estimates(values)
    assert poses_equal(graph.estimate(a(0)), gtsam.Pose2())


def test_update_estimates_with_a_nan_pose_raises_data_error() -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises(DataError, match="non-finite pose estimate"):
        graph.update_estimates({a(0): gtsam.Pose2(np.nan, 0.0, 0.0)})


@pytest.mark.parametrize("estimate", [gtsam.Pose3(), np.array([1.0, 2.0])], ids=["pose3", "point2"])
def test_update_estimates_from_a_dict_rejects_an_estimate_of_another_type(
    estimate: gtsam.Pose3 | np.ndarray,
) -> None:
    graph = se2_chain([a(0), a(1)])
    with pytest.raises((GraphError, DataError)):
        graph.update_estimates({a(0): estimate})


def test_update_estimates_from_values_rejects_a_value_of_another_type_with_an_openlamp_error() -> None:
    graph = se2_chain([a(0), a(1)])
    values = gtsam.Values()
    values.insert(a(1), gtsam.Pose3())
    with pytest.raises((GraphError, DataError)):
        graph.update_estimates(values)


# ---- trajectories ---------------------------------------------------------------------------------


def test_trajectories_separate_two_plain_id_odometry_chains() -> None:
    graph = se2_chain([0, 1, 2, 3, 4])
    other = se2_chain([10, 11, 12])
    graph.merge(other)
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (2, 11), gtsam.Pose2(), I3))
    labels = graph.trajectories()
    assert labels == {0: 0, 1: 0, 2: 0, 3: 0, 4: 0, 10: 10, 11: 10, 12: 10}


def test_trajectories_separate_two_symbol_chains_and_skip_landmarks() -> None:
    graph = se2_chain([a(0), a(1), a(2)])
    for key in (b(0), b(1)):
        graph.add_node(key, gtsam.Pose2(), stamp=float(key_index(key)))
    graph.add_edge(odom2(b(0), b(1)))
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(1), b(1)), gtsam.Pose2(), I3))
    graph.add_node(make_key("A", 0), np.zeros(2))
    labels = graph.trajectories()
    assert set(labels) == {a(0), a(1), a(2), b(0), b(1)}
    assert {labels[a(i)] for i in range(3)} == {a(0)}
    assert {labels[b(i)] for i in range(2)} == {b(0)}


def test_trajectories_give_every_unconnected_pose_its_own_label() -> None:
    graph = PoseGraph()
    for key in (5, 6, 7):
        graph.add_node(key, gtsam.Pose3())
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (5, 7), gtsam.Pose3(), I6))
    assert graph.trajectories() == {5: 5, 6: 6, 7: 7}


# ---- aliasing ------------------------------------------------------------------------------------
def L(i: int) -> int:
    return make_key("A", i)


def sighted_graph() -> PoseGraph:
    """Three poses; landmarks A0 (seen from a0, a1) and A1 (seen from a1 twice, a2), a loop closure."""
    graph = PoseGraph()
    for i in range(3):
        graph.add_node(a(i), gtsam.Pose3(gtsam.Rot3(), np.array([float(i), 0.0, 0.0])), stamp=float(i))
    graph.add_node(L(0), np.array([1.0, 2.0, 0.0]), stamp=0.5)
    graph.add_node(L(1), np.array([1.1, 2.0, 0.0]), stamp=1.5)
    for i in range(2):
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (a(i), a(i + 1)), gtsam.Pose3(), I6))
    graph.add_edge(
        Edge(EdgeKind.LANDMARK, (a(0), L(0)), np.array([1.0, 2.0, 0.0]), I3, source="artifact:drill")
    )
    graph.add_edge(
        Edge(EdgeKind.LANDMARK, (a(1), L(0)), np.array([0.0, 2.0, 0.0]), I3, source="artifact:drill")
    )
    graph.add_edge(
        Edge(EdgeKind.LANDMARK, (a(1), L(1)), np.array([0.1, 2.0, 0.0]), I3, 0, source="artifact:drill")
    )
    graph.add_edge(
        Edge(EdgeKind.LANDMARK, (a(1), L(1)), np.array([0.1, 2.1, 0.0]), I3, 1, source="artifact:drill")
    )
    graph.add_edge(
        Edge(EdgeKind.LANDMARK, (a(2), L(1)), np.array([-0.9, 2.0, 0.0]), I3, source="artifact:drill")
    )
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a(0), a(2)), gtsam.Pose3(), I6))
    return graph


def test_aliased_replaces_the_aliased_node_and_keeps_every_edge_id() -> None:
    graph = sighted_graph()
    copy = graph.aliased({L(1): L(0)})
    assert L(1) not in copy and L(0) in copy and len(copy) == len(graph) - 1
    assert len(copy.edges) == len(graph.edges)
    for edge_id, (old, new) in enumerate(zip(graph.edges, copy.edges, strict=True)):
        assert new.kind == old.kind and new.measurement is old.measurement and new.source == old.source
        assert new.keys == tuple(L(0) if k == L(1) else k for k in old.keys), edge_id
    # a1 saw both: its sightings of A1 take the next free parallel indices after its sighting of A0.
    assert [e.index for e in copy.edges if e.keys == (a(1), L(0))] == [0, 1, 2]
    assert len({e.identity for e in copy.edges}) == len(copy.edges)
    assert graph.edge(4).keys == (a(1), L(1))  # the original is untouched
    np.testing.assert_allclose(copy.estimate(L(0)), graph.estimate(L(0)))


def test_aliased_with_no_aliases_is_an_equal_copy() -> None:
    graph = sample_graph()
    assert_same_graph(graph.aliased({}), graph)


@pytest.mark.parametrize(
    ("aliases", "message"),
    [
        ({L(1): L(1)}, "cannot stand for itself"),
        ({L(7): L(0)}, "unknown node A7"),
        ({L(1): L(7)}, "unknown node A7"),
        ({L(1): L(0), L(0): a(0)}, "aliased itself"),
        ({L(1): a(1)}, "cannot stand for"),
        ({a(2): a(0)}, "itself"),  # the loop closure a0-a2 would join a0 to itself
    ],
)
def test_aliased_refuses_what_cannot_be_one_node(aliases: dict[int, int], message: str) -> None:
    with pytest.raises(GraphError, match=message):
        sighted_graph().aliased(aliases)


def test_an_aliased_copy_is_a_graph_of_its_own() -> None:
    graph = sighted_graph()
    copy = graph.aliased({L(1): L(0)})
    copy.update_estimates({L(0): np.array([5.0, 5.0, 5.0]), a(1): gtsam.Pose3()})
    np.testing.assert_allclose(graph.estimate(L(0)), [1.0, 2.0, 0.0])
    assert copy.pose_dim == 3 and copy.version == len(copy) + len(copy.edges)
    rebuilt = PoseGraph()
    assert rebuilt.merge(copy).rejected == []  # every edge of the copy passes the graph's own checks
    assert_same_graph(rebuilt, copy)
    with pytest.raises(GraphError):
        copy.add_edge(Edge(EdgeKind.LANDMARK, (a(0), L(1)), np.zeros(3), I3))  # A1 is gone


def test_aliasing_again_gives_the_same_remapped_edges_and_their_factors() -> None:
    graph = sighted_graph()
    first = graph.aliased({L(1): L(0)})
    again = graph.aliased({L(1): L(0)})
    remapped = [i for i, e in enumerate(graph.edges) if first.edge(i) is not e]
    assert remapped == [4, 5, 6]  # the sightings of A1
    for edge_id in remapped:
        assert again.edge(edge_id) is first.edge(edge_id)  # the same object: its GTSAM factor is kept
        assert edge_factor(again.edge(edge_id)) is edge_factor(first.edge(edge_id))
    # Other aliases make other edges, and the first aliasing's copy is not changed by them.
    other = graph.aliased({L(0): L(1)})
    assert other.edge(2).keys == (a(0), L(1)) and first.edge(2).keys == (a(0), L(0))
    assert graph.aliased({L(1): L(0)}).edge(4).keys == (a(1), L(0))
