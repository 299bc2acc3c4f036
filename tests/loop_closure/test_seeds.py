"""The base station's loop seeds: each side to its robot's nearest node, waiting bounded, refusals counted."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core.keys import make_key
from openlamp.core.messages import LoopSeed
from openlamp.loop_closure.descriptors import DescriptorConfig
from openlamp.loop_closure.seeds import SeedBook, SeedView, SeedWaitConfig


def _view(
    scans: set[int], same_frame: bool = True, attempted: frozenset[tuple[int, int]] = frozenset()
) -> SeedView:
    """A base station whose every node sits at the origin, with keyed scans of ``scans`` (floor only)."""
    floor = np.random.default_rng(0).uniform(-10.0, 10.0, (500, 3)) * np.array([1.0, 1.0, 0.0])
    return SeedView(
        scans.__contains__,
        lambda key: np.eye(4),
        lambda key: floor,
        lambda a, b: same_frame,
        lambda a, b: (a, b) in attempted,
        10.0,
        DescriptorConfig(),
    )


def _book(**settings: float) -> SeedBook:
    book = SeedBook(SeedWaitConfig(**settings))
    for i in range(5):
        book.add_node("alpha", make_key("a", i), 100.0 + 10.0 * i)
        book.add_node("bravo", make_key("b", i), 200.0 + 10.0 * i)
    return book


def _refused(book: SeedBook) -> dict[str, int]:
    return {k.removeprefix("refused: "): n for k, n in book.counts.items() if k.startswith("refused: ")}


def test_a_seed_waits_for_its_place_and_then_pairs_the_nodes_nearest_in_stamp() -> None:
    book = _book()
    scans = {make_key("a", i) for i in range(5)} | {make_key("b", i) for i in range(5)}
    book.add(LoopSeed("bravo", 252.0, "alpha", 113.0), now=0.0)  # bravo's graph reaches only 240 s
    assert book.ready(10.0, _view(scans)) == [] and len(book) == 1
    book.add_node("bravo", make_key("b", 5), 255.0)
    scans.add(make_key("b", 5))
    [found] = book.ready(20.0, _view(scans))
    assert (found.key, found.other_key) == (make_key("b", 5), make_key("a", 1))
    assert found.match is None and found.distance_m == 0.0  # frames tied, near in the estimate
    assert book.counts == {"received": 1, "queued": 1} and len(book) == 0


def test_a_seed_without_keyed_scans_waits_and_is_refused_when_the_mission_ends() -> None:
    book = _book()
    book.add(LoopSeed("bravo", 221.0, "alpha", 131.0), now=0.0)
    assert book.ready(5.0, _view(set())) == []
    assert book.ready(6.0, _view(set()), final=True) == []
    assert _refused(book) == {"its place has no keyed scan": 1}


def test_unknown_robots_places_never_sent_and_malformed_seeds_are_counted_refusals() -> None:
    book = _book(max_wait_s=60.0, max_node_gap_s=30.0)
    every = {make_key(p, i) for p in "ab" for i in range(5)}
    book.add(LoopSeed("bravo", 220.0, "omega", 50.0), now=0.0)  # a robot the base never heard of
    book.add(LoopSeed("bravo", 220.0, "alpha", 5000.0), now=0.0)  # alpha never sent that place
    book.add(LoopSeed("bravo", 220.0, "alpha", -500.0), now=0.0)  # long before alpha's first node
    book.add(LoopSeed("bravo", 220.0, "alpha", float("nan")), now=0.0)
    book.add(LoopSeed("alpha", 120.0, "alpha", 100.0), now=0.0)  # the robot's own: it verifies those
    assert book.ready(30.0, _view(every)) == [] and len(book) == 2  # unknown and not yet sent wait
    assert book.ready(61.0, _view(every)) == [] and len(book) == 0  # and are refused once they waited
    assert _refused(book) == {
        "unknown robot 'omega'": 1,
        "no pose node within 30 s of the place's stamp": 2,
        "a non-finite stamp": 1,
        "both places are one robot's (the robot verifies those)": 1,
    }
    assert book.counts["received"] == 5


def test_the_waiting_seeds_are_bounded_and_pairs_registered_already_are_not_queued_again() -> None:
    book = _book(max_waiting=3)
    for k in range(5):
        book.add(LoopSeed("bravo", 900.0 + k, "alpha", 100.0), now=0.0)
    assert len(book) == 3 and _refused(book) == {"more than 3 seeds waiting": 2}
    book = _book()
    every = {make_key(p, i) for p in "ab" for i in range(5)}
    book.add(LoopSeed("bravo", 200.0, "alpha", 100.0), now=0.0)
    view = _view(every, attempted=frozenset({(make_key("b", 0), make_key("a", 0))}))
    assert book.ready(1.0, view) == []
    assert _refused(book) == {"the pair was registered already": 1}


def test_between_robots_in_unrelated_frames_the_guess_comes_from_the_descriptors() -> None:
    book = _book()
    every = {make_key(p, i) for p in "ab" for i in range(5)}
    book.add(LoopSeed("bravo", 200.0, "alpha", 100.0), now=0.0)
    # A scan of floor alone has no walls to describe: the seed is refused, with the descriptor's reason.
    assert book.ready(1.0, _view(every, same_frame=False)) == []
    [(reason, count)] = _refused(book).items()
    assert reason.startswith("descriptor: no point lies") and count == 1


def test_wait_settings_must_be_positive() -> None:
    with pytest.raises(ValueError, match="max_wait_s"):
        SeedWaitConfig(max_wait_s=0.0)
    with pytest.raises(ValueError, match="max_waiting"):
        SeedWaitConfig(max_waiting=0)
