"""The readable part of a ROS 1 bag that has lost its index: cut short, or never closed by its recorder.

A ROS 1 bag (format 2.0) keeps the index a reader needs (its connections, where each chunk lies) at
its end, written when the recorder closes it. A bag cut short by a full disk or a copy that stopped,
or left unclosed by a recorder that died, has none, and rosbags refuses it; ROS's own answer is
``rosbag reindex``, which users of ROS 2 machines do not have. The records before the damage are
still there in order: each chunk holds the connection records of the topics it first carries, then
the messages. Walking the records from the start finds every whole chunk, and the readable part is
written out again as a bag with its index (rosbags' writer), which any reader opens.

The record layout (http://wiki.ros.org/Bags/Format/2.0): a 4-byte little-endian header length, the
header (fields of a 4-byte length and ``name=value``), a 4-byte data length, the data. Header field
``op`` says the record: 0x02 message data, 0x03 bag header, 0x04 index data, 0x05 chunk, 0x06 chunk
info, 0x07 connection.
"""

from __future__ import annotations

import bz2
import mmap
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from openlamp.errors import DataError

MAGIC = b"#ROSBAG V2.0\n"
_OP_MESSAGE, _OP_CHUNK, _OP_CONNECTION = 0x02, 0x05, 0x07
_MAX_RECORD = 1 << 31
"""No header or data of a real bag is this long; a length above it is damage, not a record."""


@dataclass
class Salvage:
    """What was read from a damaged ROS 1 bag: the byte where the readable part ends, and its counts."""

    end: int
    size: int
    chunks: int = 0
    messages: int = 0
    last_ns: int | None = None
    why: str = ""
    topics: dict[int, tuple[str, str]] = field(default_factory=dict)

    def where(self, path: Path) -> str:
        """One phrase saying where the damage is, for a warning."""
        after = f", the last stamped {self.last_ns / 1e9:.3f} s" if self.last_ns is not None else ""
        return (
            f"{path}: no index (a ROS 1 bag cut short or never closed), read up to byte {self.end:,} "
            f"of {self.size:,} ({self.chunks} whole chunks, {self.messages} messages{after}): {self.why}"
        )


def _fields(header: bytes) -> dict[str, bytes]:
    """A record header's fields by name (raise DataError when the lengths do not add up)."""
    out: dict[str, bytes] = {}
    at = 0
    while at < len(header):
        if at + 4 > len(header):
            raise DataError("a header field is cut")
        (size,) = struct.unpack_from("<I", header, at)
        at += 4
        item = header[at : at + size]
        if len(item) != size or b"=" not in item:
            raise DataError("a header field is malformed")
        name, value = item.split(b"=", 1)
        out[name.decode("ascii", "replace")] = value
        at += size
    return out


def _records(data: Any, start: int) -> Iterator[tuple[int, dict[str, bytes], bytes, int]]:
    """(offset, header fields, data, next offset) of each whole record from ``start``; stops at the damage
    by raising DataError saying what it is."""
    at = start
    while at < len(data):
        if at + 4 > len(data):
            raise DataError(f"cut in a record's header length at byte {at:,}")
        (header_len,) = struct.unpack_from("<I", data, at)
        if header_len > _MAX_RECORD or at + 4 + header_len + 4 > len(data):
            raise DataError(f"cut in a record's header at byte {at:,}")
        header = _fields(data[at + 4 : at + 4 + header_len])
        (data_len,) = struct.unpack_from("<I", data, at + 4 + header_len)
        body_at = at + 8 + header_len
        if data_len > _MAX_RECORD or body_at + data_len > len(data):
            raise DataError(f"cut in a record's data at byte {at:,}")
        yield at, header, data[body_at : body_at + data_len], body_at + data_len
        at = body_at + data_len


def _chunk_data(header: dict[str, bytes], data: bytes) -> bytes:
    """A chunk's records, decompressed (``none``, ``bz2`` or ``lz4`` as ROS 1 writes them)."""
    compression = header.get("compression", b"none").decode("ascii", "replace")
    if compression == "none":
        return data
    if compression == "bz2":
        return bz2.decompress(data)
    if compression == "lz4":
        import lz4.frame  # rosbags' own dependency for ROS 1 bags

        return bytes(lz4.frame.decompress(data))
    raise DataError(f"unknown chunk compression {compression!r}")


