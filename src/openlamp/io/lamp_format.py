"""LAMP's dataset format: bags of ``pose_graph_msgs/PoseGraph`` increments and ``pose_graph_msgs/KeyedScan``s.

LAMP 2.0's robots send their base station ``/<robot>/lamp/pose_graph_incremental`` and
``/<robot>/lamp/keyed_scans``; its datasets are bags of those topics. This module turns them into
openlamp's own base-station input (``GraphUpdate`` and ``KeyedScan``), and back, for tests and export.

Conventions kept from LAMP's code rather than its message comments: an edge's and a node's 36
covariance values are copied row-major into a GTSAM noise model, so they are in GTSAM's order
(rotation first) although the ``.msg`` comment lists translation first; an IMU edge carries the
body-frame direction of the world's "up" in ``pose.position`` and its sigma (not a variance) in
``covariance[0]``; a prior is on ``key_from``, an IMU edge on ``key_to``. Robots are named by the
topic's namespace, as LAMP's base station subscribes to them. A LAMP message carries no version, so
the n-th graph message of a robot is the increment from version n-1 to n (a full graph, from 0).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from openlamp.core.geometry import FloatArray, pose_from_matrix, pose_to_matrix
from openlamp.core.graph import Edge, EdgeKind, IncrementalGraph, Node
from openlamp.core.keys import format_key, is_landmark, key_prefix
from openlamp.core.messages import GraphUpdate, KeyedScan
from openlamp.errors import DataError, KeyFormatError
from openlamp.io.bag_open import BagPaths
from openlamp.io.ros import BagReport, bag_topics, open_bags
from openlamp.io.ros_codec import decode_cloud, header_msg, pose_msg, transform_matrix, typestore

GRAPH_TYPE = "pose_graph_msgs/msg/PoseGraph"
SCAN_TYPE = "pose_graph_msgs/msg/KeyedScan"
GRAPH_TOPIC = "lamp/pose_graph_incremental"
SCAN_TOPIC = "lamp/keyed_scans"

# The fields of LAMP's pose_graph_msgs, as its base station reads them (used when a bag carries no
# definitions, and to write bags in LAMP's format).
DEFINITIONS = {
    "pose_graph_msgs/msg/PoseGraphNode": """\
std_msgs/Header header
uint64 key
string ID
geometry_msgs/Pose pose
float64[36] covariance
""",
    "pose_graph_msgs/msg/PoseGraphEdge": """\
uint64 key_from
uint64 key_to
int32 type
int32 ODOM=0
int32 PRIOR=1
int32 IMU=2
int32 LOOPCLOSE=3
int32 ARTIFACT=4
int32 UWB_RANGE=5
int32 UWB_BETWEEN=6
int32 INTERROB_RANGE=7
int32 INTERROB_BETW=8
geometry_msgs/Pose pose
float64[36] covariance
float64 range
float64 range_error
""",
    GRAPH_TYPE: """\
std_msgs/Header header
bool incremental
pose_graph_msgs/PoseGraphNode[] nodes
pose_graph_msgs/PoseGraphEdge[] edges
""",
    SCAN_TYPE: """\
uint64 key
sensor_msgs/PointCloud2 scan
""",
}

ODOM, PRIOR, IMU, LOOPCLOSE, ARTIFACT, UWB_RANGE, UWB_BETWEEN = range(7)
TYPE_NAMES = (
    *("ODOM", "PRIOR", "IMU", "LOOPCLOSE", "ARTIFACT", "UWB_RANGE", "UWB_BETWEEN"),
    *("INTERROB_RANGE", "INTERROB_BETW"),
)
"""LAMP's edge type names by number (the inter-robot ones have no openlamp kind)."""
KIND_OF_TYPE = {
    ODOM: EdgeKind.ODOMETRY,
    PRIOR: EdgeKind.PRIOR,
    IMU: EdgeKind.ATTITUDE,
    LOOPCLOSE: EdgeKind.LOOP_CLOSURE,
    ARTIFACT: EdgeKind.LANDMARK,
    UWB_RANGE: EdgeKind.UWB_RANGE,
    UWB_BETWEEN: EdgeKind.UWB_DROP,
}
TYPE_OF_KIND = {kind: t for t, kind in KIND_OF_TYPE.items()}
"""Openlamp's edge kinds LAMP has a type for (a position fix has none and is not written)."""

