"""The live base's pacing: its clock goes on while the robot ahead stands still, its writes are spaced.

Items are the robots' real outputs on the live test's mission, handed to ``LiveBase.take`` as they
come off the link (no robot processes: the base's own loop is what is checked).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from openlamp.core.keys import RobotRegistry
from openlamp.core.messages import GraphUpdate, KeyedScan
from openlamp.errors import OpenLampError
from openlamp.io import wire
from openlamp.io.files import write_text
from openlamp.nodes.config import BaseConfig
from openlamp.nodes.outputs import StepOutput
from openlamp.runtime.background_writer import can_fork_writers
from openlamp.runtime.live_base import LiveBase
from openlamp.runtime.replay import MissionReplay, read_messages, replay_robots
from openlamp.runtime.zenoh_link import ZenohLink, stream_key
from openlamp.runtime.zenoh_router import free_local_port

Items = dict[str, list[tuple[GraphUpdate | KeyedScan, bytes]]]
STEP_S = 0.1  # the base's step, in mission seconds: short, so the wall-clock pace shows in tenths


@pytest.fixture(scope="module")
def items(three_robots_50s_bag: Path) -> Items:
    """Each robot's sequenced items on the three-robot mission, encoded as its live robot sends them."""
    out: Items = {}

    def listen(name: str, step: StepOutput) -> None:
        stamp = step.pose.stamp if step.pose is not None else 0.0
        made: list[GraphUpdate | KeyedScan] = (
            [GraphUpdate(name, stamp, step.graph)] if len(step.graph) else []
        )
        for item in [*made, *step.scans]:
            mine = out.setdefault(name, [])
            mine.append((item, wire.encode(item, name, len(mine) + 1)))

    replay_robots(
        read_messages(three_robots_50s_bag), listener=listen, registry=registry(["alpha", "bravo", "charlie"])
    )
    return out


def registry(names: list[str]) -> RobotRegistry:
    """The robots in name order, each with the next free key prefix (as lamp run gives them)."""
    reg = RobotRegistry()
    for name in names:
        reg.add_default(name)
    return reg


@pytest.fixture
def link() -> Iterator[ZenohLink]:
    """The base's link, listening on loopback (nothing else on it)."""
    with ZenohLink("base", listen=[f"tcp/127.0.0.1:{free_local_port()}"]) as opened:
        yield opened


def live_base(folder: Path, link: ZenohLink, names: list[str], writes: list[bool], period: float) -> LiveBase:
    """A live base solving after every step, recording each write's ``final`` flag (inline: a
    forked writer's list would be the child's)."""
    config = BaseConfig(solve_period_s=STEP_S, min_solve_gap_s=0.0)

    def write(_run: MissionReplay, final: bool) -> None:
        writes.append(final)

    return LiveBase(
        config,
        dict(registry(names)),
        folder,
        link,
        write,
        base_step_s=STEP_S,
        write_period_s=period,
        background=False,
    )


def feed(live: LiveBase, name: str, items: list[tuple[GraphUpdate | KeyedScan, bytes]]) -> None:
    """Hand the items to the base as they would come off the link."""
    for _item, data in items:
        assert live.take(stream_key(name), data) == name


def poses(items: list[tuple[GraphUpdate | KeyedScan, bytes]]) -> set[int]:
    """The node keys of the graph updates among the items."""
    return {n.key for item, _ in items if isinstance(item, GraphUpdate) for n in item.increment.nodes}


def test_nodes_arriving_behind_the_newest_stamp_are_solved_before_the_end(
    items: Items, link: ZenohLink, tmp_path: Path
) -> None:
    names = sorted(items)
    ahead, behind = names[-1], names[0]  # the last robot starts 20 s into the mission
    live = live_base(tmp_path / "base", link, names, [], 0.0)
    try:
        feed(live, ahead, items[ahead])  # the robot ahead has sent all it has: its clock stands at the end
        live.step()
        early = items[behind][:10]
        assert max(item.stamp for item, _ in early) < max(item.stamp for item, _ in items[ahead])
        feed(live, behind, early)
        live.step()  # the clock has not stood still for a step yet
        assert not poses(early) & set(live.base.travel)
        time.sleep(STEP_S * 1.5)
        live.step()  # now it goes on at wall speed: the early robot's nodes are merged and solved
        assert poses(early) <= set(live.base.travel)
    finally:
        live.close()


