"""A run's whole pose graph as one file (``session.json.gz``): what ``lamp evaluate`` re-optimises.

g2o holds pose nodes and relative-pose edges only. An evaluation also needs the node stamps (to
match a total station's timestamped fixes), the landmark nodes and their sightings (to pin surveyed
artifacts), the absolute factors (gate priors, attitude, fixes), which robot owns which key prefix,
which closures the base station rejected, and which landmark keys make up each reported artifact.
The file is gzipped JSON: readable by anything, about 1 MB per thousand nodes.

Layout (``format: openlamp-session``, ``version: 1``)::

    robots:    {prefix: robot name}
    nodes:     [[key, stamp or null, [x, y, z, qw, qx, qy, qz] or [x, y, z]], ...]
    edges:     [{kind, keys, measurement, information (row-major), index, stamp, source, accepted}]
    artifacts: [{id, class, members: [keys]}]

Sessions hold SE(3) graphs only: a planar graph is refused rather than silently lifted.
"""

from __future__ import annotations

import gzip
import json
import zlib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from openlamp.core.geometry import pose3_from_xyz_quat, pose3_to_xyz_quat
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.records import Session
from openlamp.errors import DataError, GraphError, KeyFormatError
from openlamp.io.files import write_bytes

FORMAT = "openlamp-session"
VERSION = 1
FILENAME = "session.json.gz"

# The measurement sizes each kind can have in an SE(3) graph (7: a pose; 3: a point or direction).
_MEASUREMENT_SIZES = {
    EdgeKind.ODOMETRY: (7,),
    EdgeKind.PRIOR: (7,),
    EdgeKind.LOOP_CLOSURE: (7,),
    EdgeKind.LANDMARK: (3, 7),
    EdgeKind.UWB_RANGE: (1,),
    EdgeKind.UWB_DROP: (3,),
    EdgeKind.ATTITUDE: (3,),
    EdgeKind.POSITION_FIX: (3,),
}


def _measurement_json(edge: Edge) -> list[float]:
    meas = edge.measurement
    if isinstance(meas, gtsam.Pose3):
        return [float(v) for v in pose3_to_xyz_quat(meas)]
    if isinstance(meas, gtsam.Pose2):
        raise GraphError("a session holds SE(3) graphs only; this one is planar")
    return [float(v) for v in np.asarray(meas, dtype=float).reshape(-1)]


def session_json(
    graph: PoseGraph,
    robots: Mapping[str, str],
    rejected: Iterable[int] = (),
    artifacts: Iterable[tuple[str, str, Iterable[int]]] = (),
) -> dict[str, Any]:
    """The JSON document of a session (see the module docstring)."""
    if graph.pose_dim == 2:
        raise GraphError("a session holds SE(3) graphs only; this one is planar")
    rejected = set(rejected)
    nodes = []
    for node in graph.nodes():
        est = node.estimate
        values = pose3_to_xyz_quat(est) if isinstance(est, gtsam.Pose3) else np.asarray(est, dtype=float)
        nodes.append([node.key, node.stamp, [float(v) for v in np.asarray(values).reshape(-1)]])
    edges = []
    for edge_id, edge in enumerate(graph.edges):
        edges.append(
            {
                "kind": edge.kind.value,
                "keys": list(edge.keys),
                "measurement": _measurement_json(edge),
                "information": [float(v) for v in np.asarray(edge.information, dtype=float).reshape(-1)],
                "index": edge.index,
                "stamp": edge.stamp,
                "source": edge.source,
                "accepted": edge_id not in rejected,
            }
        )
    return {
        "format": FORMAT,
        "version": VERSION,
        "robots": dict(robots),
        "nodes": nodes,
        "edges": edges,
        "artifacts": [
            {"id": name, "class": label, "members": [int(k) for k in members]}
            for name, label, members in artifacts
        ],
    }


def write_session(
    target: str | Path,
    graph: PoseGraph,
    robots: Mapping[str, str],
    rejected: Iterable[int] = (),
    artifacts: Iterable[tuple[str, str, Iterable[int]]] = (),
) -> Path:
    """Write a session file (gzipped JSON); return its path."""
    path = Path(target)
    text = json.dumps(session_json(graph, robots, rejected, artifacts), separators=(",", ":"))
    # No name, mtime 0: the same run writes the same bytes wherever it is written.
    write_bytes(path, gzip.compress(text.encode(), mtime=0))  # whole or not at all
    return path


