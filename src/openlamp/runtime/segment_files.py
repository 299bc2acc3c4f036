"""Append-only segment files with a per-record checksum: what the outbox and the session log stand on.

A store is one folder: ``manifest.json`` (kind, robot, format version), a ``lock`` file held with
``flock`` while a process has the store open, and segment files named after the sequence number of
their first record (``00000000000000000001.seg``). A segment starts with an 8-byte magic; each record
is a 16-byte header (payload length u32, seq u64, CRC32 u32, little-endian) and the payload. The CRC
covers the length, the seq and the payload, so a record whose header was torn is caught as well as
one whose payload was.

Every append is written with one ``write`` and flushed to the disk (``fsync``) before it returns; a
segment is created under a temporary name, synced, renamed into place and the folder synced, so a
segment never exists without its magic. Only the last segment can end in a record that was being
written when the process died: reopening drops it (truncating the file) with one logged warning. A
bad record anywhere else means the disk or a person changed a file; that is a DataError naming the
file and the byte offset, never a silent skip.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

from openlamp.errors import DataError

try:  # POSIX; elsewhere a second process on the same folder is not detected
    import fcntl
except ImportError:  # pragma: no cover - not on Linux
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
LOCK = "lock"
SEGMENT_SUFFIX = ".seg"
TRASH_SUFFIX = ".trash"  # a segment being deleted by a compaction
TMP_SUFFIX = ".tmp"  # a file being written before its rename into place
MAGIC = b"OLAMPSG1"
HEADER = struct.Struct("<IQI")  # payload length, seq, CRC32 of (length, seq, payload)
MAX_RECORD_BYTES = 256 * 1024 * 1024  # above the wire's bound of one message, below a broken length field
DEFAULT_SEGMENT_BYTES = 8 * 1024 * 1024


@dataclass(frozen=True)
class Location:
    """Where bytes of a payload lie in a segment file, to read them back when they are needed."""

    path: Path
    offset: int
    length: int

    def part(self, skip: int) -> Location:
        """The same payload without its first ``skip`` bytes."""
        return Location(self.path, self.offset + skip, self.length - skip)


@dataclass(frozen=True)
class Record:
    """One record read back from a segment: its seq, payload, and where it was found."""

    seq: int
    payload: bytes
    path: Path
    offset: int

    @property
    def location(self) -> Location:
        """Where the payload lies."""
        return Location(self.path, self.offset + HEADER.size, len(self.payload))


@dataclass
class _Segment:
    path: Path
    first_seq: int
    last_seq: int  # first_seq - 1 while empty
    size: int


def fsync_folder(folder: Path) -> None:
    """Make a file's creation, rename or removal in ``folder`` durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_durably(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically and durably (temporary file, fsync, rename, folder fsync)."""
    tmp = path.with_name(path.name + TMP_SUFFIX)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        _write_all(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    fsync_folder(path.parent)


def read_json(path: Path) -> dict[str, Any]:
    """A small JSON object of a store (manifest, ack state), or a DataError that names the file."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: unreadable ({err})") from None
    if not isinstance(doc, dict):
        raise DataError(f"{path}: expected a JSON object")
    return doc


def as_payload(payload: bytes) -> bytes:
    """``payload`` as bytes (a bytearray or memoryview is copied); anything else is a TypeError."""
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, bytearray | memoryview):
        return bytes(payload)
    raise TypeError(f"a payload must be bytes, got {type(payload).__name__}")


def _write_all(fd: int, data: bytes | memoryview) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _a(noun: str) -> str:
    return f"{'an' if noun[:1] in 'aeiou' else 'a'} {noun}"


def _segment_name(first_seq: int) -> str:
    return f"{first_seq:020d}{SEGMENT_SUFFIX}"


def _crc(length: int, seq: int, payload: bytes | memoryview) -> int:
    return zlib.crc32(payload, zlib.crc32(struct.pack("<IQ", length, seq)))


def encode_record(seq: int, payload: bytes) -> bytes:
    """The bytes of one record: header and payload."""
    return HEADER.pack(len(payload), seq, _crc(len(payload), seq, payload)) + payload


class _Torn(Exception):
    """The last segment ends in a record that was never completely written."""

    def __init__(self, offset: int, why: str) -> None:
        super().__init__(why)
        self.offset = offset
        self.why = why


def _parse(path: Path, data: bytes, last: bool, end: int | None = None) -> Iterator[tuple[int, int, bytes]]:
    """Yield (offset, seq, payload) of each record of a segment; raise _Torn or DataError at a bad one.

    A bad record is torn (only possible in the last segment) when it runs past the end of the file or
    when nothing but zeros follows its start (a file extended by a power cut); anything else is
    corruption in the middle of the file.
    """
    size = len(data) if end is None else end
    if data[: len(MAGIC)] != MAGIC:
        if last and size < len(MAGIC):
            raise _Torn(0, "a segment header cut short")
        raise DataError(f"{path}: not an openlamp segment file (bad magic at byte 0)")
    offset = len(MAGIC)
    while offset < size:
        if size - offset < HEADER.size:
            _bad(path, data, offset, size, last, "a record header cut short", past_end=True)
        length, seq, crc = HEADER.unpack_from(data, offset)
        stop = offset + HEADER.size + length
        if length > MAX_RECORD_BYTES or stop > size:
            _bad(path, data, offset, size, last, f"a record of {length} bytes running past the end", True)
        payload = data[offset + HEADER.size : stop]
        if _crc(length, seq, payload) != crc:
            _bad(path, data, offset, size, last, "a CRC mismatch", past_end=stop == size)
        yield offset, seq, payload
        offset = stop


def _bad(path: Path, data: bytes, offset: int, size: int, last: bool, why: str, past_end: bool) -> NoReturn:
    if last and (past_end or not data[offset:size].strip(b"\x00")):
        raise _Torn(offset, why)
    raise DataError(
        f"{path}: corrupt record at byte {offset} ({why}) with data after it; the file was changed "
        "after it was written: move the folder aside and restore it from a copy"
    )


class SegmentLog:
    """A folder of append-only segments of (seq, payload) records, durable on every append."""

    def __init__(
        self,
        folder: Path,
        kind: str,
        robot: str | None,
        counts: Counter[str],
        segment_bytes: int = DEFAULT_SEGMENT_BYTES,
    ) -> None:
        """Open or create the store ``folder`` of ``kind``, refusing another kind's or robot's folder."""
        if segment_bytes < 1:
            raise ValueError(f"segment_bytes must be positive, got {segment_bytes}")
        self.folder = Path(folder)
        self.kind = kind
        self.counts = counts
        self.segment_bytes = segment_bytes
        self._segments: list[_Segment] = []
        self._fd: int | None = None  # the last segment, open for appending
        self._lock_fd: int | None = None
        self.manifest = self._claim(robot)

    # -- opening -------------------------------------------------------------------------------------
    def _claim(self, robot: str | None) -> dict[str, Any]:
        folder = self.folder
        if folder.exists() and not folder.is_dir():
            raise DataError(f"{folder}: not a folder; give a folder for the {self.kind}")
        folder.mkdir(parents=True, exist_ok=True)
        manifest_path = folder / MANIFEST
        if manifest_path.exists():
            manifest = self._check_manifest(read_json(manifest_path), robot)
            self._lock()
        else:
            others = sorted(p.name for p in folder.iterdir() if not p.name.endswith(TMP_SUFFIX))
            if others and others != [LOCK]:
                raise DataError(
                    f"{folder}: holds other files ({', '.join(others[:3])}) and no {MANIFEST}; "
                    f"give an empty or new folder for the {self.kind}"
                )
            self._lock()
            manifest = {"kind": self.kind, "robot": robot or "", "format": FORMAT_VERSION}
            write_durably(manifest_path, json.dumps(manifest, indent=1).encode() + b"\n")
        for leftover in folder.iterdir():
            if leftover.name.endswith((TMP_SUFFIX, TRASH_SUFFIX)):
                leftover.unlink()
        return manifest

    def _check_manifest(self, manifest: dict[str, Any], robot: str | None) -> dict[str, Any]:
        where = self.folder / MANIFEST
        if manifest.get("kind") != self.kind:
            raise DataError(
                f"{where}: this folder holds an openlamp {manifest.get('kind')!r}, not {_a(self.kind)}"
            )
        if manifest.get("format") != FORMAT_VERSION:
            raise DataError(
                f"{where}: {self.kind} format {manifest.get('format')!r}; "
                f"this openlamp reads {FORMAT_VERSION}"
            )
        if robot is not None and manifest.get("robot") != robot:
            raise DataError(
                f"{where}: this is robot {manifest.get('robot')!r}'s {self.kind}, not {robot!r}'s"
            )
        return manifest

    def _lock(self) -> None:
        if fcntl is None:  # pragma: no cover
            return
        fd = os.open(self.folder / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise DataError(
                f"{self.folder}: the {self.kind} is already open (in another process, or in this one)"
            ) from None
        self._lock_fd = fd

    def recover(self) -> Iterator[Record]:
        """Read every record once, in order, checking it; drop a torn tail of the last segment."""
        paths = sorted(p for p in self.folder.iterdir() if p.name.endswith(SEGMENT_SUFFIX))
        previous: int | None = None
        for index, path in enumerate(paths):
            first = self._first_seq_of(path)
            if previous is not None and first != previous + 1:
                raise DataError(f"{path}: starts at seq {first} but the segment before it ends at {previous}")
            segment = _Segment(path, first, first - 1, 0)
            last = index == len(paths) - 1
            data = path.read_bytes()
            try:
                for offset, seq, payload in _parse(path, data, last):
                    expected = segment.last_seq + 1
                    if seq != expected:
                        raise DataError(f"{path}: record at byte {offset} has seq {seq}, expected {expected}")
                    segment.last_seq = seq
                    yield Record(seq, payload, path, offset)
                segment.size = len(data)
            except _Torn as torn:
                segment.size = self._drop_torn_tail(path, len(data), torn)
            previous = segment.last_seq
            if last and segment.last_seq < first and segment.size:
                # Made just before the process stopped, before its first record: the next append
                # may have another seq than its name says.
                path.unlink()
                fsync_folder(self.folder)
            elif segment.size:
                self._segments.append(segment)
        self._open_last()

    def _first_seq_of(self, path: Path) -> int:
        stem = path.name[: -len(SEGMENT_SUFFIX)]
        if not stem.isdigit() or int(stem) < 1:
            raise DataError(f"{path}: not a segment name of the {self.kind} (a first seq expected)")
        return int(stem)

    def _drop_torn_tail(self, path: Path, size: int, torn: _Torn) -> int:
        self.counts["torn_tail"] += 1
        log.warning(
            "%s: dropped %d bytes at byte %d (%s): a record being written when the process stopped",
            path,
            size - torn.offset,
            torn.offset,
            torn.why,
        )
        if torn.offset < len(MAGIC):
            path.unlink()
            fsync_folder(self.folder)
            return 0
        os.truncate(path, torn.offset)
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        return torn.offset

    def _open_last(self) -> None:
        if self._segments:
            self._fd = os.open(self._segments[-1].path, os.O_WRONLY | os.O_APPEND)

    # -- writing -------------------------------------------------------------------------------------
    def append(self, seq: int, payload: bytes) -> Location:
        """Write one record and sync it to the disk before returning; where its payload lies."""
        return self.append_many([(seq, payload)])[0]

    def append_many(self, records: list[tuple[int, bytes]]) -> list[Location]:
        """Write records of consecutive seqs with one write and one sync, before returning.

        They go into one segment (a batch may take it past ``segment_bytes``), so a failed write cuts
        the whole batch off again. A kill inside the write can leave the first records whole and the
        next one torn: the next open drops the torn one, as for a single record.
        """
        if not records:
            return []
        for _, payload in records:
            if len(payload) > MAX_RECORD_BYTES:
                raise DataError(
                    f"a payload of {len(payload)} bytes; the {self.kind} stores at most {MAX_RECORD_BYTES}"
                )
        if self._fd is None or self._segments[-1].size >= self.segment_bytes:
            self._start_segment(records[0][0])
        assert self._fd is not None
        data = b"".join(encode_record(seq, payload) for seq, payload in records)
        segment = self._segments[-1]
        try:
            _write_all(self._fd, data)
            os.fsync(self._fd)
        except OSError:
            # A full disk or an I/O error: cut the half-written batch off again, or the next append
            # would follow it and turn a torn tail into corruption in the middle of the file.
            os.ftruncate(self._fd, segment.size)
            raise
        locations = []
        offset = segment.size
        for _, payload in records:
            locations.append(Location(segment.path, offset + HEADER.size, len(payload)))
            offset += HEADER.size + len(payload)
        segment.size += len(data)
        segment.last_seq = records[-1][0]
        return locations

    def read_at(self, locations: list[Location]) -> list[bytes]:
        """The payloads at ``locations`` (each file opened once), read back from the disk."""
        out = []
        handles: dict[Path, int] = {}
        try:
            for where in locations:
                if where.path not in handles:
                    handles[where.path] = os.open(where.path, os.O_RDONLY)
                data = os.pread(handles[where.path], where.length, where.offset)
                if len(data) != where.length:
                    raise DataError(f"{where.path}: cut short at byte {where.offset} while it was open")
                out.append(data)
        finally:
            for fd in handles.values():
                os.close(fd)
        return out

    def _start_segment(self, first_seq: int) -> None:
        path = self.folder / _segment_name(first_seq)
        tmp = path.with_name(path.name + TMP_SUFFIX)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        try:
            _write_all(fd, MAGIC)
            os.fsync(fd)
            os.rename(tmp, path)
            fsync_folder(self.folder)
        except BaseException:
            os.close(fd)
            raise
        if self._fd is not None:
            os.close(self._fd)
        self._fd = fd
        self._segments.append(_Segment(path, first_seq, first_seq - 1, len(MAGIC)))

    def drop_through(self, seq: int, before: Callable[[], None] | None = None) -> int:
        """Delete the segments whose records all have seqs <= ``seq``; return how many.

        The segment being appended to stays unless it is full. Each goes by a rename to ``.trash``
        first, then the folder is synced, then the files are removed: a crash halfway leaves whole
        segments or trash that the next open removes, never a half-deleted file. ``before`` runs
        first when anything is to go (the outbox syncs its ack there).
        """
        done = [
            s
            for i, s in enumerate(self._segments)
            if s.last_seq <= seq and (i < len(self._segments) - 1 or s.size >= self.segment_bytes)
        ]
        if not done:
            return 0
        if before is not None:
            before()
        if done[-1] is self._segments[-1] and self._fd is not None:
            os.close(self._fd)
            self._fd = None
        trash = []
        for segment in done:
            target = segment.path.with_name(segment.path.name + TRASH_SUFFIX)
            os.rename(segment.path, target)
            trash.append(target)
        fsync_folder(self.folder)
        for target in trash:
            target.unlink()
        fsync_folder(self.folder)
        self._segments = [s for s in self._segments if s not in done]
        return len(done)

    # -- reading back --------------------------------------------------------------------------------
    def snapshot(self) -> list[tuple[Path, int]]:
        """The segments and their sizes now: what ``read`` will read, while appends go on."""
        return [(s.path, s.size) for s in self._segments]

    def read(self, snapshot: list[tuple[Path, int]]) -> Iterator[Record]:
        """Read back the records of a ``snapshot``, checking each again."""
        for path, size in snapshot:
            with path.open("rb") as handle:
                data = handle.read(size)
            for offset, seq, payload in _parse(path, data, last=False, end=size):
                yield Record(seq, payload, path, offset)

    @property
    def last_seq(self) -> int:
        """The seq of the last record on disk (0 when there is none)."""
        return self._segments[-1].last_seq if self._segments else 0

    @property
    def segment_count(self) -> int:
        """How many segment files the store has."""
        return len(self._segments)

    def close(self) -> None:
        """Close the files and release the folder (nothing to write: every append is already on disk)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._lock_fd)
            self._lock_fd = None

    def __del__(self) -> None:
        # A store dropped without close() releases its folder too (at once in CPython), so a test or
        # a restarted loop in the same process can open it again.
        with contextlib.suppress(Exception):
            self.close()


