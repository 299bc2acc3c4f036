"""The robot's durable outbox: every sequenced item it must send the base, kept until the base acks it.

``append`` numbers an item (1, 2, 3, ... with no gaps, for the life of the folder) and returns only
once it is on the disk, so an item the robot node handed over survives ``kill -9`` and a power cut.
``ack(n)`` says the base has durably logged 1..n: the ack is written first (``acked.json``, atomically),
then the segment files that hold only acknowledged items are removed. Reopening the folder gives back
exactly the unacknowledged items, in order, and numbering goes on after the highest seq ever handed
out, so a seq is never reused even when every segment was compacted away. docs/durability.md.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import Counter
from pathlib import Path

from openlamp.errors import DataError
from openlamp.runtime.segment_files import (
    DEFAULT_SEGMENT_BYTES,
    SegmentLog,
    as_payload,
    read_json,
    write_durably,
)

log = logging.getLogger(__name__)

KIND = "outbox"
ACKED = "acked.json"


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
            self._acked = self._read_acked()
            self._items: dict[int, bytes] = {}
            first = 0
            for record in self._store.recover():
                first = first or record.seq
                if record.seq > self._acked:
                    self._items[record.seq] = record.payload
            if first > self._acked + 1:
                raise DataError(
                    f"{self._store.folder}: items {self._acked + 1}..{first - 1} are missing (acked up to "
                    f"{self._acked}, the first segment starts at {first}): was a segment file removed?"
                )
            self._next = max(self._acked, self._store.last_seq) + 1
            self._store.drop_through(self._acked)  # a compaction the last process did not finish
        except BaseException:
            self._store.close()
            raise

    @property
    def robot(self) -> str:
        """The robot named in the manifest ("" when the outbox was made without one)."""
        return str(self._store.manifest.get("robot", ""))

    def _read_acked(self) -> int:
        path = self._store.folder / ACKED
        if not path.exists():
            return 0
        value = read_json(path).get("acked_upto")
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise DataError(f"{path}: acked_upto must be a whole number >= 0, got {value!r}")
        return value

    def append(self, payload: bytes) -> int:
        """Store ``payload`` under the next seq and return it, once it is flushed and synced to the disk."""
        data = as_payload(payload)
        with self._lock:
            seq = self._next
            self._store.append(seq, data)
            self._items[seq] = data
            self._next = seq + 1
            return seq

    def unacked(self, limit: int | None = None) -> list[tuple[int, bytes]]:
        """The items the base has not acknowledged, in seq order (the first ``limit`` of them if given)."""
        with self._lock:
            items = iter(self._items.items())
            if limit is None:
                return list(items)
            return [item for _, item in zip(range(max(limit, 0)), items, strict=False)]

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
            # The ack goes to the disk before any segment is removed: numbering resumes after it even
            # when the compaction leaves no segment behind.
            write_durably(self._store.folder / ACKED, json.dumps({"acked_upto": upto}).encode() + b"\n")
            self._acked = upto
            for seq in range(min(self._items, default=upto + 1), upto + 1):
                self._items.pop(seq, None)
            self._store.drop_through(upto)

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

    def __enter__(self) -> Outbox:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
