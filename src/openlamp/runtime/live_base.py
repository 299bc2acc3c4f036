"""``lamp base``: the base station fed live over Zenoh, its session log written before every ack.

Each robot sends one sequenced stream (``openlamp/<robot>/stream``). An item is decoded
(``io.wire``), checked against the base's state (``runtime.intake``), logged durably
(``runtime.session_log``), and only then handed to the base station, in each robot's seq order,
through the same feed the replay uses (``runtime.replay.BaseFeed``). The base acknowledges per robot
the highest contiguous seq it logged, after every batch and every second (a robot back from an
outage hears it even if it sends nothing new). Refused input is counted by reason and never
touches the graph.

The base station steps on the mission clock of what arrived (as in a replay: one step per
``base_step_s`` of mission time), the steps run on a wall-clock cadence, and after every solve the
caller's ``write`` puts ``lamp run``'s outputs into the folder. The clock is the newest stamp heard;
while it stands still but items still arrive (the robot ahead has ended, the others go on), it
goes on at wall speed, so what arrives late is solved within a step, not only at the end. The
outputs are rewritten at most every ``write_period_s`` of wall time (they grow with the map and the
solves wait while they are written): a solve in between is written at the first step after the
period; the last solve, and a snapshot, are always written. Restarted on the same folder, it
rebuilds the base station from the session log's delivered items, in the order they were first
delivered, and goes on: the robots resend what it had not acknowledged.
"""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from threading import Event
from typing import Any, Protocol

from openlamp.core.geometry import FloatArray
from openlamp.core.keys import Robot, format_key, is_landmark
from openlamp.core.messages import (
    Ack,
    GraphUpdate,
    KeyedScan,
    LoopSeed,
    ManualLoopClosure,
    OperatorCommand,
    RobotPose,
)
from openlamp.errors import OpenLampError, WireError
from openlamp.io import wire
from openlamp.nodes.base_station import BaseOutput, BaseStationLamp
from openlamp.nodes.config import BaseConfig
from openlamp.runtime.background_writer import BackgroundWriter
from openlamp.runtime.intake import Intake
from openlamp.runtime.live_positions import LivePositions
from openlamp.runtime.replay import BaseFeed, MissionReplay, ReplayReport
from openlamp.runtime.session_log import SessionLog
from openlamp.runtime.stream_refusals import (
    FILLING_REASONS,
    RefusalMemory,
    read_refused,
    refused_record,
    stand_in_for,
)
from openlamp.runtime.zenoh_link import OPERATOR_KEY, SNAPSHOT_KEY, STATUS_KEY, ZenohLink, ack_key

log = logging.getLogger(__name__)

LOG_FOLDER = "session_log"
"""The session log's folder inside the base's output folder."""
STREAM_KINDS = ("graph_update", "keyed_scan", "loop_seed")
OPERATOR_KINDS = ("manual_loop_closure", "operator_command")
DEFAULT_WRITE_PERIOD_S = 5.0
"""Wall seconds between two writes of the outputs at most (``lamp base --write-period``)."""

Writer = Callable[[MissionReplay, bool], None]
"""Writes a run's outputs (``final``: the last time, with the report's figures)."""
SnapshotWriter = Callable[[MissionReplay, Path], None]
"""Writes a run's outputs into the folder given (a snapshot's)."""


class View(Protocol):
    """A live view of the base (``viz.live.LiveView``): told every base step and every robot pose."""

    def __call__(self, stamp: float, base: BaseStationLamp, out: BaseOutput) -> None:
        """Log what one base step changed (trajectories after a merge or a solve)."""

    def log_robot_pose(self, robot: str, stamp: float, T_base: FloatArray) -> None:
        """Log where ``robot`` is now, in the base's frame (``runtime.live_positions``)."""


@dataclass
class RobotView:
    """What the base knows of one robot's link: seqs heard and logged, its last node, its pose."""

    heard_upto: int = 0
    acked: int = 0
    items: int = 0
    scans: int = 0
    refused_items: int = 0
    """Sequenced items taken as refused (runtime.stream_refusals): acknowledged, never merged."""
    last_node: str = ""
    last_heard: float = 0.0
    """time.monotonic() of the last sample from the robot (0: none yet)."""


@dataclass
class BaseStats:
    """The base's counters beyond the base station's own: refusals by reason, operator commands."""

    refused: Counter[str] = field(default_factory=Counter)
    operator: int = 0
    recent_operator: list[float] = field(default_factory=list)
    """The stamps of the last operator commands taken (an operator waits to see its own)."""
    snapshots: dict[float, tuple[bool, str]] = field(default_factory=dict)
    """Each snapshot request's stamp: whether it was written, and where or why not."""


