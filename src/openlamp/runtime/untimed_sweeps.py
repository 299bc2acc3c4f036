"""Point clouds read from a bag without per-point times get them from their azimuth, when they can.

A robot deskews each keyed scan from its points' firing times; a driver that writes x, y, z and
intensity only (or a time field of zeros) leaves a sweep taken while turning smeared by its turn.
Such a sweep, if it is a spinning lidar's in firing order, gets its times from its azimuths
(``frontend.firing_times``) over one sweep's duration: ``RobotConfig.sweep_period_s``, or else the
time between the robot's clouds when they come fast enough to be every sweep (a bag thinned to a
sweep a second holds no clue to how long one lasted). One log line a robot says what was done, and
why not when it could not be, and one at the end how many sweeps could not be timed. Clouds that
carry times pass untouched, as do folder sources (KITTI's scans are deskewed already; a scan
folder's are not sweeps in firing order).
"""

from __future__ import annotations

import logging
import statistics
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from openlamp.core.messages import PointCloud, SensorMessage
from openlamp.frontend.firing_times import MIN_POINTS, spin_of, spin_times

log = logging.getLogger(__name__)

MAX_SWEEP_S = 0.25
"""Clouds further apart than this are not every sweep (spinning lidars turn at 5 to 20 Hz): their
spacing says nothing of a sweep's duration."""
RATE_SAMPLES = 9
"""The duration read from the clouds is the median of this many last gaps (a dropped sweep is one)."""


@dataclass
class _Robot:
    """One robot's clouds so far: their recent gaps, and what was said about them."""

    last: float | None = None
    gaps: deque[float] = field(default_factory=lambda: deque(maxlen=RATE_SAMPLES))
    starts: deque[float] = field(default_factory=lambda: deque(maxlen=RATE_SAMPLES))
    """Where its last full sweeps started (the azimuth of their first point, rad: ``full_sweep_start``)."""
    timed: int = 0
    left: int = 0
    """Sweeps without point times that got them, and those of a timed robot's that could not."""
    said: set[str] = field(default_factory=set)


def with_sweep_times(
    messages: Iterable[SensorMessage], sweep_period_s: float | None = None
) -> Iterator[SensorMessage]:
    """The messages, with firing times from the azimuth for each cloud that has none and can get them.

    ``sweep_period_s``: one sweep's duration (s); None reads it from the clouds' rate; 0 leaves every
    cloud as it is.
    """
    if sweep_period_s is not None and sweep_period_s <= 0.0:
        yield from messages
        return
    robots: dict[str, _Robot] = {}
    for message in messages:
        if isinstance(message, PointCloud):
            robot = robots.setdefault(message.robot, _Robot())
            message = _timed(message, robot, sweep_period_s)
        yield message
    for name, robot in sorted(robots.items()):
        if robot.timed and robot.left:
            log.warning(
                "%s: %d of its %d sweeps without point times were timed by their azimuth; %d could not "
                "be (too little of a turn, or not in firing order) and were not deskewed",
                name,
                robot.timed,
                robot.timed + robot.left,
                robot.left,
            )


def _timed(cloud: PointCloud, robot: _Robot, period: float | None) -> PointCloud:
    """The cloud with firing times from its azimuth, or as it is (and why, once a robot)."""
    found, why, duration = _step(cloud, robot, period)
    if why is not None:
        _say(
            robot,
            why,
            logging.INFO if found is not None else logging.WARNING,
            _words(why, cloud.robot, duration),
        )
    if why == "timed":
        robot.timed += 1
    elif why == "shape":
        robot.left += 1
    return cloud if found is None else replace(cloud, time_s=found)


def _step(
    cloud: PointCloud, robot: _Robot, period: float | None
) -> tuple[npt.NDArray[np.float32] | None, str | None, float]:
    """The robot's clouds' gap to this one noted, then ``_decided`` for it."""
    if robot.last is not None and cloud.stamp > robot.last:
        robot.gaps.append(cloud.stamp - robot.last)
    robot.last = cloud.stamp
    return _decided(cloud, list(robot.gaps), period, robot.starts)


def _decided(
    cloud: PointCloud, gaps: list[float], period: float | None, starts: deque[float]
) -> tuple[npt.NDArray[np.float32] | None, str | None, float]:
    """Times for ``cloud`` (None: it keeps its own), the reason to say (None: nothing to say), the
    duration used: the one rule of the stream and of ``point_time_note``.

    A full sweep starts at its first point, which joins ``starts``; a sweep of part of the circle
    starts where the last full ones did (its first return need not be its first firing)."""
    times = np.asarray(cloud.time_s)
    if len(times) < MIN_POINTS or np.any(times != 0.0):
        return None, None, 0.0  # the driver gave them, or too few points to read them from (an empty sweep)
    duration = period
    if duration is None:
        if not gaps:
            return None, None, 0.0  # the first cloud: nothing to read a duration from yet
        duration = statistics.median(gaps)
        if duration > MAX_SWEEP_S:
            return None, "slow", duration
    spin = spin_of(np.asarray(cloud.points))
    usual = float(np.angle(np.mean(np.exp(1j * np.asarray(starts))))) if starts else None
    found = spin_times(spin, duration, usual)
    start = spin.full_start if found is not None and spin is not None else None
    if start is not None:
        starts.append(start)
    return found, "timed" if found is not None else "shape", duration


def _words(why: str, robot: str, duration: float) -> str:
    """The one line that says what was done about a robot's untimed clouds, and why."""
    if why == "slow":
        return (
            f"{robot}: its point clouds have no point times and come {duration:.2f} s apart, more than a "
            "sweep lasts: they are not deskewed (set robot.sweep_period_s to the lidar's sweep time)"
        )
    if why == "shape":
        return (
            f"{robot}: a point cloud without point times is not a spinning lidar's sweep in firing order "
            "(a full circle, its azimuth advancing along the list): not deskewed"
        )
    return (
        f"{robot}: its point clouds have no point times: each point's is read from its azimuth "
        f"(a spinning lidar, {duration:.3f} s a sweep)"
    )


def point_time_note(clouds: Iterable[PointCloud], sweep_period_s: float | None = None) -> str | None:
    """What a run would do about the point times of one robot's first clouds, in one line (None: they
    carry their own, or are too few to say)."""
    if sweep_period_s is not None and sweep_period_s <= 0.0:
        return None
    robot = _Robot()
    said = None
    for cloud in clouds:
        if len(cloud.time_s) >= MIN_POINTS and np.any(np.asarray(cloud.time_s) != 0.0):
            return None  # times of its own
        _, why, duration = _step(cloud, robot, sweep_period_s)
        if why is not None:
            said = _words(why, cloud.robot, duration)
    return said


def _say(robot: _Robot, what: str, level: int, text: str) -> None:
    """Log ``text`` the first time this robot's clouds give reason ``what``."""
    if what not in robot.said:
        robot.said.add(what)
        log.log(level, "%s", text)
