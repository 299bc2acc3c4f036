"""UWB handlers: beacon drops make the beacon's node, ranges tie pose nodes to dropped beacons."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core.graph import EdgeKind
from openlamp.core.keys import UWB_PREFIX, key_index, key_prefix
from openlamp.core.messages import UwbDrop, UwbRange
from openlamp.handlers.uwb_beacons import UwbDropHandler, UwbRangeHandler, beacon_key


def test_beacon_keys_come_from_the_id_and_are_the_same_everywhere() -> None:
    assert key_prefix(beacon_key("beacon_7")) == UWB_PREFIX and key_index(beacon_key("beacon_7")) == 7
    assert beacon_key("north") == beacon_key("north") != beacon_key("south")


def test_a_drop_places_the_beacon_from_the_node_before(context) -> None:
    drop = UwbDrop("alpha", 100.6, "beacon_3", np.array([-0.5, 0.0, -0.3]))
    data = UwbDropHandler().handle(drop, context)
    assert data.rejected is None
    (node,) = data.nodes
    (edge,) = data.edges
    assert node.key == beacon_key("beacon_3")
    assert edge.kind == EdgeKind.UWB_DROP and edge.keys == (context.keys[0], node.key)
    T = context.offset(context.keys[0], 100.6)
    local = T[:3, :3] @ drop.position_base + T[:3, 3]
    np.testing.assert_allclose(edge.measurement, local)
    np.testing.assert_allclose(edge.information, np.eye(3) / (0.05 + 0.02 * np.linalg.norm(T[:3, 3])) ** 2)
    np.testing.assert_allclose(node.estimate, (context.pose(context.keys[0]) @ np.r_[local, 1])[:3])


def test_a_beacon_dropped_twice_is_refused(context, refused) -> None:
    drop = UwbDrop("alpha", 100.6, "beacon_3", np.zeros(3))
    context.apply(UwbDropHandler().handle(drop, context))
    refused(UwbDropHandler().handle(drop, context), "beacon beacon_3 dropped twice")


@pytest.mark.parametrize(
    ("beacon", "position", "reason"),
    [
        ("beacon_1", np.array([np.nan, 0, 0]), "non-finite position"),
        ("beacon_1", np.zeros(4), "non-finite position"),
        ("", np.zeros(3), "beacon id gives no key"),
        ("beacon_" + "9" * 20, np.zeros(3), "beacon id gives no key"),
    ],
)
def test_bad_drops_are_refused(context, refused, beacon, position, reason) -> None:
    refused(UwbDropHandler().handle(UwbDrop("alpha", 100.6, beacon, position), context), reason)


def test_a_drop_before_the_first_node_is_refused(empty_context, refused) -> None:
    refused(UwbDropHandler().handle(UwbDrop("alpha", 1.0, "b1", np.zeros(3)), empty_context), "first node")


def test_a_range_goes_to_the_nearest_node_with_the_gap_as_noise(context) -> None:
    context.extra_keys.add(beacon_key("beacon_3"))
    reading = UwbRange("alpha", 101.7, "beacon_3", 12.5, 0.1)
    data = UwbRangeHandler().handle(reading, context)
    (edge,) = data.edges
    assert data.nodes == () and edge.kind == EdgeKind.UWB_RANGE
    assert edge.keys == (context.keys[2], beacon_key("beacon_3"))  # 102 s is nearer than 101 s
    gap = np.linalg.norm(context.offset(context.keys[2], 101.7)[:3, 3])
    assert 0.25 < gap < 0.35
    np.testing.assert_allclose(edge.measurement, [12.5])
    np.testing.assert_allclose(edge.information, [[1 / (0.1**2 + gap**2)]])
    context.apply(data)
    assert UwbRangeHandler().handle(reading, context).edges[0].index == 1


@pytest.mark.parametrize(
    ("range_m", "sigma_m"),
    [(np.nan, 0.1), (-1.0, 0.1), (5.0, 0.0), (5.0, np.inf), (5.0, -0.1), (np.inf, 0.1), ("5", 0.1)],
)
def test_bad_ranges_are_refused(context, refused, range_m, sigma_m) -> None:
    context.extra_keys.add(beacon_key("beacon_3"))
    refused(
        UwbRangeHandler().handle(UwbRange("alpha", 101.0, "beacon_3", range_m, sigma_m), context), "bad range"
    )


def test_a_range_to_an_unknown_beacon_is_refused(context, refused) -> None:
    reading = UwbRange("alpha", 101.0, "beacon_4", 3.0, 0.1)
    refused(UwbRangeHandler().handle(reading, context), "beacon not dropped (yet)")


def test_a_range_before_the_first_node_is_refused(empty_context, refused) -> None:
    refused(UwbRangeHandler().handle(UwbRange("alpha", 1.0, "b1", 3.0, 0.1), empty_context), "first node")
