"""How much memory ``lamp optimize``'s robust solve of a graph needs, so that one too large is refused.

A solve that needs more memory than the machine has is not slow: the kernel's out-of-memory killer
ends it with SIGKILL, no message and nothing written, after the minutes the reading took. So the
need is estimated from the graph's size and checked against the memory available, before the file
is read (from its size) and again, exactly, before the solve (from its nodes and edges).

The estimate is per element (a node or an edge) of the graph, measured with
``benchmarks/large_graph.py`` (PCM + GNC from a chordal start, each case's peak resident memory):
SE(2) spirals of 100,000 and 1,000,000 poses peaked at 812 MiB and 6.6 GB, about 3.2 kB an element
over the interpreter's own; an SE(3) one of 100,000 poses at 1,055 MiB, about 4.5 kB an element.
A g2o line is one element and no longer than ``MAX_LINE_BYTES``, so a file's size gives a lower
bound of its elements: enough to refuse a file far too large before spending minutes reading it.
"""

from __future__ import annotations

from openlamp.errors import SolverError

__all__ = ["BYTES_PER_ELEMENT", "MAX_LINE_BYTES", "check_fits", "solve_bytes"]

BYTES_PER_ELEMENT = {2: 3_200, 3: 4_500}
"""Peak memory of the solve per node or edge, by pose dimension (SE(2), SE(3))."""

BASE_BYTES = 250 << 20
"""The interpreter with numpy, GTSAM and openlamp loaded, before any graph."""

MAX_LINE_BYTES = 600
"""Bytes of a g2o line at most: an SE(3) edge's 30 fields at 20 characters (SE(2) lines are 60 to 120)."""


def solve_bytes(elements: int, pose_dim: int | None) -> int:
    """The solve's estimated peak memory (bytes) for a graph of ``elements`` nodes and edges."""
    return BASE_BYTES + elements * BYTES_PER_ELEMENT[3 if pose_dim == 3 else 2]


def check_fits(what: str, elements: int, pose_dim: int | None, available: int | None) -> None:
    """Refuse a graph of ``elements`` nodes and edges whose solve needs more than ``available`` bytes.

    Before reading a file, ``elements`` is its size over ``MAX_LINE_BYTES`` (at least that many
    lines) with ``pose_dim`` 2, the smaller need; after, the graph's own counts. None: not known.
    """
    if available is None:
        return
    need = solve_bytes(elements, pose_dim)
    if need > available:
        raise SolverError(
            f"{what}: optimising {elements:,} nodes and edges needs about {need / 1e9:.1f} GB of memory "
            f"and {available / 1e9:.1f} GB is available; split the graph or use a machine with more memory"
        )
