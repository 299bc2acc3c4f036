"""Deterministic replay: a recorded or simulated mission fed to the robot nodes in stamp order.

Every message goes to its robot's node; every ``step_s`` of mission time each node steps. Heavy
work (registration, solves) runs inline, so the same bag always gives the same graph.
"""

from __future__ import annotations

import multiprocessing
import pickle
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from queue import Empty
from typing import Any

import numpy as np

from openlamp.core.keys import Robot, RobotRegistry
from openlamp.core.messages import GraphUpdate, KeyedScan, SensorMessage
from openlamp.errors import DataError, KeyFormatError, ReplayError
from openlamp.io.bag_open import BagPaths, as_paths, bag_name
from openlamp.io.kitti import KittiSequence
from openlamp.io.lamp_format import is_lamp_bag, read_lamp_bag
from openlamp.io.results_mcap import NOT_A_RECORDING, is_results_bag
from openlamp.io.ros import BagReport, bag_robots, bag_topics, bare_topics, read_bag, topic_map
from openlamp.io.scan_folder import ScanFolder
from openlamp.nodes.base_station import BaseOutput, BaseStationLamp
from openlamp.nodes.config import BaseConfig, RobotConfig
from openlamp.nodes.robot import RobotLamp, StepOutput
from openlamp.nodes.robot_solve import run_solve
from openlamp.runtime.own_odometry import with_own_lidar_odometry
from openlamp.runtime.untimed_sweeps import with_sweep_times
from openlamp.runtime.workers import WorkerSolver, WorkerVerifier

Listener = Callable[[str, StepOutput], None]
BaseListener = Callable[[float, BaseStationLamp, BaseOutput], None]
"""Called after every base-station step with the mission time, the base station and its output."""


@dataclass
class ReplayReport:
    """What a replay did: messages per robot, unknown robots, wall time, mission span."""

    messages: Counter[str] = field(default_factory=Counter)
    unknown_robots: Counter[str] = field(default_factory=Counter)
    out_of_order: int = 0
    wall_s: float = 0.0
    span_s: float = 0.0
    end_s: float = 0.0
    """The last message's stamp."""

    @property
    def realtime_factor(self) -> float:
        """Mission seconds per wall-clock second (above 1 is faster than real time)."""
        return self.span_s / self.wall_s if self.wall_s > 0 else float("inf")


def replay_robots(
    messages: Iterable[SensorMessage],
    robots: Iterable[str] | None = None,
    config: RobotConfig | None = None,
    step_s: float = 0.1,
    listener: Listener | None = None,
    progress: Callable[[float], None] | None = None,
    start: float | None = None,
    registry: RobotRegistry | None = None,
    solve_at_end: bool = True,
    solves: WorkerSolver | None = None,
) -> tuple[dict[str, RobotLamp], ReplayReport]:
    """Run one RobotLamp per robot over ``messages``; robots not named are created when first heard.

    The robots step every ``step_s`` from ``start`` (default: the first message's stamp), so that
    several replays of parts of one mission step on the same clock. A robot already in ``registry``
    keeps its key prefix there (so do they across such replays); others get the next free one.
    ``solve_at_end`` False leaves out the last on-board solve after the last outputs: a live robot
    sends nothing after them, so only the nodes' own outputs (``lamp run``'s) would hold it.
    ``solves`` runs the on-board solves of robots made with ``inline_solve`` False in its worker
    (without it, such a robot's jobs are solved here as they come: deterministic, as inline).
    """
    registry = registry if registry is not None else RobotRegistry()
    # A robot with clouds but no odometry of its own gets openlamp's lidar odometry (one log line).
    messages = with_own_lidar_odometry(messages, config)
    nodes: dict[str, RobotLamp] = {}
    allowed = None if robots is None else set(robots)
    for name in sorted(allowed or ()):
        nodes[name] = RobotLamp(_robot(registry, name), config)
    report = ReplayReport()
    started = time.perf_counter()
    first: float | None = None
    last = -float("inf")
    next_step = 0.0
    for message in messages:
        if allowed is not None and message.robot not in allowed:
            report.unknown_robots[message.robot] += 1
            continue
        node = nodes.get(message.robot)
        if node is None:
            node = nodes[message.robot] = RobotLamp(_robot(registry, message.robot), config)
        if message.stamp < last:
            report.out_of_order += 1  # handled by the node's own checks; counted here
        last = max(last, message.stamp)
        if first is None:
            first = message.stamp
            next_step = (message.stamp if start is None else start) + step_s
        next_step = _step_until(nodes, message.stamp, next_step, step_s, listener, progress, solves)
        node.handle(message)
        report.messages[message.robot] += 1
    _finish_robots(nodes, listener, solve_at_end, solves)
    report.wall_s = time.perf_counter() - started
    report.span_s = 0.0 if first is None else last - first
    report.end_s = 0.0 if first is None else last
    return nodes, report


