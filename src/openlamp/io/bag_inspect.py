"""What a bag holds, for ``lamp inspect``: each topic's count, rate, time span and silences, the static
transform tree, and the damaged parts, from one streamed pass over the bag.

Counts come from the bags' own indexes (rosbag2 metadata, MCAP statistics, ROS 1 index); the pass reads
every message's record time (no message is held, only its time: 8 bytes) and decodes ``/tf_static``
alone, so a bag of tens of GB is read once at disk speed with little memory.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.io.bag_open import BagFile, BagPaths, bag_name, bags_in
from openlamp.io.ros import (
    BagDamage,
    add_static_transforms,
    is_static_tf,
    open_bags,
)

GAP_FACTOR = 5.0
"""A silence of a topic longer than this many of its median periods is a gap."""
LISTED_GAPS = 5
"""How many of a topic's gaps are listed (the longest; all are counted)."""


@dataclass(frozen=True)
class Silence:
    """A stretch with no message on a topic: when it began (s, record time) and how long it lasted."""

    start_s: float
    length_s: float


@dataclass
class TopicSummary:
    """One topic of a bag: its type, its messages (as indexed, and as read), their times and silences."""

    topic: str
    msgtype: str
    count: int
    read: int = 0
    start_s: float | None = None
    end_s: float | None = None
    rate_hz: float | None = None
    median_period_s: float | None = None
    longest_silence: Silence | None = None
    gap_count: int = 0
    gaps: list[Silence] = field(default_factory=list)
    """The longest silences over ``GAP_FACTOR`` median periods (at most ``LISTED_GAPS``), in time order."""


@dataclass
class BagSummary:
    """A bag (or several read as one): the files, each topic, the time span, the static tree, damage."""

    bags: list[BagFile]
    topics: list[TopicSummary]
    start_s: float | None
    end_s: float | None
    static_tf: dict[str, tuple[str, FloatArray]]
    damage: list[BagDamage]


def summarize_bag(path: BagPaths, gap_factor: float = GAP_FACTOR) -> BagSummary:
    """Summarise a bag (or several bags read as one, in time order) in one pass over its messages."""
    bags = bags_in(path)
    damage: list[BagDamage] = []
    stamps: dict[str, array[int]] = {}
    tree: dict[str, tuple[str, FloatArray]] = {}
    counts: dict[str, tuple[str, int]] = {}
    with open_bags(path, damage) as reader:
        for c in reader.connections:
            _, n = counts.get(c.topic, (c.msgtype, 0))
            counts[c.topic] = (c.msgtype, n + c.msgcount)
            stamps.setdefault(c.topic, array("q"))
        if reader.connections:
            _read_stamps(reader, stamps, tree, bag_name(path))
    topics = [
        topic_summary(topic, msgtype, count, np.frombuffer(stamps[topic], dtype=np.int64), gap_factor)
        for topic, (msgtype, count) in sorted(counts.items())
    ]
    starts = [t.start_s for t in topics if t.start_s is not None]
    ends = [t.end_s for t in topics if t.end_s is not None]
    return BagSummary(
        bags, topics, min(starts) if starts else None, max(ends) if ends else None, tree, damage
    )


def _read_stamps(
    reader: Any, stamps: dict[str, array[int]], tree: dict[str, tuple[str, FloatArray]], name: str
) -> None:
    """Append every message's record time to its topic's stamps; decode the static transforms."""
    static = {c.id for c in reader.connections if is_static_tf(c.topic, c.msgtype)}
    for connection, stamp, raw in reader.messages():
        stamps[connection.topic].append(stamp)
        if connection.id in static:
            add_static_transforms(tree, reader.deserialize(raw, connection), name)


def topic_summary(topic: str, msgtype: str, count: int, ns: np.ndarray, gap_factor: float) -> TopicSummary:
    """A topic's rate, span and silences from its messages' record times (ns, in time order)."""
    out = TopicSummary(topic, msgtype, count, read=len(ns))
    if len(ns) == 0:
        return out
    out.start_s, out.end_s = float(ns[0]) / 1e9, float(ns[-1]) / 1e9
    if len(ns) < 2:
        return out
    periods = np.diff(ns) / 1e9
    span = out.end_s - out.start_s
    out.rate_hz = (len(ns) - 1) / span if span > 0 else None
    out.median_period_s = float(np.median(periods))
    longest = int(np.argmax(periods))
    out.longest_silence = Silence(float(ns[longest]) / 1e9, float(periods[longest]))
    if out.median_period_s > 0:
        over = np.flatnonzero(periods > gap_factor * out.median_period_s)
        out.gap_count = len(over)
        listed = sorted(over[np.argsort(-periods[over], kind="stable")[:LISTED_GAPS]])
        out.gaps = [Silence(float(ns[i]) / 1e9, float(periods[i])) for i in listed]
    return out
