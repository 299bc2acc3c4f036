"""``lamp robot``: one robot node fed by its recorded data at real time (or X times it), over Zenoh.

The node is the replay's (``runtime.replay.replay_robots``, the same reader, the same clock and
key prefixes as ``lamp run`` gives the robot), so the robot stays a pure state machine; this module
only paces its messages on the monotonic clock and looks after the link between two messages. Every
sequenced output (graph updates, keyed scans) is appended to the durable outbox before it is
published (while the robot is behind its pace, the items of up to ``batch_s`` of steps go in
together, with one sync); the base's acks drop items from it; what stays unacked is sent again
when the base's liveliness token comes back and every ``resend_s`` while unacked, a window at a
time. Publishing never waits for the link, so a dead link never holds up the sensor loop. The
current pose goes out best effort, ten times a second at most.

Restarted on the same outbox, the robot runs its node again from the start at full speed, without
publishing, until it has made as many items as the outbox has seqs, then goes on at the real-time
rate: the node is deterministic, so it makes the same items again (the outbox's copies are
sent).

Before an item gets a seq it is checked as every base checks it (``runtime.stream_refusals.vet``):
what a base would refuse for its content is counted and logged here and never sent (a graph update
goes as its emptied stand-in, so the base's chain of updates goes on), so a refused item never
holds up the stream.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from threading import Event
from typing import Protocol, TypeVar

import numpy as np

from openlamp.core.keys import RobotRegistry
from openlamp.core.messages import Ack, GraphUpdate, KeyedScan, LoopSeed, SensorMessage
from openlamp.errors import DataError, WireError
from openlamp.io import wire
from openlamp.io.bag_open import as_paths, bag_name
from openlamp.io.lamp_format import is_lamp_bag
from openlamp.io.ros import bag_robots, topic_map
from openlamp.nodes.config import RobotConfig
from openlamp.nodes.robot import StepOutput
from openlamp.runtime.intake import IntakeLimits
from openlamp.runtime.outbox import Outbox
from openlamp.runtime.replay import FOLDER_SOURCES, MessageSource, read_messages, replay_robots
from openlamp.runtime.stream_refusals import vet
from openlamp.runtime.workers import WorkerSolver
from openlamp.runtime.zenoh_link import ZenohLink, ack_key, pose_key, stream_key

log = logging.getLogger(__name__)


class Stamped(Protocol):
    """Anything with a stamp in seconds: a sensor message, a recorded robot output."""

    @property
    def stamp(self) -> float:
        """Seconds."""
        ...


S = TypeVar("S", bound=Stamped)

BASE = "base"
"""The liveliness name of the base station's process."""


class Stopped(Exception):
    """The robot was asked to stop (SIGTERM, Ctrl-C) while its data was still being read."""


@dataclass(frozen=True)
class RobotInput:
    """One robot's messages in stamp order, the mission's first stamp and every robot's prefix."""

    messages: Iterable[SensorMessage]
    start: float
    registry: RobotRegistry


def robot_input(
    source: MessageSource,
    name: str,
    topics: Mapping[str, str] | None = None,
    sweep_period_s: float | None = None,
) -> RobotInput:
    """The messages of robot ``name`` and the clock and prefixes ``lamp run`` would give it
    (``sweep_period_s`` as ``RobotConfig.sweep_period_s``)."""
    rename = topic_map(topics)
    if isinstance(source, FOLDER_SOURCES):
        names = list(source.robots)
    else:
        paths = [str(p) for p in as_paths(source)]
        if is_lamp_bag(paths):
            raise DataError(f"{bag_name(source)} is in LAMP's format: it holds no robot's sensor data to run")
        names = bag_robots(source, rename)
    if name not in names:
        raise DataError(f"no robot {name!r} in {_where(source)}: it has {', '.join(names)}")
    # The robot's own stream starts with the mission's first message when it is the only robot:
    # one opening of the bag rather than two.
    alone = names == [name]
    stream = iter(read_messages(source, names, None, rename, alone, sweep_period_s))
    first = next(stream, None)
    if first is None:
        raise DataError(f"{_where(source)}: no message of any robot could be read")
    registry = RobotRegistry()
    for one in names:  # every robot process gives each robot the prefix lamp run would
        registry.add_default(one)
    messages = (
        itertools.chain([first], stream)
        if alone
        else read_messages(source, [name], None, rename, sweep_period_s=sweep_period_s)
    )
    return RobotInput(messages, first.stamp, registry)


def _where(source: MessageSource) -> str:
    return bag_name(source.folder if isinstance(source, FOLDER_SOURCES) else source)


@dataclass
class RobotLinkStats:
    """What the robot's link did: items made, published, sent again, and the base's acks."""

    made: int = 0
    skipped: int = 0
    """Items made again after a restart that the outbox already had."""
    published: int = 0
    resent: int = 0
    acks: int = 0
    refused: Counter[str] = field(default_factory=Counter)
    """Items refused on board by reason (runtime.stream_refusals.vet): never sent as they were made."""


