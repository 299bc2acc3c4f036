"""Loop seeds at the base station: a place recogniser's claim that two robots were at one place.

A robot verifies the seeds that name two of its own places; one that names another robot's place it
hands on (``StepOutput.seeds``), since only the base station has both robots' keyed scans. Here each
side of a seed becomes the pose node of its robot nearest in stamp. A seed usually arrives before its
own robot's node of that stamp (the robot hands it on once its odometry reaches the stamp, the node
comes with the next scan), and over a link the other robot's graph may come late: so a seed waits
until both robots' graphs have reached its stamps and both nodes have their keyed scans, at most
``max_wait_s`` of mission time and ``max_waiting`` seeds, and is then refused with a counted reason.

A ready pair becomes a candidate of its own (``base:seed``), registered and judged like every other.
Its initial guess: the estimate, as a radius candidate's, when the two robots' frames are tied and
the estimate puts the places within the search radius; otherwise the two scans' descriptor
alignment, as a place-recognition candidate's, since the seed, like a descriptor match, says the
places are one whatever the estimate says. Between robots in unrelated frames the frame-tie rule
then holds the verified closure as it holds descriptor matches (``loop_closure.frame_ties``).
"""

from __future__ import annotations

import bisect
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core.geometry import FloatArray
from openlamp.core.messages import LoopSeed
from openlamp.errors import DataError
from openlamp.loop_closure.descriptors import (
    DescriptorConfig,
    PlaceMatch,
    descriptor_distances,
    scan_descriptor,
)

__all__ = ["RECLOSED", "SEED", "SeedBook", "SeedCandidate", "SeedView", "SeedWaitConfig"]

SEED = "base:seed"
"""How the base station's closure records and edges name a seed's candidate (``proposed_by``, ``source``)."""
RECLOSED = "a closure of the robot pair was accepted within the reclosing distance"
"""Why a queued seed was not registered after all (``search.reclose_distance_m``)."""


class SeedWaitConfig(BaseModel):
    """How long loop seeds naming another robot's place wait at the base station for their places."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_wait_s: float = Field(300.0, gt=0.0, le=1e9)
    """A seed whose places (nodes with keyed scans) have not arrived after this much mission time is refused.

    Over a link that drops for minutes a robot's graph arrives late; the wait covers such a dropout."""
    max_waiting: int = Field(1000, ge=1, le=10_000_000)
    """Seeds waiting at most: beyond this the oldest is refused (a flood of seeds stays bounded)."""
    max_node_gap_s: float = Field(30.0, gt=0.0, le=1e9)
    """A seed's place is its robot's pose node nearest in stamp, which must lie within this of the stamp.

    A robot makes a node every metre or so, and none while it stands still: half a minute covers a
    stop, and a stamp past the robot's last node by more is a place it never sent."""


@dataclass(frozen=True)
class SeedView:
    """What the seed book reads of the base station (``key`` and ``other`` are pose keys)."""

    has_scan: Callable[[int], bool]
    pose: Callable[[int], FloatArray]
    points: Callable[[int], FloatArray]
    same_frame: Callable[[int, int], bool]
    """Whether the two keys' robots have estimates in one frame (``loop_closure.frames``)."""
    attempted: Callable[[int, int], bool]
    """Whether the pair was registered already (``CandidateQueue.attempted``)."""
    search_radius_m: float
    """Within this in the estimate (and the frames tied) the estimate gives the guess."""
    descriptors: DescriptorConfig
    """The descriptors that align the two scans otherwise."""


@dataclass(frozen=True)
class SeedCandidate:
    """A seed's two pose nodes, ready to queue: register ``key`` onto ``other_key``."""

    key: int
    other_key: int
    distance_m: float
    """Its rank in the candidate queue: the estimate's distance, or the search radius for a guess by
    descriptors (as a place-recognition candidate)."""
    match: PlaceMatch | None
    """The descriptor alignment that gives the initial guess (None: the estimate gives it)."""


@dataclass(frozen=True)
class _Waiting:
    seed: LoopSeed
    since: float  # mission time the base took it in