SOURCE_OF_KIND = {
    EdgeKind.PRIOR: "fiducial",
    EdgeKind.ATTITUDE: "imu",
    EdgeKind.UWB_RANGE: "uwb",
    EdgeKind.UWB_DROP: "uwb",
}
"""The source openlamp's robots give these kinds (a LAMP prior is the fiducial gate's)."""

POSITION_KINDS = frozenset({EdgeKind.LANDMARK, EdgeKind.UWB_DROP})
UNKNOWN_ROTATION_SIGMA = 1e3
"""Sigma (rad) written for the rotation of an artifact or beacon edge, which openlamp does not measure."""

ARTIFACT_PREFIX = "artifact:"


def lamp_typestore() -> Any:
    """Openlamp's typestore with LAMP's ``pose_graph_msgs`` types registered."""
    from rosbags.typesys import get_types_from_msg

    store = typestore()
    for name, text in DEFINITIONS.items():
        store.register(get_types_from_msg(text, name))
    return store


def is_lamp_bag(path: BagPaths) -> bool:
    """Whether a bag holds LAMP's incremental pose graphs (and so feeds the base station directly)."""
    return any(msgtype == GRAPH_TYPE for msgtype, _ in bag_topics(path).values())


def lamp_robot(topic: str) -> str:
    """The robot of a LAMP topic ``/<robot>/lamp/...`` ("" for another topic)."""
    parts = topic.strip("/").split("/")
    return parts[0] if len(parts) == 3 and parts[1] == "lamp" else ""


# ------------------------------------------------------------------------------------------ decode
def _finite(values: Any, what: str) -> FloatArray:
    out = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(out)):
        raise DataError(f"{what} is not finite")
    return out


def _pose(msg: Any, what: str) -> FloatArray:
    p, q = msg.position, msg.orientation
    _finite([p.x, p.y, p.z, q.x, q.y, q.z, q.w], what)
    if abs(math.sqrt(q.x**2 + q.y**2 + q.z**2 + q.w**2) - 1.0) > 1e-3:
        raise DataError(f"{what} has a quaternion of norm far from 1")
    return transform_matrix(p, q)


def _information(covariance: FloatArray, what: str) -> FloatArray:
    cov = _finite(covariance, f"{what}'s covariance")
    cov = 0.5 * (cov + cov.T)
    if np.linalg.eigvalsh(cov).min() <= 0.0:
        raise DataError(f"{what}'s covariance is not positive definite")
    return np.asarray(np.linalg.inv(cov), dtype=float)


