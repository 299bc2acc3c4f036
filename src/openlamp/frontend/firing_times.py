"""Firing times for a spinning lidar's sweep whose driver gives none: the head's azimuth is its clock.

A keyed scan is deskewed from each point's firing time (``PointCloud.time_s``). Some drivers, and
many converted recordings, carry x, y, z and intensity only; a sweep taken while turning then keeps
its turn (a 1 rad/s turn over a 0.1 s sweep is 5.7 deg between its first and last firing). A spinning
lidar fires its columns at a constant rate while its head turns once, so a point's azimuth about the
spin axis says when it fired, as LOAM and its successors read it: its angle from the first firing,
taken in the direction the head turns, over a full turn, times the sweep's duration.

What the points must show for that to hold, all from the cloud itself: they are listed in firing
order (drivers list a sweep column by column, or ring by ring, each ring in firing order), so the
azimuth advances steadily one way along the list and turns at least once round; and they cover the
full circle. A cloud that does not (a solid-state lidar's pattern, a cloud sorted or filtered in
another order, a narrow field of view) gets no times, and the caller says so. A sweep starts at its
first point, unless that lies well past where the lidar's full sweeps start (``start_rad``): then
its first firings met nothing (a portal, an open cavern) and it starts where they do, and it may see
only part of the circle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from openlamp.core.geometry import FloatArray

MIN_POINTS = 1000
"""A sweep with fewer valid points is not judged (too few to tell a spin from noise)."""
MIN_RANGE_M = 0.3
"""Points closer than this to the spin axis have no azimuth to speak of (and a zero point is none)."""
STEP_RAD = math.radians(10.0)
"""Consecutive points this close in azimuth are one step of the head's turn (larger steps are a new
ring, a gap, or noise, and do not count towards the turn)."""
MIN_TURNS = 0.75
"""Along the list the small steps must add up to this many turns of the head, one way."""
SECTORS = 36
MIN_COVERED = 0.75
"""The share of the circle's ``SECTORS`` sectors a spinning lidar's sweep covers at least."""
MAX_WRAPS = 0.01
"""At most this share of consecutive points may jump by more than half a sweep in time: a ring's
end and the next ring's start do once a ring, a cloud in another order does all the time."""
FULL = 0.95
"""A sweep that covers this share of the circle starts at its first point, most likely: such sweeps
tell where a lidar's sweeps start."""
START_SLACK_RAD = math.radians(10.0)
"""A sweep whose first point lies further than this past where the lidar's sweeps start (the way
its head turns) started with no return (an open sector): it is timed from the usual start."""


@dataclass(frozen=True)
class Spin:
    """What a cloud's list says of a spinning head: its valid points' azimuths (rad, in list order),
    the way the head turns (+1 counter-clockwise seen from above, -1 clockwise) and how many turns
    the list's small steps add up to."""

    valid: npt.NDArray[np.bool_]
    azimuth: FloatArray
    direction: float
    turns: float

    @property
    def first(self) -> float:
        """The azimuth of the first point listed."""
        return float(self.azimuth[0])

    def share(self, start: float) -> FloatArray:
        """Each valid point's share of a turn past ``start``, the way the head turns, in [0, 1)."""
        return np.asarray(np.mod(self.direction * (self.azimuth - start), 2.0 * math.pi) / (2.0 * math.pi))

    def covered(self, start: float) -> float:
        """The share of the circle's sectors that hold points."""
        sectors = np.minimum((self.share(start) * SECTORS).astype(np.int64), SECTORS - 1)
        return float(np.unique(sectors).size / SECTORS)

    @property
    def full_start(self) -> float | None:
        """Where the sweep started (rad) if it covers the circle (``FULL``): its first point; else None."""
        return self.first if self.covered(self.first) >= FULL else None

    def past(self, start: float) -> float:
        """How far the first point lies past ``start`` the way the head turns (rad, in (-pi, pi])."""
        return float(np.mod(self.direction * (self.first - start) + math.pi, 2.0 * math.pi) - math.pi)