class LiveRobot:
    """One robot node at ``rate`` times real time, its outputs through ``outbox`` and ``link``."""

    def __init__(
        self,
        name: str,
        link: ZenohLink,
        outbox: Outbox,
        rate: float = 1.0,
        resend_s: float = 3.0,
        window: int = 64,
        stop: Event | None = None,
        limits: IntakeLimits | None = None,
        batch_s: float = 0.1,
    ) -> None:
        """Send as ``name``; ``window``: the most unacked items sent again at once; ``limits``: the
        base's, which the robot's items are checked against before they get a seq; ``batch_s``: the
        longest a step's items wait for the next steps' while the robot is behind its pace."""
        self.name = name
        self.link = link
        self.outbox = outbox
        self.rate = rate
        self.resend_s = resend_s
        self.window = window
        self.stop = stop or Event()
        self.stats = RobotLinkStats()
        self.limits = limits
        self._sent_at: dict[int, float] = {}  # unacked seq -> when last sent (the payloads stay on disk)
        self._skip = outbox.next_seq - 1  # what an earlier run of this robot already made
        self._base_alive = False
        self._progress = -np.inf  # when an ack last moved the acked seq on (or the base came back)
        self._last_pose = -np.inf
        self.batch_s = batch_s
        self._held: list[GraphUpdate | KeyedScan | LoopSeed] = []  # made, not yet in the outbox
        self._held_since = np.inf
        self.solves = (0, 0)
        """Solve jobs sent to the worker, and those that failed there (``run``'s ``solve_worker``)."""
        link.subscribe(ack_key(name))

    @property
    def unacked(self) -> int:
        """Items the base has not acknowledged."""
        return self.outbox.backlog

    def run(
        self,
        data: RobotInput,
        config: RobotConfig | None = None,
        step_s: float = 0.1,
        solve_worker: bool = False,
    ) -> None:
        """Run the robot over its data, paced, sending as it goes (Stopped when asked to stop).

        ``solve_worker`` runs the on-board solves in a worker process (``runtime.workers.WorkerSolver``),
        so a slow solve never holds up the sensor loop. Its results come back when they are done, so
        a restart's catch-up need not make the same items again: that is for a fresh outbox.
        """
        solves = None
        if solve_worker:
            config = (config or RobotConfig()).model_copy(update={"inline_solve": False})
            solves = WorkerSolver()
        try:
            replay_robots(
                self.paced(data.messages),
                [self.name],
                config,
                step_s,
                self._listen,
                lambda _stamp: self.service(0.0),
                data.start,
                data.registry,
                solve_at_end=False,  # its result would stay on board: the base solves the graph itself
                solves=solves,
            )
        except Stopped:
            self.flush()  # what was made is as good as sent: a restart would only make it again
            raise
        finally:
            if solves is not None:
                self.solves = (solves.submitted, solves.failed)
                solves.close()
        self.flush()

    def flush(self) -> None:
        """Send the items held back while the robot was behind its pace (``batch_s``)."""
        if self._held:
            held, self._held, self._held_since = self._held, [], np.inf
            self.send_all(held)

    def drain(self, timeout_s: float | None = None) -> bool:
        """After the data: serve the link until every item is acked (True) or ``timeout_s`` passes."""
        self.flush()
        until = np.inf if timeout_s is None else time.monotonic() + timeout_s
        while self.outbox.backlog and time.monotonic() < until and not self.stop.is_set():
            self.service(0.1)
        return not self.outbox.backlog

    # ------------------------------------------------------------ the sensor loop
    def paced(self, messages: Iterable[S]) -> Iterator[S]:
        """The messages, each when its stamp is due at ``rate`` (none held back while catching up),
        the link served while they wait."""
        origin: tuple[float, float] | None = None  # (wall, stamp) the pace counts from
        for message in messages:
            if self.stop.is_set():
                raise Stopped
            if self.stats.made < self._skip:
                origin = None  # catching up: as fast as the node goes
            elif origin is None:
                origin = (time.monotonic(), message.stamp)
            else:
                due = origin[0] + (message.stamp - origin[1]) / self.rate
                if due > time.monotonic():
                    self.flush()  # on time again: nothing waits for the next steps
                while (wait := due - time.monotonic()) > 0:
                    self.service(min(wait, 0.05))
            yield message

    def _listen(self, _name: str, out: StepOutput) -> None:
        """One step's outputs: each sequenced item into the outbox and out; the pose, best effort."""
        stamp = out.pose.stamp if out.pose is not None else None
        items: list[GraphUpdate | KeyedScan | LoopSeed] = []
        if len(out.graph):
            items.append(GraphUpdate(self.name, stamp if stamp is not None else 0.0, out.graph))
        items.extend(out.scans)
        items.extend(out.seeds)  # seeds naming another robot's place: the base verifies them
        now = time.monotonic()
        if items and self.batch_s > 0.0 and self.stats.made >= self._skip:
            # Behind its pace (catching up, a --rate above what the node keeps up with), a step's
            # items wait for the next steps' up to batch_s: one outbox sync for all of them. Each
            # sync is milliseconds on the disk; at real time the pace flushes them every step.
            self._held.extend(items)
            self._held_since = min(self._held_since, now)
        elif items:
            self.send_all(items)
        if now - self._held_since >= self.batch_s:  # checked at every step, with items or without
            self.flush()
        if out.pose is not None and now - self._last_pose >= 0.1 and self.stats.made >= self._skip:
            self._last_pose = now
            self.link.publish(pose_key(self.name), wire.encode(out.pose, self.name))

    def send(self, item: GraphUpdate | KeyedScan | LoopSeed) -> bool:
        """Check ``item``, append it to the outbox and publish it; False when it was refused on board
        (and not even a stand-in goes) or a run before a restart made it."""
        return self.send_all([item])[0]

    def send_all(self, items: list[GraphUpdate | KeyedScan | LoopSeed]) -> list[bool]:
        """``send`` of several items in order, the ones kept appended to the outbox with one sync.

        A step makes a graph update and a keyed scan together: one fsync for both halved the robot's
        waits on the disk. Every item is still on the disk before any of them is published.
        """
        kept: list[tuple[int, bytes]] = []
        sent = []
        for item in items:
            seq = self.stats.made + 1
            vetted = vet(item, self.name, seq, self.limits)  # before the skip: a restart refuses the same
            if vetted.reason is not None:
                self._refused(item, seq, vetted.reason, vetted.payload is not None)
            if vetted.payload is None:
                sent.append(False)
                continue
            self.stats.made = seq
            if seq <= self._skip:  # made before a restart: in the outbox already, or acked
                self.stats.skipped += 1
                sent.append(False)
                continue
            kept.append((seq, vetted.payload))
            sent.append(True)
        if kept:
            assigned = self.outbox.append_many([payload for _, payload in kept])
            for (seq, _), given in zip(kept, assigned, strict=True):
                if given != seq:
                    raise DataError(f"{self.name}: the outbox gave seq {given} to item {seq}")
            for seq, payload in kept:
                self._publish(seq, payload)
        return sent

    def _refused(self, item: object, seq: int, reason: str, stand_in: bool) -> None:
        """Count and log an item a base would refuse for its content."""
        self.stats.refused[reason] += 1
        # A warning for the first of each reason, so that a robot whose every scan is bad does not
        # flood its log; the counts keep the rest.
        report = log.warning if self.stats.refused[reason] == 1 else log.debug
        what = "sent emptied in its place" if stand_in else "not sent"
        kind = type(item).__name__
        report("%s: a %s refused on board (%s), %s (item %d)", self.name, kind, reason, what, seq)

    def _publish(self, seq: int, payload: bytes) -> None:
        self.link.publish(stream_key(self.name), payload)
        self._sent_at[seq] = time.monotonic()
        self.stats.published += 1

    # ------------------------------------------------------------------ the link
    def service(self, wait_s: float) -> None:
        """Take the acks that came (waiting up to ``wait_s``), then send again what is due."""
        if self.stop.is_set():
            raise Stopped
        item = self.link.receive(wait_s)
        while item is not None:
            self._on_ack(item[1])
            item = self.link.receive()
        alive = self.link.alive(BASE)
        if alive and not self._base_alive:
            self._sent_at.clear()  # the base is back: everything unacked is due again
            self._progress = -np.inf
        self._base_alive = alive
        if alive:  # with no base, a resend would only be dropped
            self._resend()

    def _on_ack(self, data: bytes) -> None:
        try:
            body = wire.decode(data).body
        except WireError as err:
            log.warning("%s: a bad ack (%s) ignored", self.name, err.reason)
            return
        if not isinstance(body, Ack) or body.robot != self.name:
            return
        self.stats.acks += 1
        if body.upto <= self.outbox.acked_upto:
            return
        self.outbox.ack(body.upto)
        self._progress = time.monotonic()
        for seq in [s for s in self._sent_at if s <= body.upto]:
            del self._sent_at[seq]

    def _resend(self) -> None:
        """Send again the oldest unacked items not sent in the last ``resend_s``, a window of them,
        once the acks have not moved on for ``resend_s`` (a base that acks, however late, is not
        flooded with copies of what it is still taking in)."""
        now = time.monotonic()
        oldest = self.outbox.acked_upto + 1
        if not self.outbox.backlog or now - self._progress < self.resend_s:
            return
        if now - self._sent_at.get(oldest, -np.inf) < self.resend_s:
            return  # the oldest was sent lately: so was the window behind it
        for seq, payload in self.outbox.unacked(self.window):
            if now - self._sent_at.get(seq, -np.inf) >= self.resend_s:
                self._publish(seq, payload)
                self.stats.resent += 1


def run_robot(
    robot: LiveRobot,
    data: RobotInput,
    config: RobotConfig | None,
    timeout_s: float | None,
    progress: Callable[[str], None] | None = None,
) -> bool:
    """Run ``robot`` over ``data`` and wait for the base's acks; True when everything was acked."""
    robot.run(data, config)
    if progress is not None:
        progress(f"{robot.name}: data ended, {robot.unacked} items unacked")
    return robot.drain(timeout_s)
