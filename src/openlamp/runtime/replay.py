"""Deterministic replay: a recorded or simulated mission fed to the robot nodes in stamp order.

Every message goes to its robot's node; every ``step_s`` of mission time each node steps. Heavy
work (registration, solves) runs inline, so the same bag always gives the same graph.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from openlamp.core.keys import RobotRegistry
from openlamp.core.messages import GraphUpdate, SensorMessage
from openlamp.lamp.base import BaseConfig, BaseOutput, BaseStationLamp
from openlamp.lamp.robot import RobotConfig, RobotLamp, StepOutput
from openlamp.runtime.workers import WorkerVerifier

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
) -> tuple[dict[str, RobotLamp], ReplayReport]:
    """Run one RobotLamp per robot over ``messages``; robots not named are created when first heard."""
    registry = RobotRegistry()
    nodes: dict[str, RobotLamp] = {}
    allowed = None if robots is None else set(robots)
    for name in sorted(allowed or ()):
        nodes[name] = RobotLamp(registry.add_default(name), config)
    report = ReplayReport()
    started = time.perf_counter()
    first: float | None = None
    last = -float("inf")
    next_step: float | None = None
    for message in messages:
        if allowed is not None and message.robot not in allowed:
            report.unknown_robots[message.robot] += 1
            continue
        node = nodes.get(message.robot)
        if node is None:
            node = nodes[message.robot] = RobotLamp(registry.add_default(message.robot), config)
        if message.stamp < last:
            report.out_of_order += 1  # handled by the node's own checks; counted here
        last = max(last, message.stamp)
        if first is None:
            first = message.stamp
            next_step = message.stamp + step_s
        assert next_step is not None
        while message.stamp >= next_step:
            for name, robot in nodes.items():
                out = robot.step(next_step)
                if listener is not None:
                    listener(name, out)
            if progress is not None:
                progress(next_step)
            next_step += step_s
        node.handle(message)
        report.messages[message.robot] += 1
    for name, robot in nodes.items():
        out = robot.finish()
        if listener is not None:
            listener(name, out)
        if robot.config.optimize_on_board:
            robot.solve()
    report.wall_s = time.perf_counter() - started
    report.span_s = 0.0 if first is None else last - first
    return nodes, report


@dataclass
class MissionReplay:
    """A full replay: the robots, the base station, and what the replay did."""

    robots: dict[str, RobotLamp]
    base: BaseStationLamp
    report: ReplayReport
    robots_wall_s: float = 0.0
    base_wall_s: float = 0.0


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
    if workers > 0:
        base_config = (base_config or BaseConfig()).model_copy(update={"inline_verification": False})
    base = BaseStationLamp(base_config)
    executor = WorkerVerifier(base, workers) if workers > 0 else None
    step = base.step if executor is None else executor.step
    next_base: list[float] = []
    base_s = [0.0]
    stamps: dict[str, float] = {}

    def deliver(name: str, out: StepOutput) -> None:
        stamp = out.pose.stamp if out.pose is not None else stamps.get(name, 0.0)
        stamps[name] = stamp
        if len(out.graph):
            base.handle(GraphUpdate(name, stamp, out.graph))
        for scan in out.scans:
            base.handle_scan(scan.robot, scan.key, scan.stamp, scan.points)

    def tick(stamp: float) -> None:
        if not next_base:
            next_base.append(stamp + base_step_s)
        while stamp >= next_base[0]:
            started = time.perf_counter()
            out = step(next_base[0])
            base_s[0] += time.perf_counter() - started
            if base_listener is not None:
                base_listener(next_base[0], base, out)
            next_base[0] += base_step_s
        if progress is not None:
            progress(stamp)

    started = time.perf_counter()
    try:
        nodes, report = replay_robots(messages, robots, config, step_s, deliver, tick)
        last = max(stamps.values(), default=0.0)
        base_started = time.perf_counter()
        out = base.finish(last) if executor is None else executor.finish(last)
    finally:
        if executor is not None:
            executor.close()
    base_s[0] += time.perf_counter() - base_started
    if base_listener is not None:
        base_listener(last, base, out)
    report.wall_s = time.perf_counter() - started
    return MissionReplay(nodes, base, report, report.wall_s - base_s[0], base_s[0])
