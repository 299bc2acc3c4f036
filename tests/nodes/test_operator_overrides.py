"""Tests of openlamp.nodes.operator_overrides: what the back-end sees once the operator has rejected
a closure or ignored a robot, and the verdict a closure's record gets after a solve."""

from __future__ import annotations

import gtsam
import numpy as np

from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key
from openlamp.core.messages import OperatorCommand
from openlamp.nodes.operator_overrides import OperatorOverrides

ROBOTS = {"a": "alpha", "b": "bravo"}


def graph_of_two_robots() -> tuple[PoseGraph, int, int]:
    """Three nodes each of robots a and b, their odometry, an intra- and an inter-robot closure."""
    graph = PoseGraph()
    step = gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0.0, 0.0]))
    for prefix in "ab":
        for i in range(3):
            graph.add_node(make_key(prefix, i), gtsam.Pose3(gtsam.Rot3(), np.array([float(i), 0.0, 0.0])))
            if i:
                keys = (make_key(prefix, i - 1), make_key(prefix, i))
                graph.add_edge(Edge(EdgeKind.ODOMETRY, keys, step, np.eye(6)))
    intra = graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (make_key("a", 0), make_key("a", 2)), step, np.eye(6)))
    inter = graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (make_key("a", 1), make_key("b", 1)), step, np.eye(6)))
    assert intra is not None and inter is not None
    return graph, intra, inter


def test_with_nothing_overridden_the_back_end_sees_the_graph_itself() -> None:
    graph, _, _ = graph_of_two_robots()
    part, ids = OperatorOverrides().solvable_graph(graph, ROBOTS)
    assert part is graph and ids == list(range(len(graph.edges)))


def test_a_rejected_closure_leaves_the_solvable_graph_and_a_revived_one_comes_back() -> None:
    graph, intra, inter = graph_of_two_robots()
    operator = OperatorOverrides()
    reject = OperatorCommand(0.0, "reject", make_key("a", 2), make_key("a", 0))
    assert operator.judge_closures(graph, reject) is None and operator.rejected == {intra}
    part, ids = operator.solvable_graph(graph, ROBOTS)
    assert part is not graph and intra not in ids and inter in ids
    assert [part.edge(i) for i in range(len(ids))] == [graph.edge(g) for g in ids]
    assert operator.verdict(intra, make_key("a", 2), {}, ROBOTS) == (False, "rejected by the operator")
    revive = OperatorCommand(0.0, "restore", make_key("a", 0), make_key("a", 2))
    assert operator.judge_closures(graph, revive) is None and operator.rejected == set()


def test_an_ignored_robot_takes_its_nodes_and_every_edge_to_them_out() -> None:
    graph, intra, inter = graph_of_two_robots()
    operator = OperatorOverrides()
    operator.ignored_robots.add("bravo")
    assert operator.ignored_prefixes(ROBOTS) == {"b"}
    part, ids = operator.solvable_graph(graph, ROBOTS)
    assert sorted(part.keys()) == sorted(make_key("a", i) for i in range(3))
    assert intra in ids and inter not in ids
    assert operator.verdict(inter, make_key("b", 1), {}, ROBOTS) == (False, "robot ignored by the operator")


def test_the_back_ends_verdict_comes_after_the_operators() -> None:
    _, intra, inter = graph_of_two_robots()
    operator = OperatorOverrides()
    rejected = {inter: "gnc: final weight 0.00 (below 0.5)"}
    assert operator.verdict(inter, make_key("a", 1), rejected, ROBOTS) == (
        False,
        "robust back-end: gnc: final weight 0.00 (below 0.5)",
    )
    assert operator.verdict(intra, make_key("a", 0), rejected, ROBOTS) == (True, "accepted")


def test_a_closure_command_without_two_keys_or_without_a_closure_says_why() -> None:
    graph, _, _ = graph_of_two_robots()
    operator = OperatorOverrides()
    assert operator.judge_closures(graph, OperatorCommand(0.0, "reject", make_key("a", 0))) == (
        "reject needs two keys"
    )
    missing = OperatorCommand(0.0, "reject", make_key("a", 0), make_key("b", 2))
    assert operator.judge_closures(graph, missing) == "no loop closure between a0 and b2"
    assert operator.rejected == set()
