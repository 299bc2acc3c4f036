"""``results.mcap``: a run's results as standard ROS 2 messages in one MCAP file, for Foxglove and RViz.

Every message is in one fixed frame, ``map`` (the frame of ``trajectories/*.tum``, ``map.ply`` and
``artifacts.csv``), so no transform is needed to show them together. Each topic holds one message,
stamped (log time and header) at the mission's end in mission time; a path's poses keep their nodes'
own stamps. The topics (``TOPIC_TYPES``):

- ``/<robot>/path`` (``nav_msgs/msg/Path``): the optimised trajectory, one pose per node;
- ``/<robot>/odometry_path`` (``nav_msgs/msg/Path``): the robot's fused odometry, when known;
- ``/map`` (``sensor_msgs/msg/PointCloud2``): the fused map, ``x y z`` (float32) and ``robot`` (uint8,
  the robot's index as in ``map.ply``), when there is one;
- ``/artifacts`` (``visualization_msgs/msg/MarkerArray``): a sphere (namespace ``artifacts``) and a
  text label ``<class> <id>`` (namespace ``artifact_labels``) per artifact, marker id its row;
- ``/loop_closures`` (``visualization_msgs/msg/MarkerArray``): LINE_LIST markers between the two nodes
  of each closure, namespaces ``accepted/inter``, ``accepted/intra`` (green), ``rejected/inter`` and
  ``rejected/intra`` (red); inter-robot lines are the wider.
"""

from __future__ import annotations

import shutil
import tempfile
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.io.ros import BagWriter
from openlamp.io.ros_codec import cloud2_msg, header_msg, point_msg, pose_msg

FILENAME = "results.mcap"
FRAME = "map"

PATH_TYPE = "nav_msgs/msg/Path"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
MARKERS_TYPE = "visualization_msgs/msg/MarkerArray"

TOPIC_TYPES = {
    "/<robot>/path": PATH_TYPE,
    "/<robot>/odometry_path": PATH_TYPE,
    "/map": CLOUD_TYPE,
    "/artifacts": MARKERS_TYPE,
    "/loop_closures": MARKERS_TYPE,
}
"""Every topic of a results file and its type."""

NOT_A_RECORDING = (
    "a run's results file (paths, map, artifacts and closures, as lamp run writes them into "
    "OUT/results.mcap), not a recording: open it in Foxglove or RViz"
)


def is_results_bag(topics: Mapping[str, tuple[str, int]]) -> bool:
    """Whether a bag's topics (``io.ros.bag_topics``: type and count each) are those of a results file."""

    def known(topic: str, msgtype: str) -> bool:
        parts = topic.split("/")
        if len(parts) == 3 and parts[0] == "" and parts[2] in ("path", "odometry_path"):
            return msgtype == PATH_TYPE
        return TOPIC_TYPES.get(topic) == msgtype

    return bool(topics) and all(known(topic, msgtype) for topic, (msgtype, _) in topics.items())


_ARTIFACT_M = 1.0
"""Diameter of an artifact's sphere: big enough to find in a map of 0.2 m voxels."""
_LINE_M = {"inter": 0.15, "intra": 0.08}
_COLOURS = {True: (0.1, 0.8, 0.2, 1.0), False: (0.9, 0.1, 0.1, 1.0)}


@dataclass(frozen=True)
class ArtifactMark:
    """A reported artifact as drawn: its id (``A3``), class and position in the map."""

    id: str
    label: str
    position: FloatArray


@dataclass(frozen=True)
class ClosureLine:
    """A loop closure as drawn: the positions of its two nodes, its verdict and kind (inter, intra)."""

    a: FloatArray
    b: FloatArray
    accepted: bool
    kind: str


