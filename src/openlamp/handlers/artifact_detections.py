"""Artifact detections: a sighting edge from the pose node before the detection to a landmark.

The detection is placed on the fused trajectory: the node before its stamp, composed with the
fused odometry from that node to the stamp, whose length adds to the sighting's noise (2 cm plus
2 % of the gap). The sighting goes to the landmark of the same class nearest to it in the current
map estimate within ``gate_m``; without one, a new landmark starts there. This first choice only
decides which node takes the edge: ``openlamp.mapping.artifact_table`` revises which landmarks are one
artifact after every solve.
"""

from __future__ import annotations

import numpy as np

from openlamp.core.graph import Edge, EdgeKind
from openlamp.core.messages import ArtifactDetection
from openlamp.handlers.handler import (
    FactorData,
    HandlerContext,
    NewNode,
    apply_point,
    finite_array,
    is_covariance,
)

ARTIFACT_SOURCE = "artifact:"
"""Landmark edges of artifacts carry ``artifact:<class>`` as their source (the artifact table reads it)."""


class ArtifactHandler:
    """Turns an ArtifactDetection into a landmark sighting (and a new landmark when none is near)."""

    def __init__(self, gate_m: float = 3.0) -> None:
        """Gate sightings to landmarks of their class within ``gate_m`` (metres, map frame)."""
        self.gate_m = gate_m

    def handle(self, message: ArtifactDetection, context: HandlerContext) -> FactorData:
        """Return the sighting edge (and the new landmark), or why the detection was refused."""
        node = context.node_before(message.stamp)
        if node is None:
            return FactorData.reject("before the first node")
        p = finite_array(message.position_base, (3,))
        cov = finite_array(message.covariance, (3, 3))
        if p is None or cov is None:
            return FactorData.reject("non-finite position or covariance")
        if not is_covariance(cov):
            return FactorData.reject("covariance is not symmetric positive semi-definite")
        if not isinstance(message.label, str) or not message.label or ":" in message.label:
            return FactorData.reject("no class label (or one with a colon)")
        T = context.offset(node, message.stamp)
        local = apply_point(T, p)
        local_cov = T[:3, :3] @ cov @ T[:3, :3].T + np.eye(3) * (0.02 + 0.02 * np.linalg.norm(T[:3, 3])) ** 2
        world = apply_point(context.pose(node), local)
        key = self._nearest(context, message.label, world)
        nodes: tuple[NewNode, ...] = ()
        if key is None:
            key = context.next_landmark_key()
            nodes = (NewNode(key, world, message.stamp),)
        index = context.next_parallel_index(EdgeKind.LANDMARK, (node, key))
        edge = Edge(
            EdgeKind.LANDMARK,
            (node, key),
            local,
            np.asarray(np.linalg.inv(local_cov), dtype=float),
            index,
            message.stamp,
            f"{ARTIFACT_SOURCE}{message.label}",
        )
        return FactorData(nodes, (edge,))

    def _nearest(self, context: HandlerContext, label: str, world: np.ndarray) -> int | None:
        """The landmark of this class nearest to ``world`` within the gate (the first one on a tie)."""
        best, best_d = None, self.gate_m
        for key, position in context.landmarks(label).items():
            d = float(np.linalg.norm(np.asarray(position) - world))
            if d < best_d:
                best, best_d = key, d
        return best