class SeedBook:
    """Loop seeds waiting for their places, each robot's pose nodes by stamp, and what became of the seeds.

    ``counts`` holds ``received``, ``queued`` and ``refused: <reason>``; what the registration made of
    a queued seed is in the base station's closure records (``base:seed``).
    """

    def __init__(self, config: SeedWaitConfig | None = None) -> None:
        """Start with no seed and no node."""
        self.config = config or SeedWaitConfig()
        self.counts: Counter[str] = Counter()
        self._waiting: deque[_Waiting] = deque()
        self._stamps: dict[str, list[float]] = {}
        self._keys: dict[str, list[int]] = {}

    def __len__(self) -> int:
        """The number of seeds waiting."""
        return len(self._waiting)

    def add(self, seed: LoopSeed, now: float) -> None:
        """Take in one seed at mission time ``now`` (the oldest waiting is refused past ``max_waiting``)."""
        self.counts["received"] += 1
        if not (math.isfinite(seed.stamp) and math.isfinite(seed.other_stamp)):
            self._refuse("a non-finite stamp")
        elif seed.robot == seed.other_robot:
            self._refuse("both places are one robot's (the robot verifies those)")
        else:
            self._waiting.append(_Waiting(seed, now if math.isfinite(now) else -math.inf))
            if len(self._waiting) > self.config.max_waiting:
                self._waiting.popleft()
                self._refuse(f"more than {self.config.max_waiting} seeds waiting")

    def add_node(self, robot: str, key: int, stamp: float | None) -> None:
        """Note a pose node of ``robot`` the base station placed (a node without a stamp is no place)."""
        if stamp is None or not math.isfinite(stamp):
            return
        stamps, keys = self._stamps.setdefault(robot, []), self._keys.setdefault(robot, [])
        i = bisect.bisect_right(stamps, stamp)
        stamps.insert(i, float(stamp))
        keys.insert(i, key)

    def ready(self, now: float, view: SeedView, final: bool = False) -> list[SeedCandidate]:
        """The seeds whose two places have arrived, as candidates; refuse those that waited too long.

        ``final``: the robots' data has ended, so what has not arrived never will.
        """
        out: list[SeedCandidate] = []
        waiting, self._waiting = self._waiting, deque()
        for item in waiting:
            if not math.isfinite(item.since):  # taken in before the base's first step: it waits from now
                item = _Waiting(item.seed, now)
            expired = final or (math.isfinite(item.since) and now - item.since > self.config.max_wait_s)
            pair = self._pair(item.seed, view, expired)
            if pair is None:
                self._waiting.append(item)
            elif isinstance(pair, str):
                self._refuse(pair)
            elif view.attempted(*pair):
                self._refuse("the pair was registered already")
            else:
                found = _candidate(pair[0], pair[1], view)
                if isinstance(found, str):
                    self._refuse(found)
                else:
                    self.counts["queued"] += 1
                    out.append(found)
        return out

    def _pair(self, seed: LoopSeed, view: SeedView, expired: bool) -> tuple[int, int] | str | None:
        """The two pose keys of a seed (None: still waiting; a string: refused, why)."""
        keys = []
        for robot, stamp in ((seed.robot, seed.stamp), (seed.other_robot, seed.other_stamp)):
            key = self._side(robot, stamp, view, expired)
            if not isinstance(key, int):
                return key
            keys.append(key)
        return keys[0], keys[1]

    def _side(self, robot: str, stamp: float, view: SeedView, expired: bool) -> int | str | None:
        stamps = self._stamps.get(robot)
        if not stamps:
            return f"unknown robot {robot!r}" if expired else None
        if stamps[-1] < stamp and not expired:
            return None  # the robot's graph has not reached the stamp yet
        i = bisect.bisect_left(stamps, stamp)
        nearest = min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - stamp))
        if abs(stamps[nearest] - stamp) > self.config.max_node_gap_s:
            return f"no pose node within {self.config.max_node_gap_s:g} s of the place's stamp"
        key = self._keys[robot][nearest]
        if not view.has_scan(key):
            return "its place has no keyed scan" if expired else None
        return key

    def _refuse(self, why: str) -> None:
        self.counts[f"refused: {why}"] += 1


def _candidate(key: int, other: int, view: SeedView) -> SeedCandidate | str:
    """The candidate of a seed's pair, with its guess (the estimate, or the descriptors' alignment)."""
    distance = float(np.linalg.norm(view.pose(key)[:3, 3] - view.pose(other)[:3, 3]))
    radius = view.search_radius_m
    if view.same_frame(key, other) and distance <= radius:
        return SeedCandidate(key, other, distance, None)
    config = view.descriptors
    try:
        query = scan_descriptor(view.points(key), config)
        distances, yaws = descriptor_distances(query, [scan_descriptor(view.points(other), config)], config)
    except DataError as err:
        return f"descriptor: {err}"
    return SeedCandidate(key, other, radius, PlaceMatch(other, float(distances[0]), float(yaws[0])))
