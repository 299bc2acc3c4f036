"""PoseGraph: the single source of truth of a robot or of the base station.

It holds nodes (key, stamp, estimate) and typed edges with their measurement and information, a
version counter that every structural change advances, incremental diffs, an idempotent merge and
the update of estimates from a solver result. It does no optimisation and no I/O.
"""

from __future__ import annotations

import bisect
import logging
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import TypeAlias

import gtsam
import numpy as np

from openlamp.core.geometry import FloatArray, Pose, pose_is_finite, poses_equal, tangent_dim
from openlamp.core.keys import format_key, is_landmark, key_index, key_prefix
from openlamp.core.noise import check_information
from openlamp.errors import DataError, GraphError

log = logging.getLogger(__name__)

Estimate: TypeAlias = Pose | FloatArray
Measurement: TypeAlias = Pose | FloatArray | float


class EdgeKind(StrEnum):
    """The kinds of edge a pose graph holds, each with its own measurement type."""

    ODOMETRY = "odometry"  # relative pose between consecutive pose nodes
    PRIOR = "prior"  # absolute pose of one node (fiducial gate, anchor)
    LOOP_CLOSURE = "loop_closure"  # relative pose between two non-consecutive pose nodes
    LANDMARK = "landmark"  # relative pose or position of a landmark seen from a pose node
    UWB_RANGE = "uwb_range"  # scalar range between a pose node and a beacon
    UWB_DROP = "uwb_drop"  # relative position of a beacon where a robot dropped it
    ATTITUDE = "attitude"  # gravity direction in the body frame of one pose node
    POSITION_FIX = "position_fix"  # absolute position of one node (total station)


UNARY_KINDS = frozenset({EdgeKind.PRIOR, EdgeKind.ATTITUDE, EdgeKind.POSITION_FIX})
RELATIVE_POSE_KINDS = frozenset({EdgeKind.ODOMETRY, EdgeKind.LOOP_CLOSURE})


@dataclass(frozen=True, eq=False)
class Node:
    """A pose or landmark node: its key, its time stamp (seconds, if known) and its current estimate."""

    key: int
    estimate: Estimate
    stamp: float | None = None

    def __repr__(self) -> str:
        return f"Node({format_key(self.key)}, stamp={self.stamp})"


@dataclass(frozen=True, eq=False)
class Edge:
    """A measurement between nodes (or on one node), with its information matrix in GTSAM order.

    ``index`` tells apart parallel measurements of the same kind between the same keys (benchmark
    files have them); together with ``kind`` and ``keys`` it is the edge's identity in a merge.
    """

    kind: EdgeKind
    keys: tuple[int, ...]
    measurement: Measurement
    information: FloatArray
    index: int = 0
    stamp: float | None = None
    source: str = ""

    @property
    def identity(self) -> tuple[EdgeKind, tuple[int, ...], int]:
        """Return what identifies this edge in a merge: kind, keys and parallel index."""
        return (self.kind, self.keys, self.index)

    def same_as(self, other: Edge, tol: float = 1e-9) -> bool:
        """Return True when ``other`` carries the same measurement and information."""
        if self.identity != other.identity:
            return False
        if not np.allclose(self.information, other.information, rtol=1e-9, atol=tol):
            return False
        return _measurements_equal(self.measurement, other.measurement, tol)

    def __repr__(self) -> str:
        keys = "-".join(format_key(k) for k in self.keys)
        return f"Edge({self.kind.value} {keys}#{self.index})"


def _measurements_equal(a: Measurement, b: Measurement, tol: float) -> bool:
    if isinstance(a, gtsam.Pose2 | gtsam.Pose3) or isinstance(b, gtsam.Pose2 | gtsam.Pose3):
        return (
            isinstance(a, gtsam.Pose2 | gtsam.Pose3)
            and isinstance(b, gtsam.Pose2 | gtsam.Pose3)
            and poses_equal(a, b, tol)
        )
    return bool(np.allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=0.0, atol=tol))