def _connection(header: dict[str, bytes], data: bytes) -> tuple[int, str, dict[str, str]]:
    """A connection record's id, topic and its connection header (type, md5sum, definition, ...)."""
    (conn,) = struct.unpack("<I", header["conn"])
    info = {name: value.decode("utf-8", "replace") for name, value in _fields(data).items()}
    return conn, header["topic"].decode("utf-8", "replace"), info


def _ros2_name(msgtype: str) -> str:
    """``pkg/Name`` as rosbags names types (``pkg/msg/Name``), which its ROS 1 writer turns back."""
    package, _, name = msgtype.partition("/")
    return msgtype if "/msg/" in msgtype or not name else f"{package}/msg/{name}"


def salvage_ros1(path: Path, target: Path) -> Salvage | None:
    """Write the whole chunks of ROS 1 bag ``path`` before its damage into ``target`` as an indexed bag.

    Return what was kept, or None when ``path`` is no ROS 1 bag or holds no whole chunk.
    """
    with path.open("rb") as stream:
        if stream.read(len(MAGIC)) != MAGIC:
            return None
        # Mapped, not read: a ROS 1 bag may be tens of gigabytes; only its chunks are copied out.
        with mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ) as data:
            return _salvage(data, target)


def _salvage(data: Any, target: Path) -> Salvage | None:
    """``salvage_ros1`` on the bag's bytes (a memory map), chunk by chunk (a bag may not fit in memory)."""
    from rosbags.rosbag1 import Writer

    found = Salvage(end=len(MAGIC), size=len(data))
    writer = None
    opened: dict[int, Any] = {}
    try:
        for _, header, body, after in _records(data, len(MAGIC)):
            if header.get("op") == bytes([_OP_CHUNK]):
                connections, messages = _chunk_records(header, body)
                if writer is None:
                    writer = Writer(target)
                    writer.open()
                _copy_chunk(writer, opened, found, connections, messages)
            found.end = after
    except (DataError, KeyError, struct.error, OSError, ValueError, EOFError) as err:
        found.why = str(err) or type(err).__name__
    else:
        found.why = "its index is missing"
    finally:
        if writer is not None:
            writer.close()
    return found if writer is not None else None


Connection = tuple[int, str, dict[str, str]]
Message = tuple[int, int, bytes]


def _chunk_records(header: dict[str, bytes], body: bytes) -> tuple[list[Connection], list[Message]]:
    """The connection records and messages (connection, stamp in ns, bytes) of one whole chunk."""
    connections, messages = [], []
    for _, inner, payload, _ in _records(_chunk_data(header, body), 0):
        op = inner.get("op")
        if op == bytes([_OP_CONNECTION]):
            connections.append(_connection(inner, payload))
        elif op == bytes([_OP_MESSAGE]):
            (conn,) = struct.unpack("<I", inner["conn"])
            sec, nsec = struct.unpack("<II", inner["time"])
            messages.append((conn, sec * 1_000_000_000 + nsec, bytes(payload)))
    return connections, messages


def _copy_chunk(
    writer: Any,
    opened: dict[int, Any],
    found: Salvage,
    connections: list[Connection],
    messages: list[Message],
) -> None:
    """Write one chunk's connections (the first time each is seen) and messages into the salvaged bag."""
    for conn, topic, info in connections:
        if conn not in opened:
            opened[conn] = writer.add_connection(
                topic,
                _ros2_name(info.get("type", "")),
                msgdef=info.get("message_definition", ""),
                md5sum=info.get("md5sum", ""),
                callerid=info.get("callerid"),
                latching=int(info["latching"]) if info.get("latching", "").isdigit() else None,
            )
            found.topics[conn] = (topic, info.get("type", ""))
    for conn, stamp, payload in messages:
        if conn in opened:  # a message before its connection record is damage too
            writer.write(opened[conn], stamp, payload)
            found.messages += 1
            found.last_ns = stamp if found.last_ns is None else max(found.last_ns, stamp)
    found.chunks += 1
