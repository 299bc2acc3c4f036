"""The read-only view of a robot node that its data handlers get (``handlers.handler.HandlerContext``).

The handlers (``openlamp.handlers``) place their factors through it: the pose node before or nearest
a stamp, the odometry offset from a node, the current estimates, the landmarks of a class. It reads
the node's state and changes none of it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import EdgeKind

if TYPE_CHECKING:
    from openlamp.nodes.robot import RobotLamp

__all__ = ["RobotContext"]


class RobotContext:
    """The read-only view of a RobotLamp that its handlers get (``handlers.handler.HandlerContext``)."""

    def __init__(self, lamp: RobotLamp) -> None:
        self._lamp = lamp
        self._by_key: dict[int, Any] = {}  # key -> the robot's node record

    def _node(self, key: int) -> Any:
        nodes = self._lamp._nodes
        if len(self._by_key) != len(nodes):
            self._by_key.update((n.key, n) for n in nodes[len(self._by_key) :])
        return self._by_key[key]

    def node_before(self, stamp: float) -> int | None:
        """Return the last pose node at or before ``stamp`` (the first node before it all)."""
        return self._lamp._node_before(stamp).key if self._lamp._nodes else None

    def nearest_node(self, stamp: float) -> int | None:
        """Return the pose node nearest in time to ``stamp``."""
        return self._lamp._nearest_node(stamp).key if self._lamp._nodes else None

    def offset(self, key: int, stamp: float) -> FloatArray:
        """Return T_node_t along the fused odometry."""
        return self._lamp._offset(self._node(key), stamp)

    def pose(self, key: int) -> FloatArray:
        """Return the current estimate T_map_node."""
        return self._lamp._pose(key)

    def has_key(self, key: int) -> bool:
        """Return True when the graph holds ``key``."""
        return key in self._lamp.graph

    def has_edge(self, kind: EdgeKind, keys: tuple[int, ...], index: int = 0) -> bool:
        """Return True when the graph holds this edge."""
        return self._lamp.graph.find_edge(kind, keys, index) is not None

    def next_parallel_index(self, kind: EdgeKind, keys: tuple[int, ...]) -> int:
        """Return the first free parallel index between ``keys``."""
        return self._lamp.graph.next_parallel_index(kind, keys)

    def landmarks(self, label: str) -> Mapping[int, FloatArray]:
        """Return the current positions of this class's landmarks."""
        # An aliased landmark stands for its artifact: a new sighting goes to the canonical node,
        # even one of another class (a misclassification the association absorbed), so that a
        # repeated misreading does not start a landmark each time.
        graph, aliases = self._lamp.graph, self._lamp.aliases
        out: dict[int, FloatArray] = {}
        for key in self._lamp._landmarks.get(label, []):
            canonical = aliases.get(key, key)
            if canonical not in out:
                out[canonical] = np.asarray(graph.estimate(canonical), dtype=float)
        return out

    def next_landmark_key(self) -> int:
        """Return the key of the robot's next landmark."""
        return self._lamp.robot.landmark_key(self._lamp._landmark_count)
