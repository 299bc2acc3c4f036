"""Tests of openlamp.nodes.solve.GraphSolver, the solve bookkeeping both nodes share, on small graphs:
true and false closures, verdicts held across solves, the kept PCM and when it is rebuilt, artifact
aliases and their write-back, solving part of a graph, and a failed solve that changes nothing."""

from __future__ import annotations

from collections import Counter
from typing import Any

import gtsam
import numpy as np
import pytest

from openlamp.backend.robust import RobustConfig
from openlamp.backend.solvers import SolverConfig
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key
from openlamp.mapping.artifact_table import ARTIFACT_SOURCE, AssociationConfig
from openlamp.nodes import solve as solve_module
from openlamp.nodes.solve import GraphSolver

INFORMATION = np.diag([1e4, 1e4, 1e4, 400.0, 400.0, 400.0])  # 0.01 rad, 5 cm
LAP = 28  # nodes of one lap of the 10 m x 4 m rectangle, 1 m apart


def a(i: int) -> int:
    """Robot a's pose key ``i``."""
    return make_key("a", i)


def b(i: int) -> int:
    """Robot b's pose key ``i``."""
    return make_key("b", i)


def add(graph: PoseGraph, edge: Edge) -> int:
    """Add a new edge to ``graph``; return its id."""
    edge_id = graph.add_edge(edge)
    assert edge_id is not None
    return edge_id


def point(graph: PoseGraph, key: int) -> np.ndarray:
    """The estimate of point node ``key``."""
    estimate = graph.estimate(key)
    assert isinstance(estimate, np.ndarray)
    return estimate


def solver(failures: Counter[str] | None = None, **robust: Any) -> GraphSolver:
    """A solver with the nodes' robust settings (LM from the given estimates)."""
    config = RobustConfig(solver=SolverConfig(init="given"), **robust)
    return GraphSolver("test", config, AssociationConfig(), failures=failures)


def rectangle(i: int) -> gtsam.Pose3:
    """The true pose of node ``i`` on laps of a 10 m x 4 m rectangle, facing along its side."""
    s = i % LAP
    corners = [(0.0, (0.0, 0.0)), (np.pi / 2, (10.0, 0.0)), (np.pi, (10.0, 4.0)), (-np.pi / 2, (0.0, 4.0))]
    lengths = [10, 4, 10, 4]
    for (yaw, (x, y)), length in zip(corners, lengths, strict=True):
        if s < length:
            step = np.array([np.cos(yaw), np.sin(yaw)]) * s
            return gtsam.Pose3(gtsam.Rot3.Rz(yaw), np.array([x + step[0], y + step[1], 0.0]))
        s -= length
    raise AssertionError("unreachable")


def two_laps() -> tuple[PoseGraph, list[int], int]:
    """One robot's two laps with a yaw-biased odometry, a prior, four true closures and a false one.

    The second lap closes onto the first at four places; the false closure claims a place 3 m away
    from where the robot was. Returns the graph, the true closures' and the false one's edge ids.
    """
    graph = PoseGraph()
    truth = [rectangle(i) for i in range(2 * LAP)]
    bias = gtsam.Pose3(gtsam.Rot3.Rz(0.004), np.zeros(3))
    measured = [truth[i].between(truth[i + 1]).compose(bias) for i in range(len(truth) - 1)]
    estimate = truth[0]
    for i in range(len(truth)):
        graph.add_node(a(i), estimate, float(i))
        if i:
            graph.add_edge(Edge(EdgeKind.ODOMETRY, (a(i - 1), a(i)), measured[i - 1], INFORMATION))
        if i < len(measured):
            estimate = estimate.compose(measured[i])
    graph.add_edge(Edge(EdgeKind.PRIOR, (a(0),), truth[0], np.eye(6) * 1e6))
    true_ids = []
    for i in (3, 9, 15, 21):
        edge = Edge(EdgeKind.LOOP_CLOSURE, (a(i), a(i + LAP)), truth[i].between(truth[i + LAP]), INFORMATION)
        true_ids.append(add(graph, edge))
    off = gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 0.0, 0.0]))
    false = Edge(EdgeKind.LOOP_CLOSURE, (a(5), a(40)), truth[5].between(truth[40]).compose(off), INFORMATION)
    return graph, true_ids, add(graph, false)


