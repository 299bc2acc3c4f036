"""The robot's durable outbox: every sequenced item it must send the base, kept until the base acks it.

``append`` numbers an item (1, 2, 3, ... with no gaps, for the life of the folder) and returns only
once it is on the disk, so an item the robot node handed over survives ``kill -9`` and a power cut.
``ack(n)`` says the base has durably logged 1..n: it is written to ``acked`` at once (so it survives
``kill -9``) and synced to the disk before any segment file holding only acknowledged items is
removed (so it survives a power cut whenever it matters: an ack lost to a power cut only makes the
robot resend items the base already has, which the base drops as duplicates). Reopening the folder gives back
exactly the unacknowledged items, in order, and numbering goes on after the highest seq ever handed
out, so a seq is never reused even when every segment was compacted away. docs/durability.md.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import struct
import threading
import zlib
from collections import Counter
from pathlib import Path

from openlamp.errors import DataError
from openlamp.runtime.segment_files import (
    DEFAULT_SEGMENT_BYTES,
    Location,
    SegmentLog,
    as_payload,
    write_durably,
)

log = logging.getLogger(__name__)

KIND = "outbox"
ACKED = "acked"
_SLOT = struct.Struct("<QI")  # acked seq, CRC32 of it; two slots written in turn, so a torn write
# of one leaves the other: the valid slot with the higher seq is the ack.


class _AckFile:
    """The acknowledged seq of an outbox, in two checksummed slots of one small file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        if not path.exists():
            write_durably(path, _slot(0) * 2)
        self.value = read_acked(path.parent)
        data = path.read_bytes()
        values = [_read_slot(data, i) for i in range(2)]
        self._next_slot = 0 if values[0] is None or (values[1] is not None and values[0] <= values[1]) else 1
        self._fd = os.open(path, os.O_WRONLY)
        self.synced = True

    def write(self, value: int) -> None:
        """Record ``value``: in the OS at once (survives kill -9), on the disk at the next ``sync``."""
        os.pwrite(self._fd, _slot(value), self._next_slot * _SLOT.size)
        self._next_slot ^= 1
        self.value = value
        self.synced = False

    def sync(self) -> None:
        """Put the last written value on the disk."""
        if not self.synced:
            os.fsync(self._fd)
            self.synced = True

    def close(self) -> None:
        """Close the file (again is harmless)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


def read_acked(folder: Path | str) -> int:
    """The acknowledged seq of the outbox in ``folder``, read without opening it (0 before any ack)."""
    path = Path(folder) / ACKED
    if not path.exists():
        return 0
    data = path.read_bytes()
    values = [v for v in (_read_slot(data, 0), _read_slot(data, 1)) if v is not None]
    if not values:
        raise DataError(f"{path}: both copies of the acknowledged seq are corrupt; move the folder aside")
    return max(values)


def _slot(value: int) -> bytes:
    raw = value.to_bytes(8, "little")
    return _SLOT.pack(value, zlib.crc32(raw))


def _read_slot(data: bytes, index: int) -> int | None:
    if len(data) < (index + 1) * _SLOT.size:
        return None
    value, crc = _SLOT.unpack_from(data, index * _SLOT.size)
    return int(value) if zlib.crc32(value.to_bytes(8, "little")) == crc else None


class Outbox:
    """A robot's sequenced, durable queue of payloads the base has not acknowledged yet (thread-safe)."""

    def __init__(
        self, folder: Path, robot: str | None = None, *, segment_bytes: int = DEFAULT_SEGMENT_BYTES
    ) -> None:
        """Create the outbox in ``folder`` or reopen it, recovering what a killed process left.

        ``robot`` is written into a new outbox's manifest; reopening with another name is refused
        (None accepts any). A torn last record is dropped with a logged warning (``counts["torn_tail"]``).
        """
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._store = SegmentLog(Path(folder), KIND, robot, self.counts, segment_bytes)
        try:
            self._ack_file = _AckFile(self._store.folder / ACKED)
            self._acked = self._ack_file.value
            # Where each unacknowledged payload lies, not the payload: a robot cut off for an hour
            # keeps its keyed scans on the disk, not in memory.
            self._items: dict[int, Location] = {}
            first = 0
            for record in self._store.recover():
                first = first or record.seq
                if record.seq > self._acked:
                    self._items[record.seq] = record.location
            if first > self._acked + 1:
                raise DataError(
                    f"{self._store.folder}: items {self._acked + 1}..{first - 1} are missing (acked up to "
                    f"{self._acked}, the first segment starts at {first}): was a segment file removed?"
                )
            self._next = max(self._acked, self._store.last_seq) + 1
            self._store.drop_through(self._acked)  # a compaction the last process did not finish
        except BaseException:
            self._store.close()
            if hasattr(self, "_ack_file"):
                self._ack_file.close()
            raise

    @property
    def robot(self) -> str:
        """The robot named in the manifest ("" when the outbox was made without one)."""
        return str(self._store.manifest.get("robot", ""))

    def append(self, payload: bytes) -> int:
        """Store ``payload`` under the next seq and return it, once it is flushed and synced to the disk."""
        return self.append_many([payload])[0]

    def append_many(self, payloads: list[bytes]) -> list[int]:
        """Store several payloads under the next seqs with one sync; return their seqs.

        A failed write leaves none of them; a process killed inside the write may leave the first
        ones whole (the next open drops the torn one), as if they had been appended one by one.
        """
        data = [as_payload(p) for p in payloads]
        with self._lock:
            seqs = list(range(self._next, self._next + len(data)))
            locations = self._store.append_many(list(zip(seqs, data, strict=True)))
            self._items.update(zip(seqs, locations, strict=True))
            self._next += len(data)
            return seqs

    def unacked(self, limit: int | None = None) -> list[tuple[int, bytes]]:
        """The items the base has not acknowledged, in seq order (the first ``limit`` of them if given).

        Read back from the disk: ask for a ``limit`` at a time to keep a long backlog out of memory.
        """
        with self._lock:
            items = self._items.items()
            chosen = list(items) if limit is None else list(itertools.islice(items, max(limit, 0)))
            payloads = self._store.read_at([where for _, where in chosen])
            return [(seq, data) for (seq, _), data in zip(chosen, payloads, strict=True)]

    def ack(self, upto: int) -> None:
        """Drop every item with seq <= ``upto``: idempotent, an ack below the acked seq is ignored.

        An ack beyond the last seq handed out (a base that remembers another outbox of this robot)
        is counted (``counts["ack_beyond_appended"]``), logged and cut to the last seq.
        """
        with self._lock:
            if upto <= self._acked:
                return
            if upto >= self._next:
                self.counts["ack_beyond_appended"] += 1
                log.warning(
                    "%s: ack up to %d but only %d items were ever appended; acking %d",
                    self._store.folder,
                    upto,
                    self._next - 1,
                    self._next - 1,
                )
                upto = self._next - 1
                if upto <= self._acked:
                    return
            self._ack_file.write(upto)
            self._acked = upto
            for seq in range(min(self._items, default=upto + 1), upto + 1):
                self._items.pop(seq, None)
            # The ack is on the disk before any segment goes: numbering resumes after it even when
            # the compaction leaves no segment behind, so a seq is never handed out twice.
            self._store.drop_through(upto, before=self._ack_file.sync)

    @property
    def next_seq(self) -> int:
        """The seq the next append will get."""
        return self._next

    @property
    def acked_upto(self) -> int:
        """The highest seq the base has acknowledged (0 before any ack)."""
        return self._acked

    @property
    def backlog(self) -> int:
        """How many items wait for an ack."""
        return len(self._items)

    @property
    def segment_count(self) -> int:
        """How many segment files are on disk now."""
        return self._store.segment_count

    def close(self) -> None:
        """Release the folder; everything appended is already on disk, so nothing is written."""
        with self._lock:
            self._store.close()
            self._ack_file.close()

    def __enter__(self) -> Outbox:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
