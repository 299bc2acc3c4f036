"""The one codec between openlamp messages and ROS messages, and ROS 1 / ROS 2 bag reading and writing.

Standard ROS 2 types are used wherever one exists (``sensor_msgs/PointCloud2``, ``sensor_msgs/Imu``,
``nav_msgs/Odometry``, ``geometry_msgs/PoseWithCovarianceStamped``, ``geometry_msgs/PointStamped``);
the rest are ``openlamp_msgs`` types whose definitions are below and are stored in every bag written,
so any rosbags reader, Foxglove or rerun can decode them without our code.

Topics are ``/<robot>/<name>`` (see ``TOPICS``). ROS pose covariances put translation first; ours
put rotation first (GTSAM's order), and the conversion happens here only. An odometry message's pose
covariance is the covariance of the increment since the previous message of the same source (the
drift it adds), not of the absolute pose, which grows without bound and says nothing about one step.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from typing import Any

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.messages import (
    ODOMETRY_SOURCES,
    ArtifactDetection,
    FiducialObservation,
    Imu,
    LoopSeed,
    Odometry,
    OdometrySource,
    PointCloud,
    SensorMessage,
    TotalStationFix,
    UwbDrop,
    UwbRange,
)
from openlamp.errors import DataError

MSG_DEFINITIONS = {
    "openlamp_msgs/msg/ArtifactDetection": """\
# An object of interest seen by the robot; the position is in header.frame_id (the base frame).
std_msgs/Header header
string label
float64 confidence
geometry_msgs/Point position
float64[9] covariance
""",
    "openlamp_msgs/msg/UwbRange": """\
# A range from the robot's UWB antenna to a beacon, with its standard deviation.
std_msgs/Header header
string beacon_id
float64 range
float64 sigma
""",
    "openlamp_msgs/msg/UwbDrop": """\
# The robot dropped a beacon; it lies at position in header.frame_id (the base frame).
std_msgs/Header header
string beacon_id
geometry_msgs/Point position
""",
    "openlamp_msgs/msg/LoopSeed": """\
# A place recogniser's claim that the robot at header.stamp sees the place other_robot saw at other_stamp.
std_msgs/Header header
string other_robot
builtin_interfaces/Time other_stamp
float64 score
""",
}


TOPICS = {
    "points": "sensor_msgs/msg/PointCloud2",
    "imu": "sensor_msgs/msg/Imu",
    "odometry/lidar": "nav_msgs/msg/Odometry",
    "odometry/visual": "nav_msgs/msg/Odometry",
    "odometry/wheel": "nav_msgs/msg/Odometry",
    "artifacts": "openlamp_msgs/msg/ArtifactDetection",
    "uwb/ranges": "openlamp_msgs/msg/UwbRange",
    "uwb/drops": "openlamp_msgs/msg/UwbDrop",
    "fiducial": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "total_station": "geometry_msgs/msg/PointStamped",
    "loop_seeds": "openlamp_msgs/msg/LoopSeed",
}
"""Topic names under ``/<robot>/`` and their message types."""


USED_TYPES = frozenset(TOPICS.values())
"""Every message type openlamp reads from a mission topic (the rest of a bag is counted and skipped)."""


# ROS (x, y, z, rx, ry, rz) index of each GTSAM (rx, ry, rz, x, y, z) index; the permutation is its
# own inverse, so one flat index reorders a 6x6 matrix either way.
_ROS_OF_GTSAM = np.array([3, 4, 5, 0, 1, 2])


_REORDER = (_ROS_OF_GTSAM[:, None] * 6 + _ROS_OF_GTSAM[None, :]).reshape(36)


_CLOUD_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "ring", "time"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
        "offsets": [0, 4, 8, 12, 16, 18],
        "itemsize": 22,
    }
)


def typestore() -> Any:
    """Return a ROS 2 (Humble) typestore with the openlamp message types registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    for name, text in MSG_DEFINITIONS.items():
        store.register(get_types_from_msg(text, name))
    return store


def topic_of(message: SensorMessage) -> str:
    """Return the topic a message is written to."""
    name = {
        PointCloud: "points",
        Imu: "imu",
        ArtifactDetection: "artifacts",
        UwbRange: "uwb/ranges",
        UwbDrop: "uwb/drops",
        FiducialObservation: "fiducial",
        TotalStationFix: "total_station",
        LoopSeed: "loop_seeds",
    }.get(type(message))
    if isinstance(message, Odometry):
        name = f"odometry/{message.source}"
    if name is None:
        raise DataError(f"no ROS topic for a {type(message).__name__}")
    return f"/{message.robot}/{name}"


