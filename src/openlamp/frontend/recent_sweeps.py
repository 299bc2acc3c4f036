"""The sweeps a robot received since its last node, from which its next keyed scan gathers returns.

A keyed scan needs enough returns (``RobotConfig.keyed_scan_returns``): one sweep of a dense lidar
holds them, a sparse or non-repetitive lidar's does not. The robot then gathers, newest first, the
sweeps received since its previous node, each moved into the node's frame by the odometry. Only
sweeps in a row are gathered: each within ``CONTIGUOUS`` sweep periods of the next one. The period
is how long the earlier sweep lasted, from its points' firing times (a spinning lidar's turn, a
solid-state one's integration time); for a driver that gives no firing times, the shortest time
between two sweeps received. A full-rate recording's sweeps are in a row. A sweep further back was taken where
the robot stood still for a while (a thinned recording's idle sweep), or across a gap in the
recording: not part of the moment the node's sweep shows.
"""

from __future__ import annotations

import math
from collections import Counter, deque

import numpy as np

from openlamp.core.messages import PointCloud

__all__ = ["CONTIGUOUS", "LONGEST_SWEEP_S", "RecentSweeps"]

CONTIGUOUS = 1.5
"""Sweeps are in a row when each is within this many sweep periods of the next one."""

LONGEST_SWEEP_S = 10.0
"""Firing times beyond this are a driver's garbage, not a sweep's length (lidars turn at 1 Hz or faster)."""


class RecentSweeps:
    """The robot's sweeps since its last node (at most ``capacity``), and what its keyed scans gathered."""

    def __init__(self, capacity: int) -> None:
        """Keep the newest ``capacity`` sweeps that made no node (0: keep none, gather nothing)."""
        self._sweeps: deque[PointCloud] = deque(maxlen=max(capacity, 1))
        self._capacity = capacity
        self._gap = math.inf  # the shortest time between two sweeps received
        self._last: float | None = None
        self.gathered: Counter[int] = Counter()
        """How many keyed scans were made of how many sweeps."""
        self.returns = 0
        """The returns all keyed scans were gathered from (before filtering)."""

    def heard(self, cloud: PointCloud) -> None:
        """Note a sweep's arrival (every sweep, node or not): the shortest gap stands in for a period."""
        if self._last is not None and cloud.stamp > self._last:
            self._gap = min(self._gap, cloud.stamp - self._last)
        self._last = cloud.stamp

    def keep(self, cloud: PointCloud) -> None:
        """Keep a sweep that made no node, for the next keyed scan."""
        if self._capacity > 0:
            self._sweeps.append(cloud)

    def clear(self) -> None:
        """Let the kept sweeps go (the node's own sweep was enough)."""
        self._sweeps.clear()

    def before(self, stamp: float) -> list[PointCloud]:
        """The kept sweeps in a row before ``stamp``, newest first; all kept ones are let go."""
        run: list[PointCloud] = []
        newer = stamp
        for older in reversed(self._sweeps):
            if newer - older.stamp > CONTIGUOUS * self._period_s(older):
                break
            run.append(older)
            newer = older.stamp
        self._sweeps.clear()  # a sweep goes into one keyed scan at most
        return run

    def _period_s(self, cloud: PointCloud) -> float:
        """How long ``cloud`` lasted by its firing times, or the shortest gap between two sweeps."""
        times = np.asarray(cloud.time_s, dtype=float)
        longest = float(np.max(times)) if times.size else 0.0
        return longest if 0.0 < longest <= LONGEST_SWEEP_S else self._gap

    def made(self, sweeps: int, returns: int) -> None:
        """Count a keyed scan made of ``sweeps`` sweeps holding ``returns`` returns."""
        self.gathered[sweeps] += 1
        self.returns += returns
