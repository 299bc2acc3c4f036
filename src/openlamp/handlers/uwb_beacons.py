"""UWB beacons: a drop places the beacon seen from the pose node before it; ranges tie nodes to it.

A beacon's key is the same on every robot (its id's number, or a hash of the id), so the base
station sees one beacon that several robots range to. Ranges go to the node nearest in time; the
fused travel between that node and the range's stamp adds to the range's sigma, since the range
was taken from where the base was, not from the node.
"""

from __future__ import annotations

import re
import zlib

import numpy as np

from openlamp.core.graph import Edge, EdgeKind
from openlamp.core.keys import UWB_PREFIX, make_key
from openlamp.core.messages import UwbDrop, UwbRange
from openlamp.errors import KeyFormatError
from openlamp.handlers.handler import (
    FactorData,
    HandlerContext,
    NewNode,
    apply_point,
    finite_array,
    finite_scalar,
)


def beacon_key(beacon_id: str) -> int:
    """The key of a UWB beacon, the same on every robot: its id's number, or a hash of the id."""
    match = re.search(r"(\d+)$", beacon_id)
    index = int(match.group(1)) if match else zlib.crc32(beacon_id.encode()) % (1 << 24)
    return make_key(UWB_PREFIX, index)


def _key_of(beacon_id: object) -> int | None:
    if not isinstance(beacon_id, str) or not beacon_id:
        return None
    try:
        return beacon_key(beacon_id)
    except KeyFormatError:  # an id whose number does not fit a key
        return None


class UwbDropHandler:
    """Turns a UwbDrop into the beacon's node and the edge from the node it was dropped at."""

    def handle(self, message: UwbDrop, context: HandlerContext) -> FactorData:
        """Return the beacon node and its drop edge, or why the drop was refused."""
        node = context.node_before(message.stamp)
        if node is None:
            return FactorData.reject("before the first node")
        key = _key_of(message.beacon_id)
        if key is None:
            return FactorData.reject("beacon id gives no key")
        position = finite_array(message.position_base, (3,))
        if position is None:
            return FactorData.reject("non-finite position")
        if context.has_key(key):
            return FactorData.reject(f"beacon {message.beacon_id} dropped twice")
        T = context.offset(node, message.stamp)
        local = apply_point(T, position)
        world = apply_point(context.pose(node), local)
        info = np.eye(3) / (0.05 + 0.02 * np.linalg.norm(T[:3, 3])) ** 2
        edge = Edge(EdgeKind.UWB_DROP, (node, key), local, info, stamp=message.stamp, source="uwb")
        return FactorData((NewNode(key, world, message.stamp),), (edge,))


class UwbRangeHandler:
    """Turns a UwbRange into a range edge from the nearest pose node to a dropped beacon."""

    def handle(self, message: UwbRange, context: HandlerContext) -> FactorData:
        """Return the range edge, or why the range was refused."""
        node = context.nearest_node(message.stamp)
        if node is None:
            return FactorData.reject("before the first node")
        key = _key_of(message.beacon_id)
        if key is None or not context.has_key(key):
            return FactorData.reject("beacon not dropped (yet) in this graph")
        range_m, sigma_m = finite_scalar(message.range_m), finite_scalar(message.sigma_m)
        if range_m is None or sigma_m is None or range_m < 0 or sigma_m <= 0:
            return FactorData.reject("bad range or sigma")
        gap = float(np.linalg.norm(context.offset(node, message.stamp)[:3, 3]))
        # The range is from the pose at its stamp, not the node's: the gap between them is noise.
        sigma = float(np.hypot(sigma_m, gap))
        index = context.next_parallel_index(EdgeKind.UWB_RANGE, (node, key))
        edge = Edge(
            EdgeKind.UWB_RANGE,
            (node, key),
            np.array([range_m]),
            np.array([[1 / sigma**2]]),
            index,
            message.stamp,
            "uwb",
        )
        return FactorData((), (edge,))
