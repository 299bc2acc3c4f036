"""The base station's intake: every decoded message checked against the settings and the base's state
before it touches the graph, each refusal counted under one short reason.

The codec (``io.wire``) refuses bytes that are not a message. The intake refuses messages that are
well formed but must not go in: an unknown robot, a key of another robot's prefix, NaN or infinite
numbers, keys or stamps far in the future, a node sent again with another pose, a scan too large
to be a keyed scan, a body that does not fit its kind. What the base station already refuses on
its own (repeated or early updates in ``handlers.robot_graph``, repeated keyed scans and clashing
prefixes in ``nodes.base_station``) is not checked again here: ``refusals`` reads those counters
and files each under the same reasons, so every refused message is counted once, under one code.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import gtsam
import numpy as np

from openlamp.core.graph import Edge, IncrementalGraph, Node
from openlamp.core.keys import UWB_PREFIX, Robot, key_index, key_prefix
from openlamp.core.messages import (
    GraphUpdate,
    KeyedScan,
    LoopSeed,
    ManualLoopClosure,
    OperatorCommand,
    RobotPose,
)
from openlamp.errors import ConfigError, WireError
from openlamp.io.wire import BODY_TYPES, Envelope, decode
from openlamp.nodes.base_station import BaseStationLamp

INTAKE_REASONS = (
    "unexpected_kind",
    "unknown_robot",
    "schema",
    "non_finite",
    "wrong_prefix",
    "future",
    "conflict",
    "oversized_scan",
    "duplicate",
    "merge",
)
"""The reasons the intake refuses a decoded message under (with the codec's, ``io.wire.REASONS``)."""

_STREAM_KINDS = frozenset({"graph_update", "keyed_scan", "loop_seed"})
_ROBOT_KINDS = _STREAM_KINDS | {"robot_pose"}
_OPERATOR_KINDS = frozenset({"manual_loop_closure", "operator_command"})


@dataclass(frozen=True)
class IntakeLimits:
    """How far a message may reach before the intake calls it hostile."""

    max_scan_points: int = 2_000_000
    """More points than this in one keyed scan: refused (``oversized_scan``)."""
    max_stamp_ahead_s: float = 3600.0
    """A stamp this far past the newest the robot (or, before its first, any robot) sent: ``future``."""
    max_keys_ahead: int = 10_000
    """A key index this far past the robot's highest of that prefix (beyond the message's own new
    nodes): ``future``."""

    def __post_init__(self) -> None:
        """Refuse limits that would refuse everything or nothing sensible."""
        if self.max_scan_points < 1 or self.max_keys_ahead < 1 or not self.max_stamp_ahead_s > 0:
            raise ConfigError(f"intake limits must be positive, got {self}")


class Intake:
    """Validates decoded messages for one base station; counts what it refuses in ``counts``."""

    def __init__(self, robots: Mapping[str, str | Robot], limits: IntakeLimits | None = None) -> None:
        """Accept only ``robots``: name -> pose-key prefix (its landmarks use the upper case), or Robot."""
        self.limits = limits or IntakeLimits()
        self.counts: Counter[str] = Counter()
        self._prefixes: dict[str, frozenset[str]] = {}
        for name, robot in robots.items():
            if isinstance(robot, str):
                pose, landmark = robot, robot.upper()
            else:
                pose, landmark = robot.pose_prefix, robot.landmark_prefix
            self._prefixes[name] = frozenset({pose, landmark, UWB_PREFIX})
        self._newest: dict[str, float] = {}
        self._highest: dict[str, int] = {}  # key prefix -> highest index admitted
        self._sent: dict[int, tuple[float | None, int]] = {}  # node key -> what its robot sent

    # ----------------------------------------------------------------------------------- checks
    def receive(self, data: bytes, base: BaseStationLamp) -> Envelope | None:
        """Decode and admit one message; None (and counted) when either refuses it."""
        try:
            envelope = decode(data)
        except WireError as err:
            self.counts[err.reason] += 1
            return None
        return envelope if self.admit(envelope, base) is None else None

    def admit(self, envelope: Envelope, base: BaseStationLamp) -> str | None:
        """None when ``envelope`` may go to ``base``; else the reason, counted in ``counts``."""
        reason = self._judge(envelope, base)
        if reason is None:
            self._remember(envelope)
        else:
            self.counts[reason] += 1
        return reason

    def knows(self, robot: str) -> bool:
        """Whether the settings name ``robot`` (a stream the base takes at all)."""
        return robot in self._prefixes

    def note(self, envelope: Envelope) -> None:
        """Take in what an item admitted before tells (stamps, keys, nodes) without checking it again:
        a restarted base replaying its session log does this, so later checks hold as before."""
        self._remember(envelope)

    def _judge(self, envelope: Envelope, base: BaseStationLamp) -> str | None:
        reason = _kind_reason(envelope)
        if reason is not None or envelope.kind in _OPERATOR_KINDS:
            return reason or _body_reason(envelope)
        if envelope.robot not in self._prefixes:
            return "unknown_robot"
        return _body_reason(envelope) or self._judge_robot(envelope.robot, envelope.body, base)

    def _judge_robot(self, robot: str, body: object, base: BaseStationLamp) -> str | None:
        if isinstance(body, LoopSeed) and body.other_robot not in self._prefixes:
            return "unknown_robot"
        keys = _keys_of(body)
        if any(key_prefix(k) not in self._prefixes[robot] for k in keys):
            return "wrong_prefix"
        if self._ahead(robot, _stamps_of(body)) or self._keys_ahead(body, keys):
            return "future"
        if isinstance(body, GraphUpdate) and self._conflicts(body.increment, base):
            return "conflict"
        return _size_reason(body, self.limits)

    def _ahead(self, robot: str, stamps: Iterable[float]) -> bool:
        newest = self._newest.get(robot, max(self._newest.values(), default=None))
        if newest is None:
            return False  # the first message of all sets the clock
        return any(s > newest + self.limits.max_stamp_ahead_s for s in stamps)

    def _keys_ahead(self, body: object, keys: list[int]) -> bool:
        """Whether a key jumps far past its prefix's highest (a graph's own new nodes may extend it)."""
        new = (
            Counter(key_prefix(n.key) for n in body.increment.nodes) if isinstance(body, GraphUpdate) else {}
        )
        for key in keys:
            prefix = key_prefix(key)
            if prefix == UWB_PREFIX:
                continue  # beacons are numbered by the beacon, not by the robot's travel
            reach = self._highest.get(prefix, -1) + new.get(prefix, 0) + self.limits.max_keys_ahead
            if key_index(key) > reach:
                return True
        return False

    def _conflicts(self, increment: IncrementalGraph, base: BaseStationLamp) -> bool:
        """Whether a node comes again with another stamp or estimate than its robot first sent (the
        base's graph keeps the stamps, not the robot's estimates: those it re-places)."""
        for node in increment.nodes:
            sent = self._sent.get(node.key)
            if sent is not None and sent != _fingerprint(node):
                return True
            if sent is None and node.key in base.graph and base.graph.node(node.key).stamp != node.stamp:
                return True
        return False

    def _remember(self, envelope: Envelope) -> None:
        body = envelope.body
        if envelope.kind not in _ROBOT_KINDS:
            return
        stamps = list(_stamps_of(body))
        if stamps:
            self._newest[envelope.robot] = max(self._newest.get(envelope.robot, -math.inf), *stamps)
        for key in _keys_of(body):
            prefix = key_prefix(key)
            self._highest[prefix] = max(self._highest.get(prefix, -1), key_index(key))
        if isinstance(body, GraphUpdate):
            for node in body.increment.nodes:
                self._sent.setdefault(node.key, _fingerprint(node))

    # ------------------------------------------------------------------------------- refusals
    def refusals(self, base: BaseStationLamp) -> Counter[str]:
        """Every refusal so far under its reason: the intake's own, the codec's it counted, and what
        ``base`` refused of what it was handed (repeats, clashing prefixes, rejected merges)."""
        out = Counter(self.counts)
        for text, count in base.handler.counters.items():
            reason = _handler_reason(text)
            if reason is not None:
                out[reason] += count
        for text, count in base.counters.rejected.items():
            reason = _base_reason(text, self._prefixes)
            if reason is not None:
                out[reason] += count
        return out


def content_reason(envelope: Envelope, limits: IntakeLimits | None = None) -> str | None:
    """Why every base refuses ``envelope`` whatever it holds (None: no such reason): a body not of its
    kind or not the sender's, a stream item without a seq, NaN or infinity, a scan not ``(N, 3)`` or
    over ``limits.max_scan_points``. A robot runs it on its own items before giving them a seq."""
    return (
        _kind_reason(envelope)
        or _body_reason(envelope)
        or _size_reason(envelope.body, limits or IntakeLimits())
    )


def _kind_reason(envelope: Envelope) -> str | None:
    """A kind the base never takes in (acks and status go out of it), or a body not of its kind."""
    if envelope.kind not in _ROBOT_KINDS | _OPERATOR_KINDS:
        return "unexpected_kind"
    return None if isinstance(envelope.body, BODY_TYPES[envelope.kind]) else "schema"


def _body_reason(envelope: Envelope) -> str | None:
    """A body of its kind that is not the sender's, lacks (or has) a seq, holds NaN or infinity, or is
    a scan that is no ``(N, 3)`` array."""
    kind, body = envelope.kind, envelope.body
    if kind in _OPERATOR_KINDS:
        return None if _finite(body) else "non_finite"
    if getattr(body, "robot", None) != envelope.robot or (envelope.seq > 0) != (kind in _STREAM_KINDS):
        return "schema"  # a stream item has its seq, a pose none, and the body is the sender's
    if not _finite(body):
        return "non_finite"
    if isinstance(body, KeyedScan) and (np.ndim(body.points) != 2 or np.shape(body.points)[1] != 3):
        return "schema"
    return None


def _size_reason(body: object, limits: IntakeLimits) -> str | None:
    """A keyed scan of more points than the limit."""
    if isinstance(body, KeyedScan) and len(body.points) > limits.max_scan_points:
        return "oversized_scan"
    return None


def hand_to_base(envelope: Envelope, base: BaseStationLamp) -> bool:
    """Give an admitted message to the base station node; False for kinds the node does not take."""
    body = envelope.body
    if isinstance(body, GraphUpdate | ManualLoopClosure | OperatorCommand | LoopSeed):
        base.handle(body)
        return True
    if isinstance(body, KeyedScan):
        base.handle_scan(body.robot, body.key, body.stamp, body.points, body.match)
        return True
    return False


# ------------------------------------------------------------------------------------- helpers
def _handler_reason(text: str) -> str | None:
    """The reason of one of ``RobotGraphHandler``'s counters (None: not a refusal, a hold)."""
    if text == "repeated update" or " held twice" in text:
        return "duplicate"
    if "keys of another robot" in text:
        return "wrong_prefix"
    if "before its start" in text:
        return "schema"
    return None


def _base_reason(text: str, robots: Mapping[str, object]) -> str | None:
    """The reason of one of the base station's rejections of a message handed to it (None: a verdict
    of its own work, such as a registration refused, not a message refused)."""
    if text == "keyed scan repeated":
        return "duplicate"
    if " belongs to " in text:
        return "wrong_prefix"
    if text.startswith("keyed scan"):
        return "schema"
    robot, _, _ = text.partition(": ")
    if robot in robots:  # "<robot>: <why the merge refused a node or an edge>"
        return "merge"
    return None


def _keys_of(body: object) -> list[int]:
    if isinstance(body, GraphUpdate):
        inc = body.increment
        return [n.key for n in inc.nodes] + [k for e in inc.edges for k in e.keys]
    if isinstance(body, KeyedScan):
        return [body.key]
    return []


def _stamps_of(body: object) -> Iterable[float]:
    if isinstance(body, GraphUpdate):
        inc = body.increment
        yield body.stamp
        yield from (n.stamp for n in inc.nodes if n.stamp is not None)
        yield from (e.stamp for e in inc.edges if e.stamp is not None)
    elif isinstance(body, KeyedScan | RobotPose | LoopSeed):
        yield body.stamp


def _values(value: object) -> np.ndarray:
    if isinstance(value, gtsam.Pose2 | gtsam.Pose3):
        return np.asarray(value.matrix(), dtype=float)
    return np.asarray(value, dtype=float)


def _fingerprint(node: Node) -> tuple[float | None, int]:
    """What identifies a node as its robot sent it: its stamp and a hash of its estimate's exact values
    (a hash, not the bytes: the intake keeps one per node of the mission)."""
    return node.stamp, hash(_values(node.estimate).tobytes())


def _finite(body: object) -> bool:
    """Whether every number of a message is finite (the codec refuses others; this holds for messages
    that did not come through it)."""
    try:
        return all(bool(np.all(np.isfinite(_values(v)))) for v in _numbers(body))
    except (TypeError, ValueError):
        return False


def _numbers(body: object) -> Iterable[object]:
    if isinstance(body, GraphUpdate):
        yield body.stamp
        yield from _graph_numbers(body.increment)
    elif isinstance(body, KeyedScan):
        yield from (body.stamp, body.points)
        if body.match is not None:
            yield from (body.match.overlap, body.match.residual, body.match.inlier_m)
    elif isinstance(body, RobotPose):
        yield from (body.stamp, body.T_map_base, body.T_map_odom)
    elif isinstance(body, LoopSeed):
        yield from (body.stamp, body.other_stamp, body.score)
    elif isinstance(body, ManualLoopClosure):
        yield body.stamp
        if body.T_other_key is not None:
            yield body.T_other_key
    elif isinstance(body, OperatorCommand):
        yield body.stamp


def _graph_numbers(inc: IncrementalGraph) -> Iterable[object]:
    for node in inc.nodes:
        yield node.estimate
        if node.stamp is not None:
            yield node.stamp
    edge: Edge
    for edge in inc.edges:
        yield from (edge.measurement, edge.information)
        if edge.stamp is not None:
            yield edge.stamp


def describe(counts: Mapping[str, int]) -> str:
    """One line of refusals by reason, most frequent first (for logs and the status)."""
    if not counts:
        return "nothing refused"
    return ", ".join(f"{reason} {count}" for reason, count in Counter(counts).most_common() if count)


__all__ = ["INTAKE_REASONS", "Intake", "IntakeLimits", "content_reason", "describe", "hand_to_base"]
