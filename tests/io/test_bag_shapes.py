"""Bags of every shape (a rosbag2 folder named x.bag, a bare .mcap, a bare .db3, a ROS 1 bag, compressed
bags, several bags of one mission, a bag cut short), each through ``lamp inspect`` and ``lamp run``:
every shape of one mission gives the run the mission's own bag gives."""

from __future__ import annotations

import json
import shutil
import struct
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.messages import Imu
from openlamp.errors import DataError
from openlamp.io.bag_inspect import summarize_bag
from openlamp.io.bag_open import bag_files
from openlamp.io.ros import BagWriter, bag_damage, bag_topics, check_bag, open_bags, read_bag
from openlamp.io.ros_codec import robot_of_topic, typestore
from openlamp.sim.mission import Mission
from openlamp.sim.recording import write_mission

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


def copy_ros1(source: Path, target: Path, compression: str = "", chunk_bytes: int = 0) -> Path:
    """A ROS 1 bag file at ``target`` with ``source``'s messages (ROS 1 serialised; bz2 or lz4 chunks;
    chunks of about ``chunk_bytes`` when given, rosbags' 1 MiB otherwise)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer

    store = typestore()
    writer = Writer(target)
    if chunk_bytes:
        writer.chunk_threshold = chunk_bytes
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
    "bare db3 of zstd messages": lambda s, d: bare_storage(
        copy_ros2(s, d / "zsq", storage="sqlite3", compression="message"), d / "b" / "x.db3"
    ),
    "bare mcap of zstd messages": lambda s, d: bare_storage(
        copy_ros2(s, d / "zm", compression="message"), d / "b" / "x.mcap"
    ),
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


# ------------------------------------------------------------------ through lamp inspect and lamp run

_TIMINGS = {"wall_s", "realtime_factor", "base_realtime_factor", "robots_wall_s", "base_wall_s"}


def _run(args: list[str], out: Path, *options: str) -> dict[str, Any]:
    """``lamp run ARGS -o OUT`` (quiet); its summary."""
    result = runner.invoke(app, ["run", *args, "-o", str(out), "-q", *options])
    assert result.exit_code == 0, result.output
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return summary


def _inspect(args: list[str]) -> dict[str, Any]:
    """``lamp inspect ARGS --json``, read back."""
    result = runner.invoke(app, ["inspect", *args, "--json"])
    assert result.exit_code == 0, result.output
    report: dict[str, Any] = json.loads(result.output)
    return report


def _flat(value: Any, prefix: str = "") -> dict[str, Any]:
    """A nested summary as one level of ``a.b.c`` keys (timings left out)."""
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for key, item in value.items():
            if key not in _TIMINGS:
                out.update(_flat(item, f"{prefix}{key}."))
        return out
    return {prefix.rstrip("."): value}


def _assert_same_run(got: Path, want: Path, exact: bool = True) -> None:
    """Two runs of one mission: the same fused graph and summary (but timings), byte for byte when
    ``exact``; else the same nodes, edges and counts and every node within a millimetre. A ROS 1
    bag hands on the messages of one record time in another order than MCAP (two such ties here),
    and its messages take the general decoder, not the CDR fast path: the solves start from poses a
    few bits apart."""
    a, b = (json.loads((folder / "summary.json").read_text()) for folder in (got, want))
    graphs = [(folder / "pose_graph.g2o").read_text() for folder in (got, want)]
    if exact:
        assert graphs[0] == graphs[1]
        assert _flat(a) == _flat(b)
        return
    tokens = [g.split() for g in graphs]
    assert len(tokens[0]) == len(tokens[1])
    # Record names and node keys alike.
    real = [("." in t or "e" in t) and not t[0].isalpha() for t in tokens[1]]
    assert [t for t, r in zip(tokens[0], real, strict=True) if not r] == [
        t for t, r in zip(tokens[1], real, strict=True) if not r
    ]
    # Every node where the other run put it, to a millimetre.
    vertices = [
        np.array(
            [[float(v) for v in line.split()[2:]] for line in g.splitlines() if line.startswith("VERTEX")]
        )
        for g in graphs
    ]
    np.testing.assert_allclose(vertices[0][:, :3], vertices[1][:, :3], atol=1e-3)
    assert _flat(a).keys() == _flat(b).keys()
    # The map's points are voxels: a node a fraction of a millimetre away may fill one more.
    assert a.pop("map_points") == pytest.approx(b.pop("map_points"), rel=1e-3)
    counts = [{k: v for k, v in _flat(x).items() if not isinstance(v, float)} for x in (a, b)]
    assert counts[0] == counts[1]


@pytest.fixture(scope="module")
def one_robot_run(
    one_robot_60s_folder: tuple[Path, Mapping[str, int]], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, Path]:
    """The one-robot mission's bag and its run (robots and base station in one process)."""
    bag = one_robot_60s_folder[0] / "bag"
    out = tmp_path_factory.mktemp("one_robot_run") / "run"
    _run([str(bag)], out, "--processes", "0")
    return bag, out