def two_robots() -> tuple[PoseGraph, int]:
    """Two robots on parallel 20 m lines 2 m apart, each put in the world by its gate prior, and one
    false inter-robot closure 3 m off: alone in its robot pair PCM cannot test it, GNC rejects it."""
    graph = PoseGraph()
    truth: dict[int, gtsam.Pose3] = {}
    for key, y in ((a, 0.0), (b, 2.0)):
        poses = [gtsam.Pose3(gtsam.Rot3(), np.array([float(i), y, 0.0])) for i in range(20)]
        for i, pose in enumerate(poses):
            truth[key(i)] = pose
            graph.add_node(key(i), pose, float(i))
            if i:
                rel = poses[i - 1].between(pose)
                graph.add_edge(Edge(EdgeKind.ODOMETRY, (key(i - 1), key(i)), rel, INFORMATION))
        graph.add_edge(Edge(EdgeKind.PRIOR, (key(0),), poses[0], np.eye(6) * 1e6))
    off = gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 0.0, 0.0]))
    claimed = truth[a(10)].between(truth[b(12)]).compose(off)
    return graph, add(graph, Edge(EdgeKind.LOOP_CLOSURE, (a(10), b(12)), claimed, INFORMATION))


def positions(graph: PoseGraph, keys: list[int]) -> np.ndarray:
    """The estimated positions of pose nodes ``keys``."""
    return np.array([np.asarray(graph.estimate(k).translation()) for k in keys])  # type: ignore[union-attr]


# ------------------------------------------------------------------------------------ closures
def test_a_solve_keeps_the_true_closures_rejects_the_false_one_and_writes_the_estimate_back() -> None:
    graph, true_ids, false_id = two_laps()
    keys = [a(i) for i in range(2 * LAP)]
    drifted = np.abs(positions(graph, keys) - np.array([rectangle(i).translation() for i in range(2 * LAP)]))
    assert drifted.max() > 0.5  # dead reckoning: the bias bent the second lap
    lamp = solver()
    result = lamp.solve(graph, {}, warm=False)
    assert result is not None and lamp.solves == 1 and lamp.last_result is result
    assert false_id in lamp.rejected_edges and false_id not in lamp.settled
    assert set(true_ids) <= lamp.settled and not set(true_ids) & set(lamp.rejected_edges)
    truth = np.array([rectangle(i).translation() for i in range(2 * LAP)])
    assert np.abs(positions(graph, keys) - truth).max() < 0.3  # the graph holds the solved estimate


def test_a_verdict_of_gnc_is_held_by_the_next_warm_solve_instead_of_being_judged_again() -> None:
    graph, false_id = two_robots()
    lamp = solver()
    assert lamp.solve(graph, {}, warm=False) is not None
    cold_reason = lamp.rejected_edges[false_id]
    assert cold_reason.startswith("gnc: final weight")  # PCM let it through, GNC did not
    again = lamp.solve(graph, {}, warm=True)
    assert again is not None and again.mode == "pcm+gnc, warm"
    assert lamp.rejected_edges[false_id] == cold_reason  # held, not judged afresh
    # A solver that did not see the cold solve judges the closure again by its residual.
    fresh = solver()
    assert fresh.solve(graph, {}, warm=True) is not None
    assert fresh.rejected_edges[false_id].startswith("gnc threshold")


# ----------------------------------------------------------------------------------- kept PCM
def landmark_graph() -> tuple[PoseGraph, int, int]:
    """A 12-node line with two landmarks of one class 10 cm apart, each seen from three nodes."""
    graph = PoseGraph()
    for i in range(12):
        graph.add_node(a(i), gtsam.Pose3(gtsam.Rot3(), np.array([float(i), 0.0, 0.0])), float(i))
        if i:
            rel = gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0.0, 0.0]))
            graph.add_edge(Edge(EdgeKind.ODOMETRY, (a(i - 1), a(i)), rel, INFORMATION))
    graph.add_edge(Edge(EdgeKind.PRIOR, (a(0),), gtsam.Pose3(), np.eye(6) * 1e6))
    first, second = make_key("A", 0), make_key("A", 1)
    for landmark, where, seen_from in ((first, 5.0, (3, 4, 5)), (second, 5.1, (7, 8, 9))):
        graph.add_node(landmark, np.array([where, 2.0, 0.0]))
        for i in seen_from:
            local = np.array([where - i, 2.0, 0.0])
            source = f"{ARTIFACT_SOURCE}backpack"
            graph.add_edge(Edge(EdgeKind.LANDMARK, (a(i), landmark), local, np.eye(3) * 100.0, source=source))
    return graph, first, second


