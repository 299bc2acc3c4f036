"""g2o pose-graph files: VERTEX_SE2/EDGE_SE2 and VERTEX_SE3:QUAT/EDGE_SE3:QUAT.

Ids are plain integers or gtsam Symbol keys (``ord(c) << 56 | index``); both are openlamp keys as
they are. Numbers are written at full double precision (shortest round-trip form) because GTSAM's
own writer rounds to 6 significant digits, which alone raises the error of a KITTI-like graph.
"""

from __future__ import annotations

import heapq
import io
import logging
import math
import os
from array import array
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import BinaryIO, TextIO

import gtsam
import numpy as np

from openlamp.core.geometry import FloatArray, Pose, pose2_from_xyt, pose3_from_xyz_quat, pose3_to_xyz_quat
from openlamp.core.graph import Edge, EdgeKind, PoseGraph, is_consecutive
from openlamp.core.keys import format_key, is_landmark, key_prefix
from openlamp.core.noise import (
    effective_information,
    g2o_information_to_gtsam,
    gtsam_information_to_g2o,
)
from openlamp.errors import DataError, GraphError, KeyFormatError
from openlamp.io.files import source_name, write_text

log = logging.getLogger(__name__)

Source = str | Path | TextIO

_SIZES = {"VERTEX_SE2": 5, "EDGE_SE2": 12, "VERTEX_SE3:QUAT": 9, "EDGE_SE3:QUAT": 31}
_IGNORED = frozenset({"FIX"})  # g2o's gauge fixing; openlamp anchors the gauge itself
_SE3_ORDER = np.array([3, 4, 5, 0, 1, 2])  # g2o's [t, R] information order to GTSAM's [R, t]


ReadProgress = Callable[[str, int, int], None]
"""Called while graphs are read with (what is being done, how far, of how much; 0 when unknown):
``("reading <file>", bytes read, file size)``, then ``("building the graph", edges added, edges)``."""

_PROGRESS: ContextVar[ReadProgress | None] = ContextVar("g2o_read_progress", default=None)
_PROGRESS_EVERY = 1 << 16  # edges added between two progress calls
_PROGRESS_BYTES = 1 << 18  # bytes read between two progress calls
_CHUNK = 1 << 16  # edges whose information matrices are checked at once (bounds the temporaries)


@contextmanager
def reading_progress(callback: ReadProgress) -> Iterator[None]:
    """Report the progress of every ``read_g2o`` inside the block to ``callback``."""
    token = _PROGRESS.set(callback)
    try:
        yield
    finally:
        _PROGRESS.reset(token)


def _report(what: str, done: int, total: int) -> None:
    callback = _PROGRESS.get()
    if callback is not None:
        callback(what, done, total)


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
    if not all(map(math.isfinite, values)):
        raise DataError(f"{where}: non-finite number")
    return values


@contextmanager
def _lines(source: Source) -> Iterator[tuple[str, Iterator[str]]]:
    """The name of ``source`` and its lines, read one at a time (a file is never held whole).

    Lines are split as ``str.splitlines`` splits them, so line numbers are those of any editor.
    """
    if not isinstance(source, str | Path):
        yield source_name(source), (part for line in source for part in line.splitlines())
        return
    path = Path(source)
    try:
        handle = path.open("rb")
    except OSError as err:
        raise DataError(f"cannot read g2o file {path}: {err.strerror}") from None
    with handle:
        yield str(path), _decoded(path, handle)


def _decoded(path: Path, handle: BinaryIO) -> Iterator[str]:
    """The lines of an open file, decoded, with the reading progress reported as it goes."""
    try:
        size = os.fstat(handle.fileno()).st_size
    except OSError:
        size = 0
    done = reported = 0
    what = f"reading {path.name}"
    try:
        for raw in handle:
            done += len(raw)
            if done - reported >= _PROGRESS_BYTES:
                _report(what, done, size)
                reported = done
            yield from raw.decode().splitlines()
    except UnicodeDecodeError:
        raise DataError(f"cannot read g2o file {path}: it is not text") from None
    except OSError as err:
        raise DataError(f"cannot read g2o file {path}: {err.strerror}") from None
    _report(what, done, size)


