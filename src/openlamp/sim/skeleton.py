"""A floor plan's skeleton as a graph of corridors: thinning, tracing, pruning spurs, straight pieces.

The mine world (``openlamp.sim.mine``) thins its floor plan to one-pixel lines (Zhang-Suen), traces
them into junctions, ends and the paths between, prunes short spurs and simplifies each path into
straight corridors whose ends are shared exactly, which is what the route planner needs.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from openlamp.core.geometry import FloatArray

BoolArray = NDArray[np.bool_]


MIN_SEGMENT_M = 1.5
"""Shortest corridor piece: network_graph merges corridor ends closer than 1 m into one junction."""


_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def thin(mask: BoolArray) -> BoolArray:
    """Zhang-Suen thinning, then removal of the staircase pixels it leaves: a one-pixel skeleton."""
    img = np.pad(mask, 1).astype(np.uint8)

    def ring(a: NDArray[np.uint8]) -> list[NDArray[np.uint8]]:
        h, w = a.shape
        # P2 .. P9: north, then clockwise.
        steps = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))
        return [a[1 + di : h - 1 + di, 1 + dj : w - 1 + dj] for di, dj in steps]

    changed = True
    while changed:
        changed = False
        for step in (0, 1):
            p2, p3, p4, p5, p6, p7, p8, p9 = ring(img)
            seq = (p2, p3, p4, p5, p6, p7, p8, p9, p2)
            count = sum(s.astype(np.int32) for s in seq[:8])
            rises = sum(((a == 0) & (b == 1)).astype(np.int32) for a, b in itertools.pairwise(seq))
            if step == 0:
                side = (p2 * p4 * p6 == 0) & (p4 * p6 * p8 == 0)
            else:
                side = (p2 * p4 * p8 == 0) & (p2 * p6 * p8 == 0)
            core = img[1:-1, 1:-1]
            delete = (core == 1) & (count >= 2) & (count <= 6) & (rises == 1) & side
            if delete.any():
                core[delete] = 0
                changed = True
    _remove_staircases(img)
    return np.asarray(img[1:-1, 1:-1] == 1, dtype=bool)


def _remove_staircases(img: NDArray[np.uint8]) -> None:
    """Delete, one at a time, pixels that are 8-simple and not ends: the skeleton stays connected."""
    # Yokoi's connectivity number over x1 .. x8 = east, then counter-clockwise.
    ccw = ((0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1))
    changed = True
    while changed:
        changed = False
        for i, j in zip(*np.nonzero(img), strict=True):
            x = [int(img[i + di, j + dj]) for di, dj in ccw]
            if sum(x) < 2:
                continue
            n = [1 - v for v in x]
            n8 = sum(n[k] - n[k] * n[(k + 1) % 8] * n[(k + 2) % 8] for k in (0, 2, 4, 6))
            if n8 == 1:
                img[i, j] = 0
                changed = True


@dataclass
class SkeletonEdge:
    """A skeleton polyline between two of its nodes."""

    a: int
    b: int
    path: FloatArray  # (K, 2) metres, from node a to node b

    @property
    def length(self) -> float:
        """The polyline's length in metres."""
        return float(np.linalg.norm(np.diff(self.path, axis=0), axis=1).sum())