def test_the_kept_pcm_is_rebuilt_only_when_the_association_of_a_landmark_it_has_seen_changes() -> None:
    graph, first, second = landmark_graph()
    lamp = solver()
    assert lamp.solve(graph, {}) is not None and lamp.pcm.builds == 1
    assert lamp.solve(graph, {}) is not None and lamp.pcm.builds == 1  # kept
    aliases = lamp.associate(graph)
    assert aliases == {second: first}  # one backpack, seen twice
    assert lamp.solve(graph, aliases) is not None
    assert lamp.pcm.builds == 2 and lamp.aliases == aliases
    assert lamp.solve(graph, aliases) is not None and lamp.pcm.builds == 2
    assert lamp.solve(graph, aliases, full=True) is not None and lamp.pcm.builds == 3  # a full solve


def test_an_aliased_landmark_takes_its_artifacts_solved_position() -> None:
    graph, first, second = landmark_graph()
    lamp = solver()
    assert lamp.solve(graph, {second: first}) is not None
    np.testing.assert_allclose(point(graph, second), point(graph, first))
    assert 5.005 < float(point(graph, first)[0]) < 5.095  # between the two sightings
    (artifact,) = lamp.artifacts(graph, min_observations=2)
    assert artifact.label == "backpack" and artifact.observations == 6
    assert len(lamp.artifacts(graph, revise=False)) == 2  # no association: two landmarks


def test_solving_part_of_the_graph_maps_the_verdicts_to_the_whole_graphs_edge_ids() -> None:
    graph, true_ids, false_id = two_laps()
    # Leave out the first true closure, as the base station leaves out an operator-rejected one.
    ids = [i for i in range(len(graph.edges)) if i != true_ids[0]]
    part = PoseGraph()
    for node in graph.nodes():
        part.add_node(node.key, node.estimate, node.stamp)
    for i in ids:
        part.add_edge(graph.edge(i))
    lamp = solver()
    assert lamp.solve(graph, {}, part=part, ids=ids, warm=False) is not None
    assert false_id in lamp.rejected_edges  # the whole graph's id, not the part's
    assert set(true_ids[1:]) <= lamp.settled and true_ids[0] not in lamp.settled
    assert lamp.pcm.builds == 0  # not kept for a part: edge ids would not stay put
    assert lamp.solve(graph, {}, part=part, ids=ids) is not None and false_id in lamp.rejected_edges


# --------------------------------------------------------------------------------- failures
def test_a_solve_that_fails_is_counted_and_keeps_the_previous_estimate_and_verdicts() -> None:
    graph, _, false_id = two_laps()
    failures: Counter[str] = Counter()
    lamp = solver(failures)
    assert lamp.solve(graph, {}, warm=False) is not None
    before = positions(graph, [a(i) for i in range(2 * LAP)])
    verdicts, settled = dict(lamp.rejected_edges), set(lamp.settled)
    # An alias to a node the graph does not have: the aliasing raises a GraphError.
    assert lamp.solve(graph, {a(3): make_key("A", 99)}) is None
    assert failures == Counter({"solve failed: GraphError": 1})
    assert lamp.solves == 1 and lamp.rejected_edges == verdicts and lamp.settled == settled
    assert lamp.aliases == {} and false_id in lamp.rejected_edges
    np.testing.assert_array_equal(positions(graph, [a(i) for i in range(2 * LAP)]), before)


def test_an_error_that_is_not_openlamps_is_counted_the_same_way(monkeypatch: pytest.MonkeyPatch) -> None:
    graph, _, _ = two_laps()
    failures: Counter[str] = Counter()
    lamp = solver(failures)

    def broken(*_: Any, **__: Any) -> None:
        raise RuntimeError("gtsam: indeterminant linear system")

    monkeypatch.setattr(solve_module, "robust_optimize", broken)
    assert lamp.solve(graph, {}) is None and lamp.solve(graph, {}) is None
    assert failures == Counter({"solve failed: RuntimeError": 2}) and lamp.solves == 0
