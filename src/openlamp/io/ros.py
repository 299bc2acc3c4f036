"""ROS 1 / ROS 2 bags: reading them (any shape, one or several at once: ``bag_open``), writing them (ROS 2,
MCAP), topics, tf.

The messages inside are converted by ``openlamp.io.ros_codec``, the one codec between openlamp and ROS.
"""

from __future__ import annotations

import logging
import tempfile
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.messages import (
    SensorMessage,
)
from openlamp.errors import ConfigError, DataError
from openlamp.io import mcap_integrity
from openlamp.io.bag_open import (
    BagFile,
    BagPaths,
    MergedReader,
    bag_name,
    bags_in,
    file_kind,
    open_one,
)
from openlamp.io.ros1_salvage import salvage_ros1
from openlamp.io.ros_codec import (
    TOPICS,
    USED_TYPES,
    decode,
    encode,
    fast_cdr,
    fast_decode,
    odometry_source,
    robot_of_topic,
    stamp_ns,
    transform_matrix,
    typestore,
)

log = logging.getLogger(__name__)


def topic_map(topics: Mapping[str, str] | None) -> dict[str, str]:
    """A checked map from a bag's topics to the openlamp topics they are read as.

    A robot's own bag seldom follows ``/<robot>/<kind>`` (``/velodyne_points``, ``/imu/data``,
    ``/odom``), so each of its topics can be given the name it would have in a mission bag
    (``/husky/points``, ``/husky/imu``, ``/husky/odometry/wheel``). A leading slash is added where it
    is missing. Raise ConfigError for a name without a robot, a robot name that is not an
    identifier, a kind that is not one of ``ros_codec.TOPICS``, or two topics read as one.
    """
    out: dict[str, str] = {}
    for source, target in (topics or {}).items():
        if not isinstance(source, str) or not isinstance(target, str) or not source.strip("/"):
            raise ConfigError(f"a topic must be named by a topic, got {source!r}: {target!r}")
        source, target = "/" + source.lstrip("/"), "/" + target.lstrip("/")
        robot = robot_of_topic(target)
        if not robot.isidentifier():
            raise ConfigError(
                f"topic {source} is mapped to {target}: it must be /<robot>/<kind>, the robot an identifier"
            )
        if kind_of_topic(target) not in TOPICS:
            raise ConfigError(
                f"topic {source} is mapped to {target}: {kind_of_topic(target)!r} is not a kind openlamp "
                f"reads (the kinds: {', '.join(TOPICS)})"
            )
        out[source] = target
    repeated = sorted(t for t, n in Counter(out.values()).items() if n > 1)
    if repeated:
        raise ConfigError(f"more than one topic is mapped to {', '.join(repeated)}")
    return out


def kind_of_topic(topic: str) -> str:
    """What a robot's topic carries: its names after ``/<robot>/`` (``odometry/lidar``; "" if bare)."""
    parts = topic.strip("/").split("/")
    return "/".join(parts[1:])


def check_mapped_types(rename: Mapping[str, str], types: Mapping[str, str]) -> None:
    """Raise ConfigError when a topic mapped to a kind carries another type than that kind's.

    ``types`` gives each of the bag's topics its message type. An Odometry topic mapped to
    ``/<robot>/imu`` would otherwise be read as odometry, whatever the map says.
    """
    for source, target in rename.items():
        expected, got = TOPICS.get(kind_of_topic(target)), types.get(source)
        if got is not None and expected is not None and got != expected:
            raise ConfigError(
                f"topic {source} is mapped to {target}, a {kind_of_topic(target)} topic of type {expected}, "
                f"but it carries {got}: map it to the kind of its type"
            )


def bare_topics(path: BagPaths, topics: Mapping[str, str] | None = None) -> Counter[str]:
    """The messages of a bag's topics that belong to no robot (after ``topics``), counted by reason.

    ``read_bag`` skips them (it counts them itself when it reads every robot).
    """
    rename = topic_map(topics)
    out: Counter[str] = Counter()
    for topic, (msgtype, count) in bag_topics(path).items():
        use = topic_use(topic, msgtype, rename)
        if not use.robot:
            out[use.why] += count
    return out