@dataclass
class Results:
    """What a results file shows; ``end_s`` is the mission's end (mission time, seconds)."""

    end_s: float
    paths: Mapping[str, Trajectory] = field(default_factory=dict)
    odometry_paths: Mapping[str, Trajectory] = field(default_factory=dict)
    map_xyz: FloatArray | None = field(default_factory=lambda: np.zeros((0, 3)))
    """The map's points (None: no map, no ``/map`` topic; a robots-only run has none)."""
    map_robot: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.uint8))
    artifacts: Sequence[ArtifactMark] = ()
    closures: Sequence[ClosureLine] = ()


def write_results_mcap(target: str | Path, results: Results) -> Counter[str]:
    """Write ``results`` as one MCAP file at ``target``; return the messages written per topic.

    rosbags writes a rosbag2 folder: it is written in a temporary folder beside ``target`` and its
    one MCAP file moved into place, so no partial file is ever at ``target``.
    """
    target = Path(target)
    _check(results)
    with tempfile.TemporaryDirectory(prefix=".results-mcap-", dir=target.parent) as spare:
        bag = Path(spare) / "results"
        with BagWriter(bag) as writer:
            for robot, trajectory in sorted(results.paths.items()):
                writer.write_ros(
                    f"/{robot}/path", PATH_TYPE, results.end_s, _path(writer.store, trajectory, results.end_s)
                )
            for robot, trajectory in sorted(results.odometry_paths.items()):
                message = _path(writer.store, trajectory, results.end_s)
                writer.write_ros(f"/{robot}/odometry_path", PATH_TYPE, results.end_s, message)
            if results.map_xyz is not None:
                cloud = _cloud(writer.store, results.map_xyz, results.map_robot, results.end_s)
                writer.write_ros("/map", CLOUD_TYPE, results.end_s, cloud)
            markers = _artifact_markers(writer.store, results.artifacts, results.end_s)
            writer.write_ros("/artifacts", MARKERS_TYPE, results.end_s, markers)
            lines = _closure_markers(writer.store, results.closures, results.end_s)
            writer.write_ros("/loop_closures", MARKERS_TYPE, results.end_s, lines)
        (written,) = bag.glob("*.mcap")
        shutil.move(written, target)
    return writer.counts


def _check(results: Results) -> None:
    """Raise DataError for results no viewer could show: non-finite numbers, a map of mismatched columns."""
    xyz = np.zeros((0, 3)) if results.map_xyz is None else np.asarray(results.map_xyz, float).reshape(-1, 3)
    if results.map_xyz is not None and len(xyz) != len(results.map_robot):
        raise DataError(f"the map has {len(xyz)} points but {len(results.map_robot)} robot indices")
    if not np.isfinite(results.end_s) or not np.all(np.isfinite(xyz)):
        raise DataError("the results hold a non-finite stamp or map point")


def _path(store: Any, trajectory: Trajectory, end_s: float) -> Any:
    """A nav_msgs/Path of a trajectory's poses, each stamped with its node's stamp."""
    types = store.types
    poses = [
        types["geometry_msgs/msg/PoseStamped"](
            header=header_msg(store, float(t), FRAME), pose=pose_msg(store, T)
        )
        for t, T in zip(trajectory.stamps, trajectory.poses, strict=True)
    ]
    return types[PATH_TYPE](header=header_msg(store, end_s, FRAME), poses=poses)


def _cloud(store: Any, xyz: FloatArray, robot: np.ndarray, end_s: float) -> Any:
    """A PointCloud2 of x, y, z (float32) and robot (uint8), 16 bytes a point so the floats stay aligned."""
    layout = np.dtype(
        {
            "names": ["x", "y", "z", "robot"],
            "formats": ["<f4", "<f4", "<f4", "u1"],
            "offsets": [0, 4, 8, 12],
            "itemsize": 16,
        }
    )
    points = np.zeros(len(xyz), dtype=layout)
    for i, axis in enumerate("xyz"):
        points[axis] = xyz[:, i]
    points["robot"] = robot
    return cloud2_msg(store, header_msg(store, end_s, FRAME), points, CLOUD_TYPE)