class LiveBase:
    """The base station over a Zenoh link, with its durable session log in ``folder``."""

    def __init__(
        self,
        config: BaseConfig,
        robots: Mapping[str, Robot],
        folder: Path,
        link: ZenohLink,
        write: Writer,
        workers: int = 0,
        base_step_s: float = 1.0,
        cadence_s: float = 0.2,
        snapshot: SnapshotWriter | None = None,
        write_period_s: float = DEFAULT_WRITE_PERIOD_S,
        background: bool | None = None,
        view: View | None = None,
    ) -> None:
        """Take only the ``robots`` named (name -> Robot, its key prefixes); open (or reopen and
        replay) the session log in ``folder`` and listen on ``link``; ``snapshot`` writes what an
        operator's snapshot asks for (None: they are refused); ``write`` runs after a solve, at most
        every ``write_period_s`` wall seconds (0: after every solve), in a forked child where
        ``background`` (None: where the platform can fork); ``view`` is told every step and where
        each robot is now (``lamp base --view``)."""
        if not math.isfinite(write_period_s) or write_period_s < 0:
            raise OpenLampError(f"the write period must be 0 or more seconds, not {write_period_s}")
        self.folder = folder
        self.link = link
        self.write = BackgroundWriter(write, fork=background)
        self.snapshot_writer = snapshot
        self.view = view
        self.positions = LivePositions()
        self._shown_pose: dict[str, float] = {}  # the stamp of each robot's pose shown last
        self.cadence_s = cadence_s
        self.write_period_s = write_period_s
        self.write_s = 0.0
        """Wall seconds the loop spent handing out writes (a fork each; the children's are
        ``write.stats``)."""
        self.writes = 0
        self._next_write = -math.inf
        self.intake = Intake(robots)
        self.refusals = RefusalMemory()
        self.stats = BaseStats()
        self.robots: dict[str, RobotView] = {}
        self.feed = BaseFeed(config, base_step_s, None, self._on_step, workers)
        self.report = ReplayReport()
        self._started = time.perf_counter()
        self._first: float | None = None
        self._solved = False
        self._clock = -math.inf
        """The mission time the base station is stepped to (see ``_tick``)."""
        self._clock_wall = 0.0
        """time.monotonic() when ``_clock`` last moved."""
        self._fresh = False
        """Whether items were delivered since ``_clock`` last moved."""
        self._rebuilding = True
        self._seen_operator: set[bytes] = set()
        self.session = SessionLog(folder / LOG_FOLDER)
        self.rebuilt = self._rebuild()
        link.subscribe("openlamp/*/stream")
        link.subscribe("openlamp/*/pose")
        link.subscribe(OPERATOR_KEY)
        link.subscribe(SNAPSHOT_KEY)

    @property
    def base(self) -> BaseStationLamp:
        """The base station."""
        return self.feed.base

    # ------------------------------------------------------------------ restart
    def _rebuild(self) -> int:
        """Feed the base station every item the log delivered before a restart; return how many."""
        count = 0
        for robot, seq, payload in self.session.delivered():
            if seq <= 0:
                self._operator(payload, replaying=True)
            else:
                self._readmit(payload)
                self._deliver(robot, seq, payload)
                view = self._view(robot)
                view.heard_upto = max(view.heard_upto, seq)
            count += 1
            self._tick()
        for robot, view in self.robots.items():
            view.acked = self.session.acked_upto(robot)
        self._solved = False  # the outputs are written once the rebuild is done, by the caller
        self._rebuilding = False
        if count:
            log.info("session log: %d items replayed into the base station", count)
        return count

    def _readmit(self, payload: bytes) -> None:
        """Let the intake see again an item it admitted before the restart (it remembers keys and stamps)."""
        if read_refused(payload) is not None:
            return  # refused then: the intake kept nothing of it
        reason = self.intake.admit(wire.decode(payload), self.base)
        if reason is not None:  # judged against a later state than when it came: it was admitted then
            self.intake.counts[reason] -= 1

    # --------------------------------------------------------------------- loop
    def serve(self, stop: Event, idle_s: float = 0.05) -> None:
        """Take what arrives, ack, step and write, until ``stop`` is set."""
        next_tick = next_status = next_acks = time.monotonic()
        while not stop.is_set():
            touched = self._drain(self.link.receive(idle_s), budget_s=0.1)
            now = time.monotonic()
            if now >= next_acks:
                touched |= set(self.robots)
                next_acks = now + 1.0
            for robot in sorted(touched):
                self._ack(robot)
            if now >= next_tick:
                self.step()
                next_tick = now + self.cadence_s
            if now >= next_status:
                self.link.publish(STATUS_KEY, wire.encode(self.status(), ""))
                next_status = now + 1.0

    def _drain(self, first: tuple[str, bytes] | None, budget_s: float) -> set[str]:
        """Handle ``first`` and what else waits, for up to ``budget_s``; return the robots to ack."""
        touched: set[str] = set()
        item, until = first, time.monotonic() + budget_s
        while item is not None:
            key, data = item
            robot = self.take(key, data)
            if robot is not None:
                touched.add(robot)
            if time.monotonic() > until:
                break
            item = self.link.receive()
        return touched

    def step(self) -> None:
        """Step the base station up to the latest mission time heard; write the outputs after a solve."""
        self.write.poll()  # a finished writer starts the write held for it
        self._tick()
        if self._solved and time.monotonic() >= self._next_write:
            self._solved = False  # a solve since is written at the first step after the period
            self._write(final=False)

    def finish(self) -> None:
        """Verify what waits, solve a last time and write the outputs with the figures."""
        self.feed.finish()
        self._write(final=True)

    def _write(self, final: bool) -> None:
        started = time.monotonic()
        self.write(self.run(), final)
        self.write_s += time.monotonic() - started
        self.writes += 1
        self._next_write = started + self.write_period_s

    def close(self) -> None:
        """Wait for the writer; stop the verification workers and release the session log."""
        self.write.close()
        self.feed.close()
        self.session.close()

    def run(self) -> MissionReplay:
        """The base station and what it took, as a replay (what the run writers read)."""
        self.report.wall_s = time.perf_counter() - self._started
        first = self._first if self._first is not None else 0.0
        self.report.end_s = max(self.feed.stamps.values(), default=first)
        self.report.span_s = self.report.end_s - first
        return MissionReplay({}, self.feed.base, self.report, 0.0, self.feed.base_s)

    def _tick(self) -> None:
        """Step the base station to its clock: the newest stamp heard, or, while that stands still and
        items still arrive, on at wall speed (never while rebuilding: that would depend on its speed)."""
        if not self.feed.stamps:
            return
        heard, waited = max(self.feed.stamps.values()), time.monotonic() - self._clock_wall
        if heard > self._clock:
            self._clock = heard
        elif self._fresh and not self._rebuilding and waited >= self.feed.base_step_s:
            # Robots' clocks need not agree (robots started at once on a recorded mission, or one ahead of
            # the rest): pacing the base by the one ahead alone would leave the others' nodes unsolved.
            self._clock += waited
        else:
            return
        self._fresh = False
        self.feed.tick(self._clock)
        self._clock_wall = time.monotonic()  # counted from the step's end: a long catch-up is no wait

    def _on_step(self, stamp: float, base: BaseStationLamp, out: BaseOutput) -> None:
        self._solved = self._solved or out.solved
        if self.view is not None:
            self.view(stamp, base, out)
            if out.merged_nodes:
                for robot in list(self.robots):
                    self._show_pose(robot)  # a pose that came before its robot's first merged node

    # ------------------------------------------------------------------- input
    def take(self, key: str, data: bytes) -> str | None:
        """One sample from the link; return the robot to acknowledge (None: no stream item)."""
        parts = key.split("/")
        if key == OPERATOR_KEY:
            self._operator(data)
            return None
        if key == SNAPSHOT_KEY:
            self._snapshot(data)
            return None
        if len(parts) != 3 or parts[0] != "openlamp" or parts[2] not in ("stream", "pose"):
            self.stats.refused["key"] += 1
            return None
        try:
            envelope = wire.decode(data)
        except WireError as err:
            self.stats.refused[err.reason] += 1
            return None
        if envelope.robot != parts[1]:
            self.stats.refused["wrong_key"] += 1  # a robot speaks on its own keys only
            return None
        reason = self.intake.admit(envelope, self.base)
        if reason is not None:  # counted by the intake
            return self._refused(envelope, data, reason) if parts[2] == "stream" else None
        if parts[2] == "pose":
            self._pose(envelope)
            return None
        return self._stream(envelope, data)

    def _stream(self, envelope: wire.Envelope, data: bytes) -> str | None:
        if envelope.kind not in STREAM_KINDS or envelope.seq < 1:
            self.stats.refused["not_sequenced"] += 1
            return None
        return self._log_item(envelope.robot, envelope.seq, data)

    def _refused(self, envelope: wire.Envelope, data: bytes, reason: str) -> str | None:
        """A refused stream item: taken as refused (logged, acked, never merged) once its robot has sent
        the same bytes again, so that it does not hold up the robot's stream (runtime.stream_refusals)."""
        robot, seq = envelope.robot, envelope.seq
        if reason not in FILLING_REASONS or envelope.kind not in STREAM_KINDS or seq < 1:
            return None
        if not self.intake.knows(robot) or not self.refusals.again(robot, seq, data):
            return None
        report = log.warning if not any(v.refused_items for v in self.robots.values()) else log.debug
        report("%s item %d refused (%s), sent again: taken as refused and acknowledged", robot, seq, reason)
        return self._log_item(robot, seq, refused_record(reason, data, stand_in_for(envelope)))

    def _log_item(self, robot: str, seq: int, data: bytes) -> str:
        """Log one item of ``robot``'s stream and deliver what it makes deliverable; the robot to ack."""
        view = self._view(robot)
        view.last_heard = time.monotonic()
        view.heard_upto = max(view.heard_upto, seq)
        for logged, payload in self.session.accept(robot, seq, data):
            self._deliver(robot, logged, payload)
        view.acked = self.session.acked_upto(robot)
        return robot

    def _deliver(self, robot: str, seq: int, payload: bytes) -> None:
        """Hand one logged item, in its robot's seq order, to the base station."""
        view = self._view(robot)
        view.items += 1
        self._fresh = True
        refused = read_refused(payload)
        if refused is not None:
            view.refused_items += 1
            stand_in = wire.decode(refused.stand_in).body if refused.stand_in else None
            if isinstance(stand_in, GraphUpdate):  # emptied: the robot's later updates follow on from it
                self.feed.take(stand_in)
            return
        body = wire.decode(payload).body
        self.report.messages[robot] += 1
        if isinstance(body, GraphUpdate | KeyedScan):
            self.feed.take(body)
            self._first = body.stamp if self._first is None else min(self._first, body.stamp)
            self.feed.stamps[robot] = max(body.stamp, self.feed.stamps.get(robot, body.stamp))
        if isinstance(body, KeyedScan):
            view.scans += 1
        elif isinstance(body, GraphUpdate):
            self.positions.note_update(body)
            poses = [n.key for n in body.increment.nodes if not is_landmark(n.key)]
            if poses:
                view.last_node = format_key(max(poses))
        elif isinstance(body, LoopSeed):
            self.feed.base.handle(body)  # verified at the base (loop_closure.seeds)
        else:
            log.warning("%s item %d: a %s is not a stream item", robot, seq, type(body).__name__)

    def _pose(self, envelope: wire.Envelope) -> None:
        body = envelope.body
        if not isinstance(body, RobotPose):
            self.stats.refused["not_a_pose"] += 1
            return
        view = self._view(envelope.robot)
        view.last_heard = time.monotonic()
        self.positions.note_pose(body)
        if self.positions.latest(envelope.robot) is not body:
            return  # an older pose, overtaken on the link
        self._show_pose(envelope.robot)

    def _show_pose(self, robot: str) -> None:
        """Show the robot's newest pose in the live view, once, as soon as it can be placed."""
        pose = self.positions.latest(robot)
        if self.view is None or pose is None or self._shown_pose.get(robot) == pose.stamp:
            return
        placed = self._placed(robot)
        if placed is not None:
            self.view.log_robot_pose(robot, pose.stamp, placed)
            self._shown_pose[robot] = pose.stamp

    def _operator(self, data: bytes, replaying: bool = False) -> None:
        """An operator's command: logged, then given to the base station (a repeat is dropped)."""
        if data in self._seen_operator:
            return  # the operator sends again until its command shows in the status
        try:
            envelope = wire.decode(data)
        except WireError as err:
            self.stats.refused[err.reason] += 1
            return
        body = envelope.body
        if envelope.kind not in OPERATOR_KINDS or not isinstance(body, ManualLoopClosure | OperatorCommand):
            self.stats.refused["not_operator"] += 1
            return
        if not replaying and self.intake.admit(envelope, self.base) is not None:
            return  # counted by the intake
        if not replaying:
            self.session.log_operator(data)
        self._seen_operator.add(data)
        self.base.handle(body)
        self.stats.operator += 1
        self.stats.recent_operator = [*self.stats.recent_operator[-19:], body.stamp]

    def _snapshot(self, data: bytes) -> None:
        """An operator's snapshot request: write the outputs of now into its folder (a repeat is dropped)."""
        try:
            body = wire.decode(data).body
        except WireError as err:
            self.stats.refused[err.reason] += 1
            return
        folder, stamp = (body.get("snapshot"), body.get("stamp")) if isinstance(body, dict) else (None, None)
        if not isinstance(folder, str) or not isinstance(stamp, float) or not math.isfinite(stamp):
            self.stats.refused["not_snapshot"] += 1
            return
        if stamp in self.stats.snapshots:
            return  # the operator sends again until the status shows the answer
        self.stats.snapshots[stamp] = self.write_snapshot(Path(folder))
        log.info("snapshot %s: %s", folder, self.stats.snapshots[stamp][1])
        while len(self.stats.snapshots) > 20:
            del self.stats.snapshots[next(iter(self.stats.snapshots))]

    def write_snapshot(self, target: Path) -> tuple[bool, str]:
        """Write ``lamp run``'s outputs of now into ``target`` (new or empty), whole or not at all:
        they are written beside it and moved in. Whether it was written, and where or why not."""
        if self.snapshot_writer is None:
            return False, "this base writes no snapshots"
        if not target.is_absolute():
            return False, f"{target} is not an absolute path"
        if target.exists() and (not target.is_dir() or any(target.iterdir())):
            return False, f"{target} is not a new or empty folder"
        if not len(self.base.travel):
            return False, "nothing merged yet"
        temp: Path | None = None
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            temp = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
            self.snapshot_writer(self.run(), temp)
            if target.exists():
                target.rmdir()  # empty, checked above
            temp.rename(target)
        except (OSError, OpenLampError) as err:
            if temp is not None:
                shutil.rmtree(temp, ignore_errors=True)
            return False, f"cannot write {target}: {err}"
        return True, str(target)

    def _ack(self, robot: str) -> None:
        upto = self.session.acked_upto(robot)
        self.link.publish(ack_key(robot), wire.encode(Ack(robot, upto), ""))

    def _view(self, robot: str) -> RobotView:
        view = self.robots.get(robot)
        if view is None:
            view = self.robots[robot] = RobotView()
        return view

    # ------------------------------------------------------------------ status
    def _placed(self, robot: str) -> FloatArray | None:
        """Where the robot is now in the base's frame (``runtime.live_positions``), if it can tell."""
        return self.positions.placed(robot, self.base.pose_or_none)

    def _position(self, robot: str) -> dict[str, Any]:
        """The robot's position now, in the base's frame once its first node is merged, else its own."""
        placed, pose = self._placed(robot), self.positions.latest(robot)
        if pose is None:
            return {"position": None, "position_frame": None, "pose_stamp": None}
        T, frame = (pose.T_map_base, "robot") if placed is None else (placed, "base")
        return {"position": [float(v) for v in T[:3, 3]], "position_frame": frame, "pose_stamp": pose.stamp}

    def status(self) -> dict[str, Any]:
        """What ``lamp status`` shows: per robot its link, backlog and last node; the counted refusals."""
        now = time.monotonic()
        robots = {}
        for name, view in sorted(self.robots.items()):
            robots[name] = {
                "last_node": view.last_node,
                "acked": view.acked,
                "backlog": max(view.heard_upto - view.acked, 0),
                "items": view.items,
                "keyed_scans": view.scans,
                "refused_items": view.refused_items,
                "linked": self.link.alive(name),
                "heard_s_ago": None if not view.last_heard else round(now - view.last_heard, 1),
                **self._position(name),
            }
        refused = Counter(self.stats.refused)
        refused.update(self.intake.refusals(self.base))
        refused["too_far_ahead"] += self.session.counts["too_far_ahead"]
        refused = +refused  # the reasons counted at least once
        return {
            "robots": robots,
            "refused": dict(refused),
            "nodes": len(self.base.travel),
            "solves": self.base.counters.solves,
            "operator_commands": self.stats.operator,
            "operator_stamps": list(self.stats.recent_operator),
            "rebuilt_items": self.rebuilt,
            "snapshots": [[stamp, done, what] for stamp, (done, what) in self.stats.snapshots.items()],
        }