def _bare_topic_reason(topic: str, msgtype: str) -> str:
    """Why a topic of no robot is skipped: mapping it to a robot would help only for a type we read."""
    if msgtype in USED_TYPES:
        return f"{topic}: no robot (map it to /<robot>/... in the settings' topics)"
    return f"{topic}: type {msgtype} not used"


@dataclass(frozen=True)
class TopicUse:
    """What ``read_bag`` does with a topic: the robot it belongs to ("" for none), the kind it is read
    as (``points``, ``imu``, ``odometry/lidar``, ...; "" when skipped), and why it is skipped."""

    robot: str
    kind: str
    why: str = ""
    wrong_kind: bool = False
    """Named as a kind of another type (``/<robot>/imu`` carrying Odometry): its topic is not read."""


def topic_use(topic: str, msgtype: str, rename: Mapping[str, str] | None = None) -> TopicUse:
    """What a bag's topic of ``msgtype`` feeds in openlamp, after ``rename`` (a checked ``topic_map``)."""
    named = (rename or {}).get(topic, topic)
    robot, kind = robot_of_topic(named), kind_of_topic(named)
    if not robot:
        return TopicUse("", "", _bare_topic_reason(topic, msgtype))
    if TOPICS.get(kind, msgtype) != msgtype:
        return TopicUse(robot, "", f"{topic}: a {kind} topic must carry {TOPICS[kind]}, not {msgtype}", True)
    if msgtype not in USED_TYPES:
        return TopicUse(robot, "", f"{topic}: type {msgtype} not used")
    if msgtype == TOPICS["odometry/lidar"]:  # decoded by type, its source named by the topic's last name
        return TopicUse(robot, f"odometry/{odometry_source(named)}")
    return TopicUse(robot, next(k for k, t in TOPICS.items() if t == msgtype))


def static_transforms(path: BagPaths) -> dict[str, tuple[str, FloatArray]]:
    """A bag's static transform tree (``/tf_static``): each child frame's parent and ``T_parent_child``."""
    out: dict[str, tuple[str, FloatArray]] = {}
    with open_bags(path, []) as reader:
        wanted = [c for c in reader.connections if is_static_tf(c.topic, c.msgtype)]
        if not wanted:
            return out
        for connection, _, raw in reader.messages(connections=wanted):
            add_static_transforms(out, reader.deserialize(raw, connection), bag_name(path))
    return out


def is_static_tf(topic: str, msgtype: str) -> bool:
    """Whether a topic is a static transform tree (``/tf_static`` of TFMessage)."""
    return msgtype == "tf2_msgs/msg/TFMessage" and topic.rstrip("/").endswith("tf_static")


def add_static_transforms(tree: dict[str, tuple[str, FloatArray]], message: Any, bag: str) -> None:
    """Add the transforms of one decoded TFMessage to ``tree`` (child: parent, ``T_parent_child``)."""
    for transform in message.transforms:
        T = transform_matrix(transform.transform.translation, transform.transform.rotation)
        if not np.all(np.isfinite(T)):
            raise DataError(f"{bag}: a non-finite static transform to {transform.child_frame_id}")
        tree[transform.child_frame_id.lstrip("/")] = (transform.header.frame_id.lstrip("/"), T)


def transform_between(tree: Mapping[str, tuple[str, FloatArray]], base: str, frame: str) -> FloatArray | None:
    """``T_base_frame`` through a transform tree (``static_transforms``), or None when not connected."""

    def to_root(name: str) -> tuple[str, FloatArray]:
        T = np.eye(4)
        seen = {name}
        while name in tree:
            name, T_parent_child = tree[name][0], tree[name][1]
            T = T_parent_child @ T
            if name in seen:  # a cycle: a broken tree
                break
            seen.add(name)
        return name, T

    root_base, T_root_base = to_root(base.lstrip("/"))
    root_frame, T_root_frame = to_root(frame.lstrip("/"))
    if root_base != root_frame:
        return None
    return np.asarray(lie.inverse(T_root_base[None])[0] @ T_root_frame, dtype=float)