def _finite(values: Any, size: int | tuple[int, ...], where: str) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise DataError(f"{where}: expected numbers") from None
    sizes = (size,) if isinstance(size, int) else size
    if array.ndim != 1 or array.size not in sizes:
        raise DataError(f"{where}: expected {' or '.join(map(str, sizes))} numbers, got {array.size}")
    if not np.all(np.isfinite(array)):
        raise DataError(f"{where}: NaN or infinite value")
    return array


def read_session(source: str | Path) -> Session:
    """Read a session file; raise DataError on anything malformed."""
    path = Path(source)
    try:
        with gzip.open(path, "rt") as handle:
            doc = json.load(handle)
    except FileNotFoundError:
        raise DataError(f"{path}: no such session file") from None
    except (OSError, EOFError, zlib.error, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: not a readable session file ({err})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise DataError(f"{path}: not an openlamp session (format {FORMAT!r} expected)")
    if doc.get("version") != VERSION:
        raise DataError(f"{path}: session version {doc.get('version')!r}; this openlamp reads {VERSION}")
    try:
        return _session_of(doc, str(path))
    except (
        KeyError,
        TypeError,
        IndexError,
        ValueError,
        AttributeError,
        OverflowError,
        KeyFormatError,
    ) as err:
        if isinstance(err, DataError):
            raise
        raise DataError(f"{path}: malformed session ({type(err).__name__}: {err})") from None


def _session_of(doc: dict[str, Any], name: str) -> Session:
    """The Session a parsed document describes; DataError naming the first bad node, edge or artifact."""
    graph = PoseGraph()
    for i, (key, stamp, values) in enumerate(doc["nodes"]):
        _add_node(graph, key, stamp, values, f"{name}: node {i}")
    rejected = set()
    for i, item in enumerate(doc["edges"]):
        where = f"{name}: edge {i}"
        edge = _edge_of(item, where)
        try:
            edge_id = graph.add_edge(edge)
        except (GraphError, DataError) as err:
            raise DataError(f"{where}: {err}") from None
        if edge_id is None:
            raise DataError(f"{where}: the same edge appears twice")
        if not item.get("accepted", True):
            rejected.add(edge_id)
    artifacts = {}
    for item in doc.get("artifacts", []):
        members = tuple(int(k) for k in item["members"])
        missing = [k for k in members if k not in graph]
        if missing:
            raise DataError(f"{name}: artifact {item['id']} names landmark keys not in the graph")
        artifacts[str(item["id"])] = (str(item["class"]), members)
    robots = {str(p): str(r) for p, r in doc.get("robots", {}).items()}
    return Session(graph, robots, rejected, artifacts)


def _add_node(graph: PoseGraph, key: Any, stamp: Any, values: Any, where: str) -> None:
    """Add one stored node (a pose as xyz + quaternion, or a point) to ``graph``."""
    vec = _finite(values, (3, 7), where)
    try:
        estimate: Any = pose3_from_xyz_quat(vec) if vec.size == 7 else vec
        added = graph.add_node(int(key), estimate, None if stamp is None else float(stamp))
    except (GraphError, DataError) as err:
        raise DataError(f"{where}: {err}") from None
    if not added:
        raise DataError(f"{where}: key {key} appears twice")


def _edge_of(item: dict[str, Any], where: str) -> Edge:
    """The Edge a stored edge entry describes (its measurement's size checked against its kind)."""
    try:
        kind = EdgeKind(item["kind"])
    except ValueError:
        raise DataError(f"{where}: unknown edge kind {item['kind']!r}") from None
    meas_where = f"{where} {kind.value} measurement"
    meas_values = _finite(item["measurement"], _MEASUREMENT_SIZES[kind], meas_where)
    try:
        measurement: Any = pose3_from_xyz_quat(meas_values) if meas_values.size == 7 else meas_values
    except DataError as err:
        raise DataError(f"{meas_where}: {err}") from None
    if kind == EdgeKind.UWB_RANGE:
        measurement = float(meas_values[0])
    info = np.asarray(item["information"], dtype=float)
    n = round(float(np.sqrt(info.size)))
    if n * n != info.size or not np.all(np.isfinite(info)):
        raise DataError(f"{where}: the information matrix is not square or not finite")
    return Edge(
        kind,
        tuple(int(k) for k in item["keys"]),
        measurement,
        info.reshape(n, n),
        int(item.get("index", 0)),
        None if item.get("stamp") is None else float(item["stamp"]),
        str(item.get("source", "")),
    )