def _step_until(
    nodes: dict[str, RobotLamp],
    stamp: float,
    next_step: float,
    step_s: float,
    listener: Listener | None,
    progress: Callable[[float], None] | None,
    solves: WorkerSolver | None = None,
) -> float:
    """Step every robot at each tick of the clock up to ``stamp``; return the next tick."""
    while stamp >= next_step:
        for name, robot in nodes.items():
            if solves is not None:
                out = solves.step(name, robot, next_step)
            else:
                out = robot.step(next_step)
                _solve_here(robot)
            if listener is not None:
                listener(name, out)
        if progress is not None:
            progress(next_step)
        next_step += step_s
    return next_step


def _solve_here(robot: RobotLamp) -> None:
    """The solve a robot offers as a job (``inline_solve`` False), solved in this process at once."""
    job = robot.solve_job()
    if job is not None:
        robot.take_solve(job, run_solve(job))


def _finish_robots(
    nodes: dict[str, RobotLamp],
    listener: Listener | None,
    solve: bool = True,
    solves: WorkerSolver | None = None,
) -> None:
    """Process what each robot still holds, hand out its last outputs, and (``solve``) solve on board a
    last time."""
    for name, robot in nodes.items():
        if solves is not None:
            out = solves.finish(name, robot)
        else:
            out = robot.finish()
            _solve_here(robot)
        if listener is not None:
            listener(name, out)
        if solve and robot.config.optimize_on_board:
            # Warm, as every solve before it: a cold GNC was a tenth of a robot's time.
            robot.solve(warm=True)


def _robot(registry: RobotRegistry, name: str) -> Robot:
    """The robot ``name`` of ``registry``, added with the next free prefix if it is not there yet."""
    try:
        return registry[name]
    except KeyFormatError:
        return registry.add_default(name)


@dataclass
class MissionReplay:
    """A full replay: the robots, the base station, and what the replay did."""

    robots: dict[str, RobotLamp]
    base: BaseStationLamp
    report: ReplayReport
    robots_wall_s: float = 0.0
    base_wall_s: float = 0.0


class BaseFeed:
    """The base-station side of a replay: robot outputs in as over the link, steps on the mission clock."""

    def __init__(
        self,
        base_config: BaseConfig | None,
        base_step_s: float,
        progress: Callable[[float], None] | None,
        base_listener: BaseListener | None,
        workers: int,
    ) -> None:
        if workers > 0:
            base_config = (base_config or BaseConfig()).model_copy(update={"inline_verification": False})
        self.base = BaseStationLamp(base_config)
        self.executor = WorkerVerifier(self.base, workers) if workers > 0 else None
        self.base_step_s = base_step_s
        self.progress = progress
        self.listener = base_listener
        self.next_base: float | None = None
        self.base_s = 0.0
        self.stamps: dict[str, float] = {}

    def deliver(self, name: str, out: StepOutput) -> None:
        """Hand one robot step's output to the base station: its graph increment, scans and seeds."""
        stamp = out.pose.stamp if out.pose is not None else self.stamps.get(name, 0.0)
        self.stamps[name] = stamp
        for seed in out.seeds:  # seeds naming another robot's place, verified at the base
            self.base.handle(seed)
        if len(out.graph):
            self.take(GraphUpdate(name, stamp, out.graph))
        for scan in out.scans:
            self.take(scan)

    def take(self, item: GraphUpdate | KeyedScan) -> None:
        """Hand one item as it came over the link to the base station: a graph update or a keyed scan."""
        if isinstance(item, GraphUpdate):
            self.base.handle(item)
        else:
            self.base.handle_scan(item.robot, item.key, item.stamp, item.points, item.match)

    def tick(self, stamp: float) -> None:
        """The robots have stepped to ``stamp``: step the base station for every period passed."""
        step = self.base.step if self.executor is None else self.executor.step
        if self.next_base is None:
            self.next_base = stamp + self.base_step_s
        while stamp >= self.next_base:
            started = time.perf_counter()
            out = step(self.next_base)
            self.base_s += time.perf_counter() - started
            if self.listener is not None:
                self.listener(self.next_base, self.base, out)
            self.next_base += self.base_step_s
        if self.progress is not None:
            self.progress(stamp)

    def finish(self) -> None:
        """Verify what waits, solve a last time, and tell the listener."""
        last = max(self.stamps.values(), default=0.0)
        started = time.perf_counter()
        out = self.base.finish(last) if self.executor is None else self.executor.finish(last)
        self.base_s += time.perf_counter() - started
        if self.listener is not None:
            self.listener(last, self.base, out)

    def close(self) -> None:
        """Stop the verification workers, if any."""
        if self.executor is not None:
            self.executor.close()


