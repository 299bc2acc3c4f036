"""Bags of every shape (a rosbag2 folder named x.bag, a bare .mcap, a bare .db3, a ROS 1 bag, compressed
bags, several bags of one mission, a bag cut short), each through ``lamp inspect`` and ``lamp run``:
every shape of one mission gives the run the mission's own bag gives."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from openlamp.core.messages import Imu
from openlamp.errors import DataError
from openlamp.io.bag_inspect import summarize_bag
from openlamp.io.bag_open import bag_files
from openlamp.io.ros import BagWriter, bag_topics, read_bag
from openlamp.io.ros_codec import robot_of_topic, typestore

runner = CliRunner()
EPOCH = 1_700_000_000.0

# ------------------------------------------------------------------------------ copies in each shape

Keep = Callable[[str, int], bool]
"""Which messages (topic, log time in ns) a copy keeps."""


def _every(topic: str, stamp: int) -> bool:
    return True


def copy_ros2(
    source: Path, target: Path, storage: str = "mcap", compression: str = "", keep: Keep = _every
) -> Path:
    """A rosbag2 folder at ``target`` with ``source``'s messages (those ``keep`` keeps), byte for byte.

    ``storage`` is mcap or sqlite3; ``compression`` is "", "file", "message" or "storage" (zstd).
    """
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer(target, version=9, storage_plugin=plugin)
    if compression:
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

        mode = getattr(CompressionMode, compression.upper())
        writer.set_compression(mode, CompressionFormat.ZSTD)
    with AnyReader([source], default_typestore=store) as reader, writer:
        out: dict[int, Any] = {}
        for connection, stamp, raw in reader.messages():
            if not keep(connection.topic, stamp):
                continue
            if connection.id not in out:
                out[connection.id] = writer.add_connection(
                    connection.topic, connection.msgtype, typestore=store
                )
            writer.write(out[connection.id], stamp, raw)
    return target


def bare_storage(folder: Path, target: Path) -> Path:
    """The one storage file of a rosbag2 folder, alone at ``target`` (no metadata.yaml beside it)."""
    (storage,) = [f for f in folder.iterdir() if f.suffix in (".mcap", ".db3")]
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(storage, target)
    return target


def copy_ros1(source: Path, target: Path, compression: str = "") -> Path:
    """A ROS 1 bag file at ``target`` with ``source``'s messages (ROS 1 serialised; bz2 or lz4 chunks)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer

    store = typestore()
    writer = Writer(target)
    if compression:
        writer.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    with AnyReader([source], default_typestore=store) as reader, writer:
        out = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        for connection, stamp, raw in reader.messages():
            message = store.deserialize_cdr(raw, connection.msgtype)
            writer.write(out[connection.id], stamp, store.serialize_ros1(message, connection.msgtype))
    return target


def split_in_time(source: Path, first: Path, second: Path, at_ns: int) -> tuple[Path, Path]:
    """Two rosbag2 folders: the messages before ``at_ns``, and the rest."""
    copy_ros2(source, first, keep=lambda topic, stamp: stamp < at_ns)
    copy_ros2(source, second, keep=lambda topic, stamp: stamp >= at_ns)
    return first, second


def split_by_robot(source: Path, folder: Path) -> list[Path]:
    """One rosbag2 folder per robot of ``source`` under ``folder`` (bare topics go with the first)."""
    from rosbags.highlevel import AnyReader

    with AnyReader([source], default_typestore=typestore()) as reader:
        robots = sorted({robot_of_topic(c.topic) for c in reader.connections} - {""})
    out = []
    for index, robot in enumerate(robots):
        target = folder / f"{robot}.bag"  # a ROS 2 folder named as people name them

        def mine(topic: str, stamp: int, robot: str = robot, first: bool = index == 0) -> bool:
            return robot_of_topic(topic) == robot or (first and not robot_of_topic(topic))

        out.append(copy_ros2(source, target, keep=mine))
    return out


# ------------------------------------------------------------------------------ reading each shape


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two robots' IMUs at 100 Hz for 10 s (alpha silent for 1 s from 4 s), and a static tf tree."""
    folder = tmp_path_factory.mktemp("small") / "source"
    rng = np.random.default_rng(1)
    with BagWriter(folder) as bag:
        for k in range(1000):
            if not 400 < k < 500:
                bag.write(Imu("alpha", EPOCH + 0.01 * k, rng.normal(size=3), rng.normal(size=3)))
            bag.write(Imu("bravo", EPOCH + 0.01 * k + 0.004, rng.normal(size=3), rng.normal(size=3)))
    source = folder.parent / "with_tree"
    _add_static_tf(folder, source)
    return source


