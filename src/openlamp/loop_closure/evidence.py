"""Closures of one robot pair close together along both paths share their evidence.

Two closures a few metres apart between the same two robots register scans of the same walls: their
errors are not independent (the same corridor leaves the same direction weak, the same misplaced
wall pulls both), yet the back-end would count each as a full measurement. So each accepted closure
is weighed by the closures of its pair already accepted within ``window_m`` of travel of it on both
robots: with ``n`` of them, its information is divided by ``1 + n``. A run of closures every few
metres then tells the graph about as much per metre of travel as one closure per window did, while
the places between keep theirs (recall is about the places; the weight is about how much they say).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from openlamp.core.graph import Edge
from openlamp.core.keys import key_prefix
from openlamp.errors import DataError

_Pair = tuple[str, str]


class SharedEvidence:
    """Accepted closures' travel per robot pair, and the weight a new closure of the pair gets."""

    def __init__(self, window_m: float) -> None:
        """Closures within ``window_m`` of travel on both robots share evidence (0: none do)."""
        if not math.isfinite(window_m) or window_m < 0:
            raise DataError(f"shared evidence window must be a finite number of metres >= 0, got {window_m}")
        self.window_m = float(window_m)
        self._travel: dict[_Pair, list[tuple[float, float]]] = {}

    def record(self, a: int, b: int, travelled_a: float, travelled_b: float) -> None:
        """Record an accepted closure between node ``a`` at ``travelled_a`` and ``b`` at ``travelled_b``."""
        pair, ends = _ordered(a, b, travelled_a, travelled_b)
        self._travel.setdefault(pair, []).append(ends)

    def neighbours(self, a: int, b: int, travelled_a: float, travelled_b: float) -> int:
        """How many recorded closures of the pair lie within the window of this one on both robots."""
        if self.window_m <= 0:
            return 0
        pair, (ta, tb) = _ordered(a, b, travelled_a, travelled_b)
        found = self._travel.get(pair)
        if not found:
            return 0
        ends = np.asarray(found, dtype=np.float64)
        near = (np.abs(ends[:, 0] - ta) <= self.window_m) & (np.abs(ends[:, 1] - tb) <= self.window_m)
        return int(near.sum())

    def weigh(self, edge: Edge, travelled_a: float, travelled_b: float) -> Edge:
        """The closure ``edge`` (keys a, b at that travel) with its information shared with its neighbours."""
        a, b = edge.keys
        n = self.neighbours(a, b, travelled_a, travelled_b)
        if n == 0:
            return edge
        return replace(edge, information=np.asarray(edge.information, dtype=np.float64) / (1 + n))

    def closures(self) -> int:
        """Number of recorded closures over all pairs."""
        return sum(len(v) for v in self._travel.values())


def _ordered(a: int, b: int, ta: float, tb: float) -> tuple[_Pair, tuple[float, float]]:
    """The pair's robots in a fixed order, and the two ends' travel in that order.

    Within one robot, the later end comes first, so that a closure's two ends never swap roles."""
    ra, rb = key_prefix(a), key_prefix(b)
    if (ra, ta) < (rb, tb):
        ra, rb, ta, tb = rb, ra, tb, ta
    return (ra, rb), (float(ta), float(tb))
