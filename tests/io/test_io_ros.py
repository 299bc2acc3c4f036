"""The ROS codec and bags: exact round trips of every kind, self-describing bags, bad input, real bags."""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openlamp.core.messages import (
    ArtifactDetection,
    FiducialObservation,
    Imu,
    LoopSeed,
    Odometry,
    PointCloud,
    SensorMessage,
    TotalStationFix,
    UwbDrop,
    UwbRange,
)
from openlamp.errors import ConfigError, DataError
from openlamp.io.ros import (
    BagReport,
    BagWriter,
    bag_robots,
    bag_topics,
    bare_topics,
    frame_ids,
    read_bag,
    static_transforms,
    topic_map,
    transform_between,
)
from openlamp.io.ros_codec import (
    covariance_from_ros,
    covariance_to_ros,
    decode,
    encode,
    fast_cdr,
    fast_decode,
    quat_xyzw,
    stamp_ns,
    typestore,
)
from openlamp.nodes.config import RobotConfig
from openlamp.runs.settings import suggest_settings, suggest_topics

EPOCH = 1_700_000_000.0
POSE_FIELDS = {"T_odom_base", "T_world_base"}
STAMP_FIELDS = {"stamp", "other_stamp"}


def random_pose(rng: np.random.Generator, spread_m: float = 50.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3) * spread_m
    return T


def random_covariance(rng: np.random.Generator, n: int) -> np.ndarray:
    """A full (not diagonal) SPD covariance, so that any mix-up of its entries shows."""
    a = rng.normal(size=(n, n)) * 0.1
    return a @ a.T + np.diag(rng.uniform(1e-4, 1e-2, n))


def sweep(rng: np.random.Generator, robot: str, stamp: float, count: int = 3000) -> PointCloud:
    """A VLP-16-like sweep: 16 rings, firing times over 0.1 s, ranges of a few metres."""
    azimuth = np.sort(rng.uniform(0.0, 2 * np.pi, count))
    ring = rng.integers(0, 16, count).astype(np.uint16)
    elevation = np.radians(-15.0 + 2.0 * ring)
    r = rng.uniform(0.5, 30.0, count)
    points = np.stack(
        [
            r * np.cos(elevation) * np.cos(azimuth),
            r * np.cos(elevation) * np.sin(azimuth),
            r * np.sin(elevation),
        ],
        axis=1,
    ).astype(np.float32)
    intensity = rng.uniform(0.0, 100.0, count).astype(np.float32)
    time_s = (azimuth / (2 * np.pi) * 0.1).astype(np.float32)
    return PointCloud(robot, stamp, points, intensity, ring, time_s)


def every_kind(seed: int = 0) -> list[SensorMessage]:
    """Messages of every kind from two robots, in time order, with stamps that are not round numbers."""
    rng = np.random.default_rng(seed)
    out: list[SensorMessage] = []
    for robot, start in (("alpha", EPOCH + 0.123456789), ("bravo", EPOCH + 30.987654321)):
        out.append(FiducialObservation(robot, start, random_pose(rng), random_covariance(rng, 6)))
        for k in range(40):
            t = start + 0.0005 + 0.010000001 * k
            out.append(Imu(robot, t, rng.normal(0.0, 0.3, 3), rng.normal([0.0, 0.0, 9.81], 0.2)))
        for k, source in enumerate(("lidar", "visual", "wheel")):
            for j in range(3):
                out.append(
                    Odometry(
                        robot,
                        start + 0.1 * j + 0.0013 + 0.001 * k,
                        source,
                        random_pose(rng),
                        random_covariance(rng, 6),
                    )
                )
        out.append(sweep(rng, robot, start + 0.05))
        out.append(
            ArtifactDetection(
                robot, start + 0.2, "backpack", rng.normal(size=3) * 5, random_covariance(rng, 3), 0.87
            )
        )
        out.append(UwbRange(robot, start + 0.25, "beacon_3", 17.234567, 0.05))
        out.append(UwbDrop(robot, start + 0.3, "beacon_3", np.array([0.1, -0.2, -0.5])))
        out.append(TotalStationFix(robot, start + 0.35, rng.normal(size=3) * 20))
        out.append(LoopSeed(robot, start + 0.4, "alpha", EPOCH + 0.000000007, 0.8))
    out.sort(key=lambda m: m.stamp)
    assert len({stamp_ns(m.stamp) for m in out}) == len(out)  # no ties: one time order only
    return out


def assert_same(got: SensorMessage, want: SensorMessage) -> None:
    assert type(got) is type(want)
    for f in dataclasses.fields(want):
        a, b = getattr(got, f.name), getattr(want, f.name)
        if f.name in STAMP_FIELDS:
            assert stamp_ns(a) == stamp_ns(b), f.name
        elif f.name in POSE_FIELDS:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=f.name)
        elif isinstance(b, np.ndarray):
            a = np.asarray(a)
            if b.dtype != np.float64:  # point-cloud fields: the same type and the same bits
                assert a.dtype == b.dtype, f.name
            assert a.shape == b.shape, f.name
            assert a.tobytes() == np.ascontiguousarray(b, dtype=a.dtype).tobytes(), f.name
        else:
            assert a == b, f.name


