"""Maximum clique of a consistency graph: exact branch and bound, with a heuristic fallback.

Vertices are loop closures; an edge joins two mutually consistent ones. The exact search is a
Tomita-style branch and bound with a greedy-colouring bound on Python-integer bitsets, after
k-core pruning (a vertex of core number below the best size found cannot extend it). It is exact
unless the graph has more than ``EXACT_MAX_VERTICES`` vertices or the search expands more than
``EXPANSION_BUDGET`` nodes; then the best clique found so far (at least the greedy one) is returned
and flagged as not proven maximum.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

EXACT_MAX_VERTICES = 5000
EXPANSION_BUDGET = 200_000


@dataclass(frozen=True)
class CliqueResult:
    """A clique as sorted vertex indices, and whether it is proven maximum."""

    members: tuple[int, ...]
    exact: bool


def _bits(mask: int) -> Iterable[int]:
    while mask:
        low = mask & -mask
        yield low.bit_length() - 1
        mask ^= low


def core_numbers(adj: Sequence[int]) -> list[int]:
    """Return the core number of every vertex (Batagelj-Zaversnik peeling)."""
    n = len(adj)
    degree = [a.bit_count() for a in adj]
    core = [0] * n
    removed = 0
    alive = (1 << n) - 1
    current = 0
    buckets: dict[int, set[int]] = {}
    for v, d in enumerate(degree):
        buckets.setdefault(d, set()).add(v)
    low = 0
    while removed < n:
        while not buckets.get(low):
            low += 1
        v = buckets[low].pop()
        current = max(current, low)
        core[v] = current
        alive &= ~(1 << v)
        removed += 1
        for u in _bits(adj[v] & alive):
            buckets[degree[u]].discard(u)
            degree[u] -= 1
            buckets.setdefault(degree[u], set()).add(u)
            low = min(low, degree[u])
    return core


def greedy_clique(adj: Sequence[int], candidates: int | None = None) -> list[int]:
    """Return a clique grown greedily in order of degree within ``candidates`` (one pass)."""
    pool = ((1 << len(adj)) - 1) if candidates is None else candidates
    clique: list[int] = []
    for v in sorted(_bits(pool), key=lambda u: -(adj[u] & pool).bit_count()):
        if pool >> v & 1:
            clique.append(v)
            pool &= adj[v]
    return clique


def _colour_order(adj: Sequence[int], p: int) -> tuple[list[int], list[int]]:
    """Greedy colouring of ``p``: vertices in colour order, with their colour (an upper bound)."""
    order: list[int] = []
    colours: list[int] = []
    colour = 0
    uncoloured = p
    while uncoloured:
        colour += 1
        q = uncoloured
        while q:
            low = q & -q
            v = low.bit_length() - 1
            q &= ~adj[v] & ~low
            uncoloured &= ~low
            order.append(v)
            colours.append(colour)
    return order, colours


def max_clique(adj: Sequence[int], candidates: int | None = None, lower_bound: int = 0) -> CliqueResult:
    """Return a maximum clique of the graph given by bitset adjacency rows ``adj``.

    ``candidates`` restricts the search to a vertex subset; a clique must beat ``lower_bound``
    vertices to be returned (an empty result means none does).
    """
    n = len(adj)
    pool = ((1 << n) - 1) if candidates is None else candidates
    if not pool:
        return CliqueResult((), True)
    best = greedy_clique(adj, pool)
    if len(best) <= lower_bound:
        best = []
    best_size = max(len(best), lower_bound)
    if pool.bit_count() > EXACT_MAX_VERTICES:
        return CliqueResult(tuple(sorted(best)), False)
    _, colours = _colour_order(adj, pool)
    if colours and colours[-1] <= best_size:
        return CliqueResult(tuple(sorted(best)), True)  # the greedy clique meets the colour bound
    members, adj = _dense_first(adj, pool, best_size)
    found, exact = _branch_and_bound(adj, (1 << len(members)) - 1, best_size)
    if not found:
        return CliqueResult(tuple(sorted(best)), exact)
    return CliqueResult(tuple(sorted(members[i] for i in found)), exact)


def _dense_first(adj: Sequence[int], pool: int, best_size: int) -> tuple[list[int], list[int]]:
    """The vertices whose core number can still beat ``best_size``, renumbered densest first.

    Renumbered by decreasing core number and degree: the colouring then takes dense vertices first,
    which tightens its bound enormously on dense consistency graphs (MCQ's order). Returns the kept
    vertices (old numbers, in their new order) and their adjacency in the new numbering.
    """
    core = core_numbers([adj[v] & pool if pool >> v & 1 else 0 for v in range(len(adj))])
    kept = [v for v in _bits(pool) if core[v] + 1 > best_size]
    kept_mask = sum(1 << v for v in kept)
    members = sorted(kept, key=lambda v: (-core[v], -(adj[v] & kept_mask).bit_count()))
    new_index = {v: i for i, v in enumerate(members)}
    return members, [sum(1 << new_index[u] for u in _bits(adj[v] & kept_mask)) for v in members]


def _branch_and_bound(adj: Sequence[int], pool: int, best_size: int) -> tuple[list[int], bool]:
    """A clique of more than ``best_size`` vertices (empty if none), and whether the search was exhaustive.

    Depth-first search with an explicit stack: cliques of thousands of vertices occur (every loop
    closure of a clean graph agrees with every other), deeper than Python's recursion allows.
    A frame is [candidates, vertex order, colours, next position]; each frame but the root was
    entered by adding one vertex to ``clique``.
    """
    found: list[int] = []
    clique: list[int] = []
    order, colours = _colour_order(adj, pool)
    stack: list[list[Any]] = [[pool, order, colours, len(order) - 1]]
    expansions = 0
    while stack:
        frame = stack[-1]
        p, order, colours, i = frame
        if i < 0 or len(clique) + colours[i] <= best_size:
            stack.pop()
            if stack:
                v = clique.pop()
                stack[-1][0] &= ~(1 << v)
                stack[-1][3] -= 1
            continue
        v = order[i]
        sub = p & adj[v]
        clique.append(v)
        if sub:
            expansions += 1
            if expansions > EXPANSION_BUDGET:
                return found, False
            sub_order, sub_colours = _colour_order(adj, sub)
            stack.append([sub, sub_order, sub_colours, len(sub_order) - 1])
            continue
        if len(clique) > best_size:
            best_size = len(clique)
            found = list(clique)
        clique.pop()
        frame[0] &= ~(1 << v)
        frame[3] -= 1
    return found, True


class IncrementalClique:
    """A maximum clique kept up to date as vertices arrive one at a time.

    When a vertex ``v`` arrives, any clique without ``v`` already existed, so the new maximum is
    either the old one or ``v`` plus a maximum clique of ``v``'s neighbours: one small search per
    arrival instead of a rebuild.
    """

    def __init__(self) -> None:
        self.adj: list[int] = []
        self.best: tuple[int, ...] = ()
        self.exact = True
        self._ineligible = 0  # bitset of vertices that may never join a clique

    def __len__(self) -> int:
        return len(self.adj)

    def add(self, neighbours: Iterable[int], eligible: bool = True) -> int:
        """Add a vertex adjacent to ``neighbours`` (existing indices); return its index.

        An ineligible vertex (one that failed a unary check) is stored but never joins a clique.
        """
        v = len(self.adj)
        mask = 0
        for u in neighbours:
            if not 0 <= u < v:
                raise ValueError(f"neighbour {u} of new vertex {v} does not exist")
            mask |= 1 << u
        mask &= ~self._ineligible
        if not eligible:
            self._ineligible |= 1 << v
            self.adj.append(0)
            return v
        for u in _bits(mask):
            self.adj[u] |= 1 << v
        self.adj.append(mask)
        result = (
            max_clique(self.adj, mask, lower_bound=len(self.best) - 1) if mask else CliqueResult((), True)
        )
        self.exact = self.exact and result.exact
        if len(result.members) + 1 > len(self.best):
            self.best = tuple(sorted((*result.members, v)))
        return v

    def recompute(self, candidates: int | None = None) -> tuple[int, ...]:
        """Search the whole graph again (after edges were removed or thresholds changed)."""
        result = max_clique(self.adj, candidates)
        self.best, self.exact = result.members, result.exact
        return self.best
