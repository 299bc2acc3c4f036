"""The operator's word at the base station: loop closures rejected by hand, and robots ignored.

LAMP's base station took these on topics of their own (ignore and revive loop closures, ignored
robots); here they arrive as ``OperatorCommand`` messages. ``OperatorOverrides`` keeps what was
decided and answers what the base's solve asks: which part of the graph the back-end sees, and
what a closure's record says after the solve. The base station itself redraws the map when a robot
is ignored or restored.
"""

from __future__ import annotations

from collections.abc import Callable, Container, Mapping, Sequence

import numpy as np

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.core.keys import format_key, key_prefix
from openlamp.core.messages import ManualLoopClosure, OperatorCommand

__all__ = ["OperatorOverrides", "manual_guess"]


def manual_guess(
    message: ManualLoopClosure,
    known: Sequence[int],
    pose: Callable[[int], FloatArray],
    max_correction_m: float,
    scans: Container[int],
) -> FloatArray | str:
    """The registration's start for an operator's closure (``T_other_key``), or what is wrong with it.

    ``known``: those of its two keys that are pose nodes of the base; ``scans``: the keys with a keyed scan.
    """
    for key in (message.key, message.other_key):
        if key not in known:
            return f"unknown pose node {format_key(key)}"
    if message.key == message.other_key:
        return "a node with itself"
    if message.T_other_key is not None:
        guess = np.asarray(message.T_other_key, dtype=float)
        if guess.shape != (4, 4) or not np.all(np.isfinite(guess)):
            return "the relative pose is not a finite 4x4"
    else:
        # "Same place": the operator knows the places match, not how the robots were turned.
        current = lie.inverse(pose(message.other_key)[None])[0] @ pose(message.key)
        guess = current if np.linalg.norm(current[:3, 3]) < max_correction_m else np.eye(4)
    if message.key not in scans or message.other_key not in scans:
        return "a node has no keyed scan"
    return guess


class OperatorOverrides:
    """Closures the operator rejected (edge ids of the base's graph) and robots the operator ignores."""

    def __init__(self) -> None:
        """Start with nothing overridden."""
        self.rejected: set[int] = set()
        self.ignored_robots: set[str] = set()

    def ignored_prefixes(self, robot_names: Mapping[str, str]) -> set[str]:
        """Pose-key prefixes of the ignored robots (``robot_names``: prefix -> robot)."""
        return {p for p, r in robot_names.items() if r in self.ignored_robots}

    def judge_closures(self, graph: PoseGraph, command: OperatorCommand) -> str | None:
        """Reject or revive every loop closure between the command's two keys; return why not, or None."""
        if command.key is None or command.other_key is None:
            return f"{command.action} needs two keys"
        ids = [
            i
            for i in graph.edge_ids(EdgeKind.LOOP_CLOSURE)
            if set(graph.edge(i).keys) == {command.key, command.other_key}
        ]
        if not ids:
            return f"no loop closure between {format_key(command.key)} and {format_key(command.other_key)}"
        if command.action == "reject":
            self.rejected.update(ids)
        else:
            self.rejected.difference_update(ids)
        return None

    def solvable_graph(self, graph: PoseGraph, robot_names: Mapping[str, str]) -> tuple[PoseGraph, list[int]]:
        """The part of ``graph`` the back-end sees (no ignored robot, no rejected closure), and its edge ids.

        ``graph`` itself while nothing is overridden (so the kept PCM can follow it).
        """
        if not self.ignored_robots and not self.rejected:
            return graph, list(range(len(graph.edges)))
        ignored = self.ignored_prefixes(robot_names)
        sub = PoseGraph()
        keep_nodes = set()
        for node in graph.nodes():
            if key_prefix(node.key) in ignored:
                continue
            sub.add_node(node.key, node.estimate, node.stamp)
            keep_nodes.add(node.key)
        ids = []
        for i, edge in enumerate(graph.edges):
            if i in self.rejected or not set(edge.keys) <= keep_nodes:
                continue
            sub.add_edge(edge)
            ids.append(i)
        return sub, ids

    def verdict(
        self, edge_id: int, key: int, rejected: Mapping[int, str], robot_names: Mapping[str, str]
    ) -> tuple[bool, str]:
        """A closure's verdict after a solve: the operator's word first, then the back-end's."""
        if edge_id in self.rejected:
            return False, "rejected by the operator"
        if edge_id in rejected:
            return False, f"robust back-end: {rejected[edge_id]}"
        # Called for every closure record after every solve: build the prefixes only when a robot is ignored.
        if self.ignored_robots and key_prefix(key) in self.ignored_prefixes(robot_names):
            return False, "robot ignored by the operator"
        return True, "accepted"
