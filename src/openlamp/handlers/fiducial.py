"""Fiducial-gate calibrations: an absolute pose prior on the pose node nearest in time.

The calibration that arrives before the robot's first node is not a handler's business: the
robot keeps it and puts its first node in the world frame with it (``gate_prior``). Any later one
(the robot passing the gate again) becomes a prior on the nearest node, at most one per node.
"""

from __future__ import annotations

import numpy as np

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_from_matrix
from openlamp.core.graph import Edge, EdgeKind
from openlamp.core.messages import FiducialObservation
from openlamp.handlers.handler import (
    FactorData,
    HandlerContext,
    finite_array,
    information,
    is_covariance,
    is_rigid,
)


def check_fiducial(message: FiducialObservation) -> str | None:
    """Return why a calibration is unusable (non-finite, not rigid, bad covariance), None if it is fine."""
    T = finite_array(message.T_world_base, (4, 4))
    cov = finite_array(message.covariance, (6, 6))
    if T is None or cov is None:
        return "non-finite pose or covariance"
    if not is_rigid(T):
        return "T_world_base is not a rigid transform"
    if not is_covariance(cov):
        return "covariance is not symmetric positive semi-definite"
    return None


def gate_prior(key: int, T_map_node: FloatArray, message: FiducialObservation) -> FactorData:
    """Return the prior that the gate calibration puts on the robot's first node (already in its frame)."""
    edge = Edge(
        EdgeKind.PRIOR,
        (key,),
        pose_from_matrix(T_map_node),
        information(message.covariance),
        stamp=message.stamp,
        source="fiducial",
    )
    # Not ``absolute``: the first node alone has nothing to correct, so no solve is due for it.
    return FactorData((), (edge,))


class FiducialHandler:
    """Turns a later FiducialObservation into a prior on the pose node nearest in time."""

    def handle(self, message: FiducialObservation, context: HandlerContext) -> FactorData:
        """Return the prior, or why the calibration was refused."""
        node = context.nearest_node(message.stamp)
        if node is None:
            return FactorData.reject("before the first node")
        problem = check_fiducial(message)
        if problem is not None:
            return FactorData.reject(problem)
        if context.has_edge(EdgeKind.PRIOR, (node,)):
            return FactorData.reject("node already has a prior")
        T = context.offset(node, message.stamp)
        T_world_node = np.asarray(message.T_world_base, dtype=float) @ lie.inverse(T[None])[0]
        edge = Edge(
            EdgeKind.PRIOR,
            (node,),
            pose_from_matrix(T_world_node),
            information(message.covariance),
            stamp=message.stamp,
            source="fiducial",
        )
        return FactorData((), (edge,), absolute=True)