CLI_SHAPES = (
    "rosbag2 folder named x.bag",
    "bare .mcap",
    "bare .db3",
    "ROS 1 lz4 chunks, no suffix",
    "zstd file compression",
)


@pytest.mark.parametrize("shape", CLI_SHAPES)
def test_lamp_inspect_and_lamp_run_read_every_shape_as_the_mission_bag(
    shape: str, one_robot_run: tuple[Path, Path], tmp_path: Path
) -> None:
    bag, want = one_robot_run
    copy = SHAPES[shape](bag, tmp_path)
    report, original = _inspect([str(copy)]), _inspect([str(bag)])
    assert report["robots"] == ["alpha"] and report["damage"] == []
    kind = {"bare .mcap": "mcap", "bare .db3": "db3", "ROS 1 lz4 chunks, no suffix": "ros1"}
    assert [b["kind"] for b in report["bags"]] == [kind.get(shape, "rosbag2")]
    assert report["topics"] == original["topics"] and report["duration_s"] == original["duration_s"]
    assert {t["topic"]: t["reads_as"] for t in report["topics"]}["/alpha/points"] == "points"
    _run([str(copy)], tmp_path / "run", "--processes", "0")
    _assert_same_run(tmp_path / "run", want, exact="ROS 1" not in shape)


