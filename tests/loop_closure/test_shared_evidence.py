"""Closures of one robot pair close together share their evidence (``loop_closure.evidence``)."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from pydantic import ValidationError

from openlamp.core.graph import Edge, EdgeKind
from openlamp.core.keys import make_key
from openlamp.errors import DataError
from openlamp.loop_closure.evidence import SharedEvidence
from openlamp.loop_closure.search import CandidateSearch, SearchConfig


def _closure(a: int, b: int) -> Edge:
    return Edge(EdgeKind.LOOP_CLOSURE, (b, a), gtsam.Pose3(), np.diag([100.0] * 3 + [400.0] * 3))


def test_a_run_of_closures_tells_the_graph_what_one_per_window_did() -> None:
    evidence = SharedEvidence(15.0)
    a, b = make_key("a", 0), make_key("b", 0)
    # Robot a closes with b every 8 m of both robots' travel (a 7.5 m reclosing distance).
    weights = []
    for i in range(10):
        ta, tb = 100.0 + 8.0 * i, 40.0 + 8.0 * i
        weights.append(1.0 / (1 + evidence.neighbours(a, b, ta, tb)))
        evidence.record(a, b, ta, tb)
    # The first in full, then each shares with the one 8 m before (the one 16 m before is out).
    assert weights == [1.0] + [0.5] * 9
    # About one closure's information per 16 m, as a 15 m reclosing distance gave.
    assert sum(weights) == pytest.approx(5.5)
    assert evidence.closures() == 10


def test_only_closures_near_on_both_robots_and_of_the_same_pair_are_neighbours() -> None:
    evidence = SharedEvidence(15.0)
    a, b, c = make_key("a", 0), make_key("b", 0), make_key("c", 0)
    evidence.record(a, b, 100.0, 40.0)
    assert evidence.neighbours(a, b, 110.0, 50.0) == 1
    # The pair's order and the keys' roles do not matter: b's end is still at 50 m, a's at 110 m.
    assert evidence.neighbours(b, a, 50.0, 110.0) == 1
    # Near on a's path but not on b's: another place of b's (a passes b's route again later).
    assert evidence.neighbours(a, b, 110.0, 300.0) == 0
    assert evidence.neighbours(a, c, 110.0, 50.0) == 0
    # Within one robot the later end comes first, whichever key is named first.
    evidence.record(a, a, 200.0, 20.0)
    assert evidence.neighbours(a, a, 25.0, 205.0) == 1
    assert evidence.neighbours(a, a, 205.0, 120.0) == 0
    assert SharedEvidence(0.0).neighbours(a, b, 100.0, 40.0) == 0


def test_weigh_divides_the_information_by_one_plus_the_neighbours() -> None:
    evidence = SharedEvidence(15.0)
    a, b = make_key("a", 3), make_key("b", 7)
    edge = _closure(a, b)
    assert evidence.weigh(edge, 50.0, 100.0) is edge
    evidence.record(a, b, 100.0, 50.0)
    evidence.record(a, b, 105.0, 56.0)
    shared = evidence.weigh(edge, 50.0, 100.0)
    np.testing.assert_allclose(shared.information, edge.information / 3)
    assert shared.identity == edge.identity and shared.measurement is edge.measurement


def test_the_search_records_closures_but_not_verdicts_that_only_hold_back() -> None:
    search = CandidateSearch(SearchConfig(reclose_distance_m=7.5))
    keys = {}
    for robot in "ab":
        for i in range(40):
            key = make_key(robot, i)
            keys[robot, i] = key
            search.add_node(key, np.array([float(i), 0.0 if robot == "a" else 1.0, 0.0]), float(i))
    search.hold_back(keys["a", 10], keys["b", 10])
    assert not search.reclosing.allows("a", "b", 15.0) and search.evidence.closures() == 0
    edge = _closure(keys["a", 12], keys["b", 12])
    assert search.weigh(edge) is edge
    search.record_closure(keys["a", 20], keys["b", 20])
    assert search.reclosing.allows("a", "b", 28.0) and search.evidence.closures() == 1
    np.testing.assert_allclose(search.weigh(edge).information, edge.information / 2)
    manual = replace(edge, source="manual")
    assert search.weigh(manual) is manual
    stranger = _closure(keys["a", 12], make_key("c", 1))  # a node the search does not hold
    assert search.weigh(stranger) is stranger
    off = CandidateSearch(SearchConfig(shared_evidence_m=0.0))
    for robot, i in [("a", 12), ("b", 12), ("a", 20), ("b", 20)]:
        off.add_node(keys[robot, i], np.zeros(3), float(i))
    off.record_closure(keys["a", 20], keys["b", 20])
    assert off.weigh(edge) is edge


def test_a_bad_window_is_refused() -> None:
    with pytest.raises(DataError, match="shared evidence"):
        SharedEvidence(float("nan"))
    with pytest.raises(ValidationError):
        SearchConfig(shared_evidence_m=-1.0)