def measurement_dim(kind: EdgeKind, measurement: Measurement) -> int:
    """Return the dimension of the error of a measurement (the size of its information matrix)."""
    if isinstance(measurement, gtsam.Pose2 | gtsam.Pose3):
        return tangent_dim(measurement)
    if kind == EdgeKind.UWB_RANGE:
        return 1
    if kind == EdgeKind.ATTITUDE:
        return 2
    return int(np.asarray(measurement).size)


@dataclass(frozen=True)
class IncrementalGraph:
    """The nodes and edges added to a graph between two versions (LAMP's incremental pose graph)."""

    since: int
    version: int
    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...]

    def __len__(self) -> int:
        return len(self.nodes) + len(self.edges)


@dataclass
class MergeReport:
    """What a merge did: how many nodes and edges were added, ignored as repeats, or rejected and why."""

    nodes_added: int = 0
    edges_added: int = 0
    duplicates: int = 0
    rejected: list[str] = field(default_factory=list)


class PoseGraph:
    """Nodes and typed edges of one robot or of the base station, with versions, diffs and merge."""

    def __init__(self) -> None:
        self._nodes: dict[int, Node] = {}  # replaced whole when an estimate is updated
        self._edges: list[Edge] = []
        self._edge_versions: list[int] = []
        self._node_versions: list[int] = []
        self._node_order: list[int] = []
        """Node keys in the order they came (their versions ascend), so a diff reads a suffix."""
        self._by_identity: dict[tuple[EdgeKind, tuple[int, ...], int], int] = {}
        self._version = 0
        self._pose_dim: int | None = None
        self.rejections: Counter[str] = Counter()
        self._remapped: dict[int, Edge] = {}
        """The remapped copy ``aliased`` last made of edge i: edges never change, and a copy that is
        the same object keeps its GTSAM factor (``backend.factors``) from one solve to the next."""

    # ---- inspection -------------------------------------------------------------------------------
    @property
    def version(self) -> int:
        """Return the structural version: it advances with every node or edge added."""
        return self._version

    @property
    def pose_dim(self) -> int | None:
        """Return 2 for an SE(2) graph, 3 for an SE(3) graph, None while it has no pose."""
        return self._pose_dim

    def __len__(self) -> int:
        return len(self._nodes)

    def __contains__(self, key: object) -> bool:
        return key in self._nodes

    def keys(self) -> list[int]:
        """Return all node keys in insertion order."""
        return list(self._nodes)

    def nodes(self) -> Iterator[Node]:
        """Iterate over the nodes in insertion order."""
        return iter(self._nodes.values())

    def node(self, key: int) -> Node:
        """Return the node of ``key``; raise GraphError if it is unknown."""
        node = self._nodes.get(key)
        if node is None:
            raise GraphError(f"unknown node {format_key(key)}")
        return node

    def estimate(self, key: int) -> Estimate:
        """Return the current estimate of ``key``."""
        return self.node(key).estimate

    @property
    def edges(self) -> tuple[Edge, ...]:
        """Return all edges; an edge's position here is its id."""
        return tuple(self._edges)

    def edge(self, edge_id: int) -> Edge:
        """Return the edge with id ``edge_id``."""
        if not 0 <= edge_id < len(self._edges):
            raise GraphError(f"unknown edge id {edge_id}")
        return self._edges[edge_id]

    def edge_ids(self, *kinds: EdgeKind) -> list[int]:
        """Return the ids of the edges of the given kinds (all edges when none are given)."""
        wanted = set(kinds)
        return [i for i, e in enumerate(self._edges) if not wanted or e.kind in wanted]

    def find_edge(self, kind: EdgeKind, keys: tuple[int, ...], index: int = 0) -> int | None:
        """Return the id of the edge with this identity, or None."""
        return self._by_identity.get((kind, keys, index))

    # ---- building ---------------------------------------------------------------------------------
    def add_node(self, key: int, estimate: Estimate, stamp: float | None = None) -> bool:
        """Add a node; return False when the same node is already there, raise on a conflict."""
        node = Node(key, _checked_estimate(key, estimate), None if stamp is None else float(stamp))
        if stamp is not None and not np.isfinite(node.stamp):  # type: ignore[arg-type]
            raise DataError(f"node {format_key(key)} has a non-finite stamp {stamp}")
        old = self._nodes.get(key)
        if old is not None:
            if old.stamp != node.stamp or _estimate_kind(old.estimate) != _estimate_kind(node.estimate):
                raise GraphError(
                    f"node {format_key(key)} conflicts with the existing one "
                    f"(stamp {old.stamp} vs {node.stamp}, {_estimate_kind(old.estimate)} vs "
                    f"{_estimate_kind(node.estimate)})"
                )
            return False
        if isinstance(node.estimate, gtsam.Pose2 | gtsam.Pose3):
            dim = 2 if isinstance(node.estimate, gtsam.Pose2) else 3
            if self._pose_dim is None:
                self._pose_dim = dim
            elif self._pose_dim != dim:
                raise GraphError(f"node {format_key(key)} is SE({dim}) but the graph is SE({self._pose_dim})")
        self._version += 1
        self._nodes[key] = node
        self._node_versions.append(self._version)
        self._node_order.append(key)
        return True

    def add_edge(self, edge: Edge) -> int | None:
        """Add an edge and return its id; return None for a repeat; raise on a conflict or bad edge."""
        self._check_edge(edge)
        existing = self._by_identity.get(edge.identity)
        if existing is not None:
            if self._edges[existing].same_as(edge):
                return None
            raise GraphError(f"{edge!r} conflicts with the existing edge of the same identity")
        self._version += 1
        self._edges.append(edge)
        self._edge_versions.append(self._version)
        self._by_identity[edge.identity] = len(self._edges) - 1
        return len(self._edges) - 1

    def next_parallel_index(self, kind: EdgeKind, keys: tuple[int, ...], start: int = 0) -> int:
        """Return the first free parallel index from ``start`` on for an edge of ``kind`` between ``keys``."""
        index = start
        while (kind, keys, index) in self._by_identity:
            index += 1
        return index

    def _check_edge(self, edge: Edge) -> None:
        expected = 1 if edge.kind in UNARY_KINDS else 2
        if len(edge.keys) != expected:
            raise GraphError(f"{edge.kind.value} edge needs {expected} key(s), got {len(edge.keys)}")
        if expected == 2 and edge.keys[0] == edge.keys[1]:
            raise GraphError(f"{edge!r} connects a node to itself")
        for key in edge.keys:
            if key not in self._nodes:
                raise GraphError(f"{edge!r} refers to unknown node {format_key(key)}")
        meas = edge.measurement
        if isinstance(meas, gtsam.Pose2 | gtsam.Pose3):
            if not pose_is_finite(meas):
                raise DataError(f"{edge!r} has a non-finite measurement")
            dim = 2 if isinstance(meas, gtsam.Pose2) else 3
            if self._pose_dim is not None and dim != self._pose_dim:
                raise GraphError(f"{edge!r} is SE({dim}) but the graph is SE({self._pose_dim})")
        elif not np.all(np.isfinite(np.asarray(meas, dtype=float))):
            raise DataError(f"{edge!r} has a non-finite measurement")
        info = check_information(
            edge.information, measurement_dim(edge.kind, meas), f"information of {edge!r}"
        )
        if not np.any(info):
            raise DataError(f"information of {edge!r} is zero: the measurement carries no information")

    # ---- increments -------------------------------------------------------------------------------
    def diff(self, since: int = 0) -> IncrementalGraph:
        """Return the nodes and edges added after version ``since`` (all of them for 0)."""
        # Versions increase with position, so the new nodes and edges are suffixes: a robot asks for
        # its diff every step, and a scan of every node had cost 4 % of its time.
        first = bisect.bisect_right(self._node_versions, since)
        nodes = tuple(self._nodes[key] for key in self._node_order[first:])
        start = bisect.bisect_right(self._edge_versions, since)
        return IncrementalGraph(since, self._version, nodes, tuple(self._edges[start:]))

    def merge(self, increment: IncrementalGraph | PoseGraph) -> MergeReport:
        """Merge another graph's nodes and edges: repeats are ignored, conflicts rejected and counted."""
        inc = increment.diff(0) if isinstance(increment, PoseGraph) else increment
        report = MergeReport()
        for node in inc.nodes:
            try:
                if self.add_node(node.key, node.estimate, node.stamp):
                    report.nodes_added += 1
                else:
                    report.duplicates += 1
            except (GraphError, DataError) as err:
                self._reject(report, "node", str(err))
        for edge in inc.edges:
            try:
                if self.add_edge(edge) is None:
                    report.duplicates += 1
                else:
                    report.edges_added += 1
            except (GraphError, DataError) as err:
                self._reject(report, "edge", str(err))
        return report

    def _reject(self, report: MergeReport, what: str, reason: str) -> None:
        self.rejections[what] += 1
        report.rejected.append(reason)
        log.warning("merge rejected a %s: %s", what, reason)

    # ---- estimates --------------------------------------------------------------------------------
    def update_estimates(self, result: gtsam.Values | Mapping[int, Estimate]) -> int:
        """Take new estimates for known nodes from a solver result; return how many were updated."""
        if isinstance(result, gtsam.Values):
            unknown = [k for k in result.keys() if k not in self._nodes]
            if unknown:
                raise GraphError(f"solver result holds unknown node {format_key(unknown[0])}")
            try:
                items = [(k, _value_of(result, k, self._nodes[k].estimate)) for k in result.keys()]
            except RuntimeError as err:
                raise GraphError(f"solver result does not match the graph's node types: {err}") from None
        else:
            unknown = [k for k in result if k not in self._nodes]
            if unknown:
                raise GraphError(f"solver result holds unknown node {format_key(unknown[0])}")
            items = list(result.items())
        checked = []
        for key, value in items:
            old = self._nodes[key].estimate
            new = _checked_estimate(key, value)
            if _estimate_kind(new) != _estimate_kind(old):
                raise GraphError(
                    f"node {format_key(key)} is a {_estimate_kind(old)}, "
                    f"the result gives a {_estimate_kind(new)}"
                )
            checked.append((key, new))
        for key, new in checked:  # all or nothing: a bad entry changes no estimate
            self._nodes[key] = Node(key, new, self._nodes[key].stamp)
        return len(checked)

    def values(self, keys: Iterable[int] | None = None) -> gtsam.Values:
        """Return the current estimates as gtsam Values (all nodes, or just ``keys``)."""
        out = gtsam.Values()
        for key in self._nodes if keys is None else keys:
            est = self._nodes[key].estimate
            if isinstance(est, gtsam.Pose2 | gtsam.Pose3):
                out.insert(key, est)
            else:
                out.insert(key, np.asarray(est, dtype=float))
        return out

    def with_information(self, change: Callable[[FloatArray], FloatArray]) -> PoseGraph:
        """Return a copy (same nodes, edges and edge ids) with every information matrix changed."""
        copy = PoseGraph()
        for node in self.nodes():
            copy.add_node(node.key, node.estimate, node.stamp)
        for edge in self._edges:
            copy.add_edge(replace(edge, information=change(edge.information)))
        return copy

    def aliased(self, aliases: Mapping[int, int]) -> PoseGraph:
        """Return a copy in which every aliased node is replaced by its canonical node.

        ``aliases`` maps a key to the canonical key that stands for it (two landmarks found to be
        one object). The aliased nodes are left out and every edge's keys are remapped. Edge ids
        are kept: edge ``i`` of the copy is edge ``i`` of this graph, so what a solver says about
        an edge of the copy holds for the same id here. Where remapping makes two edges share an
        identity, the later one takes the next free parallel index. Raises GraphError for an
        unknown key, a canonical key that is itself aliased, nodes of different kinds, or an edge
        that would join a node to itself.
        """
        self._check_aliases(aliases)
        # Nodes and edges are immutable and were checked when they came into this graph, and a
        # canonical node is of its alias's kind, so the copy is filled directly (a solve makes
        # one every time: the checks would cost a tenth of the solve).
        copy = PoseGraph()
        copy._pose_dim = self._pose_dim
        for key, node in self._nodes.items():
            if key not in aliases:
                copy._version += 1
                copy._nodes[key] = node
                copy._node_versions.append(copy._version)
                copy._node_order.append(key)
        for edge_id, edge in enumerate(self._edges):
            keys = tuple(aliases.get(k, k) for k in edge.keys)
            if len(keys) == 2 and keys[0] == keys[1]:
                raise GraphError(f"{edge!r} would join {format_key(keys[0])} to itself")
            index = edge.index
            if (edge.kind, keys, index) in copy._by_identity:
                index = copy.next_parallel_index(edge.kind, keys)
            if keys != edge.keys or index != edge.index:
                last = self._remapped.get(edge_id)
                if last is None or last.keys != keys or last.index != index:
                    last = self._remapped[edge_id] = replace(edge, keys=keys, index=index)
                edge = last
            copy._version += 1
            copy._by_identity[edge.identity] = len(copy._edges)  # a fresh identity: ids stay aligned
            copy._edges.append(edge)
            copy._edge_versions.append(copy._version)
        return copy

    def _check_aliases(self, aliases: Mapping[int, int]) -> None:
        """Raise GraphError for an alias ``aliased`` cannot apply (see there)."""
        for alias, canonical in aliases.items():
            name = f"alias {format_key(alias)} -> {format_key(canonical)}"
            if alias == canonical:
                raise GraphError(f"{name}: a node cannot stand for itself")
            for key in (alias, canonical):
                if key not in self._nodes:
                    raise GraphError(f"{name}: unknown node {format_key(key)}")
            if canonical in aliases:
                raise GraphError(f"{name}: the canonical node is aliased itself")
            kinds = _estimate_kind(self.estimate(alias)), _estimate_kind(self.estimate(canonical))
            if kinds[0] != kinds[1]:
                raise GraphError(f"{name}: a {kinds[0]} cannot stand for a {kinds[1]}")

    # ---- structure --------------------------------------------------------------------------------
    def trajectories(self) -> dict[int, int]:
        """Return a trajectory label for every pose node: connected components of odometry edges.

        Symbol keys with different prefixes never share a trajectory; plain-id graphs (benchmark
        files split into robots) get one trajectory per odometry-connected run.
        """
        parent = {
            k: k
            for k, node in self._nodes.items()
            if isinstance(node.estimate, gtsam.Pose2 | gtsam.Pose3) and not is_landmark(k)
        }

        def find(k: int) -> int:
            while parent[k] != k:
                parent[k] = parent[parent[k]]
                k = parent[k]
            return k

        for edge in self._edges:
            if edge.kind == EdgeKind.ODOMETRY:
                a, b = find(edge.keys[0]), find(edge.keys[1])
                if a != b:
                    parent[max(a, b)] = min(a, b)
        return {k: find(k) for k in parent}