def replay_mission(
    messages: Iterable[SensorMessage],
    robots: Iterable[str] | None = None,
    config: RobotConfig | None = None,
    base_config: BaseConfig | None = None,
    step_s: float = 0.1,
    base_step_s: float = 1.0,
    progress: Callable[[float], None] | None = None,
    base_listener: BaseListener | None = None,
    workers: int = 0,
) -> MissionReplay:
    """Run every robot and the base station over ``messages``, in stamp order.

    Each robot's step output goes to the base station as it would over the link: the incremental
    graph as a GraphUpdate, each keyed scan once. The base station steps every ``base_step_s``.
    With ``workers`` > 0 its registrations run in that many worker processes (real-time mode, not
    deterministic); with 0 they run inline and the same bag always gives the same graph.
    """
    feed = BaseFeed(base_config, base_step_s, progress, base_listener, workers)
    started = time.perf_counter()
    try:
        nodes, report = replay_robots(messages, robots, config, step_s, feed.deliver, feed.tick)
        feed.finish()
    finally:
        feed.close()
    report.wall_s = time.perf_counter() - started
    return MissionReplay(nodes, feed.base, report, report.wall_s - feed.base_s, feed.base_s)


# --------------------------------------------------------------------------- robots in processes
# A robot process sends ("tick", stamp, outputs of that step) or ("end", None, its last outputs),
# the outputs pickled, then ("done", robots, replay report, bag report) or ("failed", why, ...).


FolderSource = KittiSequence | ScanFolder
"""A folder of sweep files read as robots: a KITTI sequence (``io.kitti``), scans and a trajectory
(``io.scan_folder``)."""
FOLDER_SOURCES = (KittiSequence, ScanFolder)
MessageSource = BagPaths | FolderSource
"""What a replay reads: a bag (or several read as one), or a folder source."""


def read_messages(
    source: MessageSource,
    robots: Iterable[str] | None = None,
    report: BagReport | None = None,
    topics: Mapping[str, str] | None = None,
    warn: bool = True,
    sweep_period_s: float | None = None,
) -> Iterable[SensorMessage]:
    """The messages of ``robots`` (default: all) in stamp order, from a bag or a KITTI sequence.

    A bag's clouds without per-point times get them from their azimuth where they can
    (``runtime.untimed_sweeps``; ``sweep_period_s`` as ``RobotConfig.sweep_period_s``).
    """
    if isinstance(source, FOLDER_SOURCES):
        return source.messages(robots)
    return with_sweep_times(read_bag(source, robots, report, topics, warn=warn), sweep_period_s)


def _period(config: RobotConfig | None) -> float | None:
    """The sweep duration the robots' settings give (None: read from the clouds' rate)."""
    return None if config is None else config.sweep_period_s