class _Columns:
    """Every vertex and edge read so far, as flat arrays (a row of numbers each, and where it was
    written), so that a file of millions of lines costs its numbers, not millions of objects."""

    def __init__(self) -> None:
        self.dims: set[int] = set()
        self.names: list[str] = []
        self.vertex_keys = array("Q")
        self.vertex_values = array("d")
        self.vertex_at = array("Q")  # source index << 40 | line number
        self.edge_keys = array("Q")  # from, to
        self.edge_values = array("d")
        self.edge_at = array("Q")
        self.repaired = 0
        """How many edges had an indefinite information matrix (repaired)."""

    def where(self, at: int) -> str:
        """``file:line`` of a packed place."""
        return f"{self.names[at >> 40]}:{at & ((1 << 40) - 1)}"

    def read(self, source: Source) -> None:
        """Parse every line of ``source`` into the columns, checking each line as it comes."""
        with _lines(source) as (name, lines):
            self.names.append(name)
            base = (len(self.names) - 1) << 40
            for number, line in enumerate(lines, start=1):
                tokens = line.split()
                if not tokens or tokens[0].startswith("#") or tokens[0] in _IGNORED:
                    continue
                where = f"{name}:{number}"
                _line_dim(tokens, where, self.dims)
                if tokens[0].startswith("VERTEX"):
                    self.vertex_keys.append(_parse_id(tokens[1], where))
                    self.vertex_values.extend(_floats(tokens[2:], where))
                    self.vertex_at.append(base | number)
                else:
                    key_from, key_to = _parse_id(tokens[1], where), _parse_id(tokens[2], where)
                    if key_from == key_to:
                        raise DataError(f"{where}: edge connects node {format_key(key_from)} to itself")
                    self.edge_keys.extend((key_from, key_to))
                    self.edge_values.extend(_floats(tokens[3:], where))
                    self.edge_at.append(base | number)

    @property
    def dim(self) -> int:
        """2 for SE(2), 3 for SE(3)."""
        return 2 if self.dims == {2} else 3

    def vertices(self) -> dict[int, Pose]:
        """The vertices' poses by key; a key defined twice is an error at its second definition."""
        keys = np.frombuffer(self.vertex_keys, dtype=np.uint64)
        order = np.argsort(keys, kind="stable")
        repeated = np.flatnonzero(keys[order][1:] == keys[order][:-1])
        if len(repeated):
            # Of all second definitions, the first in file order, against the key's first one.
            second = int(order[repeated + 1].min())
            first = int(np.flatnonzero(keys == keys[second])[0])
            raise DataError(
                f"{self.where(self.vertex_at[second])}: vertex {format_key(int(keys[second]))} is defined"
                f" twice (first at {self.where(self.vertex_at[first])})"
            )
        rows = np.frombuffer(self.vertex_values, dtype=np.float64).reshape(
            len(keys), 3 if self.dim == 2 else 7
        )
        return {
            int(key): _pose(self.dim, row, self.where(at))
            for key, row, at in zip(self.vertex_keys, rows, self.vertex_at, strict=True)
        }

    def edges(self) -> tuple[np.ndarray, list[Pose], np.ndarray]:
        """The edges' key pairs (m, 2), measurements and information matrices (m, n, n), GTSAM order,
        indefinite ones repaired the way GTSAM's factorisation repairs them."""
        keys = np.frombuffer(self.edge_keys, dtype=np.uint64).reshape(-1, 2)
        n_meas, n = (3, 3) if self.dim == 2 else (7, 6)
        rows = np.frombuffer(self.edge_values, dtype=np.float64).reshape(len(keys), n_meas + n * (n + 1) // 2)
        measurements = [
            _pose(self.dim, row[:n_meas], self.where(at)) for row, at in zip(rows, self.edge_at, strict=True)
        ]
        information = np.empty((len(keys), n, n))
        upper, lower = np.triu_indices(n), np.triu_indices(n)[::-1]
        order = _SE3_ORDER if self.dim == 3 else np.arange(n)
        for begin in range(0, len(keys), _CHUNK):
            block = np.zeros((min(_CHUNK, len(keys) - begin), n, n))
            block[:, upper[0], upper[1]] = rows[begin : begin + len(block), n_meas:]
            block[:, lower[0], lower[1]] = rows[begin : begin + len(block), n_meas:]
            information[begin : begin + len(block)] = block[:, order][:, :, order]
            self._repair(information[begin : begin + len(block)], begin)
        return keys, measurements, information

    def _repair(self, block: np.ndarray, begin: int) -> None:
        """Replace the indefinite matrices of ``block`` (edges from ``begin``) by GTSAM's repaired ones."""
        scale = np.maximum(1.0, np.abs(block).max(axis=(1, 2)))
        for i in np.flatnonzero(np.linalg.eigvalsh(block)[:, 0] < -1e-9 * scale):
            where = self.where(self.edge_at[begin + i])
            log.debug("%s: indefinite information matrix, using GTSAM's repaired one", where)
            try:
                block[i] = effective_information(block[i])
            except DataError as err:
                raise DataError(f"{where}: {err}") from None
            self.repaired += 1


def read_g2o(*sources: Source) -> PoseGraph:
    """Read one or more g2o files (or text streams) into one PoseGraph.

    Several sources are read as one file: for example two robots' graphs and a file of
    inter-robot loop closures. Nodes without a VERTEX line are initialised by chaining edges
    along a spanning tree that prefers odometry. Files are read line by line into compact arrays,
    so the memory is that of the graph, not of the text; ``reading_progress`` reports how far.
    """
    if not sources:
        raise DataError("read_g2o needs at least one file")
    columns = _Columns()
    for source in sources:
        columns.read(source)
    if not columns.vertex_keys and not columns.edge_keys:
        raise DataError(f"{', '.join(source_name(s) for s in sources)}: no vertices and no edges")
    vertices = columns.vertices()
    keys, measurements, information = columns.edges()
    if columns.repaired:
        log.warning(
            "%d edges had an indefinite information matrix; using GTSAM's repaired matrices", columns.repaired
        )
    estimates = _initialise(vertices, keys, measurements)
    return _graph_of(estimates, measurements, information, columns)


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


def _graph_of(
    estimates: dict[int, Pose],
    measurements: list[Pose],
    information: np.ndarray,
    columns: _Columns,
) -> PoseGraph:
    """The PoseGraph of initialised nodes and parsed edges (repeated odometry pairs become parallel edges)."""
    graph = PoseGraph()
    for key in sorted(estimates):
        graph.add_node(key, estimates.pop(key))
    total = len(measurements)
    pairs = iter(columns.edge_keys)  # from, to, from, to, ...: no list of pairs
    for i, (key_from, key_to, meas) in enumerate(zip(pairs, pairs, measurements, strict=True)):
        ends = (key_from, key_to)
        kind = _edge_kind(*ends)
        if kind == EdgeKind.ODOMETRY and (
            graph.find_edge(kind, ends) is not None or graph.find_edge(kind, ends[::-1]) is not None
        ):
            kind = _edge_kind(*ends, parallel=True)
        index = graph.next_parallel_index(kind, ends)
        try:
            graph.add_edge(Edge(kind, ends, meas, information[i], index=index, source="g2o"))
        except (GraphError, DataError) as err:
            raise DataError(f"{columns.where(columns.edge_at[i])}: {err}") from None
        if (i + 1) % _PROGRESS_EVERY == 0:
            _report("building the graph", i + 1, total)
    _report("building the graph", total, total)
    return graph


def read_g2o_information(source: Source) -> list[FloatArray]:
    """Return every edge's information matrix exactly as written (GTSAM order), in file order.

    ``read_g2o`` repairs indefinite matrices the way GTSAM's factorisation does; this returns
    them untouched, for measures defined on the raw file such as the SE-Sync objective.
    """
    out = []
    with _lines(source) as (name, lines):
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


def _upper_to_full(values: Sequence[float], n: int) -> np.ndarray:
    full = np.zeros((n, n))
    full[np.triu_indices(n)] = values
    return full + np.triu(full, 1).T


def _pose(dim: int, values: Sequence[float] | FloatArray, where: str) -> Pose:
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


def _initialise(vertices: dict[int, Pose], keys: np.ndarray, measurements: list[Pose]) -> dict[int, Pose]:
    """Give every node an estimate (in ``vertices``, returned): its vertex, else a chain along a
    spanning tree of the edges."""
    estimates = vertices
    ends = np.unique(keys)
    known = np.fromiter(vertices, dtype=np.uint64, count=len(vertices))
    if not len(np.setdiff1d(ends, known)):
        return estimates
    growth = _SpanningGrowth(keys.tolist(), measurements, estimates)
    missing = sorted(set(growth.adjacency) - set(estimates))
    like = next(iter(estimates.values()), measurements[0])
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

    def __init__(self, pairs: list[list[int]], measurements: list[Pose], estimates: dict[int, Pose]) -> None:
        self.adjacency: dict[int, list[tuple[int, Pose, bool]]] = {}
        for (key_from, key_to), meas in zip(pairs, measurements, strict=True):
            odom = _edge_kind(key_from, key_to) == EdgeKind.ODOMETRY
            self.adjacency.setdefault(key_from, []).append((key_to, meas, odom))
            self.adjacency.setdefault(key_to, []).append((key_from, meas.inverse(), odom))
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