def _estimate_kind(estimate: Estimate) -> str:
    if isinstance(estimate, gtsam.Pose2):
        return "Pose2"
    if isinstance(estimate, gtsam.Pose3):
        return "Pose3"
    return f"Point{np.asarray(estimate).size}"


def _checked_estimate(key: int, estimate: Estimate) -> Estimate:
    if isinstance(estimate, gtsam.Pose2 | gtsam.Pose3):
        if not pose_is_finite(estimate):
            raise DataError(f"node {format_key(key)} has a non-finite pose estimate")
        return estimate
    arr = np.asarray(estimate, dtype=float).reshape(-1)
    if arr.size not in (2, 3) or not np.all(np.isfinite(arr)):
        raise DataError(f"node {format_key(key)} needs a finite pose or 2D/3D point, got {arr.tolist()}")
    return arr


def _value_of(values: gtsam.Values, key: int, like: Estimate) -> Estimate:
    if isinstance(like, gtsam.Pose2):
        return values.atPose2(key)
    if isinstance(like, gtsam.Pose3):
        return values.atPose3(key)
    if np.asarray(like).size == 2:
        return np.asarray(values.atPoint2(key), dtype=float)
    return np.asarray(values.atPoint3(key), dtype=float)


def is_consecutive(a: int, b: int) -> bool:
    """Return True for two pose keys of the same trajectory prefix whose indices differ by one."""
    return key_prefix(a) == key_prefix(b) and not is_landmark(a) and abs(key_index(a) - key_index(b)) == 1
