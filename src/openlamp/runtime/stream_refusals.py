"""A refused item must not stall its robot's stream, and a forger's copy must not cost the real item.

The base acknowledges per robot the highest seq n such that it logged 1..n; an item it refuses is
never logged, so without more every later item of that robot would wait behind it for ever, and the
robot would send it again for ever. Two rules keep the stream moving:

- **On the robot** (``vet``): before an item gets a seq, it is encoded, decoded and put through the
  checks every base makes whatever it holds (``runtime.intake.content_reason``: the codec's, finite
  numbers, shapes, the sender, the scan size). An item that fails is counted and logged on the robot
  and gets no seq (a keyed scan, a loop seed: it is not sent at all); a graph update gets a stand-in,
  the same update with no nodes and no edges (its versions kept, so the base's chain of updates goes
  on; the rest of the graph is the same minus that update's part). A genuine robot therefore never
  sends what a base refuses for its content.
- **On the base** (``RefusalMemory``): a sequenced item refused for what depends on the base's state
  (a conflicting node, a seed naming a robot the base does not take, or content under other limits
  than the robot's) is taken as refused, logged in the session log as a ``refused_record`` and
  acknowledged, only when the same bytes are refused a second time for the same robot and seq: the
  robot sends an unacknowledged item again, byte for byte. One forged envelope naming a robot and a
  real seq is only remembered; the real item, other bytes, is then judged on its own and logged
  when it passes. Refusals that say the base's settings are wrong (a key of another prefix), that a
  robot's clock or keys jumped (``future``: every later item would be as far ahead, so taking them
  as refused would drop the rest of its mission) or that cannot name a stream (an unknown sender,
  bytes that do not decode) never fill a seq: the items wait in the robot's outbox, seen in the
  status, until the cause is fixed.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections import OrderedDict
from dataclasses import dataclass, replace

from openlamp.core.graph import IncrementalGraph
from openlamp.core.messages import GraphUpdate, KeyedScan, LoopSeed
from openlamp.errors import WireError
from openlamp.io import wire
from openlamp.runtime.intake import IntakeLimits, content_reason

StreamItem = GraphUpdate | KeyedScan | LoopSeed

FILLING_REASONS = frozenset({"conflict", "unknown_robot", "non_finite", "schema", "oversized_scan"})
"""Intake refusals of a known robot's sequenced item that, seen twice byte for byte, fill its seq."""

MAGIC = b"OLREFUSD"
_HEAD = struct.Struct("<8sB")  # magic, reason length; then the reason, the sha-256 of the bytes, the stand-in
_DIGEST = 32


@dataclass(frozen=True)
class Vetted:
    """What a robot does with one item: the payload to sequence and send, and why it was refused."""

    payload: bytes | None
    """The bytes to append and publish (None: the item gets no seq and is not sent)."""
    reason: str | None
    """Why the item as made was refused (None: it goes as it is)."""


def vet(item: StreamItem, robot: str, seq: int, limits: IntakeLimits | None = None) -> Vetted:
    """The payload of ``robot``'s ``seq``-th item, checked as every base checks it (``Vetted``)."""
    payload, reason = _checked(item, robot, seq, limits)
    if reason is None:
        return Vetted(payload, None)
    if isinstance(item, GraphUpdate):
        stand_in, why = _checked(emptied(item), robot, seq, limits)
        if why is None:
            return Vetted(stand_in, reason)
    return Vetted(None, reason)


def _checked(item: StreamItem, robot: str, seq: int, limits: IntakeLimits | None) -> tuple[bytes, str | None]:
    """The encoded item and the reason a base would refuse it whatever it holds (None: none)."""
    try:
        payload = wire.encode(item, robot, seq)
        return payload, content_reason(wire.decode(payload), limits)
    except WireError as err:
        return b"", err.reason


def emptied(update: GraphUpdate, stamp: float | None = None) -> GraphUpdate:
    """``update`` with no nodes and no edges, its versions kept: the chain of updates goes on."""
    inc = update.increment
    chosen = update.stamp if stamp is None else stamp
    return replace(
        update,
        stamp=chosen if math.isfinite(chosen) else 0.0,
        increment=IncrementalGraph(inc.since, inc.version, (), ()),
    )


# ------------------------------------------------------------------------------------- the base
@dataclass(frozen=True)
class RefusedRecord:
    """A refused item as the session log keeps it: the reason, the digest of its bytes, a stand-in."""

    reason: str
    digest: bytes
    stand_in: bytes
    """A wire item to hand the base station instead (an emptied graph update), or b"" for none."""


def refused_record(reason: str, data: bytes, stand_in: bytes = b"") -> bytes:
    """The session-log payload of a refused item (it starts with ``MAGIC``, never a wire message's)."""
    name = reason.encode()[:255]
    return _HEAD.pack(MAGIC, len(name)) + name + hashlib.sha256(data).digest() + stand_in


def read_refused(payload: bytes) -> RefusedRecord | None:
    """The refused item a session-log payload records (None: it is an item as it came)."""
    if not payload.startswith(MAGIC) or len(payload) < _HEAD.size:
        return None
    _, size = _HEAD.unpack_from(payload)
    start = _HEAD.size + size
    reason = payload[_HEAD.size : start].decode(errors="replace")
    return RefusedRecord(reason, payload[start : start + _DIGEST], payload[start + _DIGEST :])


def stand_in_for(envelope: wire.Envelope) -> bytes:
    """What the base station gets for a refused item: an emptied graph update (b"" for other kinds).

    Its stamp is 0: the refused stamp may be far in the future, and the base's clock never takes a
    stand-in's stamp (``LiveBase`` hands it to the base station only).
    """
    body = envelope.body
    if not isinstance(body, GraphUpdate) or body.robot != envelope.robot:
        return b""
    try:
        return wire.encode(emptied(body, 0.0), envelope.robot, envelope.seq)
    except WireError:
        return b""


class RefusalMemory:
    """The digests of refused stream items by (robot, seq): a second refusal of the same bytes is the
    robot sending its unacknowledged item again, and only then is the item taken as refused."""

    def __init__(self, capacity: int = 4096) -> None:
        """Remember at most ``capacity`` first refusals (the oldest forgotten first: a flood only costs
        a genuine robot one more resend)."""
        self.capacity = capacity
        self._seen: OrderedDict[tuple[str, int], bytes] = OrderedDict()

    def again(self, robot: str, seq: int, data: bytes) -> bool:
        """Whether these bytes were refused before for ``robot``'s ``seq`` (else they are remembered)."""
        where, digest = (robot, seq), hashlib.sha256(data).digest()
        if self._seen.get(where) == digest:
            del self._seen[where]
            return True
        self._seen[where] = digest
        self._seen.move_to_end(where)
        while len(self._seen) > self.capacity:
            self._seen.popitem(last=False)
        return False

    def __len__(self) -> int:
        return len(self._seen)


__all__ = [
    "FILLING_REASONS",
    "RefusalMemory",
    "RefusedRecord",
    "Vetted",
    "emptied",
    "read_refused",
    "refused_record",
    "stand_in_for",
    "vet",
]