def spin_of(points: FloatArray) -> Spin | None:
    """The cloud's spin as its list shows it, or None (too few points with an azimuth)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        return None
    x, y = pts[:, 0], pts[:, 1]
    valid = np.isfinite(x) & np.isfinite(y) & (x * x + y * y > MIN_RANGE_M**2)
    if pts.shape[1] > 2:
        valid &= np.isfinite(pts[:, 2])
    if int(valid.sum()) < MIN_POINTS:
        return None
    azimuth = np.arctan2(y[valid], x[valid])
    steps = np.mod(np.diff(azimuth) + math.pi, 2.0 * math.pi) - math.pi
    turned = float(steps[np.abs(steps) < STEP_RAD].sum())
    return Spin(np.asarray(valid), azimuth, 1.0 if turned > 0.0 else -1.0, abs(turned) / (2.0 * math.pi))


def azimuth_times(
    points: FloatArray, duration_s: float, start_rad: float | None = None
) -> npt.NDArray[np.float32] | None:
    """Each point's firing time after the sweep's first (s, float32) from its azimuth about the
    sensor's z axis, for a spinning lidar's sweep in firing order; None when the cloud is not one.

    ``points`` are in the sensor's frame, in the order the cloud lists them; ``duration_s`` is one
    turn of the head; ``start_rad`` is where this lidar's full sweeps start (see the module).
    Points without a finite position or on the axis get time 0.
    """
    return spin_times(spin_of(points), duration_s, start_rad)


def spin_times(
    spin: Spin | None, duration_s: float, start_rad: float | None = None
) -> npt.NDArray[np.float32] | None:
    """``azimuth_times`` of a cloud whose spin is already read (``spin_of``)."""
    if spin is None or duration_s <= 0.0 or not math.isfinite(duration_s):
        return None
    start, partial = spin.first, False
    if start_rad is not None and spin.past(start_rad) > START_SLACK_RAD:
        start, partial = start_rad, True
    covered = spin.covered(start)
    # A sweep of part of the circle advances through that part only.
    if spin.turns < MIN_TURNS * (covered if partial else 1.0) or (not partial and covered < MIN_COVERED):
        return None
    share = _unwrapped_ends(spin.share(start), max(1, round(spin.turns)))
    if float(np.mean(np.abs(np.diff(share)) > 0.5)) > MAX_WRAPS:
        return None
    times = np.zeros(len(spin.valid), dtype=np.float32)
    times[spin.valid] = (share * duration_s).astype(np.float32)
    return times


def full_sweep_start(points: FloatArray) -> float | None:
    """Where the sweep started (rad), if it is a full one that says so (``FULL``): its first point."""
    spin = spin_of(points)
    return None if spin is None else spin.full_start


def _unwrapped_ends(share: FloatArray, runs: int) -> FloatArray:
    """``share`` with the points of a sweep's first column read as its start, and of its last as its end.

    A column's beams fire together but point a few degrees apart in azimuth (an Ouster's by up to
    about 3 deg), so some of the first column lie just behind the first point listed and read as the
    sweep's very end, and an overrun past a full turn reads as its start. Each is told by its
    neighbours in the list (a window of an eighth of a ring's run): a point among early ones is early.
    """
    window = max(8, len(share) // (8 * runs))
    early = np.concatenate(([0], np.cumsum(share < 0.5)))
    half = window // 2
    index = np.arange(len(share))
    lo, hi = np.maximum(index - half, 0), np.minimum(index + half + 1, len(share))
    early_share = (early[hi] - early[lo]) / (hi - lo)
    out = share.copy()
    out[(share >= 0.5) & (early_share > 0.5)] = 0.0
    out[(share < 0.5) & (early_share < 0.5)] = 1.0
    return out