def _add_static_tf(source: Path, target: Path) -> None:
    """A copy of a bag with one /tf_static message: base_link -> lidar, 0.2 m ahead and 0.5 m up."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore()
    types = store.types
    transform = types["geometry_msgs/msg/TransformStamped"](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=int(EPOCH), nanosec=0), frame_id="base_link"
        ),
        child_frame_id="lidar",
        transform=types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=0.2, y=0.0, z=0.5),
            rotation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        ),
    )
    tf_type = "tf2_msgs/msg/TFMessage"
    raw = bytes(store.serialize_cdr(types[tf_type](transforms=[transform]), tf_type))
    with (
        AnyReader([source], default_typestore=store) as reader,
        Writer(target, version=9, storage_plugin=StoragePlugin.MCAP) as writer,
    ):
        out = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        tf = writer.add_connection("/tf_static", tf_type, typestore=store)
        writer.write(tf, int(EPOCH * 1e9), raw)
        for connection, stamp, data in reader.messages():
            writer.write(out[connection.id], stamp, data)


SHAPES: dict[str, Callable[[Path, Path], Path]] = {
    "rosbag2 folder named x.bag": lambda s, d: copy_ros2(s, d / "x.bag"),
    "bare .mcap": lambda s, d: bare_storage(s, d / "bare" / "recording.mcap"),
    "bare mcap named .bag": lambda s, d: bare_storage(s, d / "bare" / "recording.bag"),
    "rosbag2 sqlite folder": lambda s, d: copy_ros2(s, d / "sqlite", storage="sqlite3"),
    "bare .db3": lambda s, d: bare_storage(copy_ros2(s, d / "sqlite", storage="sqlite3"), d / "b" / "x.db3"),
    "bare db3 of no suffix": lambda s, d: bare_storage(
        copy_ros2(s, d / "sq", storage="sqlite3"), d / "b" / "x"
    ),
    "zstd file compression": lambda s, d: copy_ros2(s, d / "zfile", compression="file"),
    "zstd message compression": lambda s, d: copy_ros2(s, d / "zmessage", compression="message"),
    "zstd mcap chunks": lambda s, d: copy_ros2(s, d / "zstorage", compression="storage"),
    "zstd sqlite messages": lambda s, d: copy_ros2(s, d / "zsq", storage="sqlite3", compression="message"),
    "ROS 1 bag": lambda s, d: copy_ros1(s, d / "ros1.bag"),
    "ROS 1 bz2 chunks": lambda s, d: copy_ros1(s, d / "bz2.bag", "bz2"),
    "ROS 1 lz4 chunks, no suffix": lambda s, d: copy_ros1(s, d / "lz4", "lz4"),
    "a folder of bag files": lambda s, d: bare_storage(s, d / "loose" / "part.mcap").parent,
}


@pytest.mark.parametrize("shape", SHAPES)
def test_every_shape_reads_as_the_bag_it_was_copied_from(shape: str, small_bag: Path, tmp_path: Path) -> None:
    copy = SHAPES[shape](small_bag, tmp_path)
    want = list(read_bag(small_bag))
    got = list(read_bag(copy))
    assert len(got) == len(want) == 1901
    assert [(m.robot, m.stamp) for m in got] == [(m.robot, m.stamp) for m in want]
    assert all(isinstance(m, Imu) for m in got + want)
    assert all(np.array_equal(a.gyro, b.gyro) for a, b in zip(got, want, strict=True))  # type: ignore[union-attr]
    assert bag_topics(copy) == bag_topics(small_bag)
    summary = summarize_bag(copy)
    assert summary.static_tf.keys() == {"lidar"} and summary.static_tf["lidar"][0] == "base_link"


def test_a_bag_is_known_by_what_it_is_not_by_its_name(small_bag: Path, tmp_path: Path) -> None:
    assert [b.kind for b in bag_files(copy_ros2(small_bag, tmp_path / "run1.bag"))] == ["rosbag2"]
    assert [b.kind for b in bag_files(bare_storage(small_bag, tmp_path / "a" / "x.bag"))] == ["mcap"]
    assert [b.kind for b in bag_files(copy_ros1(small_bag, tmp_path / "x.mcap"))] == ["ros1"]
    text = tmp_path / "notes.bag"
    text.write_text("not a bag")
    empty = tmp_path / "empty"
    empty.mkdir()
    for path in (text, empty, tmp_path / "missing"):
        with pytest.raises(DataError, match=str(path)):
            bag_files(path)
    with pytest.raises(DataError, match="a bag is a rosbag2 folder"):
        bag_files(text)


def test_several_bags_are_read_as_one_in_time_order_whatever_their_ros_version(
    small_bag: Path, tmp_path: Path
) -> None:
    want = list(read_bag(small_bag))
    at = int((EPOCH + 5.0) * 1e9)
    first, second = split_in_time(small_bag, tmp_path / "first", tmp_path / "second", at)
    ros1 = copy_ros1(second, tmp_path / "second.bag", "lz4")
    for parts in ([first, second], [second, first], [first, ros1]):
        got = list(read_bag(parts))
        assert [(m.robot, m.stamp) for m in got] == [(m.robot, m.stamp) for m in want]
    by_robot = split_by_robot(small_bag, tmp_path / "robots")
    assert [p.name for p in by_robot] == ["alpha.bag", "bravo.bag"]
    assert [(m.robot, m.stamp) for m in read_bag(by_robot)] == [(m.robot, m.stamp) for m in want]
    assert [m.robot for m in read_bag(by_robot, robots=["bravo"])] == ["bravo"] * 1000


def test_a_topics_rate_span_and_silences_come_from_its_record_times(small_bag: Path) -> None:
    summary = summarize_bag(small_bag)
    topics = {t.topic: t for t in summary.topics}
    alpha, bravo = topics["/alpha/imu"], topics["/bravo/imu"]
    assert (alpha.count, alpha.read, bravo.count) == (901, 901, 1000)
    assert bravo.rate_hz == pytest.approx(100.0, rel=1e-6) and bravo.gap_count == 0
    assert bravo.median_period_s == pytest.approx(0.01, abs=1e-6)
    assert alpha.longest_silence is not None
    assert alpha.longest_silence.start_s == pytest.approx(EPOCH + 4.0, abs=1e-6)
    assert alpha.longest_silence.length_s == pytest.approx(1.0, abs=1e-6)
    assert alpha.gap_count == 1 and alpha.gaps == [alpha.longest_silence]
    assert summary.start_s == pytest.approx(EPOCH) and summary.end_s == pytest.approx(EPOCH + 9.994)
    assert topics["/tf_static"].count == 1 and not summary.damage