def write(path: Path, messages: list[SensorMessage]) -> Path:
    with BagWriter(path) as bag:
        for m in messages:
            bag.write(m)
    return path


@pytest.fixture(scope="module")
def messages() -> list[SensorMessage]:
    return every_kind()


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory, messages: list[SensorMessage]) -> Path:
    return write(tmp_path_factory.mktemp("written") / "bag", messages)


def test_every_message_kind_round_trips_exactly_and_in_time_order(
    bag: Path, messages: list[SensorMessage]
) -> None:
    report = BagReport()
    back = list(read_bag(bag, report=report))
    assert {type(m) for m in back} == {type(m) for m in messages} and len({type(m) for m in back}) == 9
    assert len(back) == len(messages)
    stamps = [stamp_ns(m.stamp) for m in back]
    assert stamps == sorted(stamps)
    for got, want in zip(back, messages, strict=True):
        assert_same(got, want)
    assert not report.skipped
    assert sum(report.decoded.values()) == len(messages)


def test_messages_written_out_of_order_come_back_in_time_order(tmp_path: Path, messages: list) -> None:
    shuffled = [messages[i] for i in np.random.default_rng(3).permutation(len(messages))]
    back = list(read_bag(write(tmp_path / "bag", shuffled)))
    assert [stamp_ns(m.stamp) for m in back] == sorted(stamp_ns(m.stamp) for m in messages)


def test_stamps_keep_every_nanosecond_in_the_header_and_the_record_time(tmp_path: Path) -> None:
    # Near zero a float holds nanoseconds exactly, so stamps 1 ns apart must stay 1 ns apart.
    imus = [Imu("alpha", 5.0 + k * 1e-9, np.zeros(3), np.array([0.0, 0.0, 9.81])) for k in range(1, 4)]
    seed = LoopSeed("alpha", 7.999999999, "bravo", 1.000000001, 0.5)
    path = write(tmp_path / "bag", [*imus, seed])
    back = list(read_bag(path))
    assert [stamp_ns(m.stamp) for m in back] == [5_000_000_001, 5_000_000_002, 5_000_000_003, 7_999_999_999]
    assert stamp_ns(back[-1].other_stamp) == 1_000_000_001
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        record_times = [t for _, t, _ in reader.messages()]
    assert record_times == [5_000_000_001, 5_000_000_002, 5_000_000_003, 7_999_999_999]


def test_read_bag_keeps_only_the_robots_asked_for(bag: Path, messages: list[SensorMessage]) -> None:
    back = list(read_bag(bag, robots=["bravo"]))
    assert back and all(m.robot == "bravo" for m in back)
    assert len(back) == sum(m.robot == "bravo" for m in messages)


def test_bag_topics_lists_every_topic_with_its_type_and_count(bag: Path, messages: list) -> None:
    topics = bag_topics(bag)
    expected = {
        "imu": ("sensor_msgs/msg/Imu", 40),
        "points": ("sensor_msgs/msg/PointCloud2", 1),
        "odometry/lidar": ("nav_msgs/msg/Odometry", 3),
        "odometry/visual": ("nav_msgs/msg/Odometry", 3),
        "odometry/wheel": ("nav_msgs/msg/Odometry", 3),
        "artifacts": ("openlamp_msgs/msg/ArtifactDetection", 1),
        "uwb/ranges": ("openlamp_msgs/msg/UwbRange", 1),
        "uwb/drops": ("openlamp_msgs/msg/UwbDrop", 1),
        "fiducial": ("geometry_msgs/msg/PoseWithCovarianceStamped", 1),
        "total_station": ("geometry_msgs/msg/PointStamped", 1),
        "loop_seeds": ("openlamp_msgs/msg/LoopSeed", 1),
    }
    assert topics == {f"/{r}/{name}": v for r in ("alpha", "bravo") for name, v in expected.items()}
    assert sum(count for _, count in topics.values()) == len(messages)


def test_bag_topics_opens_a_bag_once_until_its_files_change(
    tmp_path: Path, messages: list[SensorMessage], monkeypatch: pytest.MonkeyPatch
) -> None:
    import openlamp.io.ros as ros

    path = write(tmp_path / "bag", messages)
    opened: list[object] = []
    real_open = ros.open_bags
    monkeypatch.setattr(ros, "open_bags", lambda *a, **k: opened.append(a) or real_open(*a, **k))
    first = bag_topics(path)
    first["/alpha/imu"] = ("changed by the caller", 0)  # a caller's copy: the remembered one stays
    again = bag_topics(path)
    assert len(opened) == 1 and again["/alpha/imu"] == ("sensor_msgs/msg/Imu", 40)
    shutil.rmtree(path)
    write(path, [m for m in messages if not isinstance(m, Imu)])  # the same path, another bag
    assert "/alpha/imu" not in bag_topics(path) and len(opened) == 2


