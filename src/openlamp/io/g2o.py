"""g2o pose-graph files: VERTEX_SE2/EDGE_SE2 and VERTEX_SE3:QUAT/EDGE_SE3:QUAT.

Ids are plain integers or gtsam Symbol keys (``ord(c) << 56 | index``); both are openlamp keys as
they are. Numbers are written at full double precision (shortest round-trip form) because GTSAM's
own writer rounds to 6 significant digits, which alone raises the error of a KITTI-like graph.
"""

from __future__ import annotations

import heapq
import io
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import gtsam
import numpy as np

from openlamp.core.geometry import FloatArray, Pose, pose2_from_xyt, pose3_from_xyz_quat, pose3_to_xyz_quat
from openlamp.core.graph import Edge, EdgeKind, PoseGraph, is_consecutive
from openlamp.core.keys import format_key, is_landmark, key_prefix
from openlamp.core.noise import (
    effective_information,
    g2o_information_to_gtsam,
    gtsam_information_to_g2o,
    is_positive_semidefinite,
)
from openlamp.errors import DataError, GraphError, KeyFormatError
from openlamp.io.files import read_text, source_name, write_text

log = logging.getLogger(__name__)

Source = str | Path | TextIO

_SIZES = {"VERTEX_SE2": 5, "EDGE_SE2": 12, "VERTEX_SE3:QUAT": 9, "EDGE_SE3:QUAT": 31}
_IGNORED = frozenset({"FIX"})  # g2o's gauge fixing; openlamp anchors the gauge itself


@dataclass(frozen=True)
class _RawEdge:
    key_from: int
    key_to: int
    measurement: Pose
    information: np.ndarray
    where: str
    repaired: bool = False  # its information was indefinite and GTSAM's repaired one is used


def _upper_to_full(values: Sequence[float], n: int) -> np.ndarray:
    full = np.zeros((n, n))
    full[np.triu_indices(n)] = values
    return full + np.triu(full, 1).T


def _parse_id(token: str, where: str) -> int:
    try:
        key = int(token)
    except ValueError:
        raise DataError(f"{where}: id {token!r} is not an integer") from None
    if not 0 <= key < 1 << 64:
        raise DataError(f"{where}: id {key} is not a 64-bit unsigned integer")
    try:
        key_prefix(key)
    except KeyFormatError as err:
        raise DataError(f"{where}: {err}") from None
    return key


def _floats(tokens: Sequence[str], where: str) -> list[float]:
    try:
        values = [float(t) for t in tokens]
    except ValueError as err:
        raise DataError(f"{where}: {err}") from None
    if not all(np.isfinite(values)):
        raise DataError(f"{where}: non-finite number")
    return values


def _lines(source: Source) -> tuple[str, Iterable[str]]:
    name, text = read_text(source, "g2o file")
    return name, text.splitlines()


def read_g2o(*sources: Source) -> PoseGraph:
    """Read one or more g2o files (or text streams) into one PoseGraph.

    Several sources are read as one file: for example two robots' graphs and a file of
    inter-robot loop closures. Nodes without a VERTEX line are initialised by chaining edges
    along a spanning tree that prefers odometry.
    """
    if not sources:
        raise DataError("read_g2o needs at least one file")
    vertices: dict[int, Pose] = {}
    vertex_where: dict[int, str] = {}
    edges: list[_RawEdge] = []
    dims: set[int] = set()
    for source in sources:
        name, lines = _lines(source)
        for number, line in enumerate(lines, start=1):
            tokens = line.split()
            if not tokens or tokens[0].startswith("#") or tokens[0] in _IGNORED:
                continue
            where = f"{name}:{number}"
            dim = _line_dim(tokens, where, dims)
            if tokens[0].startswith("VERTEX"):
                key = _parse_id(tokens[1], where)
                if key in vertices:
                    raise DataError(
                        f"{where}: vertex {format_key(key)} is defined twice (first at {vertex_where[key]})"
                    )
                vertices[key] = _pose(dim, _floats(tokens[2:], where), where)
                vertex_where[key] = where
            else:
                edges.append(_parse_edge(tokens, dim, where))
    if not vertices and not edges:
        raise DataError(f"{', '.join(source_name(s) for s in sources)}: no vertices and no edges")
    repaired = sum(edge.repaired for edge in edges)
    if repaired:
        log.warning(
            "%d edges had an indefinite information matrix; using GTSAM's repaired matrices", repaired
        )
    return _graph_of(_initialise(vertices, edges), edges)