@dataclass(frozen=True)
class StoreSummary:
    """What a store folder holds, read without opening it (no lock, nothing changed)."""

    folder: Path
    kind: str
    robot: str
    segments: int
    records: int
    first_seq: int  # 0 when there is no record
    last_seq: int
    size_bytes: int
    torn_tail_bytes: int  # what the next open will drop from the last segment


def summarize(folder: Path | str) -> StoreSummary:
    """Summarise a store folder read-only; a DataError if it is not one or is corrupt in the middle."""
    folder = Path(folder)
    manifest_path = folder / MANIFEST
    if not manifest_path.is_file():
        raise DataError(f"{folder}: no {MANIFEST}: not an openlamp outbox or session log")
    manifest = read_json(manifest_path)
    paths = sorted(p for p in folder.iterdir() if p.name.endswith(SEGMENT_SUFFIX))
    records = first = last_seq = size = torn = 0
    for index, path in enumerate(paths):
        data = path.read_bytes()
        size += len(data)
        try:
            for _, seq, _ in _parse(path, data, last=index == len(paths) - 1):
                records += 1
                first = first or seq
                last_seq = seq
        except _Torn as cut:
            torn = len(data) - cut.offset
    return StoreSummary(
        folder,
        str(manifest.get("kind", "")),
        str(manifest.get("robot", "")),
        len(paths),
        records,
        first,
        last_seq,
        size,
        torn,
    )