def frame_ids(path: BagPaths, topics: Iterable[str]) -> dict[str, tuple[str, str]]:
    """The frame ids of the first message on each topic: (header.frame_id, child_frame_id or "")."""
    out: dict[str, tuple[str, str]] = {}
    wanted = set(topics)
    with open_bags(path, []) as reader:
        for connection in reader.connections:
            if connection.topic not in wanted or connection.topic in out:
                continue
            for _, _, raw in reader.messages(connections=[connection]):
                msg = reader.deserialize(raw, connection)
                header = msg.header.frame_id.lstrip("/") if hasattr(msg, "header") else ""
                out[connection.topic] = (header, str(getattr(msg, "child_frame_id", "")).lstrip("/"))
                break
    return out


def bag_robots(path: BagPaths, topics: Mapping[str, str] | None = None) -> list[str]:
    """The robots of a bag's topics (after ``topics``, see ``topic_map``), in name order.

    Raise DataError when no topic belongs to a robot: a bag of bare topics needs ``topics``.
    """
    rename = topic_map(topics)
    found = bag_topics(path)
    check_mapped_types(rename, {topic: msgtype for topic, (msgtype, _) in found.items()})
    names = sorted({robot_of_topic(rename.get(t, t)) for t in found} - {""})
    if not names:
        raise DataError(
            f"{bag_name(path)}: no topic belongs to a robot (/<robot>/...): map its topics to robots in "
            "a settings file's topics section (lamp run --settings; lamp settings shows it)"
        )
    return names