@dataclass
class LampDecoder:
    """Turns one bag's LAMP messages into openlamp's; bad nodes and edges are dropped and counted."""

    rejected: Counter[str] = field(default_factory=Counter)
    _messages: Counter[str] = field(default_factory=Counter)
    _seen: dict[tuple[EdgeKind, tuple[int, ...]], list[Edge]] = field(default_factory=dict)
    _labels: dict[int, str] = field(default_factory=dict)
    _stamps: dict[int, float] = field(default_factory=dict)

    def graph(self, robot: str, msg: Any) -> GraphUpdate:
        """The GraphUpdate of one ``PoseGraph`` message of ``robot``."""
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        nodes = []
        for node in msg.nodes:
            try:
                nodes.append(self._node(node))
            except (DataError, KeyFormatError) as err:
                self.rejected[f"{robot}: node: {err}"] += 1
        edges = []
        for edge in msg.edges:
            try:
                decoded = self._edge(edge, stamp)
            except (DataError, KeyFormatError) as err:
                self.rejected[f"{robot}: edge: {err}"] += 1
                continue
            if decoded is not None:
                edges.append(decoded)
            else:
                name = TYPE_NAMES[edge.type] if 0 <= edge.type < len(TYPE_NAMES) else str(edge.type)
                self.rejected[f"{robot}: edge of type {name} not used"] += 1
        self._messages[robot] += 1
        version = self._messages[robot]
        since = version - 1 if msg.incremental else 0
        return GraphUpdate(robot, stamp, IncrementalGraph(since, version, tuple(nodes), tuple(edges)))

    def _node(self, msg: Any) -> Node:
        key = int(msg.key)
        what = f"node {format_key(key)}"
        T = _pose(msg.pose, what)
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self._stamps[key] = stamp
        if is_landmark(key):
            if msg.ID:
                self._labels[key] = msg.ID
            return Node(key, T[:3, 3].copy(), stamp)
        if not key_prefix(key).islower():
            raise DataError(f"{what} has no robot's prefix (a lower-case letter)")
        return Node(key, pose_from_matrix(T), stamp)

    def _edge(self, msg: Any, stamp: float) -> Edge | None:
        kind = KIND_OF_TYPE.get(int(msg.type))
        if kind is None:
            return None
        a, b = int(msg.key_from), int(msg.key_to)
        what = f"{kind.value} edge {format_key(a)}-{format_key(b)}"
        cov = np.asarray(msg.covariance, dtype=float).reshape(6, 6)
        source = SOURCE_OF_KIND.get(kind, "lamp")
        measurement: Any
        if kind in (EdgeKind.ODOMETRY, EdgeKind.LOOP_CLOSURE, EdgeKind.PRIOR):
            measurement = pose_from_matrix(_pose(msg.pose, what))
            info = _information(cov, what)
            keys: tuple[int, ...] = (a,) if kind == EdgeKind.PRIOR else (a, b)
        elif kind == EdgeKind.ATTITUDE:
            up = _pose(msg.pose, what)[:3, 3]
            sigma = float(_finite(cov[0, 0], f"{what}'s sigma"))
            if np.linalg.norm(up) < 1e-9 or sigma <= 0.0:
                raise DataError(f"{what} has no direction or no positive sigma")
            measurement, info, keys = -up / np.linalg.norm(up), np.eye(2) / sigma**2, (b,)
        elif kind == EdgeKind.UWB_RANGE:
            value, sigma = float(msg.range), float(msg.range_error)
            if not (math.isfinite(value) and math.isfinite(sigma) and value >= 0.0 and sigma > 0.0):
                raise DataError(f"{what} has range {value} and error {sigma}")
            measurement, info, keys = np.array([value]), np.eye(1) / sigma**2, (a, b)
        else:
            measurement = _pose(msg.pose, what)[:3, 3].copy()
            info, keys = _information(cov[3:, 3:], what), (a, b)
            if kind == EdgeKind.LANDMARK:
                source = ARTIFACT_PREFIX + self._labels.get(b, "")
        # A LAMP edge has no time: it takes its (first) pose node's, else its message's.
        edge = Edge(kind, keys, measurement, info, 0, self._stamps.get(keys[0], stamp), source)
        return self._indexed(edge)

    def _indexed(self, edge: Edge) -> Edge:
        """Give a parallel measurement its own index; a repeat keeps the index it had."""
        seen = self._seen.setdefault((edge.kind, edge.keys), [])
        for index, earlier in enumerate(seen):
            if Edge(edge.kind, edge.keys, edge.measurement, edge.information, index).same_as(earlier):
                return earlier
        out = Edge(
            edge.kind, edge.keys, edge.measurement, edge.information, len(seen), edge.stamp, edge.source
        )
        seen.append(out)
        return out

    def scan(self, robot: str, msg: Any) -> KeyedScan:
        """The KeyedScan of one LAMP ``KeyedScan`` message (its points in the node's frame)."""
        cloud = msg.scan
        stamp = cloud.header.stamp.sec + cloud.header.stamp.nanosec * 1e-9
        return KeyedScan(
            robot, int(msg.key), stamp, np.asarray(decode_cloud(robot, stamp, cloud).points, dtype=float)
        )


def read_lamp_bag(
    path: BagPaths, report: BagReport | None = None, decoder: LampDecoder | None = None
) -> Iterator[tuple[float, GraphUpdate | KeyedScan]]:
    """Yield each LAMP graph and keyed scan of a bag with its record time (s), in time order.

    Messages are deserialised with the bag's own definitions when it carries them (LAMP's
    otherwise). Other topics, undecodable messages and bad nodes or edges are counted in ``report``.
    """
    report = report if report is not None else BagReport()
    decoder = decoder if decoder is not None else LampDecoder()
    with open_bags(path) as reader:
        wanted = []
        for c in reader.connections:
            if c.msgtype in (GRAPH_TYPE, SCAN_TYPE) and lamp_robot(c.topic):
                wanted.append(c)
            else:
                report.skipped[f"{c.topic}: type {c.msgtype} not used"] += c.msgcount
        if not wanted:
            return
        fallback = lamp_typestore()
        for connection, stamp_ns, raw in reader.messages(connections=wanted):
            robot = lamp_robot(connection.topic)
            try:
                msg = _deserialize(reader, fallback, raw, connection)
                item: GraphUpdate | KeyedScan = (
                    decoder.graph(robot, msg)
                    if connection.msgtype == GRAPH_TYPE
                    else decoder.scan(robot, msg)
                )
            except Exception as err:  # rosbags raises several types for a truncated record
                report.skipped[f"{connection.topic}: undecodable ({type(err).__name__})"] += 1
                continue
            report.decoded[connection.topic] += 1
            yield stamp_ns * 1e-9, item
        report.skipped.update(decoder.rejected)
        decoder.rejected.clear()


