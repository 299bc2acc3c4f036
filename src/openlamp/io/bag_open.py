"""Bags of any shape, one or several at once: what each path is (by its content, not its name), and one
reader that merges them in time order.

rosbags' AnyReader decides between ROS 1 and ROS 2 by the names' suffixes (a ROS 2 folder named
``run1.bag`` is opened as a ROS 1 file) and reads several bags only when all are of one ROS version.
Here each path is looked at first: a folder with a ``metadata.yaml`` is a rosbag2 folder, a folder
without one holds bags of its own (its ``.mcap``, ``.db3`` or ROS 1 files), and a file is what its
first bytes say (MCAP, SQLite, ROS 1). Each bag gets its own AnyReader of the right kind, and
``MergedReader`` puts them behind one set of connections with one merged message stream. A storage
file read alone, without the ``metadata.yaml`` that said its messages were zstd-compressed, has each
compressed message decompressed as it is read (a zstd frame's magic is never a CDR message's start).
"""

from __future__ import annotations

import heapq
from collections.abc import Collection, Generator, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from openlamp.errors import DataError

BagPaths = str | Path | Sequence[str | Path]
"""One bag or several (read as one, in time order)."""

MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
"""A zstd frame's first bytes; a CDR message starts with its encapsulation header (0x00 0x01 ...) instead."""
_STORAGE_SUFFIX = {"mcap": ".mcap", "db3": ".db3"}

EXPECTED = (
    "a bag is a rosbag2 folder (with metadata.yaml), an .mcap or .db3 file, or a ROS 1 bag file "
    "(#ROSBAG V2.0), or a folder of such files"
)


@dataclass(frozen=True)
class BagFile:
    """One bag to open: its path and its kind (``rosbag2`` folder, ``mcap``, ``db3`` or ``ros1`` file)."""

    path: Path
    kind: str


def as_paths(paths: BagPaths) -> list[Path]:
    """The bags given, as a list of paths (one bag or several)."""
    if isinstance(paths, str | Path):
        return [Path(paths)]
    return [Path(p) for p in paths]


def bag_name(paths: BagPaths) -> str:
    """The bags as they are named in a message: one path, or the paths joined by commas."""
    return ", ".join(str(p) for p in as_paths(paths))


def file_kind(path: Path) -> str | None:
    """What a file is by its first bytes: ``mcap``, ``db3`` (SQLite), ``ros1``, or None for none of them."""
    try:
        with path.open("rb") as stream:
            head = stream.read(16)
    except OSError:
        return None
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "db3"
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    return None


def bag_files(path: Path) -> list[BagFile]:
    """The bags one path holds: itself (a rosbag2 folder or a bag file), or the bag files of a folder.

    Raise DataError, saying what a bag is, for a path that is none of these.
    """
    if not path.exists():
        raise DataError(f"{path}: no such bag")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return [BagFile(path, "rosbag2")]
        found = [BagFile(f, kind) for f in sorted(path.iterdir()) if f.is_file() and (kind := file_kind(f))]
        if not found:
            raise DataError(f"{path}: a folder with no metadata.yaml and no bag file in it: {EXPECTED}")
        return found
    kind = file_kind(path)
    if kind is None:
        raise DataError(f"{path}: not a bag (its first bytes are none of MCAP, SQLite, ROS 1): {EXPECTED}")
    return [BagFile(path, kind)]


def bags_in(paths: BagPaths) -> list[BagFile]:
    """Every bag the paths hold, in order; DataError for a bag given twice (it would count twice)."""
    bags = [bag for p in as_paths(paths) for bag in bag_files(p)]
    seen: dict[Path, Path] = {}
    for bag in bags:
        real = bag.path.resolve()
        if real in seen:
            raise DataError(f"{bag.path}: this bag is given twice (also as {seen[real]}); give each bag once")
        seen[real] = bag.path
    return bags


