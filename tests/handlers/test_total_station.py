"""The total-station handler: the prism's world position moved to the nearest node's base."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core.graph import EdgeKind
from openlamp.core.messages import TotalStationFix
from openlamp.handlers.total_station import TotalStationHandler

PRISM = (0.0, 0.0, 0.4)


def test_a_fix_is_the_nodes_base_position_with_the_gap_as_noise(context) -> None:
    # The truth: the base at 101.2 s, its prism 0.4 m above it, measured by the station.
    T_map_t = context.pose(context.keys[1]) @ context.offset(context.keys[1], 101.2)
    prism = (T_map_t @ np.r_[PRISM, 1.0])[:3]
    data = TotalStationHandler(PRISM, 0.01).handle(TotalStationFix("alpha", 101.2, prism), context)
    (edge,) = data.edges
    assert data.absolute and data.nodes == ()
    assert edge.kind == EdgeKind.POSITION_FIX and edge.keys == (context.keys[1],) and edge.index == 0
    # With the estimate exact, the fix is where the node's base is.
    np.testing.assert_allclose(edge.measurement, context.pose(context.keys[1])[:3, 3], atol=1e-9)
    gap = np.linalg.norm(context.offset(context.keys[1], 101.2)[:3, 3])
    sigma = np.hypot(0.01, 0.01 + 0.02 * gap)
    np.testing.assert_allclose(edge.information, np.eye(3) / sigma**2)
    context.apply(data)
    again = TotalStationHandler(PRISM, 0.01).handle(TotalStationFix("alpha", 101.1, prism), context)
    assert again.edges[0].index == 1


@pytest.mark.parametrize("position", [np.array([np.nan, 0, 0]), np.zeros(2), np.full(3, np.inf), "up"])
def test_bad_fixes_are_refused(context, refused, position) -> None:
    refused(TotalStationHandler().handle(TotalStationFix("alpha", 101.0, position), context), "non-finite")


def test_a_fix_before_the_first_node_is_refused(empty_context, refused) -> None:
    fix = TotalStationFix("alpha", 1.0, np.zeros(3))
    refused(TotalStationHandler().handle(fix, empty_context), "before the first node")
