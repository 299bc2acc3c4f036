"""The sweeps a robot received since its last node, from which its next keyed scan gathers returns.

A keyed scan needs enough returns (``RobotConfig.keyed_scan_returns``): one sweep of a dense lidar
holds them, a sparse or non-repetitive lidar's does not. The robot then gathers, newest first, the
sweeps received since its previous node, each moved into the node's frame by the odometry. Only
sweeps in a row are gathered: each within ``CONTIGUOUS`` sweep periods of the next one. The period
is how long a sweep lasts, from its points' firing times (a spinning lidar's turn, a solid-state
one's integration time); for a driver that gives no firing times, the shortest time between two
sweeps received. A full-rate recording's sweeps are in a row. A sweep further back was taken where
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
        self._duration = 0.0  # the longest sweep, by its points' firing times
        self._last: float | None = None
        self.gathered: Counter[int] = Counter()
        """How many keyed scans were made of how many sweeps."""
        self.returns = 0
        """The returns all keyed scans were gathered from (before filtering)."""

    def heard(self, cloud: PointCloud) -> None:
        """Note a sweep's arrival (every sweep, node or not): it measures the sweep period."""
        if self._last is not None and cloud.stamp > self._last:
            self._gap = min(self._gap, cloud.stamp - self._last)
        self._last = cloud.stamp
        times = np.asarray(cloud.time_s, dtype=float)
        if times.size:
            longest = float(np.max(times))
            if math.isfinite(longest) and longest <= LONGEST_SWEEP_S:
                self._duration = max(self._duration, longest)

    @property
    def period_s(self) -> float:
        """The sweep period: how long a sweep lasts, or the shortest gap between two (inf: not known)."""
        return self._duration if self._duration > 0.0 else self._gap

    def keep(self, cloud: PointCloud) -> None:
        """Keep a sweep that made no node, for the next keyed scan."""
        if self._capacity > 0:
            self._sweeps.append(cloud)

    def before(self, stamp: float) -> list[PointCloud]:
        """The kept sweeps in a row before ``stamp``, newest first; all kept ones are let go."""
        run: list[PointCloud] = []
        newer = stamp
        for older in reversed(self._sweeps):
            if newer - older.stamp > CONTIGUOUS * self.period_s:
                break
            run.append(older)
            newer = older.stamp
        self._sweeps.clear()  # a sweep goes into one keyed scan at most
        return run

    def made(self, sweeps: int, returns: int) -> None:
        """Count a keyed scan made of ``sweeps`` sweeps holding ``returns`` returns."""
        self.gathered[sweeps] += 1
        self.returns += returns
