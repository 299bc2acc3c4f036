"""The base station's durable session log: every item it accepted, written before it is acknowledged.

One log for the whole session, in arrival order: each record is an item of a robot's stream (robot,
seq, payload) or an operator entry. An item that arrives ahead of a gap (seq > acked + 1) is logged
and held; when the gap is filled the held items are delivered after it, in seq order. Duplicates
(an item already logged) are dropped without writing anything, so the base may re-ack them freely.

Nothing in the log says which items were delivered when: replaying the records through the same
rule gives the same deliveries in the same order, so ``delivered()`` after a restart hands the base
exactly the sequence the killed process handed it (operator entries included), and the items held
before the crash are not needed from the robots again. docs/durability.md.
"""

from __future__ import annotations

import logging
import struct
import threading
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from openlamp.errors import DataError
from openlamp.runtime.segment_files import DEFAULT_SEGMENT_BYTES, Location, Record, SegmentLog, as_payload

log = logging.getLogger(__name__)

KIND = "session log"
ITEM, OPERATOR = 1, 2
_ENTRY = struct.Struct("<BB")  # entry type, robot name length; then the name, the item seq (u64), the payload
_SEQ = struct.Struct("<Q")
MAX_ROBOT_NAME_BYTES = 255
DEFAULT_MAX_AHEAD = 100_000  # an item further ahead of the acked seq is refused: it would be held forever


Payload = bytes | Location
"""An item's payload, or where it lies on the disk (held items: kept out of memory)."""


class _Sequencer:
    """Per robot: the contiguous acked seq and where the items held ahead of a gap lie."""

    def __init__(self) -> None:
        self.acked: dict[str, int] = {}
        self.held: dict[str, dict[int, Location]] = {}

    def is_known(self, robot: str, seq: int) -> bool:
        return seq <= self.acked.get(robot, 0) or seq in self.held.get(robot, {})

    def offer(self, robot: str, seq: int, payload: bytes, where: Location) -> list[tuple[int, Payload]]:
        """Take a new item; return the items of ``robot`` it makes deliverable, in seq order.

        The new item comes back as its bytes, the held ones it unblocks as their locations.
        """
        if self.is_known(robot, seq):  # never written twice; a replay stays safe all the same
            return []
        acked = self.acked.get(robot, 0)
        if seq != acked + 1:
            self.held.setdefault(robot, {})[seq] = where
            return []
        out: list[tuple[int, Payload]] = [(seq, payload)]
        held = self.held.get(robot, {})
        while seq + 1 in held:
            seq += 1
            out.append((seq, held.pop(seq)))
        self.acked[robot] = seq
        return out


def _encode(kind: int, robot: str, seq: int, payload: bytes) -> bytes:
    name = robot.encode()
    return _ENTRY.pack(kind, len(name)) + name + _SEQ.pack(seq) + payload


def _decode(record: Record) -> tuple[int, str, int, int]:
    """An entry's type, robot, seq, and where in the record its payload starts."""
    data = record.payload
    try:
        kind, size = _ENTRY.unpack_from(data)
        name_end = _ENTRY.size + size
        robot = data[_ENTRY.size : name_end].decode()
        (seq,) = _SEQ.unpack_from(data, name_end)
    except (struct.error, UnicodeDecodeError):
        kind = 0
    if kind not in (ITEM, OPERATOR) or (kind == ITEM) != bool(robot) or (kind == ITEM) != (seq > 0):
        raise DataError(f"{record.path}: record at byte {record.offset} is not a session-log entry")
    return kind, robot, seq, name_end + _SEQ.size


