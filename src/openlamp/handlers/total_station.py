"""Total-station fixes: an absolute position of the base on the pose node nearest in time.

The station measures the prism, which sits at ``prism_offset_m`` in the base frame; the fix is
moved to the node's base through the fused odometry from the node to the fix's stamp, and that
gap (1 cm plus 2 % of it) adds to the station's own sigma.
"""

from __future__ import annotations

import numpy as np

from openlamp.core.graph import Edge, EdgeKind
from openlamp.core.messages import TotalStationFix
from openlamp.handlers.handler import FactorData, HandlerContext, apply_point, finite_array


class TotalStationHandler:
    """Turns a TotalStationFix into a position fix of the nearest pose node."""

    def __init__(
        self, prism_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.4), sigma_m: float = 0.01
    ) -> None:
        """Use the prism's place in the base frame and the station's sigma (metres)."""
        self.prism_offset_m = np.asarray(prism_offset_m, dtype=float)
        self.sigma_m = sigma_m

    def handle(self, message: TotalStationFix, context: HandlerContext) -> FactorData:
        """Return the position fix, or why the fix was refused."""
        node = context.nearest_node(message.stamp)
        if node is None:
            return FactorData.reject("before the first node")
        position = finite_array(message.position, (3,))
        if position is None:
            return FactorData.reject("non-finite position")
        T = context.offset(node, message.stamp)
        prism_in_node = apply_point(T, self.prism_offset_m)
        R_map_node = context.pose(node)[:3, :3]
        base = position - R_map_node @ prism_in_node
        sigma = float(np.hypot(self.sigma_m, 0.01 + 0.02 * np.linalg.norm(T[:3, 3])))
        index = context.next_parallel_index(EdgeKind.POSITION_FIX, (node,))
        edge = Edge(
            EdgeKind.POSITION_FIX, (node,), base, np.eye(3) / sigma**2, index, message.stamp, "total_station"
        )
        return FactorData((), (edge,), absolute=True)