def _robot_process(
    path: list[str] | FolderSource,
    robots: list[str],
    config: RobotConfig | None,
    step_s: float,
    start: float,
    registry: RobotRegistry,
    queue: Any,
    topics: dict[str, str],
) -> None:
    """Replay some robots of a bag and send their outputs step by step, then the robots themselves."""
    batch: list[tuple[str, StepOutput]] = []
    bag_report = BagReport()

    def progress(stamp: float) -> None:
        # Pickled now: the queue pickles in a thread later, when the robots may have moved on.
        queue.put(("tick", stamp, pickle.dumps(batch, pickle.HIGHEST_PROTOCOL)))
        batch.clear()

    try:
        nodes, report = replay_robots(
            # The parent's first read warns.
            read_messages(path, robots, bag_report, topics, False, _period(config)),
            robots,
            config,
            step_s,
            lambda name, out: batch.append((name, out)),
            progress,
            start,
            registry,
        )
        queue.put(("end", None, pickle.dumps(batch, pickle.HIGHEST_PROTOCOL)))
        queue.put(("done", nodes, report, bag_report))
    except BaseException as err:  # the parent must hear of it, or it would wait for ever
        queue.put(("failed", f"{type(err).__name__}: {err}", None, None))


def replay_bag(
    source: MessageSource,
    processes: int = 2,
    config: RobotConfig | None = None,
    base_config: BaseConfig | None = None,
    step_s: float = 0.1,
    base_step_s: float = 1.0,
    progress: Callable[[float], None] | None = None,
    base_listener: BaseListener | None = None,
    workers: int = 0,
    bag_report: BagReport | None = None,
    topics: Mapping[str, str] | None = None,
) -> MissionReplay:
    """Replay a bag (or several, read as one) with the robots in ``processes`` worker processes and the
    base station here.

    The bag's robots are split into that many groups (in name order); each process reads only its
    robots' topics and steps them on the mission's clock, and this process hands their outputs to
    the base station one step at a time, in robot-name order. So the base station sees what it sees
    in ``replay_mission`` over the same robots, and the same bag always gives the same graph; on
    two cores the robots and the base station run side by side. ``processes=0`` is
    ``replay_mission`` in this process. ``topics`` renames the bag's topics (``io.ros.topic_map``).
    A folder source (a KITTI sequence, a scan folder) is replayed the same way.
    """
    path: list[str] | FolderSource = (
        source if isinstance(source, FOLDER_SOURCES) else [str(p) for p in as_paths(source)]
    )  # one bag or several, as a worker process is given them
    bag_report = bag_report if bag_report is not None else BagReport()
    if not isinstance(path, FOLDER_SOURCES) and is_lamp_bag(
        path
    ):  # LAMP's dataset: what its base station received, no robots to run
        return replay_lamp_bag(path, base_config, base_step_s, progress, base_listener, workers, bag_report)
    if not isinstance(path, FOLDER_SOURCES) and is_results_bag(bag_topics(path)):
        raise DataError(f"{bag_name(path)}: {NOT_A_RECORDING}")
    rename = topic_map(topics)
    names = path.robots if isinstance(path, FOLDER_SOURCES) else bag_robots(path, rename)
    if processes <= 0:
        return replay_mission(
            read_messages(path, None, bag_report, rename, sweep_period_s=_period(config)),
            names,
            config,
            base_config,
            step_s,
            base_step_s,
            progress,
            base_listener,
            workers,
        )
    first = next(iter(read_messages(path, names, None, rename)), None)
    if first is None:
        where = path.folder if isinstance(path, FOLDER_SOURCES) else path
        raise DataError(f"{bag_name(where)}: no message of any robot could be read")
    if not isinstance(path, FOLDER_SOURCES):
        # The processes read their robots' topics only: the topics of no robot are counted here, once.
        bag_report.skipped.update(bare_topics(path, rename))
    registry = RobotRegistry()
    for name in names:  # every process must give a robot the prefix this one would
        registry.add_default(name)
    groups = [list(g) for g in np.array_split(np.array(names, dtype=object), min(processes, len(names)))]
    context = multiprocessing.get_context("spawn")
    queues = [context.Queue(maxsize=64) for _ in groups]
    children = [
        context.Process(
            target=_robot_process,
            args=(path, group, config, step_s, first.stamp, registry, queue, rename),
            daemon=True,
        )
        for group, queue in zip(groups, queues, strict=True)
    ]
    feed = BaseFeed(base_config, base_step_s, progress, base_listener, workers)
    started = time.perf_counter()
    report = ReplayReport()
    try:
        for child in children:
            child.start()
        _pump(queues, children, feed)
        nodes, robots_s = _collect(queues, children, report, bag_report)
        feed.finish()
    finally:
        feed.close()
        for child in children:
            child.join(timeout=5.0)
            if child.is_alive():
                child.kill()
    report.wall_s = time.perf_counter() - started
    report.span_s = report.end_s - first.stamp
    # The robot processes ran beside the base station: the robots' time is the slowest process's.
    return MissionReplay(nodes, feed.base, report, robots_s, feed.base_s)