class BagWriter:
    """Write openlamp messages into a ROS 2 bag (rosbag2, MCAP storage), one connection per topic."""

    def __init__(self, path: str | Path) -> None:
        """Prepare a bag at ``path`` (a folder that must not exist yet)."""
        self.path = Path(path)
        if self.path.exists():
            raise DataError(f"{self.path} exists: a bag is written into a new folder")
        self._store = typestore()
        self._writer: Any = None
        self._connections: dict[str, Any] = {}
        self.counts: Counter[str] = Counter()

    def __enter__(self) -> BagWriter:
        """Open the bag."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        return self

    def write(self, message: SensorMessage) -> None:
        """Append one message (stamped with its own header time)."""
        if self._writer is None:
            raise DataError("the bag is not open: use BagWriter as a context manager")
        fast = fast_cdr(message)
        if fast is not None:
            topic, msgtype, data = fast
        else:
            topic, msgtype, msg = encode(self._store, message)
            data = self._store.serialize_cdr(msg, msgtype)
        self._write(topic, msgtype, message.stamp, data)

    @property
    def store(self) -> Any:
        """The typestore the bag's messages are serialised with (to build ``write_ros``'s messages)."""
        return self._store

    def write_ros(self, topic: str, msgtype: str, stamp: float, message: Any) -> None:
        """Append one ROS message object of ``msgtype`` (built from ``store``'s types) at ``stamp``."""
        if self._writer is None:
            raise DataError("the bag is not open: use BagWriter as a context manager")
        self._write(topic, msgtype, stamp, self._store.serialize_cdr(message, msgtype))

    def _write(self, topic: str, msgtype: str, stamp: float, data: bytes) -> None:
        """Append serialised bytes on ``topic``, its connection made at its first message."""
        connection = self._connections.get(topic)
        if connection is None:
            connection = self._writer.add_connection(topic, msgtype, typestore=self._store)
            self._connections[topic] = connection
        self._writer.write(connection, stamp_ns(stamp), data)
        self.counts[topic] += 1

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        """Close the bag (also after an error, so what was written stays readable), its chunks' CRCs set."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            for file in sorted(self.path.glob("*.mcap")):
                # rosbags writes every CRC as 0 (none): without them a damaged chunk reads as data.
                mcap_integrity.write_chunk_crcs(file)


@dataclass
class BagReport:
    """What reading a bag found: messages per topic, and what was skipped and why."""

    decoded: Counter[str] = field(default_factory=Counter)
    skipped: Counter[str] = field(default_factory=Counter)


def bag_topics(path: BagPaths) -> dict[str, tuple[str, int]]:
    """Return each topic of a ROS 1 or ROS 2 bag with its type and message count."""
    # A command asks this of one bag several times (what it is, its robots, its settings), and each
    # opening parsed its metadata and message definitions again: a tenth of a second per ask.
    signature = _bag_signature(path)
    found = _TOPICS_SEEN.get(signature) if signature is not None else None
    if found is None:
        with open_bags(path) as reader:
            found = {}
            for c in reader.connections:
                _, count = found.get(c.topic, (c.msgtype, 0))
                found[c.topic] = (c.msgtype, count + c.msgcount)
        if signature is not None:
            if len(_TOPICS_SEEN) >= 8:
                _TOPICS_SEEN.pop(next(iter(_TOPICS_SEEN)))
            _TOPICS_SEEN[signature] = found
    return dict(found)


_TOPICS_SEEN: dict[tuple[object, ...], dict[str, tuple[str, int]]] = {}
"""``bag_topics`` of the last bags read, by ``_bag_signature``."""


def _bag_signature(path: BagPaths) -> tuple[object, ...] | None:
    """The bags' files as they are now: path, inode, size and change times of each (None: unknown).

    A rosbag2 folder's files are all in it (its metadata and storage files). A file rewritten in
    place to the same size within the file system's clock tick would look the same: bags are not
    edited so, they are written whole."""
    try:
        parts: list[object] = []
        for bag in bags_in(path):
            files = sorted(bag.path.iterdir()) if bag.path.is_dir() else [bag.path]
            for file in files:
                stat = file.stat()
                parts.append(
                    (str(file.resolve()), stat.st_ino, stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns)
                )
        return tuple(parts)
    except (OSError, DataError):
        return None


_ROS1_CUT = " (a ROS 1 bag keeps its index at its end, and no whole chunk was found before the damage)"


@contextmanager
def open_bags(path: BagPaths, damage: list[BagDamage] | None = None) -> Iterator[MergedReader]:
    """Open one bag or several (``bag_open``: any shape, by what each path is) as one reader.

    Each bag is opened with rosbags, its many failure types turned into one DataError. An MCAP file
    cut short is read up to the cut. With ``damage`` (a list to fill), the chunks of the MCAP files
    are checked first and the damaged ones left out of the reading, each listed there with the cut.
    """
    bags = bags_in(path)
    store = typestore()
    with tempfile.TemporaryDirectory(prefix="openlamp-cut-bag-") as spare, ExitStack() as opened:
        readers = []
        for index, bag in enumerate(bags):
            try:
                reader = open_one(bag, store)
            except Exception as err:  # rosbags raises several unrelated types for broken bags
                # A cut bag is read up to the cut by every reader; only a reader given ``damage`` hears of it.
                cut_dir = Path(spare) / str(index)
                cut_dir.mkdir()
                reader = _open_cut(bag, cut_dir, damage if damage is not None else [])
                if reader is None:
                    hint = _ROS1_CUT if bag.kind == "ros1" and "index" in str(err).lower() else ""
                    raise DataError(f"{bag.path}: cannot open as a ROS bag: {err}{hint}") from None
            opened.callback(reader.close)
            readers.append(reader)
        merged = MergedReader(readers)
        if damage is not None:
            damage.extend(_leave_out_damaged_chunks(merged))
        yield merged


def _mcap_storages(reader: Any) -> list[Any]:
    """The MCAP files of an open AnyReader (rosbags' McapReader of each, for a folder or a file)."""
    from rosbags.rosbag2.storage_mcap import McapReader

    out: list[Any] = []
    for bag in getattr(reader, "readers", []):
        storage = getattr(bag, "storage", None)
        out.extend(s for s in getattr(storage, "storages", [storage]) if isinstance(s, McapReader))
    return out


def _leave_out_damaged_chunks(reader: Any) -> list[BagDamage]:
    """Check every chunk an open reader would read; take the damaged ones out of its chunk index.

    rosbags would raise in the middle of its merged stream at a chunk whose CRC fails (ending the
    whole reading) or, for a chunk written without a CRC, hand on whatever its bytes say.
    """
    out: list[BagDamage] = []
    for storage in _mcap_storages(reader):
        topics = {c.id: (c.topic, c.msgtype) for c in storage.connections}
        kept = []
        with Path(storage.path).open("rb") as stream:
            for info in storage.chunks:
                chunk = mcap_integrity.Chunk(
                    info.chunk_start_offset,
                    info.message_start_time,
                    info.message_end_time,
                    _chunk_crc(stream, info.chunk_start_offset),
                    info.compression,
                    info.chunk_start_offset + 9 + 40 + len(info.compression.encode()),
                    info.compressed_size,
                    info.uncompressed_size,
                )
                stream.seek(chunk.data_offset)
                why = mcap_integrity.chunk_error(storage.path, chunk, stream.read(chunk.compressed_size))
                if why is None:
                    kept.append(info)
                    continue
                where = mcap_integrity.Damage(
                    Path(storage.path), chunk.offset, chunk.start_ns, chunk.end_ns, {}, why
                ).where()
                lost = Counter({topics[c]: n for c, n in info.channel_count.items() if c in topics and n})
                out.append(BagDamage(where, lost))
        storage.chunks[:] = kept
    return out


def _chunk_crc(stream: Any, offset: int) -> int:
    """The CRC a chunk record says its bytes have (0: none written)."""
    stream.seek(offset + 9 + 24)
    head = stream.read(4)
    return int.from_bytes(head, "little") if len(head) == 4 else -1


def _open_cut(bag: BagFile, spare: Path, damage: list[BagDamage]) -> Any:
    """A reader of the part before the cut of a bag whose one MCAP file was cut short, or None.

    The readable records are copied into ``spare`` with an end (a data-end record and a footer
    without summary) so that rosbags reads them by scanning; the cut goes into ``damage``.
    """
    path = bag.path
    if bag.kind == "ros1":
        return _open_salvaged_ros1(path, spare, damage)
    if bag.kind == "mcap":
        files = [path]
    elif bag.kind == "rosbag2":
        files = [f for f in sorted(path.iterdir()) if f.is_file() and file_kind(f) == "mcap"]
    else:
        files = []
    if len(files) != 1:
        return None
    try:
        _, cut = mcap_integrity.walk_chunks(files[0])
    except (DataError, OSError):
        return None
    if cut is None:
        return None
    copy = spare / (files[0].stem + ".mcap")
    mcap_integrity.write_readable_prefix(files[0], cut.offset, copy)
    try:
        reader = open_one(BagFile(copy, "mcap"), typestore())
    except Exception:  # the part before the cut is no bag either
        return None
    lost = _lost_after_cut(path, reader)
    damage.append(BagDamage(cut.where(), lost))
    return reader


def _open_salvaged_ros1(path: Path, spare: Path, damage: list[BagDamage]) -> Any:
    """A reader of the whole chunks of a ROS 1 bag without its index (``ros1_salvage``), or None."""
    copy = spare / (path.stem + ".bag")
    try:
        found = salvage_ros1(path, copy)
        if found is None:
            return None
        reader = open_one(BagFile(copy, "ros1"), typestore())
    except Exception:  # the part before the damage is no bag either
        return None
    # The counts of what came after the damage were in the lost index.
    damage.append(BagDamage(found.where(path), Counter()))
    return reader


def _lost_after_cut(path: Path, reader: Any) -> Counter[tuple[str, str]]:
    """The messages a cut bag's metadata.yaml counts beyond those of the readable part, by topic."""
    import yaml

    meta = path / "metadata.yaml"
    if not meta.is_file():
        return Counter()
    try:
        info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]["topics_with_message_count"]
        said = {
            (t["topic_metadata"]["name"], t["topic_metadata"]["type"]): int(t["message_count"]) for t in info
        }
    except Exception:  # an unreadable metadata.yaml only loses the count
        return Counter()
    have = Counter({(c.topic, c.msgtype): c.msgcount for c in reader.connections})
    return Counter({key: n - have[key] for key, n in said.items() if n > have[key]})


@dataclass
class BagDamage:
    """A damaged part of a bag left out of the reading: where (one phrase) and the messages it held, by
    (topic, type)."""

    where: str
    lost: Counter[tuple[str, str]]


def bag_damage(path: BagPaths) -> list[BagDamage]:
    """The damaged parts of a bag (or of several): chunks failing their checks, a cut end."""
    damage: list[BagDamage] = []
    with open_bags(path, damage):
        pass
    return damage


def check_bag(path: BagPaths) -> None:
    """Raise DataError naming the first damaged chunk or cut end of a bag (``lamp run --strict``)."""
    damage = bag_damage(path)
    if damage:
        first = damage[0]
        raise DataError(
            f"{first.where}: {sum(first.lost.values()):,} messages cannot be read"
            + (f" ({len(damage) - 1} more damaged parts)" if len(damage) > 1 else "")
            + " (without --strict the run skips them, with a warning)"
        )


def read_bag(
    path: BagPaths,
    robots: Iterable[str] | None = None,
    report: BagReport | None = None,
    topics: Mapping[str, str] | None = None,
    strict: bool = False,
    warn: bool = True,
) -> Iterator[SensorMessage]:
    """Yield the openlamp messages of a ROS 1 or ROS 2 bag in time order.

    ``topics`` renames the bag's topics first (``topic_map``). Topics of unknown types are skipped
    and counted in ``report``, and so, when every robot is read, are topics of no robot; a message
    that cannot be decoded is skipped, counted and logged, and reading goes on. A damaged MCAP chunk
    (its CRC, size or compression fails) is skipped whole and a bag cut short is read up to the cut:
    each such part is one warning (unless ``warn`` is False: a reader beside another that warns) and
    its messages of the wanted robots are counted in ``report``; with ``strict`` it is a DataError.
    """
    wanted = None if robots is None else set(robots)
    report = report if report is not None else BagReport()
    rename = topic_map(topics)
    damage: list[BagDamage] = []
    with open_bags(path, damage) as reader:
        if strict and damage:
            check_bag(path)
        _count_damage(damage, rename, wanted, report, warn)
        check_mapped_types(rename, {c.topic: c.msgtype for c in reader.connections})
        named = {c.id: rename.get(c.topic, c.topic) for c in reader.connections}
        connections = _robot_connections(reader, rename, wanted, report, warn)
        if not connections:
            return  # rosbags reads every connection when given none
        stream = reader.messages(connections=connections)
        # ROS 1 bags serialise differently: only rosbag2 (CDR) connections take the fast path.
        cdr = {c.id: reader.is_cdr(c) for c in connections}
        while True:
            try:
                connection, _, raw = next(stream)
            except StopIteration:
                return
            except Exception as err:  # a record broken past what the chunk checks see: keep what was read
                log.warning("%s: stopped reading at a damaged record: %s", bag_name(path), err)
                report.skipped["damaged record"] += 1
                return
            topic = named[connection.id]
            try:
                message = fast_decode(topic, connection.msgtype, raw) if cdr[connection.id] else None
                if message is None:
                    message = decode(topic, connection.msgtype, reader.deserialize(raw, connection))
            except Exception as err:
                log.warning("%s: cannot decode a message on %s: %s", bag_name(path), connection.topic, err)
                report.skipped[f"{connection.topic}: undecodable"] += 1
                continue
            if message is None:
                report.skipped[f"{connection.topic}: type {connection.msgtype} not used"] += 1
                continue
            report.decoded[connection.topic] += 1
            yield message


def _count_damage(
    damage: list[BagDamage], rename: Mapping[str, str], wanted: set[str] | None, report: BagReport, warn: bool
) -> None:
    """Warn once per damaged part of a bag and count its messages of the wanted robots as skipped."""
    for part in damage:
        mine = sum(
            n
            for (topic, _), n in part.lost.items()
            if (robot := robot_of_topic(rename.get(topic, topic))) and (wanted is None or robot in wanted)
        )
        if warn:
            total = sum(part.lost.values())
            log.warning(
                "%s: %s messages lost, read without them (lamp run --strict stops instead)",
                part.where,
                f"{total:,}" if total else "an unknown number of",
            )
        count = mine if part.lost else 1  # a cut end of unknown size still counts, once per reader
        if count:
            report.skipped[f"{part.where}: damaged, skipped"] += count


def _robot_connections(
    reader: Any, rename: Mapping[str, str], wanted: set[str] | None, report: BagReport, warn: bool = True
) -> list[Any]:
    """The bag's connections of the wanted robots; with every robot wanted, count the topics of none.

    A topic named as a kind whose type it does not carry (``/<robot>/imu`` of Odometry) is not read:
    its messages are counted, with one warning.
    """
    connections = []
    for c in reader.connections:
        use = topic_use(c.topic, c.msgtype, rename)
        if not use.robot:
            if wanted is None:
                report.skipped[use.why] += c.msgcount
        elif wanted is not None and use.robot not in wanted:
            continue
        elif use.wrong_kind:
            if warn:
                log.warning("%s: its %s messages are not read", use.why, f"{c.msgcount:,}")
            report.skipped[use.why] += c.msgcount
        else:  # a type openlamp does not use is counted message by message as it is read
            connections.append(c)
    return connections
