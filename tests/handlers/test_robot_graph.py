"""The base station's robot-graph handler: version order, repeats, gaps, key clashes, early scans."""

from __future__ import annotations

import gtsam
import numpy as np

from openlamp.core.graph import Edge, EdgeKind, IncrementalGraph, PoseGraph
from openlamp.core.keys import make_key
from openlamp.core.messages import GraphUpdate
from openlamp.handlers.robot_graph import RobotGraphHandler


def _robot_graph(prefix: str, nodes: int) -> tuple[PoseGraph, list[IncrementalGraph]]:
    """A chain grown one node at a time, with the increment of every step."""
    graph = PoseGraph()
    increments = []
    version = 0
    for i in range(nodes):
        key = make_key(prefix, i)
        graph.add_node(key, gtsam.Pose3(gtsam.Rot3(), np.array([float(i), 0.0, 0.0])), float(i))
        if i:
            graph.add_edge(
                Edge(
                    EdgeKind.ODOMETRY,
                    (make_key(prefix, i - 1), key),
                    gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0.0, 0.0])),
                    np.eye(6) * 100.0,
                )
            )
        increments.append(graph.diff(version))
        version = graph.version
    return graph, increments


def _update(robot: str, inc: IncrementalGraph) -> GraphUpdate:
    return GraphUpdate(robot, 0.0, inc)


def test_in_order_updates_are_ready_at_once_and_repeats_are_ignored() -> None:
    _, incs = _robot_graph("a", 4)
    handler = RobotGraphHandler()
    merged = PoseGraph()
    for inc in incs:
        ready = handler.take(_update("alpha", inc))
        assert ready == [inc]
        merged.merge(ready[0])
    assert handler.take(_update("alpha", incs[1])) == []
    assert handler.counters["repeated update"] == 1
    assert len(merged) == 4 and len(merged.edges) == 3


def test_an_update_past_a_gap_waits_until_the_gap_is_filled() -> None:
    full, incs = _robot_graph("a", 5)
    handler = RobotGraphHandler()
    assert handler.take(_update("alpha", incs[0])) == [incs[0]]
    assert handler.take(_update("alpha", incs[2])) == []
    assert handler.take(_update("alpha", incs[3])) == []
    gaps = handler.gaps()
    assert len(gaps) == 1 and gaps[0].robot == "alpha"
    assert gaps[0].have == incs[0].version and gaps[0].next_since == incs[2].since
    ready = handler.take(_update("alpha", incs[1]))
    assert ready == [incs[1], incs[2], incs[3]]
    assert handler.gaps() == []
    merged = PoseGraph()
    for inc in [incs[0], *ready, incs[4]]:
        merged.merge(inc)
    assert len(merged) == len(full) and len(merged.edges) == len(full.edges)


def test_a_resent_overlapping_diff_fills_a_gap_and_merges_idempotently() -> None:
    full, incs = _robot_graph("a", 5)
    handler = RobotGraphHandler()
    handler.take(_update("alpha", incs[0]))
    handler.take(_update("alpha", incs[3]))  # incs[1] and incs[2] were lost on the link
    resent = full.diff(incs[0].version)  # the robot answers the gap with everything since
    ready = handler.take(_update("alpha", resent))
    assert ready[0] is resent
    merged = PoseGraph()
    merged.merge(incs[0])
    for inc in ready:
        report = merged.merge(inc)
        assert not report.rejected
    assert len(merged) == len(full)


def test_keys_of_another_robot_are_refused() -> None:
    _, a = _robot_graph("a", 2)
    _, b = _robot_graph("b", 2)
    handler = RobotGraphHandler()
    handler.take(_update("alpha", a[0]))
    handler.take(_update("bravo", b[0]))
    assert handler.take(_update("bravo", a[1])) == []
    assert any("another robot" in reason for reason in handler.counters)


def test_a_malformed_version_range_is_counted() -> None:
    handler = RobotGraphHandler()
    assert handler.take(_update("alpha", IncrementalGraph(5, 3, (), ()))) == []
    assert any("before its start" in reason for reason in handler.counters)


def test_scans_before_their_node_are_held_and_released() -> None:
    handler = RobotGraphHandler()
    key = make_key("a", 7)
    handler.hold_scan("alpha", key, 1.0, np.zeros((10, 3)))
    assert handler.held_scans == 1
    assert handler.release_scans({make_key("a", 1)}) == []
    released = handler.release_scans({key})
    assert [k for k, *_ in released] == [key] and handler.held_scans == 0