def _pump(queues: list[Any], children: list[Any], feed: BaseFeed) -> None:
    """Hand the robot processes' step outputs to the base station until every process has ended."""
    ended = [False] * len(queues)
    while not all(ended):
        # Every process steps on the same clock: take step k from each that is still going.
        stamp: float | None = None
        for index, queue in enumerate(queues):
            if ended[index]:
                continue
            kind, when, blob = receive_from_process(queue, children[index])
            outputs: list[tuple[str, StepOutput]] = pickle.loads(blob)
            for name, out in outputs:
                feed.deliver(name, out)
            if kind == "end":
                ended[index] = True
            else:
                stamp = when
        if stamp is not None:
            feed.tick(stamp)


def _collect(
    queues: list[Any], children: list[Any], report: ReplayReport, bag_report: BagReport
) -> tuple[dict[str, RobotLamp], float]:
    """The robots each process sent back at the end, their reports folded in; the slowest one's time."""
    nodes: dict[str, RobotLamp] = {}
    robots_s = 0.0
    for index, queue in enumerate(queues):
        _, part, part_report, part_bag = receive_from_process(queue, children[index])
        nodes.update(part)
        _add_report(report, part_report)
        robots_s = max(robots_s, part_report.wall_s)
        bag_report.decoded.update(part_bag.decoded)
        bag_report.skipped.update(part_bag.skipped)
    return nodes, robots_s


def receive_from_process(queue: Any, child: Any) -> tuple[Any, ...]:
    """The next item a robot process sent; a ReplayError if it failed or died instead."""
    while True:
        try:
            item: tuple[Any, ...] = queue.get(timeout=1.0)
        except Empty:
            if not child.is_alive():
                raise ReplayError(f"a robot process died (exit code {child.exitcode})") from None
            continue
        if item[0] == "failed":
            raise ReplayError(f"a robot process failed: {item[1]}")
        return item


def _add_report(total: ReplayReport, part: ReplayReport) -> None:
    """Fold one process's replay report into the whole replay's."""
    total.messages.update(part.messages)
    total.unknown_robots.update(part.unknown_robots)
    total.out_of_order += part.out_of_order
    total.end_s = max(total.end_s, part.end_s)


def replay_lamp_bag(
    path: BagPaths,
    base_config: BaseConfig | None = None,
    base_step_s: float = 1.0,
    progress: Callable[[float], None] | None = None,
    base_listener: BaseListener | None = None,
    workers: int = 0,
    bag_report: BagReport | None = None,
) -> MissionReplay:
    """Run the base station on a bag in LAMP's format (``io.lamp_format``): the robots' graphs come
    ready-made, each delivered at its record time, the base station stepping on that clock."""
    feed = BaseFeed(base_config, base_step_s, progress, base_listener, workers)
    report = ReplayReport()
    started = time.perf_counter()
    first: float | None = None
    try:
        for stamp, item in read_lamp_bag(path, bag_report):
            first = stamp if first is None else first
            report.messages[item.robot] += 1
            feed.stamps[item.robot] = max(stamp, feed.stamps.get(item.robot, stamp))
            feed.take(item)
            feed.tick(stamp)
            report.end_s = stamp
        if first is None:
            raise DataError(f"{bag_name(path)}: no LAMP pose graph or keyed scan could be read")
        feed.finish()
    finally:
        feed.close()
    report.wall_s = time.perf_counter() - started
    report.span_s = report.end_s - first
    return MissionReplay({}, feed.base, report, 0.0, feed.base_s)
