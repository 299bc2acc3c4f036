"""What a true match looks like for one robot's scans, learnt from its own consecutive keyed scans.

A loop closure's registration is judged by two numbers that do not depend on the lidar's range,
density or noise in absolute terms:

* the **overlap**: the share of each scan's points within the inlier distance of the other scan's
  after registration, the smaller of the two ways (a scan laid over a part of the other, or the
  other over a part of it, overlaps little one way);
* the **residual**: the RMS distance of those inliers over the inlier distance. Distances to the
  nearest point of a surface that does not fit spread evenly over the inlier disc, whose RMS is
  1/sqrt(2) of its radius (``RANDOM_RESIDUAL``); a fit that holds puts them near zero.

The inlier distance itself is a number of point spacings of the two scans
(``GicpConfig.inlier_spacings``), so a sparse outdoor scan and a dense indoor one are judged alike.

What a true pair gives still depends on the sensor, the place and the scan filter, so each robot
registers every new keyed scan onto its previous one (a true pair by construction: the odometry
put them a node apart) and keeps the numbers. A closure must overlap at least
``GicpConfig.min_overlap_share`` of those pairs' median overlap, and its residual may exceed their
90th percentile by ``GicpConfig.residual_margin`` of the way to a random fit's. Against a local
map of the target's neighbours (``GicpConfig.local_map_m``) the overlap is the source's way only,
and must reach the median itself. Until a robot has registered ``MIN_SAMPLES`` pairs, ``PRIOR``
stands in.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from openlamp.core.messages import MatchQuality

__all__ = ["MatchQuality", "MatchReference", "MatchThresholds", "thresholds"]

RANDOM_RESIDUAL = 1.0 / math.sqrt(2.0)
"""The residual share of inliers spread evenly over a disc of the inlier distance (no fit)."""

MIN_SAMPLES = 10
"""Consecutive pairs a robot registers before its own reference replaces the prior."""

WINDOW = 300
"""The most recent consecutive pairs a reference keeps (the place changes along a mission)."""


@dataclass(frozen=True)
class MatchThresholds:
    """What a closure must reach: ``min_overlap`` of overlap or more, ``max_residual`` of residual or less.

    Both are shares: of points within the inlier distance, and of that distance."""

    min_overlap: float
    max_residual: float
    samples: int
    """Consecutive pairs behind these thresholds (0: the prior)."""
    map_overlap: float
    """The overlap a source must reach against a local map (the source's share only): the
    consecutive pairs' median itself. The map holds the place the source sees, so a true fit
    overlaps it as much as a scan overlaps its neighbour, where a scan a few metres off overlaps
    another scan by less."""


PRIOR = MatchQuality(overlap=0.85, residual=0.50, inlier_m=1.0)
"""A robot's reference before it has its own: a median overlap and a 90th-percentile residual of
consecutive keyed scans. They came out at 0.85 and 0.41 on real HDL-64E keyframes 3 to 12 m apart,
0.86 to 0.94 and 0.43 to 0.48 on simulated VLP-16 and OS1-64 scans a metre apart; a real mine scan
pair, unfiltered, has a residual of 0.53 at its reference pose, so the prior takes 0.50."""


class MatchReference:
    """The overlaps and residuals of one robot's consecutive keyed-scan registrations."""

    def __init__(self) -> None:
        """Start with no pairs (the prior stands in)."""
        self._overlaps: deque[float] = deque(maxlen=WINDOW)
        self._residuals: deque[float] = deque(maxlen=WINDOW)
        self.added = 0

    def __len__(self) -> int:
        """Pairs kept."""
        return len(self._overlaps)

    def add(self, quality: MatchQuality) -> None:
        """Keep one true pair's numbers."""
        self._overlaps.append(quality.overlap)
        self._residuals.append(quality.residual)
        self.added += 1

    def typical(self) -> tuple[float, float, int]:
        """(median overlap, 90th-percentile residual, pairs), or the prior's with 0 pairs."""
        if len(self) < MIN_SAMPLES:
            return PRIOR.overlap, PRIOR.residual, 0
        return (
            float(np.median(self._overlaps)),
            float(np.percentile(self._residuals, 90)),
            len(self),
        )


def thresholds(
    references: list[MatchReference | None], min_overlap_share: float, residual_margin: float
) -> MatchThresholds:
    """The thresholds a pair of scans of these robots must reach (the looser robot's, for each number).

    Two robots with different lidars each see the other's scans as they see their own at best, so
    the closure is held to the weaker of their references.
    """
    # A robot with no reference yet, like one with too few pairs, has the prior's.
    typicals = [(r or MatchReference()).typical() for r in references] or [MatchReference().typical()]
    overlap = min(t[0] for t in typicals)
    residual = max(t[1] for t in typicals)
    return MatchThresholds(
        min_overlap=min_overlap_share * overlap,
        max_residual=residual + residual_margin * max(RANDOM_RESIDUAL - residual, 0.0),
        samples=min(t[2] for t in typicals),
        map_overlap=overlap,
    )
