"""Recall against true revisits (eval.revisits) on paths whose revisits are known by construction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from openlamp.errors import DataError
from openlamp.eval.revisits import revisit_nodes, revisit_recall


def line(n: int, y: float) -> np.ndarray:
    """Nodes 1 m apart along x from 0, at height 0 and the given y."""
    return np.column_stack([np.arange(n, dtype=float), np.full(n, y), np.zeros(n)])


def square_loop() -> np.ndarray:
    """A 10 m square walked once in 1 m steps, back to its start: nodes 0 to 40, node 40 on node 0."""
    steps = [(1.0, 0.0)] * 10 + [(0.0, 1.0)] * 10 + [(-1.0, 0.0)] * 10 + [(0.0, -1.0)] * 10
    xy = np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])
    return np.column_stack([xy, np.zeros(len(xy))])


def test_robots_far_apart_have_no_revisit_and_no_recall() -> None:
    result = revisit_recall({"a": line(10, 0.0), "b": line(10, 50.0)}, [], radius_m=2.5, skip_recent_m=10.0)
    assert result.revisits == 0
    assert math.isnan(result.recall)


def test_a_straight_path_does_not_revisit_its_recent_nodes() -> None:
    flags = revisit_nodes({"a": line(30, 0.0)}, radius_m=2.5, skip_recent_m=10.0)
    assert not flags["a"].any()


def test_every_node_near_another_robot_is_a_revisit_at_any_time() -> None:
    flags = revisit_nodes({"a": line(10, 0.0), "b": line(10, 1.0)}, radius_m=2.5, skip_recent_m=10.0)
    assert flags["a"].all() and flags["b"].all()


def test_a_closed_loop_revisits_only_its_last_nodes() -> None:
    # Nodes 38 (0, 2), 39 (0, 1) and 40 (0, 0) lie within 2.5 m of node 0 or 1, 37 or more metres on;
    # nodes 1 and 2 lie as near to 39 and 40, but those come later; node 37 (0, 3) is 3 m from node 0.
    flags = revisit_nodes({"a": square_loop()}, radius_m=2.5, skip_recent_m=10.0)
    assert np.flatnonzero(flags["a"]).tolist() == [38, 39, 40]


def test_the_skip_is_travel_not_index() -> None:
    # The same loop with the skip longer than its perimeter: the start is too recent to be revisited.
    flags = revisit_nodes({"a": square_loop()}, radius_m=2.5, skip_recent_m=41.0)
    assert not flags["a"].any()


def test_a_closure_recalls_the_revisits_within_its_window_on_both_robots() -> None:
    result = revisit_recall(
        {"a": line(20, 0.0), "b": line(20, 1.0)},
        [(("a", 5), ("b", 5))],
        radius_m=2.5,
        skip_recent_m=10.0,
        window=3,
    )
    assert result.by_robot == {"a": (20, 7), "b": (20, 7)}  # nodes 2 to 8 of each
    assert result.recall == pytest.approx(14 / 40)


def test_closures_at_a_path_end_and_away_from_revisits_count_only_revisits() -> None:
    loop = square_loop()
    # 39 reaches 36-41 (38, 39, 40 of the revisits); 20 is no revisit and reaches none.
    result = revisit_recall({"a": loop}, [(("a", 39), ("a", 0)), (("a", 20), ("a", 5))], 2.5, 10.0, 3)
    assert result.by_robot == {"a": (3, 3)}
    narrow = revisit_recall({"a": loop}, [(("a", 40), ("a", 0))], 2.5, 10.0, window=1)
    assert narrow.by_robot == {"a": (3, 2)}  # 39 and 40


def test_bad_inputs_are_refused_with_what_to_fix() -> None:
    with pytest.raises(DataError, match="no such node"):
        revisit_recall({"a": line(5, 0.0)}, [(("a", 5), ("a", 0))], 2.5, 10.0)
    with pytest.raises(DataError, match="robot 'c'"):
        revisit_recall({"a": line(5, 0.0)}, [(("c", 1), ("a", 0))], 2.5, 10.0)
    with pytest.raises(DataError, match="window"):
        revisit_recall({"a": line(5, 0.0)}, [], 2.5, 10.0, window=-1)
    with pytest.raises(DataError, match="radius"):
        revisit_nodes({"a": line(5, 0.0)}, 0.0, 10.0)
    with pytest.raises(DataError, match=r"\(N, 3\)"):
        revisit_nodes({"a": np.zeros((4, 2))}, 2.5, 10.0)


def test_a_narrow_field_of_view_counts_only_passes_that_faced_the_same_way() -> None:
    # Robot b drives a's corridor twice: first the same way as a, then back the other way.
    a = line(20, 0.0)
    b = np.vstack([line(20, 1.0), line(20, 1.0)[::-1]])
    positions = {"a": a, "b": b}
    headings = {"a": np.zeros(20), "b": np.r_[np.zeros(20), np.full(20, math.pi)]}
    every = revisit_nodes(positions, 2.5, 100.0)
    assert every["b"].all() and every["a"].all()
    # A 70 deg cone: b's pass back faces away from all of a's nodes (its own first pass is too
    # recent by travel), so only its first pass is a revisit; a's nodes still face b's first pass.
    cone = revisit_nodes(positions, 2.5, 100.0, headings, 70.0)
    assert cone["b"][:20].all() and not cone["b"][20:].any() and cone["a"].all()
    # A turn of 60 deg still shares a sector with a 70 deg cone; 90 deg does not.
    for turn, shared in ((math.radians(60.0), True), (math.radians(90.0), False)):
        turned = {"a": np.zeros(20), "b": np.full(40, turn)}
        assert revisit_nodes(positions, 2.5, 100.0, turned, 70.0)["b"][:20].all() == shared
    # Round the sensor (360 deg) the headings do not matter, and none are needed.
    assert {k: v.tolist() for k, v in revisit_nodes(positions, 2.5, 100.0, None, 360.0).items()} == {
        k: v.tolist() for k, v in every.items()
    }


def test_headings_must_be_one_finite_yaw_per_node() -> None:
    positions = {"a": line(5, 0.0)}
    with pytest.raises(DataError, match="finite headings needed"):
        revisit_nodes(positions, 2.5, 10.0, {"a": np.zeros(4)}, 70.0)
    with pytest.raises(DataError, match="finite headings needed"):
        revisit_nodes(positions, 2.5, 10.0, {"a": np.r_[np.zeros(4), np.nan]}, 70.0)
    with pytest.raises(DataError, match="field of view"):
        revisit_nodes(positions, 2.5, 10.0, None, 0.0)