def stamp_ns(stamp: float) -> int:
    """Return a stamp in seconds as integer nanoseconds (what bags store)."""
    return round(stamp * 1e9)


def _time(store: Any, stamp: float) -> Any:
    ns = stamp_ns(stamp)
    return store.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(store: Any, stamp: float, frame_id: str) -> Any:
    return store.types["std_msgs/msg/Header"](stamp=_time(store, stamp), frame_id=frame_id)


def _seconds(time: Any) -> float:
    return float(time.sec) + 1e-9 * float(time.nanosec)


def quat_xyzw(R: FloatArray) -> tuple[float, float, float, float]:
    """Return the unit quaternion (x, y, z, w, w >= 0) of a rotation matrix (Shepperd's method).

    Written out for one matrix because the codec converts one pose per message, and scipy's
    batched conversion costs over 100 us per call.
    """
    m = [[float(v) for v in row] for row in R[:3, :3]]
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0.0:
        s = 2.0 * (trace + 1.0) ** 0.5
        q = ((m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s, 0.25 * s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * (1.0 + m[0][0] - m[1][1] - m[2][2]) ** 0.5
        q = (0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s, (m[2][1] - m[1][2]) / s)
    elif m[1][1] > m[2][2]:
        s = 2.0 * (1.0 + m[1][1] - m[0][0] - m[2][2]) ** 0.5
        q = ((m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s, (m[0][2] - m[2][0]) / s)
    else:
        s = 2.0 * (1.0 + m[2][2] - m[0][0] - m[1][1]) ** 0.5
        q = ((m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s, (m[1][0] - m[0][1]) / s)
    norm = sum(v * v for v in q) ** 0.5
    sign = -1.0 if q[3] < 0 else 1.0
    x, y, z, w = (sign * v / norm for v in q)
    return x, y, z, w


def _pose_msg(store: Any, T: FloatArray) -> Any:
    x, y, z, w = quat_xyzw(T)
    types = store.types
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=types["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w)),
    )


def _pose_matrix(pose: Any) -> FloatArray:
    return transform_matrix(pose.position, pose.orientation)


def transform_matrix(position: Any, q: Any) -> FloatArray:
    """The 4x4 of a ROS position (or translation) and quaternion; a zero quaternion is a DataError."""
    from scipy.spatial.transform import Rotation

    quat = np.array([q.x, q.y, q.z, q.w], dtype=float)
    if not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 1e-9:
        raise DataError("a pose has a zero or non-finite quaternion")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat / np.linalg.norm(quat)).as_matrix()
    T[:3, 3] = [position.x, position.y, position.z]
    return T


def covariance_to_ros(covariance: FloatArray) -> np.ndarray:
    """Reorder a GTSAM-order 6x6 covariance to ROS order, flattened to 36 values."""
    return np.asarray(np.asarray(covariance, dtype=float).reshape(36)[_REORDER], dtype=float)


def covariance_from_ros(values: Iterable[float]) -> FloatArray:
    """Reorder a ROS-order 36-value covariance to a GTSAM-order 6x6 matrix."""
    ros = np.asarray(values, dtype=float).reshape(36)
    return np.asarray(ros[_REORDER].reshape(6, 6), dtype=float)


def _point(store: Any, p: FloatArray) -> Any:
    return store.types["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))


def header_msg(store: Any, stamp: float, frame_id: str) -> Any:
    """A ``std_msgs/Header`` at ``stamp`` (seconds) in ``frame_id``, for writers of other messages."""
    return _header(store, stamp, frame_id)


def pose_msg(store: Any, T: FloatArray) -> Any:
    """A ``geometry_msgs/Pose`` of a 4x4 pose, for writers of other messages."""
    return _pose_msg(store, T)


def decode_cloud(robot: str, stamp: float, msg: Any) -> PointCloud:
    """A PointCloud2 of any layout as openlamp's PointCloud, for readers of other messages that hold one."""
    return _decode_cloud(robot, stamp, msg)


def point_msg(store: Any, p: FloatArray) -> Any:
    """A ``geometry_msgs/Point`` of a 3-vector, for writers of other messages."""
    return _point(store, p)


def _xyz(point: Any) -> FloatArray:
    return np.array([point.x, point.y, point.z], dtype=float)


def encode(store: Any, message: SensorMessage) -> tuple[str, str, Any]:
    """Return (topic, ROS type name, ROS message object) for an openlamp message."""
    topic = topic_of(message)
    msgtype = TOPICS[topic.split("/", 2)[2]]
    types = store.types
    base = f"{message.robot}/base_link"
    if isinstance(message, PointCloud):
        msg = _cloud_msg(store, message, msgtype)
    elif isinstance(message, Imu):
        msg = _imu_msg(store, message, msgtype)
    elif isinstance(message, Odometry):
        msg = _odometry_msg(store, message, msgtype)
    elif isinstance(message, ArtifactDetection):
        msg = types[msgtype](
            header=_header(store, message.stamp, base),
            label=message.label,
            confidence=float(message.confidence),
            position=_point(store, message.position_base),
            covariance=np.asarray(message.covariance, dtype=float).reshape(9),
        )
    elif isinstance(message, UwbRange):
        msg = types[msgtype](
            header=_header(store, message.stamp, f"{message.robot}/uwb"),
            beacon_id=message.beacon_id,
            range=float(message.range_m),
            sigma=float(message.sigma_m),
        )
    elif isinstance(message, UwbDrop):
        msg = types[msgtype](
            header=_header(store, message.stamp, base),
            beacon_id=message.beacon_id,
            position=_point(store, message.position_base),
        )
    elif isinstance(message, FiducialObservation):
        msg = types[msgtype](
            header=_header(store, message.stamp, "world"),
            pose=types["geometry_msgs/msg/PoseWithCovariance"](
                pose=_pose_msg(store, message.T_world_base), covariance=covariance_to_ros(message.covariance)
            ),
        )
    elif isinstance(message, TotalStationFix):
        msg = types[msgtype](
            header=_header(store, message.stamp, "world"), point=_point(store, message.position)
        )
    else:  # LoopSeed
        msg = types[msgtype](
            header=_header(store, message.stamp, base),
            other_robot=message.other_robot,
            other_stamp=_time(store, message.other_stamp),
            score=float(message.score),
        )
    return topic, msgtype, msg


def _cloud_msg(store: Any, message: PointCloud, msgtype: str) -> Any:
    """A PointCloud2 of x, y, z, intensity (float32), ring (uint16) and time (float32, seconds)."""
    cloud = np.zeros(len(message.points), dtype=_CLOUD_DTYPE)
    for i, axis in enumerate("xyz"):
        cloud[axis] = message.points[:, i]
    cloud["intensity"], cloud["ring"], cloud["time"] = message.intensity, message.ring, message.time_s
    return cloud2_msg(store, _header(store, message.stamp, f"{message.robot}/lidar"), cloud, msgtype)


CLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"

_FIELD_TYPES = {
    "f4": "FLOAT32",
    "f8": "FLOAT64",
    "u1": "UINT8",
    "u2": "UINT16",
    "u4": "UINT32",
    "i4": "INT32",
}
"""PointField datatypes of the numpy field kinds openlamp writes."""


def cloud2_msg(store: Any, header: Any, points: np.ndarray, msgtype: str = CLOUD2_TYPE) -> Any:
    """A PointCloud2 of a structured little-endian array: one PointField per field of its dtype."""
    types = store.types
    field_type = types["sensor_msgs/msg/PointField"]
    layout = points.dtype
    fields = [
        field_type(
            name=name, offset=offset, datatype=getattr(field_type, _FIELD_TYPES[kind.str[1:]]), count=1
        )
        for name, (kind, offset, *_) in (layout.fields or {}).items()
    ]
    return types[msgtype](
        header=header,
        height=1,
        width=len(points),
        fields=fields,
        is_bigendian=False,
        point_step=layout.itemsize,
        row_step=layout.itemsize * len(points),
        data=np.frombuffer(points.tobytes(), dtype=np.uint8),
        is_dense=True,
    )


def _imu_msg(store: Any, message: Imu, msgtype: str) -> Any:
    """A sensor_msgs/Imu with rates and specific force, and no orientation estimate."""
    types = store.types
    base = f"{message.robot}/base_link"
    vec = types["geometry_msgs/msg/Vector3"]
    unknown = np.zeros(9)
    unknown[0] = -1.0  # ROS: no orientation estimate
    return types[msgtype](
        header=_header(store, message.stamp, base),
        orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=unknown,
        angular_velocity=vec(x=float(message.gyro[0]), y=float(message.gyro[1]), z=float(message.gyro[2])),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=vec(
            x=float(message.accel[0]), y=float(message.accel[1]), z=float(message.accel[2])
        ),
        linear_acceleration_covariance=np.zeros(9),
    )


def _odometry_msg(store: Any, message: Odometry, msgtype: str) -> Any:
    """A nav_msgs/Odometry in the source's own odom frame, its covariance that of the increment."""
    types = store.types
    base = f"{message.robot}/base_link"
    vec = types["geometry_msgs/msg/Vector3"]
    zero = vec(x=0.0, y=0.0, z=0.0)
    return types[msgtype](
        header=_header(store, message.stamp, f"{message.robot}/odom_{message.source}"),
        child_frame_id=base,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose_msg(store, message.T_odom_base), covariance=covariance_to_ros(message.covariance)
        ),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](
            twist=types["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
        ),
    )


def robot_of_topic(topic: str) -> str:
    """The robot a topic belongs to: its first name under ``/<robot>/...`` ("" for a bare topic)."""
    parts = topic.strip("/").split("/")
    return parts[0] if len(parts) > 1 else ""


def odometry_source(topic: str) -> OdometrySource:
    """Which odometry source a topic carries: its last name when it is one we know, else lidar."""
    last = topic.strip("/").split("/")[-1]
    return next((s for s in ODOMETRY_SOURCES if s == last), "lidar")


def decode(topic: str, msgtype: str, msg: Any) -> SensorMessage | None:
    """Return the openlamp message for a decoded ROS message, or None for a type we do not use."""
    robot = robot_of_topic(topic)
    stamp = _seconds(msg.header.stamp) if hasattr(msg, "header") else 0.0
    if msgtype == "sensor_msgs/msg/PointCloud2":
        return _decode_cloud(robot, stamp, msg)
    if msgtype == "sensor_msgs/msg/Imu":
        a, w = msg.linear_acceleration, msg.angular_velocity
        return Imu(robot, stamp, np.array([w.x, w.y, w.z], float), np.array([a.x, a.y, a.z], float))
    if msgtype == "nav_msgs/msg/Odometry":
        return Odometry(
            robot,
            stamp,
            odometry_source(topic),
            _pose_matrix(msg.pose.pose),
            covariance_from_ros(msg.pose.covariance),
        )
    if msgtype == "openlamp_msgs/msg/ArtifactDetection":
        cov = np.asarray(msg.covariance, dtype=float).reshape(3, 3)
        return ArtifactDetection(robot, stamp, msg.label, _xyz(msg.position), cov, float(msg.confidence))
    if msgtype == "openlamp_msgs/msg/UwbRange":
        return UwbRange(robot, stamp, msg.beacon_id, float(msg.range), float(msg.sigma))
    if msgtype == "openlamp_msgs/msg/UwbDrop":
        return UwbDrop(robot, stamp, msg.beacon_id, _xyz(msg.position))
    if msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return FiducialObservation(
            robot, stamp, _pose_matrix(msg.pose.pose), covariance_from_ros(msg.pose.covariance)
        )
    if msgtype == "geometry_msgs/msg/PointStamped":
        return TotalStationFix(robot, stamp, _xyz(msg.point))
    if msgtype == "openlamp_msgs/msg/LoopSeed":
        return LoopSeed(robot, stamp, msg.other_robot, _seconds(msg.other_stamp), float(msg.score))
    return None


_RING_FIELDS = ("ring", "laser_id", "channel", "line")
"""The names drivers give a point's beam: Velodyne and Ouster ``ring``, Luminar ``laser_id``, others
``channel``, Livox ``line`` (the first present is read)."""
_TIME_FIELDS = ("time", "t", "offset_time", "timestamp", "time_sec", "time_nsec")
"""The names drivers give a point's firing time (see ``_point_times``)."""
_ABSOLUTE_S = 1e6
"""A time field above this many seconds is a clock reading (since 1970), not an offset in the sweep."""


def _point_times(cloud: np.ndarray, wanted: list[str], stamp: float, count: int) -> np.ndarray:
    """Each point's firing time in seconds after the message's stamp (float32; 0 where none is given).

    Drivers differ: Velodyne ``time`` (float seconds from the sweep's start), Ouster ``t`` and Livox
    ``offset_time`` (integer nanoseconds from it), Hesai ``timestamp`` (float seconds since 1970),
    Luminar ``time_sec`` and ``time_nsec`` (since 1970). A clock reading is turned into an offset from
    the stamp, so a sweep stamped at its end has negative offsets.
    """
    if "time_sec" in wanted and "time_nsec" in wanted:
        seconds = cloud["time_sec"].astype(np.float64) - math.floor(stamp)
        offset = seconds + 1e-9 * cloud["time_nsec"].astype(np.float64) - (stamp - math.floor(stamp))
        return offset.astype(np.float32)
    for name, scale in (("time", 1.0), ("t", 1e-9), ("offset_time", 1e-9), ("timestamp", 1.0)):
        if name not in wanted:
            continue
        values = cloud[name].astype(np.float64) * scale
        if len(values) and float(np.nanmax(np.abs(values))) > _ABSOLUTE_S:
            values = values - stamp  # a clock reading, not an offset
        return values.astype(np.float32)
    return np.zeros(count, np.float32)


def _decode_cloud(robot: str, stamp: float, msg: Any) -> PointCloud:
    """Read x, y, z (and intensity, ring, time when present) from any PointCloud2 layout."""
    if msg.is_bigendian:
        raise DataError("big-endian PointCloud2 is not supported")
    kinds = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
    fields = {f.name: f for f in msg.fields}
    if not {"x", "y", "z"} <= set(fields):
        raise DataError(f"a PointCloud2 on /{robot} has no x, y, z fields")
    wanted = [n for n in ("x", "y", "z", "intensity", *_RING_FIELDS, *_TIME_FIELDS) if n in fields]
    dtype = np.dtype(
        {
            "names": wanted,
            "formats": ["<" + kinds[fields[n].datatype] for n in wanted],
            "offsets": [fields[n].offset for n in wanted],
            "itemsize": msg.point_step,
        }
    )
    count = msg.width * msg.height
    data = np.asarray(msg.data, dtype=np.uint8)
    row_step = max(int(msg.row_step), msg.width * msg.point_step)
    needed = (msg.height - 1) * row_step + msg.width * msg.point_step if msg.height else 0
    if data.size < needed:
        raise DataError(f"a PointCloud2 on /{robot} holds {data.size} bytes for {count} points")
    if msg.height <= 1 or row_step == msg.width * msg.point_step:  # no padding: the rows as they lie
        cloud = np.frombuffer(data[: count * msg.point_step].tobytes(), dtype=dtype)
    else:  # rows of an organised cloud may be padded: read each row from its own start
        rows = [
            data[h * row_step : h * row_step + msg.width * msg.point_step].tobytes()
            for h in range(msg.height)
        ]
        cloud = np.frombuffer(b"".join(rows), dtype=dtype)
    points = np.empty((count, 3), np.float32)
    for column, axis in enumerate("xyz"):  # into their place once, whatever the fields' types
        points[:, column] = cloud[axis]
    intensity = (
        cloud["intensity"].astype(np.float32) if "intensity" in wanted else np.zeros(count, np.float32)
    )
    rings = [n for n in _RING_FIELDS if n in wanted]
    ring = cloud[rings[0]].astype(np.uint16) if rings else np.zeros(count, np.uint16)
    time = _point_times(cloud, wanted, stamp, count)
    # Drivers mark missing returns with NaN. Column by column: a reduction across each row of three
    # was most of the decoding.
    keep = np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])
    if keep.all():
        return PointCloud(robot, stamp, points, intensity, ring, time)
    return PointCloud(robot, stamp, points[keep], intensity[keep], ring[keep], time[keep])


def _cdr_string(out: bytearray, text: str) -> None:
    """Append a CDR string (aligned length, bytes, terminating zero)."""
    while len(out) % 4:
        out.append(0)
    data = text.encode()
    out += struct.pack("<I", len(data) + 1) + data + b"\0"


def _cdr_doubles(out: bytearray, values: Iterable[float]) -> None:
    while len(out) % 8:
        out.append(0)
    array = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype="<f8")
    out += array.tobytes()