def _deserialize(reader: Any, fallback: Any, raw: bytes, connection: Any) -> Any:
    """A message by the bag's own definition, or by LAMP's when the bag has none."""
    try:
        return reader.deserialize(raw, connection)
    except KeyError:  # the type is in neither the bag nor openlamp's store
        if reader.is_cdr(connection):
            return fallback.deserialize_cdr(raw, connection.msgtype)
        return fallback.deserialize_ros1(raw, connection.msgtype)


# ------------------------------------------------------------------------------------------ encode
def _as_matrix(estimate: Any) -> FloatArray:
    if isinstance(estimate, gtsam.Pose3):
        return pose_to_matrix(estimate)
    T = np.eye(4)
    T[:3, 3] = np.asarray(estimate, dtype=float).reshape(3)
    return T


def encode_graph(store: Any, update: GraphUpdate, labels: dict[int, str]) -> tuple[Any, int]:
    """A LAMP ``PoseGraph`` of an update (``lamp_typestore``'s types), and how many edges had no LAMP type.

    ``labels`` maps landmark keys to their class (filled from the artifact edges as they pass).
    """
    types = store.types
    inc = update.increment
    edges, skipped = [], 0
    for edge in inc.edges:
        if edge.kind == EdgeKind.LANDMARK and edge.source.startswith(ARTIFACT_PREFIX):
            labels.setdefault(edge.keys[1], edge.source[len(ARTIFACT_PREFIX) :])
        msg = _edge_msg(store, edge)
        if msg is None:
            skipped += 1
        else:
            edges.append(msg)
    nodes = [
        types["pose_graph_msgs/msg/PoseGraphNode"](
            header_msg(store, node.stamp if node.stamp is not None else update.stamp, ""),
            node.key,
            labels.get(node.key, "") if is_landmark(node.key) else "odom_node",
            pose_msg(store, _as_matrix(node.estimate)),
            np.zeros(36),
        )
        for node in inc.nodes
    ]
    return types[GRAPH_TYPE](header_msg(store, update.stamp, ""), True, nodes, edges), skipped


def _edge_msg(store: Any, edge: Edge) -> Any | None:
    lamp_type = TYPE_OF_KIND.get(edge.kind)
    if lamp_type is None:
        return None
    T: FloatArray = np.eye(4)
    cov: FloatArray = np.zeros((6, 6))
    value, error = 0.0, 0.0
    a = edge.keys[0]
    b = edge.keys[-1]
    if edge.kind in (EdgeKind.ODOMETRY, EdgeKind.LOOP_CLOSURE, EdgeKind.PRIOR):
        T, cov = _as_matrix(edge.measurement), np.asarray(np.linalg.inv(edge.information), dtype=float)
    elif edge.kind == EdgeKind.ATTITUDE:
        T[:3, 3] = -np.asarray(edge.measurement, dtype=float)
        cov[0, 0] = float(np.sqrt(1.0 / np.max(np.diag(edge.information))))
    elif edge.kind == EdgeKind.UWB_RANGE:
        value = float(np.asarray(edge.measurement, dtype=float).reshape(-1)[0])
        error = float(np.sqrt(1.0 / edge.information[0, 0]))
    else:
        T = _as_matrix(edge.measurement)
        cov[:3, :3] = np.eye(3) * UNKNOWN_ROTATION_SIGMA**2
        cov[3:, 3:] = np.linalg.inv(edge.information)
    return store.types["pose_graph_msgs/msg/PoseGraphEdge"](
        a, b, lamp_type, pose_msg(store, T), cov.reshape(36), value, error
    )


def encode_scan(store: Any, scan: KeyedScan) -> Any:
    """A LAMP ``KeyedScan`` of an openlamp keyed scan (float32 x, y, z)."""
    types = store.types
    points = np.ascontiguousarray(np.asarray(scan.points, dtype="<f4").reshape(-1, 3))
    field_type = types["sensor_msgs/msg/PointField"]
    fields = [field_type(name, 4 * i, 7, 1) for i, name in enumerate("xyz")]
    cloud = types["sensor_msgs/msg/PointCloud2"](
        header_msg(store, scan.stamp, ""),
        1,
        len(points),
        fields,
        False,
        12,
        12 * len(points),
        np.frombuffer(points.tobytes(), dtype=np.uint8),
        True,
    )
    return types[SCAN_TYPE](scan.key, cloud)