def test_outputs_are_written_at_most_once_a_period_and_always_at_the_end(
    items: Items, link: ZenohLink, tmp_path: Path
) -> None:
    name = sorted(items)[0]
    writes: list[bool] = []
    live = live_base(tmp_path / "base", link, [name], writes, 3600.0)
    try:
        solving = steps_in_parts(live, name, items[name], 4)
        live.finish()
    finally:
        live.close()
    assert solving >= 2
    assert writes == [False, True]  # the first solve, then nothing within the hour but the end


def test_every_solve_is_written_with_no_period(items: Items, link: ZenohLink, tmp_path: Path) -> None:
    name = sorted(items)[0]
    writes: list[bool] = []
    live = live_base(tmp_path / "base", link, [name], writes, 0.0)
    try:
        solving = steps_in_parts(live, name, items[name], 3)
    finally:
        live.close()
    assert solving >= 2
    assert writes == [False] * solving


def steps_in_parts(
    live: LiveBase, name: str, items: list[tuple[GraphUpdate | KeyedScan, bytes]], parts: int
) -> int:
    """Feed the items in ``parts`` parts, stepping the base after each; how many steps solved."""
    solving, size = 0, -(-len(items) // parts)
    for start in range(0, len(items), size):
        solves = live.base.counters.solves
        feed(live, name, items[start : start + size])
        live.step()
        solving += live.base.counters.solves > solves
    return solving


def test_a_negative_write_period_is_refused_in_one_line(link: ZenohLink, tmp_path: Path) -> None:
    with pytest.raises(OpenLampError, match="write period must be 0 or more"):
        live_base(tmp_path / "base", link, ["alpha"], [], -1.0)


@pytest.mark.skipif(not can_fork_writers(), reason="forked writers need Linux")
def test_a_slow_write_runs_beside_the_loop_and_holds_the_graph_of_its_moment(
    items: Items, link: ZenohLink, tmp_path: Path
) -> None:
    name = sorted(items)[0]
    out = tmp_path / "outputs"
    out.mkdir()

    release = tmp_path / "release"  # a large map's outputs: the child writes once the test lets it

    def write(run: MissionReplay, final: bool) -> None:
        until = time.monotonic() + 60
        while not final and not release.exists() and time.monotonic() < until:
            time.sleep(0.02)
        nodes = sorted(k for k in run.base.travel)
        write_text(out / ("final.json" if final else "solve.json"), json.dumps(nodes))

    config = BaseConfig(solve_period_s=STEP_S, min_solve_gap_s=0.0)
    live = LiveBase(
        config, dict(registry([name])), tmp_path / "base", link, write, base_step_s=STEP_S, write_period_s=0.0
    )
    stream, fed = items[name], 0
    try:
        while live.base.counters.solves == 0 and fed < len(stream) // 2:  # up to the first solve
            feed(live, name, stream[fed : fed + 5])
            fed += 5
            live.step()
        first = sorted(live.base.travel)
        assert first and live.write.busy  # the write of that solve runs in a child
        feed(live, name, stream[fed:])
        live.step()  # the loop merges and solves on while the child writes
        assert len(live.base.travel) > len(first) and live.write.busy
        release.touch()
        live.finish()
    finally:
        live.close()
    assert json.loads((out / "solve.json").read_text()) == first  # the graph as it was when asked
    assert json.loads((out / "final.json").read_text()) == sorted(live.base.travel)
    assert live.write.stats.written >= 1
