"""The base station's queue of loop-closure candidates waiting for registration, and its budget.

Candidates come from the radius search and the place-recognition search faster than GICP can
register them when several robots drive one corridor. The queue keeps them in priority order:
pairs of robots that have closed fewer loops come first (a pair's first closure ties two robots'
frames together and is worth most; the count is capped at ``met_cap``, beyond which every pair is
alike), then the nearest (most likely true). Past ``limit`` waiting candidates the worst is dropped
and counted. A pair of keys is registered at most once: a pair taken off the queue (or registered
by the operator) is never queued again.

A pure data structure: it registers nothing. ``take(budget, admit)`` hands the caller up to
``budget`` candidates, best first, that the caller's ``admit`` accepts; the caller registers them.
"""

from __future__ import annotations

import heapq
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from openlamp.core.keys import key_prefix
from openlamp.errors import ConfigError
from openlamp.loop_closure.descriptors import PlaceMatch

MET_CAP = 3
"""Closures of a robot pair beyond this do not lower its candidates' rank any more."""


@dataclass(order=True)
class QueuedCandidate:
    """One candidate waiting: register scan ``key`` onto scan ``other_key``.

    Ordered by ``priority`` (closures of its robot pair so far, capped; then distance in metres)
    and, among equals, by ``order`` of arrival.
    """

    priority: tuple[int, float]
    order: int
    key: int = field(compare=False)
    other_key: int = field(compare=False)
    how: str = field(compare=False)
    match: PlaceMatch | None = field(default=None, compare=False)
    """The descriptor match that proposed it (None: the estimate did)."""


def robot_pair(a: int, b: int) -> tuple[str, str]:
    """The two robots' pose prefixes of a closure between keys ``a`` and ``b``, sorted."""
    pa, pb = key_prefix(a), key_prefix(b)
    return (pa, pb) if pa <= pb else (pb, pa)


def _pair(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a <= b else (b, a)


class CandidateQueue:
    """Candidates waiting for registration, best first, at most ``limit`` of them."""

    def __init__(self, limit: int, met_cap: int = MET_CAP) -> None:
        """Start empty; keep at most ``limit`` candidates waiting."""
        if limit < 1:
            raise ConfigError(f"a candidate queue holds at least one candidate, got limit={limit}")
        self.limit = limit
        self.met_cap = met_cap
        self.dropped = 0
        """Candidates dropped because the queue was full."""
        self._heap: list[QueuedCandidate] = []
        self._order = 0
        self._attempted: set[tuple[int, int]] = set()
        self._closures: Counter[tuple[str, str]] = Counter()

    def __len__(self) -> int:
        """The number of candidates waiting."""
        return len(self._heap)

    @property
    def load(self) -> float:
        """How full the queue is: waiting candidates over ``limit``."""
        return len(self._heap) / self.limit

    def push(
        self, key: int, other: int, how: str, distance_m: float, match: PlaceMatch | None = None
    ) -> QueuedCandidate | None:
        """Queue a candidate (not when its pair was taken already); return the one dropped, if any."""
        if _pair(key, other) in self._attempted:
            return None
        self._order += 1
        met = min(self._closures[robot_pair(key, other)], self.met_cap)
        item = QueuedCandidate((met, float(distance_m)), self._order, key, other, how, match)
        heapq.heappush(self._heap, item)
        if len(self._heap) <= self.limit:
            return None
        worst = max(self._heap)
        self._heap.remove(worst)
        heapq.heapify(self._heap)
        self.dropped += 1
        return worst

    def take(self, budget: int, admit: Callable[[QueuedCandidate], bool]) -> list[QueuedCandidate]:
        """Take up to ``budget`` candidates off the queue, best first, each one ``admit`` lets through.

        A candidate of a pair taken already is skipped; one that ``admit`` refuses is dropped from
        the queue (``admit`` counts why, if it wants). The pairs handed out are marked taken.
        """
        out: list[QueuedCandidate] = []
        while self._heap and len(out) < budget:
            item = heapq.heappop(self._heap)
            pair = _pair(item.key, item.other_key)
            if pair in self._attempted or not admit(item):
                continue
            self._attempted.add(pair)
            out.append(item)
        return out

    def mark_attempted(self, key: int, other: int) -> None:
        """Note that the pair was registered outside the queue (an operator's closure)."""
        self._attempted.add(_pair(key, other))

    def attempted(self, key: int, other: int) -> bool:
        """Whether the pair was taken off the queue (or marked) already."""
        return _pair(key, other) in self._attempted

    def record_closure(self, key: int, other: int) -> None:
        """Count an accepted closure of the keys' robot pair (its later candidates rank lower)."""
        self._closures[robot_pair(key, other)] += 1

    def closures(self, key: int, other: int) -> int:
        """The closures counted so far for the robot pair of ``key`` and ``other``."""
        return self._closures[robot_pair(key, other)]