def _line_dim(tokens: Sequence[str], where: str, dims: set[int]) -> int:
    """Check a line's tag and field count; return its dimension (2 or 3), refusing SE(2) mixed with SE(3)."""
    tag = tokens[0]
    size = _SIZES.get(tag)
    if size is None:
        raise DataError(f"{where}: unsupported g2o tag {tag!r} (supported: {', '.join(_SIZES)})")
    if len(tokens) != size:
        raise DataError(f"{where}: {tag} needs {size - 1} fields, got {len(tokens) - 1}")
    dim = 2 if tag.endswith("SE2") else 3
    dims.add(dim)
    if len(dims) > 1:
        raise DataError(f"{where}: {tag} mixes SE(2) and SE(3) in one graph")
    return dim


def _parse_edge(tokens: Sequence[str], dim: int, where: str) -> _RawEdge:
    """One EDGE line: its keys, measurement and information (GTSAM order, repaired if indefinite)."""
    key_from, key_to = _parse_id(tokens[1], where), _parse_id(tokens[2], where)
    if key_from == key_to:
        raise DataError(f"{where}: edge connects node {format_key(key_from)} to itself")
    values = _floats(tokens[3:], where)
    n_meas = 3 if dim == 2 else 7
    meas = _pose(dim, values[:n_meas], where)
    info = _upper_to_full(values[n_meas:], 3 if dim == 2 else 6)
    if dim == 3:
        info = g2o_information_to_gtsam(info)
    repaired = not is_positive_semidefinite(info)
    if repaired:
        log.debug("%s: indefinite information matrix, using GTSAM's repaired one", where)
        try:
            info = effective_information(info)
        except DataError as err:
            raise DataError(f"{where}: {err}") from None
    return _RawEdge(key_from, key_to, meas, info, where, repaired)


def _graph_of(estimates: dict[int, Pose], edges: list[_RawEdge]) -> PoseGraph:
    """The PoseGraph of initialised nodes and parsed edges (repeated odometry pairs become parallel edges)."""
    graph = PoseGraph()
    for key in sorted(estimates):
        graph.add_node(key, estimates[key])
    for raw in edges:
        keys = (raw.key_from, raw.key_to)
        kind = _edge_kind(*keys)
        if kind == EdgeKind.ODOMETRY and (
            graph.find_edge(kind, keys) is not None or graph.find_edge(kind, keys[::-1]) is not None
        ):
            kind = _edge_kind(*keys, parallel=True)
        index = graph.next_parallel_index(kind, keys)
        try:
            graph.add_edge(Edge(kind, keys, raw.measurement, raw.information, index=index, source="g2o"))
        except (GraphError, DataError) as err:
            raise DataError(f"{raw.where}: {err}") from None
    return graph


def read_g2o_information(source: Source) -> list[FloatArray]:
    """Return every edge's information matrix exactly as written (GTSAM order), in file order.

    ``read_g2o`` repairs indefinite matrices the way GTSAM's factorisation does; this returns
    them untouched, for measures defined on the raw file such as the SE-Sync objective.
    """
    name, lines = _lines(source)
    out = []
    for number, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens or tokens[0] not in ("EDGE_SE2", "EDGE_SE3:QUAT"):
            continue
        where = f"{name}:{number}"
        if len(tokens) != _SIZES[tokens[0]]:
            raise DataError(
                f"{where}: {tokens[0]} needs {_SIZES[tokens[0]] - 1} fields, got {len(tokens) - 1}"
            )
        if tokens[0] == "EDGE_SE2":
            out.append(_upper_to_full(_floats(tokens[6:], where), 3))
        else:
            out.append(g2o_information_to_gtsam(_upper_to_full(_floats(tokens[10:], where), 6)))
    return out


def _pose(dim: int, values: Sequence[float], where: str) -> Pose:
    try:
        if dim == 2:
            return pose2_from_xyt(values)
        x, y, z, qx, qy, qz, qw = values
        return pose3_from_xyz_quat([x, y, z, qw, qx, qy, qz])
    except DataError as err:
        raise DataError(f"{where}: {err}") from None


def _edge_kind(a: int, b: int, parallel: bool = False) -> EdgeKind:
    # A second edge between consecutive poses is not odometry: it is a claim to be checked.
    if is_landmark(a) or is_landmark(b):
        return EdgeKind.LANDMARK
    return EdgeKind.ODOMETRY if is_consecutive(a, b) and not parallel else EdgeKind.LOOP_CLOSURE


