"""Tests of openlamp.loop_closure.candidate_queue: the order candidates are registered in (robot pairs
that have closed fewer loops first, then the nearest), the limit and its drop count, the budget a
take hands out, and that a pair of keys is registered at most once."""

from __future__ import annotations

import pytest

from openlamp.core.keys import make_key
from openlamp.errors import ConfigError
from openlamp.loop_closure.candidate_queue import CandidateQueue, QueuedCandidate, robot_pair
from openlamp.loop_closure.descriptors import PlaceMatch


def a(i: int) -> int:
    """Robot a's pose key ``i``."""
    return make_key("a", i)


def b(i: int) -> int:
    """Robot b's pose key ``i``."""
    return make_key("b", i)


def c(i: int) -> int:
    """Robot c's pose key ``i``."""
    return make_key("c", i)


def everything(_: QueuedCandidate) -> bool:
    """Admit every candidate."""
    return True


def taken(queue: CandidateQueue, budget: int = 100) -> list[tuple[int, int]]:
    """The (key, other_key) pairs a take hands out, in order."""
    return [(item.key, item.other_key) for item in queue.take(budget, everything)]


def test_the_nearest_candidate_comes_first_and_equals_in_the_order_they_came() -> None:
    queue = CandidateQueue(10)
    queue.push(a(1), b(1), "base:radius", 4.0)
    queue.push(a(2), b(2), "base:radius", 1.0)
    queue.push(a(3), b(3), "base:radius", 4.0)
    queue.push(a(4), b(4), "base:radius", 2.5)
    assert len(queue) == 4
    assert taken(queue) == [(a(2), b(2)), (a(4), b(4)), (a(1), b(1)), (a(3), b(3))]
    assert len(queue) == 0


def test_a_pair_of_robots_that_has_not_closed_a_loop_comes_before_a_nearer_one_that_has() -> None:
    queue = CandidateQueue(10)
    queue.record_closure(a(0), b(0))
    assert queue.closures(b(7), a(3)) == 1  # the robot pair, whichever way round
    queue.push(a(1), b(1), "base:radius", 0.5)
    queue.push(a(2), c(2), "base:descriptor", 6.0)
    assert taken(queue) == [(a(2), c(2)), (a(1), b(1))]


def test_closures_beyond_the_cap_do_not_lower_a_pairs_rank_any_more() -> None:
    queue = CandidateQueue(10, met_cap=3)
    for _ in range(3):
        queue.record_closure(a(0), b(0))
    for _ in range(7):
        queue.record_closure(a(0), c(0))
    queue.push(a(1), c(1), "base:radius", 1.0)  # 7 closures, counted as 3
    queue.push(a(2), b(2), "base:radius", 2.0)  # 3 closures
    assert taken(queue) == [(a(1), c(1)), (a(2), b(2))]


def test_past_the_limit_the_worst_candidate_is_dropped_and_counted() -> None:
    queue = CandidateQueue(3)
    assert queue.push(a(1), b(1), "base:radius", 1.0) is None
    assert queue.push(a(2), b(2), "base:radius", 5.0) is None
    assert queue.push(a(3), b(3), "base:radius", 2.0) is None
    assert queue.load == 1.0
    dropped = queue.push(a(4), b(4), "base:radius", 3.0)
    assert dropped is not None and (dropped.key, dropped.other_key) == (a(2), b(2))
    dropped = queue.push(a(5), b(5), "base:radius", 9.0)  # the newcomer itself is the worst
    assert dropped is not None and (dropped.key, dropped.other_key) == (a(5), b(5))
    assert queue.dropped == 2 and len(queue) == 3
    assert taken(queue) == [(a(1), b(1)), (a(3), b(3)), (a(4), b(4))]


def test_a_take_hands_out_at_most_its_budget_and_leaves_the_rest_waiting() -> None:
    queue = CandidateQueue(10)
    for i in range(5):
        queue.push(a(i), b(i), "base:radius", float(i))
    assert taken(queue, budget=2) == [(a(0), b(0)), (a(1), b(1))]
    assert len(queue) == 3 and queue.load == pytest.approx(0.3)
    assert taken(queue, budget=2) == [(a(2), b(2)), (a(3), b(3))]
    assert taken(queue, budget=2) == [(a(4), b(4))]
    assert taken(queue, budget=2) == []


def test_a_candidate_the_caller_refuses_leaves_the_queue_and_does_not_use_the_budget() -> None:
    queue = CandidateQueue(10)
    for i in range(4):
        queue.push(a(i), b(i), "base:radius", float(i))
    refused: list[int] = []

    def no_odd(item: QueuedCandidate) -> bool:
        if item.key % 2:
            refused.append(item.key)
            return False
        return True

    assert [item.key for item in queue.take(2, no_odd)] == [a(0), a(2)]
    assert refused == [a(1)] and len(queue) == 1  # a(3) is still waiting
    assert not queue.attempted(a(1), b(1))  # refused, not registered: it may be queued again


def test_a_pair_of_keys_is_handed_out_once_whichever_way_round_it_was_proposed() -> None:
    queue = CandidateQueue(10)
    match = PlaceMatch(b(1), 0.1, 0.3)
    queue.push(a(1), b(1), "base:descriptor", 6.0, match)
    queue.push(b(1), a(1), "base:radius", 1.0)  # the same pair, found again from the other side
    (first,) = queue.take(5, everything)
    assert (first.key, first.other_key, first.how, first.match) == (b(1), a(1), "base:radius", None)
    assert queue.attempted(a(1), b(1)) and len(queue) == 0  # the second copy was skipped
    assert queue.push(a(1), b(1), "base:radius", 0.1) is None and len(queue) == 0


def test_a_pair_the_operator_registered_is_never_queued() -> None:
    queue = CandidateQueue(10)
    queue.mark_attempted(a(4), b(9))
    queue.push(b(9), a(4), "base:radius", 1.0)
    assert len(queue) == 0 and queue.attempted(a(4), b(9))


def test_robot_pair_names_the_two_robots_sorted() -> None:
    assert robot_pair(b(3), a(7)) == ("a", "b") == robot_pair(a(7), b(3))
    assert robot_pair(a(1), a(2)) == ("a", "a")


def test_a_queue_that_holds_nothing_is_refused() -> None:
    with pytest.raises(ConfigError, match="at least one candidate"):
        CandidateQueue(0)