class SkeletonGraph:
    """Junctions and ends (nodes) joined by skeleton polylines (edges)."""

    def __init__(self) -> None:
        self.nodes: dict[int, FloatArray] = {}
        self.clearance: dict[int, float] = {}
        self.edges: dict[int, SkeletonEdge] = {}

    def add_node(self, xy: FloatArray, clearance: float) -> int:
        """Add a node at ``xy`` with its clearance to the walls; return its id."""
        n = len(self.nodes) and max(self.nodes) + 1
        self.nodes[n] = np.asarray(xy, dtype=float)
        self.clearance[n] = clearance
        return n

    def add_edge(self, a: int, b: int, path: FloatArray) -> None:
        """Join nodes ``a`` and ``b`` by the polyline ``path``."""
        self.edges[len(self.edges) and max(self.edges) + 1] = SkeletonEdge(a, b, path)

    def degree(self) -> dict[int, int]:
        """How many edges meet at each node."""
        deg = dict.fromkeys(self.nodes, 0)
        for e in self.edges.values():
            deg[e.a] += 1
            deg[e.b] += 1
        return deg

    def incident(self, n: int) -> list[int]:
        """The ids of the edges that meet at node ``n``."""
        return [k for k, e in self.edges.items() if n in (e.a, e.b)]

    def drop_isolated(self) -> None:
        """Remove nodes no edge reaches (unless one node is all there is)."""
        for n, d in self.degree().items():
            if d == 0 and len(self.nodes) > 1:
                del self.nodes[n]

    def merge_through(self) -> None:
        """Join the two corridors of every node that is neither an end nor a junction."""
        merged = True
        while merged:
            merged = False
            for n, d in self.degree().items():
                ids = self.incident(n)
                if d != 2 or len(ids) != 2:
                    continue  # an end, a junction, or a lone loop
                first, second = (self.edges[k] for k in ids)
                p = first.path if first.b == n else first.path[::-1]
                q = second.path if second.a == n else second.path[::-1]
                a = first.a if first.b == n else first.b
                b = second.b if second.a == n else second.a
                for k in ids:
                    del self.edges[k]
                del self.nodes[n]
                self.add_edge(a, b, np.vstack([p, q[1:]]))
                merged = True
                break


def trace_skeleton(
    skeleton: BoolArray, origin: tuple[float, float], cell_m: float, clearance: FloatArray
) -> SkeletonGraph:
    """The graph of a one-pixel skeleton: clusters of junction pixels and end pixels are the nodes."""
    h, w = skeleton.shape
    padded = np.pad(skeleton, 1).astype(np.int32)
    count = sum(padded[1 + di : h + 1 + di, 1 + dj : w + 1 + dj] for di, dj in _NEIGHBOURS)
    node_pixels = skeleton & (count != 2)
    labels, n_nodes = ndimage.label(node_pixels, structure=np.ones((3, 3)))
    graph = SkeletonGraph()

    def metres(i: int, j: int) -> FloatArray:
        return np.array([origin[0] + i * cell_m, origin[1] + j * cell_m])

    # A junction sits where its cluster is widest open: the middle of the crossing.
    node_of_label: dict[int, int] = {}
    for label in range(1, n_nodes + 1):
        i, j = ndimage.maximum_position(clearance, labels, label)
        node_of_label[label] = graph.add_node(metres(int(i), int(j)), float(clearance[i, j]))

    def inside(i: int, j: int) -> bool:
        return bool(0 <= i < h and 0 <= j < w)

    def around(i: int, j: int) -> list[tuple[int, int]]:
        return [(i + di, j + dj) for di, dj in _NEIGHBOURS if inside(i + di, j + dj)]

    path_pixels = skeleton & ~node_pixels
    runs, n_runs = ndimage.label(path_pixels, structure=np.ones((3, 3)))
    members: dict[int, list[tuple[int, int]]] = {}
    for i, j in zip(*np.nonzero(runs), strict=True):
        members.setdefault(int(runs[i, j]), []).append((int(i), int(j)))
    for run in range(1, n_runs + 1):
        pixels = set(members[run])
        links = {p: [q for q in around(*p) if q in pixels] for p in pixels}
        ends = sorted(p for p in pixels if len(links[p]) < 2)
        if ends:
            start = ends[0]
            a_labels = sorted({int(labels[q]) for q in around(*start) if labels[q]})
        else:  # a loop with no junction on it: one of its pixels becomes a node
            start = min(pixels)
            a_labels = []
        order = _walk(start, links)
        if a_labels:
            a = node_of_label[a_labels[0]]
            b_labels = sorted({int(labels[q]) for q in around(*order[-1]) if labels[q]})
            if len(order) == 1:
                b_labels = [x for x in b_labels if x != a_labels[0]] or b_labels
            b = node_of_label[b_labels[-1]] if b_labels else a
            inner = [metres(*p) for p in order]
            graph.add_edge(a, b, np.vstack([graph.nodes[a], *inner, graph.nodes[b]]))
        else:
            a = graph.add_node(metres(*start), float(clearance[start]))
            graph.add_edge(a, a, np.vstack([metres(*p) for p in [*order, start]]))
    return graph