def fast_cdr(message: SensorMessage) -> tuple[str, str, bytes] | None:
    """Serialise the two high-rate kinds (IMU, odometry) straight to CDR bytes, or return None.

    They are most of a bag's messages, and building rosbags' message objects for each costs more
    than casting the lidar. The bytes are the same as rosbags' serialiser gives (tested).
    """
    ns = stamp_ns(message.stamp)
    # CDR offsets count from after the 4-byte encapsulation header: keep the body separate.
    body = bytearray(struct.pack("<iI", ns // 1_000_000_000, ns % 1_000_000_000))
    if isinstance(message, Imu):
        _cdr_string(body, f"{message.robot}/base_link")
        unknown = np.zeros(9)
        unknown[0] = -1.0
        _cdr_doubles(
            body,
            np.concatenate(
                [[0.0, 0.0, 0.0, 1.0], unknown, message.gyro, np.zeros(9), message.accel, np.zeros(9)]
            ),
        )
        return topic_of(message), TOPICS["imu"], b"\x00\x01\x00\x00" + bytes(body)
    if isinstance(message, Odometry):
        _cdr_string(body, f"{message.robot}/odom_{message.source}")
        _cdr_string(body, f"{message.robot}/base_link")
        T = message.T_odom_base
        x, y, z, w = quat_xyzw(T)
        pose = [float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), x, y, z, w]
        _cdr_doubles(body, np.concatenate([pose, covariance_to_ros(message.covariance), np.zeros(42)]))
        return topic_of(message), TOPICS[f"odometry/{message.source}"], b"\x00\x01\x00\x00" + bytes(body)
    return None


def _cdr_skip_string(body: bytes | memoryview, pos: int) -> int:
    """The offset just past a CDR string that starts (aligned to 4) at or after ``pos``."""
    pos += -pos % 4
    length: int = struct.unpack_from("<I", body, pos)[0]
    return pos + 4 + length


def _pose_from(values: FloatArray) -> FloatArray:
    """A 4x4 pose from ROS's position and quaternion ``[x, y, z, qx, qy, qz, qw]``."""
    # Scalar arithmetic on one quaternion: numpy's per-call overhead on 4 numbers was 4 of the 10 s
    # one robot of the demo mission took to read its 110 000 messages.
    px, py, pz, x, y, z, w = values[:7].tolist()
    norm2 = x * x + y * y + z * z + w * w
    if not math.isfinite(norm2) or norm2 < 1e-18:
        raise DataError("a pose has a zero or non-finite quaternion")
    s = 2.0 / norm2  # the rotation of q / |q|, without normalising first
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    return np.array(
        [
            [1.0 - yy - zz, xy - wz, xz + wy, px],
            [xy + wz, 1.0 - xx - zz, yz - wx, py],
            [xz - wy, yz + wx, 1.0 - xx - yy, pz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def fast_decode(topic: str, msgtype: str, raw: bytes) -> SensorMessage | None:
    """Decode the two high-rate kinds (IMU, odometry) straight from little-endian CDR, or return None.

    The inverse of ``fast_cdr`` for any ROS 2 writer (frame names of any length): the same message
    ``decode`` gives from rosbags' objects (tested), at a tenth of the cost. Anything else, or bytes
    that do not fit the layout, returns None and takes the general path.
    """
    if raw[:2] != b"\x00\x01" or msgtype not in (TOPICS["imu"], TOPICS["odometry/lidar"]):
        return None
    body = memoryview(raw)[4:]  # CDR alignment counts from after the encapsulation header
    robot = robot_of_topic(topic)
    try:
        sec, nanosec = struct.unpack_from("<iI", body, 0)
        pos = _cdr_skip_string(body, 8)
        if msgtype == TOPICS["odometry/lidar"]:
            pos = _cdr_skip_string(body, pos)
        pos += -pos % 8
        count = 37 if msgtype == TOPICS["imu"] else 43
        values = np.frombuffer(body, dtype="<f8", count=count, offset=pos)
    except (struct.error, ValueError):
        return None
    stamp = sec + nanosec * 1e-9
    if msgtype == TOPICS["imu"]:
        return Imu(robot, stamp, values[13:16].copy(), values[25:28].copy())
    return Odometry(
        robot, stamp, odometry_source(topic), _pose_from(values), covariance_from_ros(values[7:43])
    )
