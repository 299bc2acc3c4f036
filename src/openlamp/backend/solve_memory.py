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

from openlamp.core.graph import PoseGraph
from openlamp.errors import SolverError

__all__ = ["BYTES_PER_ELEMENT", "check_file_fits", "check_graph_fits", "solve_bytes"]

BYTES_PER_ELEMENT = {2: 3_200, 3: 4_500}
"""Peak memory of the solve per node or edge, by pose dimension (SE(2), SE(3))."""

BASE_BYTES = 250 << 20
"""The interpreter with numpy, GTSAM and openlamp loaded, before any graph."""

MAX_LINE_BYTES = 600
"""Bytes of a g2o line at most: an SE(3) edge's 30 fields at 20 characters (SE(2) lines are 60 to 120)."""


def solve_bytes(elements: int, pose_dim: int | None) -> int:
    """The solve's estimated peak memory (bytes) for a graph of ``elements`` nodes and edges."""
    return BASE_BYTES + elements * BYTES_PER_ELEMENT[3 if pose_dim == 3 else 2]


def _refuse(what: str, elements: int, need: int, available: int) -> SolverError:
    return SolverError(
        f"{what}: optimising {elements:,} nodes and edges needs about {need / 1e9:.1f} GB of memory and "
        f"{available / 1e9:.1f} GB is available; split the graph or use a machine with more memory"
    )


def check_file_fits(what: str, size_bytes: int, available: int | None) -> None:
    """Refuse, before reading it, a g2o file whose solve surely needs more memory than ``available``."""
    if available is None:
        return
    elements = size_bytes // MAX_LINE_BYTES  # at least this many lines
    need = solve_bytes(elements, 2)  # the smaller of the two dimensions' needs
    if need > available:
        raise _refuse(what, elements, need, available)


def check_graph_fits(what: str, graph: PoseGraph, available: int | None) -> None:
    """Refuse a read graph whose solve needs more memory than ``available`` (None: not known)."""
    if available is None:
        return
    elements = len(graph) + len(graph.edges)
    need = solve_bytes(elements, graph.pose_dim)
    if need > available:
        raise _refuse(what, elements, need, available)