def _walk(
    start: tuple[int, int], links: dict[tuple[int, int], list[tuple[int, int]]]
) -> list[tuple[int, int]]:
    """The pixels of a run in order from ``start``, always to the first linked pixel not yet seen."""
    order = [start]
    seen = {start}
    while True:
        step = [q for q in links[order[-1]] if q not in seen]
        if not step:
            return order
        order.append(step[0])
        seen.add(step[0])


def prune_spurs(graph: SkeletonGraph, min_branch_m: float) -> None:
    """Remove spurs shorter than ``min_branch_m``, merge what they leave, contract crowded junctions."""
    changed = True
    while changed:
        graph.merge_through()
        deg = graph.degree()
        spurs = sorted(
            (e.length, k)
            for k, e in graph.edges.items()
            if e.a != e.b and (deg[e.a] == 1) != (deg[e.b] == 1) and e.length < min_branch_m
        )
        if spurs:
            _cut_spur(graph, deg, spurs)
            changed = True
            continue
        changed = _drop_loop_or_contract(graph, deg, min_branch_m)
    graph.drop_isolated()


def _cut_spur(graph: SkeletonGraph, deg: dict[int, int], spurs: list[tuple[float, int]]) -> None:
    """Cut the shortest spur, or the short tips of its junction when they are all that is there."""
    _, k = spurs[0]
    e = graph.edges[k]
    junction = e.b if deg[e.a] == 1 else e.a
    here = [s for _, s in spurs if junction in (graph.edges[s].a, graph.edges[s].b)]
    rest = deg[junction] - len(here)
    if rest >= 2:  # a junction of real corridors: the shortest tip goes, one at a time
        doomed = [k]
    elif rest == 1:  # a corridor's end thinned into a fork of short tips: the fork is the end
        doomed = here
    else:  # nothing but short tips: keep the longest
        doomed = here[:-1]
    for s in doomed:
        del graph.edges[s]
    graph.drop_isolated()


def _drop_loop_or_contract(graph: SkeletonGraph, deg: dict[int, int], min_branch_m: float) -> bool:
    """Drop one short loop, or merge two junctions within one crossing; say whether anything changed."""
    for k, e in sorted(graph.edges.items()):
        if e.a == e.b and e.length < min_branch_m:
            del graph.edges[k]
            return True
        threshold = max(MIN_SEGMENT_M, 0.5 * (graph.clearance[e.a] + graph.clearance[e.b]))
        if e.a != e.b and deg[e.a] >= 3 and deg[e.b] >= 3 and e.length < threshold:
            # Two junctions within one crossing's open space are one junction.
            keep, gone = (e.a, e.b) if graph.clearance[e.a] >= graph.clearance[e.b] else (e.b, e.a)
            del graph.edges[k]
            for other in graph.edges.values():
                if other.a == gone:
                    other.a = keep
                    other.path = np.vstack([graph.nodes[keep], other.path[1:]])
                if other.b == gone:
                    other.b = keep
                    other.path = np.vstack([other.path[:-1], graph.nodes[keep]])
            del graph.nodes[gone]
            return True
    return False


def simplified_corridor(path: FloatArray, tolerance: float) -> list[FloatArray]:
    """Douglas-Peucker, then drop corners so close to the last one that the route planner would merge them."""
    from shapely.geometry import LineString

    if len(path) > 2:
        line = LineString(path).simplify(tolerance, preserve_topology=False)
        corners = np.asarray(line.coords, dtype=float)
    else:
        corners = path
    kept = [path[0]]
    for c in corners[1:-1]:
        if np.linalg.norm(c - kept[-1]) >= MIN_SEGMENT_M and np.linalg.norm(c - path[-1]) >= MIN_SEGMENT_M:
            kept.append(c)
    kept.append(path[-1])
    return kept