class SessionLog:
    """The base's durable, replayable log of the items it accepted from each robot (thread-safe)."""

    def __init__(
        self,
        folder: Path,
        *,
        segment_bytes: int = DEFAULT_SEGMENT_BYTES,
        max_ahead: int = DEFAULT_MAX_AHEAD,
    ) -> None:
        """Create the log in ``folder`` or reopen it, recovering a torn tail as the outbox does."""
        self.counts: Counter[str] = Counter()
        self.max_ahead = max_ahead
        self._lock = threading.Lock()
        self._store = SegmentLog(Path(folder), KIND, None, self.counts, segment_bytes)
        self._state = _Sequencer()
        self._operator_entries = 0
        try:
            first = True
            for record in self._store.recover():
                if first and record.seq != 1:  # the store checks that the records run on from there
                    raise DataError(f"{record.path}: the session log starts at record {record.seq}, not 1")
                first = False
                kind, robot, seq, start = _decode(record)
                if kind == ITEM:
                    self._state.offer(robot, seq, b"", record.location.part(start))
                else:
                    self._operator_entries += 1
        except BaseException:
            self._store.close()
            raise

    def accept(self, robot: str, seq: int, payload: bytes) -> list[tuple[int, bytes]]:
        """Log an item of ``robot``'s stream and return the items of that robot now deliverable.

        Durable before it returns. [] for a duplicate (nothing is written), for an item held ahead
        of a gap, and for an item more than ``max_ahead`` past the acked seq (refused, counted).
        """
        return [(s, p) for _, s, p in self.accept_many([(robot, seq, payload)])]

    def accept_many(self, items: list[tuple[str, int, bytes]]) -> list[tuple[str, int, bytes]]:
        """``accept`` for several items (robot, seq, payload) with one sync; the deliverable ones, in order.

        The same as accepting them one by one, except that ``max_ahead`` is judged against the
        acked seqs before the batch.
        """
        checked = [(robot, seq, as_payload(payload)) for robot, seq, payload in items]
        for robot, seq, _ in checked:
            _check_item(robot, seq)
        with self._lock:
            fresh: list[tuple[str, int, bytes]] = []
            seen: set[tuple[str, int]] = set()
            for robot, seq, data in checked:
                if self._admits(robot, seq, seen):
                    seen.add((robot, seq))
                    fresh.append((robot, seq, data))
            first = self._store.last_seq + 1
            entries = [_encode(ITEM, robot, seq, data) for robot, seq, data in fresh]
            places = self._store.append_many([(first + i, entry) for i, entry in enumerate(entries)])
            out: list[tuple[str, int, Payload]] = []
            for (robot, seq, data), entry, where in zip(fresh, entries, places, strict=True):
                ready = self._state.offer(robot, seq, data, where.part(len(entry) - len(data)))
                if not ready:
                    self.counts["held"] += 1
                out += [(robot, s, p) for s, p in ready]
            return self._resolved(out)

    def _resolved(self, items: list[tuple[str, int, Payload]]) -> list[tuple[str, int, bytes]]:
        """``items`` with every location read back from the disk."""
        places = [p for _, _, p in items if isinstance(p, Location)]
        read = iter(self._store.read_at(places))
        return [(r, s, p if isinstance(p, bytes) else next(read)) for r, s, p in items]

    def _admits(self, robot: str, seq: int, seen: set[tuple[str, int]]) -> bool:
        if self._state.is_known(robot, seq) or (robot, seq) in seen:
            self.counts["duplicate"] += 1
            return False
        if seq > self._state.acked.get(robot, 0) + self.max_ahead:
            self.counts["too_far_ahead"] += 1
            # Once as a warning: a hostile peer must not flood the log (the count keeps the rest).
            report = log.warning if self.counts["too_far_ahead"] == 1 else log.debug
            report(
                "robot %r: item %d is more than %d past its acked seq; refused", robot, seq, self.max_ahead
            )
            return False
        return True

    def log_operator(self, payload: bytes) -> None:
        """Log an operator command; ``delivered()`` replays it in order with the robots' items."""
        data = as_payload(payload)
        with self._lock:
            self._store.append(self._store.last_seq + 1, _encode(OPERATOR, "", 0, data))
            self._operator_entries += 1

    def acked_upto(self, robot: str) -> int:
        """The highest n such that ``robot``'s items 1..n are all logged: what the base may acknowledge."""
        with self._lock:
            return self._state.acked.get(robot, 0)

    def held(self, robot: str) -> list[int]:
        """The seqs of ``robot``'s items logged ahead of a gap, waiting for it."""
        with self._lock:
            return sorted(self._state.held.get(robot, {}))

    def robots(self) -> list[str]:
        """The robots that have an item in the log."""
        with self._lock:
            return sorted(set(self._state.acked) | set(self._state.held))

    @property
    def operator_entries(self) -> int:
        """How many operator entries the log holds."""
        return self._operator_entries

    def delivered(self) -> Iterator[tuple[str, int, bytes]]:
        """Every delivered item as (robot, seq, payload), and operator entries as ("", 0, payload).

        In the order they were first delivered (held items right after the one that unblocked them),
        read from the disk as the log stands when this is called; appends may go on meanwhile.
        """
        with self._lock:
            snapshot = self._store.snapshot()
        state = _Sequencer()
        for record in self._store.read(snapshot):
            kind, robot, seq, start = _decode(record)
            payload = record.payload[start:]
            if kind == OPERATOR:
                yield "", 0, payload
                continue
            ready = state.offer(robot, seq, payload, record.location.part(start))
            yield from self._resolved([(robot, s, p) for s, p in ready])

    def close(self) -> None:
        """Release the folder; every accepted item is already on disk, so nothing is written."""
        with self._lock:
            self._store.close()

    def __enter__(self) -> SessionLog:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def _check_item(robot: str, seq: int) -> None:
    if not isinstance(robot, str) or not robot:
        raise DataError(f"a stream item needs a robot name, got {robot!r}")
    if len(robot.encode()) > MAX_ROBOT_NAME_BYTES:
        raise DataError(f"robot name {robot[:20]!r}...: longer than {MAX_ROBOT_NAME_BYTES} bytes")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 1:
        raise DataError(f"robot {robot!r}: a stream item needs a seq >= 1, got {seq!r}")