def open_one(bag: BagFile, store: Any) -> Any:
    """An open AnyReader of one bag, built for its kind whatever its name (rosbags' errors pass through)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag2 import Reader as Reader2
    from rosbags.typesys import Stores, get_typestore

    class _KnownKind(AnyReader):
        """AnyReader over one bag whose ROS version openlamp decided (rosbags guesses it from the suffix)."""

        def __init__(self, reader: Any, ros2: bool) -> None:
            # What AnyReader.__init__ sets, with the reader chosen here.
            self.paths = [bag.path]
            self.is2 = ros2
            self.stack = None
            self.connections = []
            self.default_typestore = store
            self.typestore = get_typestore(Stores.EMPTY)
            self.readers = [reader]

        def messages(
            self, connections: Collection[Any] = (), start: int | None = None, stop: int | None = None
        ) -> Generator[tuple[Any, int, bytes], None, None]:
            """Its messages; alone, a storage file of a message-compressed bag has its messages in zstd."""
            stream = super().messages(connections, start, stop)
            if bag.kind not in _STORAGE_SUFFIX:
                yield from stream
                return
            for connection, stamp, raw in stream:
                yield connection, stamp, _unzstd(raw) if raw[:4] == ZSTD_MAGIC else raw

    if bag.kind == "ros1":
        reader: Any = _KnownKind(Reader1(bag.path), ros2=False)
    elif bag.kind == "rosbag2" or bag.path.suffix == _STORAGE_SUFFIX[bag.kind]:
        reader = _KnownKind(Reader2(bag.path), ros2=True)
    else:  # a storage file under another name: rosbags picks its storage by the suffix
        reader = _KnownKind(_storage_file(bag), ros2=True)
    reader.open()
    return reader


def _unzstd(raw: bytes) -> bytes:
    """One message's zstd frame decompressed (rosbags' own zstd: the standard library's from 3.14)."""
    try:
        from compression import zstd  # type: ignore[import-not-found]
    except ImportError:
        from backports import zstd
    return bytes(zstd.decompress(raw))


def _storage_file(bag: BagFile) -> Any:
    """rosbags' ROS 2 Reader of a bare storage file, its storage chosen by ``bag.kind``, not its suffix."""
    from rosbags.rosbag2 import Reader as Reader2

    class _Named(Reader2):
        def __init__(self) -> None:
            # What Reader.__init__ sets, with the storage plugin of the file's kind.
            self.path = bag.path
            self.is_open = False
            self.storage = Reader2.STORAGE_PLUGINS[_STORAGE_SUFFIX[bag.kind]](bag.path)

    return _Named()


class MergedReader:
    """Several open AnyReaders behind one list of connections and one stream in time order.

    Connections are numbered anew (each bag numbers its own from 1); ``deserialize`` takes the
    connection, as a ROS 1 and a ROS 2 bag serialise the same type differently.
    """

    def __init__(self, readers: list[Any]) -> None:
        """Take the open readers (closed by ``close``)."""
        self.parts = readers
        self.connections: list[Any] = []
        self._part: dict[int, tuple[Any, Any]] = {}  # new id -> (reader, its own connection)
        self._new: dict[tuple[int, int], Any] = {}  # (reader index, own id) -> new connection
        for index, reader in enumerate(readers):
            for connection in reader.connections:
                new = connection._replace(id=len(self.connections) + 1)
                self.connections.append(new)
                self._part[new.id] = (reader, connection)
                self._new[(index, connection.id)] = new

    @property
    def readers(self) -> list[Any]:
        """rosbags' readers of every bag (one per bag)."""
        return [r for reader in self.parts for r in reader.readers]

    def messages(self, connections: Sequence[Any] = ()) -> Iterator[tuple[Any, int, bytes]]:
        """(connection, log time in ns, raw bytes) of the connections given (all when none), in time order."""
        wanted = connections or self.connections
        streams = []
        for index, reader in enumerate(self.parts):
            own = [self._part[c.id][1] for c in wanted if self._part[c.id][0] is reader]
            if own:
                streams.append(self._renamed(index, reader.messages(connections=own)))
        if len(streams) == 1:
            return streams[0]
        return heapq.merge(*streams, key=lambda item: item[1])

    def _renamed(self, index: int, stream: Iterator[Any]) -> Iterator[tuple[Any, int, bytes]]:
        for connection, stamp, raw in stream:
            yield self._new[(index, connection.id)], stamp, raw

    def deserialize(self, raw: bytes, connection: Any) -> Any:
        """A message of ``connection`` decoded by the reader of its bag."""
        return self._part[connection.id][0].deserialize(raw, connection.msgtype)

    def is_cdr(self, connection: Any) -> bool:
        """Whether a connection's messages are CDR (a ROS 2 bag's), not ROS 1 serialised."""
        return bool(self._part[connection.id][0].is2)

    def close(self) -> None:
        """Close every bag."""
        for reader in self.parts:
            reader.close()