def test_covariance_to_ros_puts_translation_first_and_from_ros_inverts_it() -> None:
    gtsam = np.array([[1.0 + 10 * i + j for j in range(6)] for i in range(6)])  # entry (i, j) = 1 + 10 i + j
    ros = covariance_to_ros(gtsam)
    assert ros.shape == (36,)
    grid = ros.reshape(6, 6)
    # ROS (x, y, z, rx, ry, rz) is GTSAM (3, 4, 5, 0, 1, 2).
    assert grid[0, 0] == gtsam[3, 3] == 34.0  # x, x
    assert grid[0, 1] == gtsam[3, 4] == 35.0  # x, y
    assert grid[2, 5] == gtsam[5, 2] == 53.0  # z, rz
    assert grid[3, 0] == gtsam[0, 3] == 4.0  # rx, x
    assert grid[5, 5] == gtsam[2, 2] == 23.0  # rz, rz
    assert grid[4, 3] == gtsam[1, 0] == 11.0  # ry, rx
    np.testing.assert_array_equal(covariance_from_ros(ros), gtsam)
    np.testing.assert_array_equal(covariance_from_ros(list(ros)), gtsam)
    # A real covariance: its translation block leads in ROS order.
    cov = random_covariance(np.random.default_rng(1), 6)
    block = covariance_to_ros(cov).reshape(6, 6)
    np.testing.assert_array_equal(block[:3, :3], cov[3:, 3:])
    np.testing.assert_array_equal(block[3:, 3:], cov[:3, :3])
    np.testing.assert_array_equal(block[:3, 3:], cov[3:, :3])


def test_quat_xyzw_matches_scipy_on_random_rotations() -> None:
    rotations = Rotation.random(500, random_state=7)
    for R, expected in zip(rotations.as_matrix(), rotations.as_quat(canonical=True), strict=True):
        q = np.array(quat_xyzw(R))
        assert q[3] >= 0.0
        np.testing.assert_allclose(q, expected, atol=1e-12)


@pytest.mark.parametrize(
    "axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, -1, 1], [1, 1, 1], [-1, 2, 0.5]]
)
def test_quat_xyzw_handles_half_turns_and_near_half_turns(axis: list[float]) -> None:
    unit = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    for angle in (np.pi, np.pi - 1e-7, np.pi - 1e-3):
        R = Rotation.from_rotvec(unit * angle).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        q = np.array(quat_xyzw(T))
        assert q[3] >= 0.0
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)
        expected = Rotation.from_matrix(R).as_quat(canonical=True)
        assert np.allclose(q, expected, atol=1e-9) or np.allclose(q, -expected, atol=1e-9)
    np.testing.assert_array_equal(quat_xyzw(np.eye(3)), [0.0, 0.0, 0.0, 1.0])


def test_the_bag_is_readable_without_openlamp_types(bag: Path, messages: list[SensorMessage]) -> None:
    # The plain mcap package is not installed here: rosbags with no typestore of its own must find
    # the openlamp_msgs definitions that the bag stores.
    from rosbags.highlevel import AnyReader

    wanted = next(m for m in messages if isinstance(m, ArtifactDetection))
    with AnyReader([bag]) as reader:
        connection = next(c for c in reader.connections if c.topic == "/alpha/artifacts")
        assert connection.msgtype == "openlamp_msgs/msg/ArtifactDetection"
        assert "string label" in connection.msgdef.data
        (_, stamp, raw), *rest = list(reader.messages(connections=[connection]))
        msg = reader.deserialize(raw, connection.msgtype)
    assert not rest
    assert stamp == stamp_ns(wanted.stamp)
    assert msg.label == "backpack" and msg.confidence == 0.87
    assert msg.header.frame_id == "alpha/base_link"
    np.testing.assert_array_equal([msg.position.x, msg.position.y, msg.position.z], wanted.position_base)
    np.testing.assert_array_equal(np.asarray(msg.covariance).reshape(3, 3), wanted.covariance)


