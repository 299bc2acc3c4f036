"""Tests of openlamp.backend.clique: exact maximum clique against brute force, the planted clique of the
CSAIL size, the incremental clique, k-cores and the lower bound."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import pytest

from openlamp.backend.clique import IncrementalClique, core_numbers, greedy_clique, max_clique

DENSITIES = [0.1, 0.3, 0.5, 0.7, 0.9]


def random_graph(rng: np.random.Generator, n: int, p: float) -> list[int]:
    """Return the bitset adjacency rows of an Erdos-Renyi graph G(n, p)."""
    upper = np.triu(rng.random((n, n)) < p, 1)
    dense = upper | upper.T
    return [sum(1 << int(j) for j in np.flatnonzero(dense[i])) for i in range(n)]


def graph_from_edges(n: int, edges: list[tuple[int, int]]) -> list[int]:
    adj = [0] * n
    for a, b in edges:
        adj[a] |= 1 << b
        adj[b] |= 1 << a
    return adj


def is_clique(adj: list[int], members: tuple[int, ...] | list[int]) -> bool:
    return all(adj[a] >> b & 1 for a, b in itertools.combinations(members, 2))


def clique_sizes(adj: list[int]) -> np.ndarray:
    """Return, for every vertex subset (bitmask), its size if it is a clique and -1 otherwise."""
    n = len(adj)
    size = np.full(1 << n, -1, dtype=np.int64)
    size[0] = 0
    for k in range(n):  # subsets whose highest vertex is k: a clique below k, all adjacent to k
        low = np.arange(1 << k)
        ok = (size[low] >= 0) & ((low & ~adj[k]) == 0)
        size[low | (1 << k)] = np.where(ok, size[low] + 1, -1)
    return size


def brute_force_max_clique(adj: list[int], within: int | None = None) -> int:
    """Return the maximum clique size over all subsets (of ``within``), by exhaustive enumeration."""
    size = clique_sizes(adj)
    masks = np.arange(size.size)
    if within is not None:
        size = np.where((masks & ~within) == 0, size, -1)
    return int(size.max())


def brute_force_cores(adj: list[int]) -> list[int]:
    """Return core numbers by the definition: the largest k whose k-core (min degree >= k) holds v."""
    n = len(adj)
    core = [0] * n
    for k in range(1, n):
        alive = set(range(n))
        changed = True
        while changed:
            changed = False
            for v in list(alive):
                if sum(1 for u in alive if adj[v] >> u & 1) < k:
                    alive.discard(v)
                    changed = True
        for v in alive:
            core[v] = k
    return core


# ---- exact maximum clique -------------------------------------------------------------------------


@pytest.mark.parametrize("density", DENSITIES)
def test_max_clique_equals_the_brute_force_maximum_on_random_graphs(density: float) -> None:
    rng = np.random.default_rng(int(density * 100))
    for n in (1, 2, 5, 9, 13, 18, 18):
        adj = random_graph(rng, n, density)
        result = max_clique(adj)
        assert result.exact
        assert is_clique(adj, result.members)
        assert len(result.members) == brute_force_max_clique(adj)
        assert list(result.members) == sorted(result.members)


def test_max_clique_of_an_empty_graph_is_empty_and_exact() -> None:
    result = max_clique([])
    assert result.members == ()
    assert result.exact


def test_max_clique_finds_a_planted_128_clique_among_378_vertices() -> None:
    # The size of CSAIL_interrobot_loop_closures_outliers.g2o: 128 true closures, 250 false ones.
    rng = np.random.default_rng(0)
    n = 378
    planted = rng.choice(n, 128, replace=False)
    for p in (0.05, 0.3, 0.5):
        upper = np.triu(rng.random((n, n)) < p, 1)
        dense = upper | upper.T
        dense[np.ix_(planted, planted)] = True
        np.fill_diagonal(dense, False)
        adj = [sum(1 << int(j) for j in np.flatnonzero(dense[i])) for i in range(n)]
        result = max_clique(adj)
        assert result.exact
        assert set(result.members) == set(planted.tolist())


def test_greedy_clique_is_a_clique_but_not_always_maximum() -> None:
    # A star's centre has the highest degree but sits in no triangle; {6, 7, 8, 9} is a 4-clique.
    star = [(0, i) for i in range(1, 6)]
    k4 = list(itertools.combinations(range(6, 10), 2))
    adj = graph_from_edges(10, star + k4)
    greedy = greedy_clique(adj)
    assert is_clique(adj, greedy)
    assert len(greedy) == 2
    assert set(max_clique(adj).members) == {6, 7, 8, 9}


@pytest.mark.parametrize("density", [0.3, 0.6])
def test_max_clique_within_random_candidates_equals_the_brute_force_maximum_of_the_subgraph(
    density: float,
) -> None:
    rng = np.random.default_rng(7)
    for _ in range(30):
        n = int(rng.integers(4, 15))
        adj = random_graph(rng, n, density)
        # Candidates that keep every edge to the vertices left out: this is what the search must ignore.
        within = int(rng.integers(1, 1 << n))
        restricted = [a & within if within >> v & 1 else 0 for v, a in enumerate(adj)]
        result = max_clique(restricted, within)
        assert all(within >> v & 1 for v in result.members)
        assert len(result.members) == brute_force_max_clique(adj, within)


CANDIDATES_DETAIL = (
    "clique.max_clique computes core numbers on [a & candidates for a in adj], which keeps the "
    "vertices outside `candidates` (with their edges into it); peeling them lowers their neighbours' "
    "degrees, so true clique members get a too-small core number, are pruned, and a smaller clique is "
    "returned with exact=True"
)
CANDIDATES_BUG = "src bug: " + CANDIDATES_DETAIL
THROUGH_ADD = "src bug, reached through IncrementalClique.add (candidates = the new vertex's neighbours): "


def test_max_clique_within_candidates_ignores_edges_to_vertices_outside_them() -> None:
    # Triangle {2, 5, 6} inside the candidates; vertex 4 (left out) hangs on vertex 2.
    adj = graph_from_edges(7, [(0, 1), (1, 3), (1, 6), (2, 4), (2, 5), (2, 6), (5, 6)])
    within = 0b1101111  # every vertex but 4
    assert brute_force_max_clique(adj, within) == 3
    result = max_clique(adj, within)
    assert len(result.members) == 3


# ---- incremental clique ---------------------------------------------------------------------------


def grow_and_compare(adj: list[int], check: Callable[[int, tuple[int, ...], int], None]) -> IncrementalClique:
    """Add the vertices of ``adj`` one at a time; after each, call ``check(v, best, batch_size)``."""
    size = clique_sizes(adj)
    clique = IncrementalClique()
    for v in range(len(adj)):
        assert clique.add([u for u in range(v) if adj[v] >> u & 1]) == v
        assert len(clique) == v + 1
        assert is_clique(adj, clique.best)
        # Subsets of the first v + 1 vertices are the masks below 2^(v+1).
        check(v, clique.best, int(size[: 1 << (v + 1)].max()))
    return clique


@pytest.mark.parametrize("density", DENSITIES)
def test_incremental_clique_is_a_clique_never_larger_than_the_batch_maximum(density: float) -> None:
    rng = np.random.default_rng(100 + int(density * 100))

    def check(v: int, best: tuple[int, ...], batch: int) -> None:
        assert len(best) <= batch

    for _ in range(40):
        clique = grow_and_compare(random_graph(rng, 16, density), check)
        assert clique.exact


def test_incremental_clique_has_the_size_of_the_batch_maximum_at_every_step() -> None:
    # 600 seeded graphs at the densities where the pruning bug shows (it hits a handful of them).
    rng = np.random.default_rng(100)

    def check(v: int, best: tuple[int, ...], batch: int) -> None:
        assert len(best) == batch, f"after vertex {v}: incremental {len(best)}, batch {batch}"

    for density in (0.3, 0.4, 0.5):
        for _ in range(200):
            adj = random_graph(rng, 18, density)
            grow_and_compare(adj, check)
            assert len(max_clique(adj).members) == brute_force_max_clique(adj)


def test_incremental_clique_finds_a_planted_128_clique_among_378_vertices_arriving_one_by_one() -> None:
    rng = np.random.default_rng(1)
    n = 378
    planted = rng.choice(n, 128, replace=False)
    upper = np.triu(rng.random((n, n)) < 0.2, 1)
    dense = upper | upper.T
    dense[np.ix_(planted, planted)] = True
    np.fill_diagonal(dense, False)
    clique = IncrementalClique()
    for v in range(n):
        clique.add([int(u) for u in np.flatnonzero(dense[v, :v])])
    assert set(clique.best) == set(planted.tolist())
    assert clique.exact


def test_incremental_clique_finds_a_clique_through_the_newest_vertex_next_to_a_pendant_vertex() -> None:
    # {2, 3, 4, 7} is a 4-clique; when 7 arrives, vertex 5 (not adjacent to 7) hangs on vertex 4.
    edges = [(0, 1), (0, 6), (0, 7), (1, 7), (2, 3), (2, 4), (2, 7), (3, 4), (3, 7), (4, 5), (4, 7), (6, 7)]
    adj = graph_from_edges(8, edges)
    clique = IncrementalClique()
    for v in range(8):
        clique.add([u for u in range(v) if adj[v] >> u & 1])
    assert brute_force_max_clique(adj) == 4
    assert len(clique.best) == 4


INELIGIBLE_BUG = (
    "src bug: IncrementalClique.add(eligible=False) clears the new vertex's edges only at insertion; a "
    "later add() naming it as a neighbour sets adj[u] |= 1 << v for it again and searches a mask that "
    "includes it, so add([], eligible=False); add([0]) gives best == (0, 1) instead of (1,)"
)


def test_incremental_clique_never_puts_an_ineligible_vertex_in_the_clique() -> None:
    ineligible = {2, 5, 11}
    for seed in range(10):
        rng = np.random.default_rng(seed)
        adj = random_graph(rng, 14, 0.8)
        clique = IncrementalClique()
        for v in range(len(adj)):
            clique.add([u for u in range(v) if adj[v] >> u & 1], eligible=v not in ineligible)
            assert not ineligible & set(clique.best)
        others = sum(1 << v for v in range(len(adj)) if v not in ineligible)
        assert len(clique.best) == brute_force_max_clique(adj, others)


def test_incremental_clique_keeps_a_lone_ineligible_vertex_out_when_a_later_vertex_names_it() -> None:
    clique = IncrementalClique()
    clique.add([], eligible=False)
    clique.add([0])
    assert clique.best == (1,)


def test_incremental_clique_keeps_ineligible_vertices_out_when_later_vertices_skip_them() -> None:
    # How PCM calls it: neighbour lists never name an unusable closure.
    ineligible = {2, 5, 11}
    for seed in range(10):
        rng = np.random.default_rng(seed)
        adj = random_graph(rng, 14, 0.8)
        clique = IncrementalClique()
        for v in range(len(adj)):
            neighbours = [u for u in range(v) if adj[v] >> u & 1 and u not in ineligible]
            clique.add(neighbours, eligible=v not in ineligible)
            assert not ineligible & set(clique.best)
        others = sum(1 << v for v in range(len(adj)) if v not in ineligible)
        assert len(clique.best) == brute_force_max_clique(adj, others)
        assert all(clique.adj[v] == 0 for v in ineligible)


def test_incremental_clique_rejects_a_neighbour_that_does_not_exist() -> None:
    clique = IncrementalClique()
    clique.add([])
    with pytest.raises(ValueError, match="neighbour 1 of new vertex 1 does not exist"):
        clique.add([1])
    with pytest.raises(ValueError, match="neighbour -1 of new vertex 1 does not exist"):
        clique.add([-1])


def test_incremental_clique_recompute_after_removing_edges_matches_the_batch_maximum() -> None:
    rng = np.random.default_rng(4)
    adj = random_graph(rng, 15, 0.7)
    clique = IncrementalClique()
    for v in range(15):
        clique.add([u for u in range(v) if adj[v] >> u & 1])
    a, b = clique.best[:2]
    clique.adj[a] &= ~(1 << b)
    clique.adj[b] &= ~(1 << a)
    reduced = list(clique.adj)
    assert len(clique.recompute()) == brute_force_max_clique(reduced)
    assert is_clique(reduced, clique.best)
    assert clique.exact


# ---- k-cores and the lower bound ------------------------------------------------------------------


@pytest.mark.parametrize("density", DENSITIES)
def test_core_numbers_match_the_k_core_definition(density: float) -> None:
    rng = np.random.default_rng(200 + int(density * 100))
    for n in (1, 4, 10, 16):
        adj = random_graph(rng, n, density)
        assert core_numbers(adj) == brute_force_cores(adj)


def test_core_numbers_of_a_clique_with_a_tail() -> None:
    # K4 on 0..3, then a path 3-4-5.
    adj = graph_from_edges(6, [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3), (3, 4), (4, 5)])
    assert core_numbers(adj) == [3, 3, 3, 3, 1, 1]


def test_max_clique_returns_nothing_when_no_clique_beats_the_lower_bound() -> None:
    rng = np.random.default_rng(5)
    adj = random_graph(rng, 14, 0.5)
    best = brute_force_max_clique(adj)
    for bound in (best, best + 3):
        result = max_clique(adj, lower_bound=bound)
        assert result.members == ()
        assert result.exact


def test_max_clique_returns_the_maximum_when_it_beats_the_lower_bound() -> None:
    rng = np.random.default_rng(6)
    for _ in range(10):
        adj = random_graph(rng, 14, 0.6)
        best = brute_force_max_clique(adj)
        for bound in range(best):
            result = max_clique(adj, lower_bound=bound)
            assert len(result.members) == best
            assert is_clique(adj, result.members)


def test_beyond_the_documented_size_the_greedy_heuristic_answers_and_says_it_is_not_proven() -> None:
    from openlamp.backend import clique

    rng = np.random.default_rng(21)
    n = clique.EXACT_MAX_VERTICES + 1
    planted = rng.choice(n, size=40, replace=False)
    adj = [0] * n
    for a in planted:
        for b in planted:
            if a != b:
                adj[int(a)] |= 1 << int(b)
    result = clique.max_clique(adj)
    assert result.exact is False
    assert len(result.members) == 40
    assert all(adj[a] >> b & 1 for a in result.members for b in result.members if a != b)


def test_an_exhausted_expansion_budget_returns_the_best_clique_so_far_unproven(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from openlamp.backend import clique

    rng = np.random.default_rng(5)
    n = 120
    dense = np.triu(rng.random((n, n)) < 0.6, 1)
    dense = dense | dense.T
    adj = [sum(1 << int(j) for j in np.flatnonzero(dense[i])) for i in range(n)]
    exact = clique.max_clique(adj)
    monkeypatch.setattr(clique, "EXPANSION_BUDGET", 3)
    limited = clique.max_clique(adj)
    assert exact.exact is True
    assert limited.exact is False
    assert 0 < len(limited.members) <= len(exact.members)
    assert all(dense[a, b] for a in limited.members for b in limited.members if a != b)