def _initialise(vertices: dict[int, Pose], edges: list[_RawEdge]) -> dict[int, Pose]:
    """Give every node an estimate: its vertex, else a chain along a spanning tree of the edges."""
    estimates = dict(vertices)
    growth = _SpanningGrowth(edges, estimates)
    missing = sorted(set(growth.adjacency) - set(estimates))
    if not missing:
        return estimates
    like = next(iter(vertices.values()), edges[0].measurement)
    identity: Pose = gtsam.Pose2() if isinstance(like, gtsam.Pose2) else gtsam.Pose3()
    for key in sorted(estimates):
        growth.push_from(key)
    growth.grow()
    for root in missing:
        if root not in estimates:
            estimates[root] = identity
            growth.push_from(root)
            growth.grow()
    return estimates


class _SpanningGrowth:
    """Prim-like growth of estimates over the edges: odometry costs 1, any other edge a lot, so chains
    follow odometry first."""

    def __init__(self, edges: list[_RawEdge], estimates: dict[int, Pose]) -> None:
        self.adjacency: dict[int, list[tuple[int, Pose, bool]]] = {}
        for raw in edges:
            odom = _edge_kind(raw.key_from, raw.key_to) == EdgeKind.ODOMETRY
            self.adjacency.setdefault(raw.key_from, []).append((raw.key_to, raw.measurement, odom))
            self.adjacency.setdefault(raw.key_to, []).append((raw.key_from, raw.measurement.inverse(), odom))
        self.estimates = estimates
        self.heap: list[tuple[int, int, int, int]] = []
        self.counter = 0

    def push_from(self, key: int) -> None:
        """Offer every edge from ``key`` to a node without an estimate."""
        for idx, (other, _, odom) in enumerate(self.adjacency.get(key, ())):
            if other not in self.estimates:
                heapq.heappush(self.heap, (0 if odom else 1, self.counter, key, idx))
                self.counter += 1

    def grow(self) -> None:
        """Chain estimates along the cheapest offered edges until none is left."""
        while self.heap:
            _, _, key, idx = heapq.heappop(self.heap)
            other, rel, _ = self.adjacency[key][idx]
            if other not in self.estimates:
                self.estimates[other] = self.estimates[key].compose(rel)  # type: ignore[arg-type]
                self.push_from(other)


def _fmt(value: float) -> str:
    return repr(float(value))


def write_g2o(graph: PoseGraph, target: str | Path | TextIO, edge_ids: Iterable[int] | None = None) -> int:
    """Write every pose node and the chosen edges (all by default) as g2o; return the edge count.

    Edge kinds that g2o cannot express (ranges, attitude, fixes) raise DataError rather than
    vanish silently.
    """
    buffer = io.StringIO()
    for node in graph.nodes():
        est = node.estimate
        if isinstance(est, gtsam.Pose2):
            buffer.write(f"VERTEX_SE2 {node.key} {_fmt(est.x())} {_fmt(est.y())} {_fmt(est.theta())}\n")
        elif isinstance(est, gtsam.Pose3):
            x, y, z, qw, qx, qy, qz = pose3_to_xyz_quat(est)
            fields = " ".join(_fmt(v) for v in (x, y, z, qx, qy, qz, qw))
            buffer.write(f"VERTEX_SE3:QUAT {node.key} {fields}\n")
        else:
            raise DataError(f"node {format_key(node.key)} is a point; g2o SE2/SE3 files cannot hold it")
    count = 0
    for edge_id in range(len(graph.edges)) if edge_ids is None else edge_ids:
        edge = graph.edge(edge_id)
        meas = edge.measurement
        if len(edge.keys) != 2 or not isinstance(meas, gtsam.Pose2 | gtsam.Pose3):
            raise DataError(f"{edge!r}: g2o SE2/SE3 files cannot hold a {edge.kind.value} edge")
        a, b = edge.keys
        if isinstance(meas, gtsam.Pose2):
            info = edge.information
            values = [meas.x(), meas.y(), meas.theta(), *info[np.triu_indices(3)]]
            buffer.write(f"EDGE_SE2 {a} {b} {' '.join(_fmt(v) for v in values)}\n")
        else:
            x, y, z, qw, qx, qy, qz = pose3_to_xyz_quat(meas)
            info = gtsam_information_to_g2o(edge.information)
            values = [x, y, z, qx, qy, qz, qw, *info[np.triu_indices(6)]]
            buffer.write(f"EDGE_SE3:QUAT {a} {b} {' '.join(_fmt(v) for v in values)}\n")
        count += 1
    write_text(target, buffer.getvalue())
    log.debug("wrote %d nodes and %d edges", len(graph), count)
    return count