def test_the_same_messages_give_byte_identical_bags(tmp_path: Path, messages: list) -> None:
    a = write(tmp_path / "a" / "bag", messages)
    b = write(tmp_path / "b" / "bag", messages)
    assert sorted(p.name for p in a.iterdir()) == ["bag.mcap", "metadata.yaml"]
    for name in ("bag.mcap", "metadata.yaml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_a_bag_is_written_into_a_new_folder_only(tmp_path: Path) -> None:
    (tmp_path / "bag").mkdir()
    with pytest.raises(DataError, match="exists"):
        BagWriter(tmp_path / "bag")
    writer = BagWriter(tmp_path / "other")
    with pytest.raises(DataError, match="not open"):
        writer.write(Imu("alpha", EPOCH, np.zeros(3), np.zeros(3)))


def test_missing_and_junk_bags_are_data_errors_naming_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "missing"
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("not a bag\n")
    junk_yaml = tmp_path / "junk_yaml"
    junk_yaml.mkdir()
    (junk_yaml / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
    junk_file = tmp_path / "random.mcap"
    junk_file.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    for path in (missing, junk, junk_yaml, junk_file):
        with pytest.raises(DataError) as err:
            list(read_bag(path))
        assert str(path) in str(err.value)
        with pytest.raises(DataError, match=str(path)):
            bag_topics(path)


def test_a_truncated_bag_is_refused_or_read_as_a_prefix(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    original: list[SensorMessage] = []
    for k in range(300):
        original.append(Imu("alpha", EPOCH + 0.01 * k, rng.normal(size=3), rng.normal(size=3)))
        if k % 10 == 5:
            original.append(sweep(rng, "alpha", EPOCH + 0.01 * k, 1500))
    written = write(tmp_path / "full" / "bag", original)
    cut = tmp_path / "cut" / "bag"
    shutil.copytree(written, cut)
    data = (cut / "bag.mcap").read_bytes()
    (cut / "bag.mcap").write_bytes(data[: int(0.6 * len(data))])
    report = BagReport()
    try:
        back = list(read_bag(cut, report=report))
    except DataError as err:
        assert str(cut) in str(err)
    else:
        assert len(back) < len(original)
        for got, want in zip(back, original, strict=False):
            assert_same(got, want)


def test_nan_points_of_a_cloud_are_dropped_and_the_rest_kept(tmp_path: Path) -> None:
    cloud = sweep(np.random.default_rng(2), "alpha", EPOCH, 500)
    points = cloud.points.copy()
    lost = np.zeros(len(points), dtype=bool)
    lost[::7] = True
    points[lost] = np.nan
    points[3, 1] = np.nan  # one coordinate is enough
    lost[3] = True
    (back,) = read_bag(write(tmp_path / "bag", [dataclasses.replace(cloud, points=points)]))
    assert isinstance(back, PointCloud)
    keep = ~lost
    assert len(back.points) == keep.sum()
    np.testing.assert_array_equal(back.points, cloud.points[keep])
    np.testing.assert_array_equal(back.intensity, cloud.intensity[keep])
    np.testing.assert_array_equal(back.ring, cloud.ring[keep])
    np.testing.assert_array_equal(back.time_s, cloud.time_s[keep])


def _ros_bag(path: Path, entries: list[tuple[str, str, Any, int]]) -> Path:
    """Write ROS messages with rosbags itself (not BagWriter), as another recorder would."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore()
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connections: dict[str, Any] = {}
    for topic, msgtype, msg, ns in entries:
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
        writer.write(connections[topic], ns, store.serialize_cdr(msg, msgtype))
    writer.close()
    return path


def test_an_odometry_with_a_zero_quaternion_is_skipped_and_counted(tmp_path: Path) -> None:
    store = typestore()
    rng = np.random.default_rng(4)
    good = [
        Odometry("alpha", EPOCH + k, "wheel", random_pose(rng), random_covariance(rng, 6)) for k in range(3)
    ]
    entries = [(*encode(store, m), stamp_ns(m.stamp)) for m in good]
    topic, msgtype, broken = encode(store, good[1])
    broken.pose.pose.orientation = store.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=0.0)
    entries[1] = (topic, msgtype, broken, stamp_ns(good[1].stamp))
    chatter = store.types["std_msgs/msg/String"](data="hello")
    entries.append(("/alpha/chatter", "std_msgs/msg/String", chatter, stamp_ns(EPOCH + 5)))
    report = BagReport()
    back = list(read_bag(_ros_bag(tmp_path / "bag", entries), report=report))
    assert len(back) == 2
    assert_same(back[0], good[0])
    assert_same(back[1], good[2])
    assert report.skipped == {
        "/alpha/odometry/wheel: undecodable": 1,
        "/alpha/chatter: type std_msgs/msg/String not used": 1,
    }
    assert report.decoded == {"/alpha/odometry/wheel": 2}


# Real bags recorded by others (evo's test data).


def real_bags(shared_data: Path) -> Path:
    folder = shared_data / "trajectories" / "bags"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    return folder


def test_the_nav2_turtlebot_mcap_odometry_decodes_to_finite_poses(shared_data: Path) -> None:
    path = real_bags(shared_data) / "nav2_turtlebot.mcap"
    topics = bag_topics(path)
    assert topics["/odom"] == ("nav_msgs/msg/Odometry", 2639)
    report = BagReport()
    # Its topics are bare (/odom, not /<robot>/odometry/...): the settings' topics name the robot.
    messages = list(read_bag(path, report=report, topics={"odom": "turtlebot/odometry/wheel"}))
    odometry = [m for m in messages if isinstance(m, Odometry)]
    assert len(odometry) == topics["/odom"][1] == report.decoded["/odom"]
    assert {(m.robot, m.source) for m in odometry} == {("turtlebot", "wheel")}
    poses = np.array([m.T_odom_base for m in odometry])
    assert np.all(np.isfinite(poses))
    rot = poses[:, :3, :3]
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9
    )
    # A turtlebot on a floor: planar, tens of metres at walking pace, no jumps (the recording has gaps).
    np.testing.assert_allclose(poses[:, 2, 3], 0.0, atol=1e-6)
    stamps = np.array([m.stamp for m in odometry])
    assert np.all(np.diff(stamps) > 0) and 900.0 < stamps[0] < stamps[-1] < 1100.0
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert np.max(steps / np.diff(stamps)) < 1.0 and 20.0 < steps.sum() < 50.0
    # tf is not a type openlamp uses: skipped, counted, never yielded.
    assert report.skipped["/tf: type tf2_msgs/msg/TFMessage not used"] == topics["/tf"][1]
    assert report.skipped["/tf_static: type tf2_msgs/msg/TFMessage not used"] == topics["/tf_static"][1]
    # amcl's pose is a type openlamp reads (a gate calibration's), but of no robot: skipped, not
    # taken for a calibration
    amcl = "/amcl_pose: no robot (map it to /<robot>/... in the settings' topics)"
    assert topics["/amcl_pose"][0] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert report.skipped[amcl] == topics["/amcl_pose"][1] > 100
    total = sum(count for _, count in topics.values())
    assert sum(report.decoded.values()) + sum(report.skipped.values()) == total
    assert sum(report.decoded.values()) == len(messages)
    # Without the map nothing is read, and the bag's robots are an error that says what to do.
    bare = BagReport()
    assert list(read_bag(path, report=bare)) == []
    assert bare.skipped["/odom: no robot (map it to /<robot>/... in the settings' topics)"] == 2639
    assert sum(bare.skipped.values()) == total and not bare.decoded
    assert bare.skipped == bare_topics(path)
    with pytest.raises(DataError, match=r"no topic belongs to a robot.*topics section"):
        bag_robots(path)
    assert bag_robots(path, {"/odom": "/turtlebot/odometry/wheel"}) == ["turtlebot"]


def test_the_ros2_sqlite_tf_bag_yields_nothing_and_counts_what_it_skipped(shared_data: Path) -> None:
    path = real_bags(shared_data) / "tf_example"
    topics = bag_topics(path)
    assert topics == {"/tf": ("tf2_msgs/msg/TFMessage", 517), "/tf_static": ("tf2_msgs/msg/TFMessage", 1)}
    report = BagReport()
    assert list(read_bag(path, report=report)) == []
    assert report.skipped == {
        "/tf: type tf2_msgs/msg/TFMessage not used": 517,
        "/tf_static: type tf2_msgs/msg/TFMessage not used": 1,
    }
    assert not report.decoded


def test_the_ros1_pose_stamped_bag_yields_nothing_and_counts_what_it_skipped(shared_data: Path) -> None:
    path = real_bags(shared_data) / "ROS_example.bag"
    topics = bag_topics(path)
    assert set(topics) == {"groundtruth", "ORB-SLAM", "S-PTAM"}
    assert {t for t, _ in topics.values()} == {"geometry_msgs/msg/PoseStamped"}
    report = BagReport()
    assert list(read_bag(path, report=report)) == []
    assert report.skipped == {
        f"{topic}: type geometry_msgs/msg/PoseStamped not used": count for topic, (_, count) in topics.items()
    }
    assert sum(report.skipped.values()) == 12765 + 8362 + 5439


def _cloud_msg(
    store: Any, fields: list[tuple[str, int, int]], cloud: np.ndarray, height: int, row_step: int
) -> Any:
    """A PointCloud2 of ``cloud`` (a structured array whose rows are already padded to ``row_step``)."""
    types = store.types
    field_type = types["sensor_msgs/msg/PointField"]
    return types["sensor_msgs/msg/PointCloud2"](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=1_700_000_000, nanosec=250_000_000),
            frame_id="alpha/os_lidar",
        ),
        height=height,
        width=len(cloud) // height,
        fields=[field_type(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
        is_bigendian=False,
        point_step=cloud.dtype.itemsize,
        row_step=row_step,
        data=np.frombuffer(cloud.tobytes(), dtype=np.uint8),
        is_dense=True,
    )


def test_an_ouster_layout_cloud_is_read_with_its_nanosecond_times(tmp_path: Path) -> None:
    # Ouster: 48-byte points, intensity float32, t uint32 nanoseconds, ring uint16, padding between.
    layout = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "t", "ring"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
            "offsets": [0, 4, 8, 16, 20, 26],
            "itemsize": 48,
        }
    )
    rng = np.random.default_rng(6)
    cloud = np.zeros(64 * 16, dtype=layout)
    for axis in "xyz":
        cloud[axis] = rng.uniform(-20.0, 20.0, len(cloud))
    cloud["intensity"] = rng.uniform(0.0, 500.0, len(cloud))
    cloud["t"] = np.tile(np.arange(64, dtype=np.uint32) * 1_562_500, 16)  # 64 columns over 100 ms
    cloud["ring"] = np.repeat(np.arange(16, dtype=np.uint16), 64)
    fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6), ("ring", 26, 4)]
    store = typestore()
    msg = _cloud_msg(store, fields, cloud, 16, 64 * 48)
    path = _ros_bag(tmp_path / "bag", [("/alpha/points", "sensor_msgs/msg/PointCloud2", msg, 1)])
    (back,) = read_bag(path)
    assert isinstance(back, PointCloud) and back.stamp == 1_700_000_000.25
    np.testing.assert_array_equal(back.points, np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1))
    np.testing.assert_array_equal(back.intensity, cloud["intensity"])
    np.testing.assert_array_equal(back.ring, cloud["ring"])
    np.testing.assert_allclose(back.time_s, cloud["t"] * 1e-9, rtol=1e-6)
    assert back.time_s.dtype == np.float32 and back.time_s.max() < 0.1


@pytest.mark.parametrize(
    ("time_field", "kind", "beam_field"),
    [
        ("offset_time", "<u4", "line"),  # Livox ROS driver 2: nanoseconds from the sweep's start
        ("timestamp", "<f8", "ring"),  # Hesai: float seconds since 1970
        ("time", "<f4", "laser_id"),  # Velodyne: float seconds from the sweep's start
        ("time", "<f4", "channel"),
    ],
)
def test_each_drivers_point_times_and_beams_are_read_as_offsets_from_the_stamp(
    tmp_path: Path, time_field: str, kind: str, beam_field: str
) -> None:
    layout = np.dtype(
        {
            "names": ["x", "y", "z", time_field, beam_field],
            "formats": ["<f4", "<f4", "<f4", kind, "<u1"],
            "offsets": [0, 4, 8, 16, 24],
            "itemsize": 32,
        }
    )
    stamp = 1_700_000_000.25
    offsets = np.linspace(0.0, 0.099, 200)  # a 10 Hz sweep stamped at its start
    cloud = np.zeros(len(offsets), dtype=layout)
    for axis in "xyz":
        cloud[axis] = np.random.default_rng(2).uniform(-9.0, 9.0, len(cloud))
    cloud[beam_field] = np.arange(len(cloud)) % 4
    if time_field == "offset_time":
        cloud[time_field] = np.round(offsets * 1e9)
    elif kind == "<f8":
        cloud[time_field] = stamp + offsets
    else:
        cloud[time_field] = offsets
    datatypes = {"<u4": 6, "<f8": 8, "<f4": 7}
    fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), (time_field, 16, datatypes[kind]), (beam_field, 24, 2)]
    msg = _cloud_msg(typestore(), fields, cloud, 1, len(cloud) * 32)
    path = _ros_bag(tmp_path / "bag", [("/alpha/points", "sensor_msgs/msg/PointCloud2", msg, 1)])
    (back,) = read_bag(path)
    assert isinstance(back, PointCloud) and back.stamp == stamp
    np.testing.assert_allclose(back.time_s, offsets, atol=2e-6)
    np.testing.assert_array_equal(back.ring, np.arange(len(cloud)) % 4)


def test_an_organised_cloud_with_padded_rows_is_read_right(tmp_path: Path) -> None:
    layout = np.dtype(
        {"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8], "itemsize": 16}
    )
    width, height, padding = 8, 4, 16
    points = np.random.default_rng(8).uniform(1.0, 10.0, (height, width, 3)).astype(np.float32)
    rows = []
    for h in range(height):
        row = np.zeros(width, dtype=layout)
        row["x"], row["y"], row["z"] = points[h, :, 0], points[h, :, 1], points[h, :, 2]
        rows.append(row.tobytes() + bytes(padding))
    store = typestore()
    msg = _cloud_msg(
        store, [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], np.zeros(width * height, layout), height, 0
    )
    msg.row_step = width * 16 + padding
    msg.data = np.frombuffer(b"".join(rows), dtype=np.uint8)
    path = _ros_bag(tmp_path / "bag", [("/alpha/points", "sensor_msgs/msg/PointCloud2", msg, 1)])
    (back,) = read_bag(path)
    np.testing.assert_array_equal(back.points, points.reshape(-1, 3))


def test_double_coordinates_are_rounded_to_float32_and_rows_with_a_nan_dropped_with_their_fields(
    tmp_path: Path,
) -> None:
    layout = np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f8"] * 3 + ["<u2"]})
    rng = np.random.default_rng(9)
    cloud = np.zeros(500, dtype=layout)
    for axis in "xyz":
        cloud[axis] = rng.uniform(-30.0, 30.0, len(cloud))
    cloud["intensity"] = np.arange(len(cloud))
    cloud["x"][::7], cloud["z"][3::11] = np.nan, np.inf
    fields = [("x", 0, 8), ("y", 8, 8), ("z", 16, 8), ("intensity", 24, 4)]
    msg = _cloud_msg(typestore(), fields, cloud, 1, len(cloud) * layout.itemsize)
    path = _ros_bag(tmp_path / "bag", [("/alpha/points", "sensor_msgs/msg/PointCloud2", msg, 1)])
    (back,) = read_bag(path)
    points = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float32)
    keep = np.isfinite(points).all(axis=1)
    assert back.points.dtype == np.float32 and back.points.tobytes() == points[keep].tobytes()
    np.testing.assert_array_equal(back.intensity, cloud["intensity"][keep].astype(np.float32))
    assert len(back.ring) == len(back.time_s) == keep.sum() < len(cloud)


def test_a_bag_closed_by_an_error_keeps_what_was_written_and_empty_clouds_survive(tmp_path: Path) -> None:
    empty = PointCloud(
        "alpha",
        EPOCH,
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.float32),
        np.zeros(0, np.uint16),
        np.zeros(0, np.float32),
    )
    imu = Imu("alpha", EPOCH + 0.01, np.array([0.01, 0.0, -0.02]), np.array([0.1, 0.0, 9.8]))
    with pytest.raises(RuntimeError, match="the robot fell over"), BagWriter(tmp_path / "bag") as bag:
        bag.write(empty)
        bag.write(imu)
        raise RuntimeError("the robot fell over")
    back = list(read_bag(tmp_path / "bag"))
    assert len(back) == 2
    assert_same(back[0], empty)
    assert_same(back[1], imu)


# The fast path for the high-rate kinds.


def test_fast_decode_gives_what_the_general_path_gives_for_any_frame_names() -> None:
    store = typestore()
    rng = np.random.default_rng(11)
    checked = 0
    for k in range(40):
        if k % 2:
            message: SensorMessage = Imu("alpha", EPOCH + 0.37 * k, rng.normal(size=3), rng.normal(size=3))
        else:
            message = Odometry(
                "bravo", EPOCH + 0.37 * k, "visual", random_pose(rng), random_covariance(rng, 6)
            )
        topic, msgtype, msg = encode(store, message)
        # Frame names of every length move the doubles' alignment: try several.
        msg.header.frame_id = "f" * (k % 9)
        if isinstance(message, Odometry):
            msg.child_frame_id = "c" * (k % 5)
        raw = bytes(store.serialize_cdr(msg, msgtype))
        fast = fast_decode(topic, msgtype, raw)
        slow = decode(topic, msgtype, store.deserialize_cdr(raw, msgtype))
        assert fast is not None and slow is not None and type(fast) is type(slow) is type(message)
        assert (fast.robot, fast.stamp) == (slow.robot, slow.stamp)
        if isinstance(fast, Imu):
            np.testing.assert_array_equal(fast.gyro, slow.gyro)  # type: ignore[attr-defined]
            np.testing.assert_array_equal(fast.accel, slow.accel)  # type: ignore[attr-defined]
        else:
            assert fast.source == slow.source == "visual"  # type: ignore[attr-defined]
            np.testing.assert_allclose(fast.T_odom_base, slow.T_odom_base, atol=1e-12)  # type: ignore[attr-defined]
            np.testing.assert_array_equal(fast.covariance, slow.covariance)  # type: ignore[attr-defined]
        checked += 1
    assert checked == 40
    # The writer's own fast serialiser reads back through it too.
    imu = Imu("charlie", EPOCH + 1.5, np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.5, 9.8]))
    topic, msgtype, raw = fast_cdr(imu)  # type: ignore[misc]
    back = fast_decode(topic, msgtype, raw)
    assert isinstance(back, Imu) and back.stamp == imu.stamp
    np.testing.assert_array_equal(back.gyro, imu.gyro)


def test_fast_decode_leaves_other_kinds_and_bad_bytes_to_the_general_path() -> None:
    store = typestore()
    rng = np.random.default_rng(12)
    odometry = Odometry("alpha", EPOCH, "lidar", random_pose(rng), random_covariance(rng, 6))
    topic, msgtype, raw = fast_cdr(odometry)  # type: ignore[misc]
    assert fast_decode(topic, msgtype, raw[:60]) is None  # cut short
    assert fast_decode(topic, msgtype, b"\x01\x00" + raw[2:]) is None  # big-endian CDR
    fix = TotalStationFix("alpha", EPOCH, np.array([1.0, 2.0, 3.0]))
    topic, msgtype, msg = encode(store, fix)
    assert fast_decode(topic, msgtype, bytes(store.serialize_cdr(msg, msgtype))) is None
    topic, msgtype, msg = encode(store, odometry)
    msg.pose.pose.orientation = store.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=0.0)
    with pytest.raises(DataError, match="quaternion"):
        fast_decode(topic, msgtype, bytes(store.serialize_cdr(msg, msgtype)))


def test_a_bag_of_its_own_topic_names_reads_through_a_topic_map_as_the_mission_bag(
    bag: Path, messages: list[SensorMessage], tmp_path: Path, renamed_copy: Any, own_topic_names: Any
) -> None:
    # alpha's topics bare, bravo's under another namespace with names openlamp would not know
    own = own_topic_names("alpha")
    bravo = [t for t in bag_topics(bag) if t.startswith("/bravo/")]
    own.update({t: "/robot2/" + t.removeprefix("/bravo/").replace("/", "_") for t in bravo})
    copy = renamed_copy(bag, tmp_path / "own", own)
    assert set(bag_topics(copy)) == set(own.values())
    back = list(read_bag(copy, topics={theirs: ours for ours, theirs in own.items()}))
    assert len(back) == len(messages)
    for got, want in zip(back, messages, strict=True):
        assert_same(got, want)
    # Unmapped, the bare topics are skipped and counted (never read as a robot ""), and a namespace
    # is a robot of its own name, /imu/data's too: only the map can tell.
    report = BagReport()
    unmapped = list(read_bag(copy, report=report))
    namespaces = {"robot2", "imu", "lio", "vins", "gate", "prism", "uwb"}
    assert {m.robot for m in unmapped} == namespaces
    bare = ["/velodyne_points", "/odom", "/detections", "/place_recognition"]
    reason = "{}: no robot (map it to /<robot>/... in the settings' topics)"
    assert report.skipped == {reason.format(t): bag_topics(copy)[t][1] for t in bare}
    assert len(unmapped) + sum(report.skipped.values()) == len(messages)
    assert bag_robots(copy) == sorted(namespaces)
    assert "alpha" in bag_robots(copy, {"/odom": "/alpha/odometry/wheel"})


def test_topic_map_adds_the_slashes_and_refuses_what_it_cannot_read() -> None:
    assert topic_map({"velodyne_points": "husky/points"}) == {"/velodyne_points": "/husky/points"}
    assert topic_map(None) == {}
    bad: list[tuple[dict[Any, Any], str]] = [
        ({"/odom": "/odometry"}, "must be /<robot>/<kind>"),
        ({"/odom": "/my-robot/odometry/wheel"}, "the robot an identifier"),
        ({"/a": "/x/imu", "/b": "x/imu"}, "more than one topic is mapped to /x/imu"),
        ({"": "/x/imu"}, "must be named by a topic"),
        ({"/a": 3}, "must be named by a topic"),
    ]
    for mapping, expected in bad:
        with pytest.raises(ConfigError, match=re.escape(expected)):
            topic_map(mapping)


def test_robots_that_own_no_topic_of_the_bag_read_nothing(bag: Path) -> None:
    # rosbags reads every connection when given none: asking for no known robot must not do that
    assert list(read_bag(bag, robots=["zulu"])) == []


def test_the_proposed_topics_map_of_a_drivers_bag_reads_it_as_the_mission_bag(
    bag: Path, messages: list[SensorMessage], tmp_path: Path, renamed_copy: Any, own_topic_names: Any
) -> None:
    own = own_topic_names("alpha")
    copy = renamed_copy(bag, tmp_path / "own", own)
    topics, notes = suggest_topics(copy, "alpha")
    # Its clouds, IMU and three odometries by type and name (lio: lidar, vins: visual, odom: wheel);
    # bravo's topics already follow /<robot>/<kind> and are left alone, as are alpha's gate pose,
    # prism fix and openlamp's own message kinds.
    kinds = ("points", "imu", "odometry/lidar", "odometry/visual", "odometry/wheel")
    assert topics == {own[f"/alpha/{kind}"]: f"/alpha/{kind}" for kind in kinds}
    assert notes == ["already named /<robot>/<kind>, and left as they are: bravo"]
    back = [m for m in read_bag(copy, topics=topics) if m.robot == "alpha"]
    want = [m for m in messages if m.robot == "alpha" and isinstance(m, PointCloud | Imu | Odometry)]
    assert len(back) == len(want)
    for got, expected in zip(back, want, strict=True):
        assert_same(got, expected)
    # A mission bag needs no map; a bad robot name is refused.
    assert suggest_topics(bag) == ({}, ["already named /<robot>/<kind>, and left as they are: alpha, bravo"])
    with pytest.raises(ConfigError, match="identifier"):
        suggest_topics(copy, "my-robot")


def test_the_real_turtlebot_static_tree_gives_where_its_lidar_and_imu_sit(shared_data: Path) -> None:
    path = real_bags(shared_data) / "nav2_turtlebot.mcap"
    tree = static_transforms(path)
    assert len(tree) == 29 and tree["shell_link"][0] == "base_link"
    # base_link to shell_link (9.42 cm up), then to the rplidar (4 cm back, 9.87 cm up, turned 90 deg)
    lidar = transform_between(tree, "base_link", "rplidar_link")
    assert lidar is not None
    np.testing.assert_allclose(lidar[:3, 3], [-0.04, 0.0, 0.0942 + 0.098715], atol=1e-12)
    np.testing.assert_allclose(lidar[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    imu = transform_between(tree, "base_link", "imu_link")
    assert imu is not None
    np.testing.assert_allclose(imu, np.r_[np.c_[np.eye(3), [0.050613, 0.043673, 0.0844]], [[0, 0, 0, 1]]])
    # a frame below another branch: the camera's IMU, four links down
    camera_imu = transform_between(tree, "imu_link", "oakd_imu_frame")
    assert camera_imu is not None and np.allclose(camera_imu[:3, :3] @ camera_imu[:3, :3].T, np.eye(3))
    assert transform_between(tree, "base_link", "nowhere") is None
    assert frame_ids(path, ["/odom", "/missing"]) == {"/odom": ("odom", "base_link")}


def test_proposed_settings_take_the_lidar_mount_from_the_static_tree(
    bag: Path, tmp_path: Path, renamed_copy: Any, own_topic_names: Any
) -> None:
    mount = (0.2, -0.1, 0.5, 0.0, 10.0, 90.0)
    T = RobotConfig(lidar_mount=mount).T_base_lidar()
    store = typestore()
    types = store.types
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
    transform = types["geometry_msgs/msg/TransformStamped"](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=1_700_000_000, nanosec=0),
            frame_id="alpha/base_link",
        ),
        child_frame_id="alpha/lidar",
        transform=types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )
    tf_type = "tf2_msgs/msg/TFMessage"
    raw = bytes(store.serialize_cdr(types[tf_type](transforms=[transform]), tf_type))
    own = own_topic_names("alpha")
    extra = (("/tf_static", tf_type, stamp_ns(EPOCH), raw),)
    with_tree = renamed_copy(bag, tmp_path / "tree", own, extra)
    settings, notes = suggest_settings(with_tree, "alpha")
    np.testing.assert_allclose(settings.robot.lidar_mount, mount, atol=1e-6)
    assert settings.robot.imu_mount == (0.0, 0.0, 0.0)  # its IMU reads in the base frame already
    assert "robot.lidar_mount from /tf_static: alpha/base_link to alpha/lidar" in notes
    assert settings.topics == suggest_topics(with_tree, "alpha")[0]
    # Without the tree the mount is left as it was, and a note says to set it.
    settings, notes = suggest_settings(renamed_copy(bag, tmp_path / "bare", own), "alpha")
    assert settings.robot.lidar_mount == RobotConfig().lidar_mount
    missing = "no static transform from alpha/base_link to alpha/lidar (/velodyne_points): set robot."
    missing += "lidar_mount"
    assert missing in notes