def _marker(store: Any, end_s: float, namespace: str, index: int, kind: int, **values: Any) -> Any:
    """A visualization_msgs/Marker in the map frame that stays until replaced (no lifetime)."""
    types = store.types
    marker = types["visualization_msgs/msg/Marker"]
    defaults: dict[str, Any] = {
        "pose": pose_msg(store, np.eye(4)),
        "scale": types["geometry_msgs/msg/Vector3"](x=1.0, y=1.0, z=1.0),
        "color": _colour(store, (1.0, 1.0, 1.0, 1.0)),
        "points": [],
        "text": "",
    }
    defaults.update(values)
    return marker(
        header=header_msg(store, end_s, FRAME),
        ns=namespace,
        id=index,
        type=kind,
        action=marker.ADD,
        lifetime=types["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
        frame_locked=False,
        colors=[],
        texture_resource="",
        texture=types["sensor_msgs/msg/CompressedImage"](
            header=header_msg(store, end_s, FRAME), format="", data=np.zeros(0, dtype=np.uint8)
        ),
        uv_coordinates=[],
        mesh_resource="",
        mesh_file=types["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8)),
        mesh_use_embedded_materials=False,
        **defaults,
    )


def _colour(store: Any, rgba: tuple[float, float, float, float]) -> Any:
    r, g, b, a = rgba
    return store.types["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a)


def _at(position: FloatArray, lift_m: float = 0.0) -> FloatArray:
    """The pose of a marker at ``position``, raised by ``lift_m``."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(position, dtype=float)
    T[2, 3] += lift_m
    return T


def _artifact_markers(store: Any, artifacts: Sequence[ArtifactMark], end_s: float) -> Any:
    """A sphere and a text label (``<class> <id>``) above it per artifact."""
    types = store.types
    marker = types["visualization_msgs/msg/Marker"]
    vector = types["geometry_msgs/msg/Vector3"]
    markers = []
    for index, artifact in enumerate(artifacts):
        markers.append(
            _marker(
                store,
                end_s,
                "artifacts",
                index,
                marker.SPHERE,
                pose=pose_msg(store, _at(artifact.position)),
                scale=vector(x=_ARTIFACT_M, y=_ARTIFACT_M, z=_ARTIFACT_M),
                color=_colour(store, (1.0, 0.55, 0.0, 0.9)),
            )
        )
        markers.append(
            _marker(
                store,
                end_s,
                "artifact_labels",
                index,
                marker.TEXT_VIEW_FACING,
                pose=pose_msg(store, _at(artifact.position, _ARTIFACT_M)),
                scale=vector(x=0.0, y=0.0, z=0.6),  # a text marker's height is its scale.z alone
                text=f"{artifact.label} {artifact.id}",
            )
        )
    return types[MARKERS_TYPE](markers=markers)


def _closure_markers(store: Any, closures: Sequence[ClosureLine], end_s: float) -> Any:
    """One LINE_LIST per verdict and kind present, two points a closure."""
    types = store.types
    marker = types["visualization_msgs/msg/Marker"]
    markers = []
    for index, (accepted, kind) in enumerate(
        (verdict, kind) for verdict in (True, False) for kind in ("inter", "intra")
    ):
        mine = [c for c in closures if c.accepted == accepted and c.kind == kind]
        if not mine:  # RViz warns about a line list without points
            continue
        width = _LINE_M[kind]
        markers.append(
            _marker(
                store,
                end_s,
                f"{'accepted' if accepted else 'rejected'}/{kind}",
                index,
                marker.LINE_LIST,
                scale=types["geometry_msgs/msg/Vector3"](x=width, y=0.0, z=0.0),
                color=_colour(store, _COLOURS[accepted]),
                points=[point_msg(store, p) for c in mine for p in (c.a, c.b)],
            )
        )
    return types[MARKERS_TYPE](markers=markers)