def test_lamp_inspect_shows_tables_of_the_topics_and_what_a_run_reads(
    one_robot_run: tuple[Path, Path],
) -> None:
    result = runner.invoke(app, ["inspect", str(one_robot_run[0])], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    for text in ("lamp inspect", "rosbag2", "robots", "alpha", "/alpha/points", "PointCloud2"):
        assert text in result.output
    rows = {line.split("│")[1].strip(): line for line in result.output.splitlines() if line.count("│") > 3}
    assert rows["PointCloud2"].split("│")[-2].strip() == ""  # the type below the topic
    assert rows["/alpha/points"].split("│")[-2].strip() == "points"
    assert rows["/alpha/odometry/lidar"].split("│")[-2].strip() == "odometry/lidar"


@pytest.fixture(scope="module")
def two_robots(two_robots_40s: Mission, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The two-robot mission as a folder (bag and ground truth) and its run."""
    folder = tmp_path_factory.mktemp("two_robots") / "mission"
    write_mission(two_robots_40s, folder, workers=0)
    out = folder.parent / "run"
    _run([str(folder)], out)
    return folder, out


@pytest.mark.slow
def test_two_bags_of_one_mission_split_in_time_run_as_the_whole_bag(
    two_robots: tuple[Path, Path], tmp_path: Path
) -> None:
    mission, want = two_robots
    whole = _inspect([str(mission)])
    middle = int((whole["start_s"] + 0.5 * whole["duration_s"]) * 1e9)
    first, second = split_in_time(mission / "bag", tmp_path / "first", tmp_path / "second", middle)
    report = _inspect([str(first), str(second)])
    assert report["start_s"] == whole["start_s"] and report["end_s"] == whole["end_s"]
    assert [t["count"] for t in report["topics"]] == [t["count"] for t in whole["topics"]]
    assert report["robots"] == ["alpha", "bravo"]
    # The truth is given (several bags have none beside them): the scores are the whole bag's too.
    _run([str(first), str(second)], tmp_path / "run", "--ground-truth", str(mission), "--processes", "0")
    _assert_same_run(tmp_path / "run", want)


@pytest.mark.slow
def test_one_bag_per_robot_runs_as_the_mission_bag_in_worker_processes(
    two_robots: tuple[Path, Path], tmp_path: Path
) -> None:
    mission, want = two_robots
    parts = split_by_robot(mission / "bag", tmp_path)
    assert [_inspect([str(p)])["robots"] for p in parts] == [["alpha"], ["bravo"]]
    _run([str(p) for p in parts], tmp_path / "run", "--ground-truth", str(mission / "ground_truth"))
    _assert_same_run(tmp_path / "run", want)
    settings = runner.invoke(app, ["settings", "--bag", str(parts[0]), "--bag", str(parts[1])])
    assert settings.exit_code == 0 and "already named /<robot>/<kind>" in settings.output


def test_several_bags_have_no_ground_truth_unless_given(
    two_robots: tuple[Path, Path], tmp_path: Path
) -> None:
    from openlamp.runs.run_mission import open_mission

    mission, _ = two_robots
    parts = split_by_robot(mission / "bag", tmp_path)
    assert open_mission(mission).truth is not None and open_mission(mission).bag == mission / "bag"
    assert open_mission(parts).truth is None and open_mission(parts).bag == tuple(parts)
    assert open_mission(parts, truth=mission).truth is not None


def test_a_bare_mcap_cut_short_is_inspected_and_run_up_to_the_cut(
    one_robot_run: tuple[Path, Path], tmp_path: Path
) -> None:
    bag, _ = one_robot_run
    cut = bare_storage(bag, tmp_path / "cut.mcap")
    data = cut.read_bytes()
    cut.write_bytes(data[: int(0.8 * len(data))])
    report = _inspect([str(cut)])
    ((part,),) = [report["damage"]]
    assert "cut.mcap: cut short at byte" in part["where"]
    whole = _inspect([str(bag)])
    assert 0 < report["duration_s"] < whole["duration_s"]
    text = runner.invoke(app, ["inspect", str(cut)], env={"COLUMNS": "200"})
    assert text.exit_code == 0 and "damaged: " in text.output and "cut short" in text.output
    summary = _run([str(cut)], tmp_path / "run", "--processes", "0")
    assert [k for k in summary["skipped_by_reason"] if "cut short" in k]
    assert summary["nodes"] > 0
    strict = runner.invoke(app, ["run", str(cut), "-o", str(tmp_path / "strict"), "--strict"])
    assert strict.exit_code == 1 and "cut short" in strict.output


def test_what_is_no_bag_is_one_line_saying_what_a_bag_is(tmp_path: Path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("not a bag")
    for command in (["inspect", str(notes)], ["run", str(notes), "-o", str(tmp_path / "o")]):
        result = runner.invoke(app, command, env={"COLUMNS": "300"})
        assert result.exit_code == 1
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and "a bag is a rosbag2 folder" in lines[0]


def test_the_real_ros1_bag_is_inspected_and_runs_through_the_proposed_settings(
    shared_data: Path, tmp_path: Path
) -> None:
    bag = shared_data / "real_sensors" / "bags" / "embag_luminar_ros1.bag"
    report = _inspect([str(bag)])
    assert [b["kind"] for b in report["bags"]] == ["ros1"] and report["robots"] == []
    counts = {t["topic"]: (t["type"], t["count"], t["read"]) for t in report["topics"]}
    assert counts["/luminar_pointcloud"] == ("sensor_msgs/msg/PointCloud2", 5, 5)
    assert report["proposed"]["topics"]["/luminar_pointcloud"] == "/robot/points"
    settings = tmp_path / "settings.yaml"
    made = runner.invoke(app, ["settings", "--bag", str(bag), "-o", str(settings)])
    assert made.exit_code == 0, made.output
    mapped = _inspect([str(bag), "--settings", str(settings)])
    assert mapped["robots"] == ["robot"] and mapped["proposed"] is None
    summary = _run([str(bag)], tmp_path / "run", "--settings", str(settings), "--processes", "0")
    assert summary["messages"] == 10  # its five clouds and five odometry messages
    assert summary["skipped_by_reason"] == {"/base_scan: type sensor_msgs/msg/LaserScan not used": 5}
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: int(bag.stat().st_size * 0.7)])
    damaged = _inspect([str(cut)])
    assert [d["where"] for d in damaged["damage"]] and "no index" in damaged["damage"][0]["where"]
    read = {t["topic"]: t["read"] for t in damaged["topics"]}
    assert 0 < read["/luminar_pointcloud"] < 5


@pytest.mark.parametrize("compression", ["", "bz2", "lz4"])
def test_a_ros1_bag_cut_short_is_read_up_to_its_last_whole_chunk(
    compression: str, small_bag: Path, tmp_path: Path
) -> None:
    ros1 = copy_ros1(small_bag, tmp_path / "whole.bag", compression, chunk_bytes=16_384)
    whole = Counter(c.topic for c, _, _ in _raw(ros1))
    cut = tmp_path / "cut.bag"
    cut.write_bytes(ros1.read_bytes()[: int(ros1.stat().st_size * 0.6)])
    got = _raw(cut)
    assert 0.4 * whole.total() < len(got) < 0.65 * whole.total()
    want = _raw(ros1)[: len(got)]  # what was read is the bag's first messages, bit for bit
    assert [(c.topic, t, raw) for c, t, raw in got] == [(c.topic, t, raw) for c, t, raw in want]
    (damage,) = bag_damage(cut)
    assert "cut.bag: no index (a ROS 1 bag cut short or never closed), read up to byte" in damage.where
    report = _inspect([str(cut)])
    assert [d["where"] for d in report["damage"]] == [damage.where]
    assert sum(t["read"] for t in report["topics"]) == len(got)
    with pytest.raises(DataError, match="no index"):
        check_bag(cut)


def test_a_ros1_bag_its_recorder_never_closed_is_read_whole(small_bag: Path, tmp_path: Path) -> None:
    ros1 = copy_ros1(small_bag, tmp_path / "whole.bag", chunk_bytes=16_384)
    data = ros1.read_bytes()
    # A recorder that died leaves index_pos 0 in the bag header and nothing after its last chunk.
    index_pos = data.index(b"index_pos=") + len(b"index_pos=")
    (end,) = struct.unpack_from("<Q", data, index_pos)
    unclosed = tmp_path / "unclosed.bag"
    unclosed.write_bytes(data[:index_pos] + bytes(8) + data[index_pos + 8 : end])
    got = _raw(unclosed)
    assert [(c.topic, t, raw) for c, t, raw in got] == [(c.topic, t, raw) for c, t, raw in _raw(ros1)]
    (damage,) = bag_damage(unclosed)
    assert "its index is missing" in damage.where


def test_a_ros1_bag_cut_in_its_first_chunk_is_one_line_saying_why_it_cannot_be_read(
    small_bag: Path, tmp_path: Path
) -> None:
    ros1 = copy_ros1(small_bag, tmp_path / "whole.bag")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(ros1.read_bytes()[: ros1.stat().st_size // 2])
    with pytest.raises(DataError, match=r"cut\.bag: cannot open as a ROS bag: .*no whole chunk"):
        list(read_bag(cut))
    result = runner.invoke(app, ["inspect", str(cut)], env={"COLUMNS": "300"})
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1


def _raw(bag: Path) -> list[tuple[Any, int, bytes]]:
    """Every message of a bag as read (connection, stamp, raw bytes)."""
    with open_bags(bag) as reader:
        return list(reader.messages())


def test_lamp_inspect_lists_a_chunk_failing_its_crc_and_counts_what_is_still_read(
    one_robot_run: tuple[Path, Path], tmp_path: Path
) -> None:
    bag = shutil.copytree(one_robot_run[0], tmp_path / "flipped")
    (mcap,) = bag.glob("*.mcap")
    data = bytearray(mcap.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 2000] = bytes(b ^ 0xFF for b in data[middle : middle + 2000])
    mcap.write_bytes(bytes(data))
    report = _inspect([str(bag)])
    ((part,),) = [report["damage"]]
    assert "CRC mismatch at byte" in part["where"] and sum(part["lost"].values()) > 0
    lost = {topic.split(" ")[0]: n for topic, n in part["lost"].items()}
    for t in report["topics"]:
        assert t["read"] == t["count"] - lost.get(t["topic"], 0)
    text = runner.invoke(app, ["inspect", str(bag)], env={"COLUMNS": "250"})
    assert text.exit_code == 0 and "damaged: " in text.output and " read)" in text.output


def test_a_bag_given_twice_is_one_line_not_its_messages_twice(small_bag: Path, tmp_path: Path) -> None:
    for command in (
        ["inspect", str(small_bag), str(small_bag)],
        ["run", str(small_bag), str(small_bag / "."), "-o", str(tmp_path / "o")],
    ):
        result = runner.invoke(app, command, env={"COLUMNS": "300"})
        assert result.exit_code == 1, result.output
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and "given twice" in lines[0], lines
    assert not (tmp_path / "o").exists()
