"""replay_bag: the robots of a bag replayed in worker processes beside the base station, on one clock.

The base station must see what it sees when everything runs in one process: the same graph, the
same loop closures, the same estimates; and a robot process that fails or dies must stop the replay
with a clear error instead of hanging it.
"""

from __future__ import annotations

import multiprocessing
import os
from pathlib import Path

import numpy as np
import pytest

from openlamp.errors import ReplayError
from openlamp.io.ros import BagReport, read_bag
from openlamp.runtime.replay import MissionReplay, receive_from_process, replay_bag, replay_mission


@pytest.fixture(scope="module")
def bag(three_robots_90s_bag: Path) -> Path:
    """A 90 s 3-robot mission written as a bag."""
    return three_robots_90s_bag


@pytest.fixture(scope="module")
def serial(bag: Path) -> MissionReplay:
    """Robots and base station in this process."""
    names = ["alpha", "bravo", "charlie"]
    return replay_mission(read_bag(bag, names), names)


@pytest.fixture(scope="module")
def parallel(bag: Path) -> tuple[MissionReplay, BagReport]:
    """The robots in two processes (alpha and bravo in one, charlie in the other)."""
    report = BagReport()
    return replay_bag(bag, processes=2, bag_report=report), report


def test_the_base_station_sees_the_same_mission_with_the_robots_in_processes(
    serial: MissionReplay, parallel: tuple[MissionReplay, BagReport]
) -> None:
    replay, _ = parallel
    assert sorted(replay.robots) == ["alpha", "bravo", "charlie"]
    # Each robot got the prefix it gets in one process, though each process registered its own.
    assert {n: r.robot.pose_prefix for n, r in replay.robots.items()} == {
        "alpha": "a",
        "bravo": "b",
        "charlie": "c",
    }
    a, b = serial.base, replay.base
    assert sorted(a.pose_keys()) == sorted(b.pose_keys()) and len(a.pose_keys()) > 100
    assert a.handler.gaps() == b.handler.gaps() == []
    assert [(c.key, c.other_key, c.accepted) for c in a.closures] == [
        (c.key, c.other_key, c.accepted) for c in b.closures
    ]
    assert sum(c.accepted and c.kind == "inter" for c in b.closures) > 0
    for key in a.pose_keys():
        np.testing.assert_allclose(a.pose_or_none(key), b.pose_or_none(key), atol=1e-9)  # type: ignore[arg-type]
    for name, robot in serial.robots.items():
        assert replay.robots[name].node_keys() == robot.node_keys()


def test_the_reports_of_the_processes_add_up(
    serial: MissionReplay, parallel: tuple[MissionReplay, BagReport]
) -> None:
    replay, bag_report = parallel
    assert replay.report.messages == serial.report.messages
    assert replay.report.span_s == pytest.approx(serial.report.span_s)
    assert sum(bag_report.decoded.values()) == sum(serial.report.messages.values())
    assert replay.robots_wall_s > 0 and replay.base_wall_s > 0


def test_no_processes_is_the_replay_in_this_process(bag: Path, serial: MissionReplay) -> None:
    replay = replay_bag(bag, processes=0)
    assert [(c.key, c.other_key, c.accepted) for c in replay.base.closures] == [
        (c.key, c.other_key, c.accepted) for c in serial.base.closures
    ]


def test_a_robot_process_that_dies_or_fails_stops_the_replay_with_a_reason() -> None:
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    # A target from the standard library: a spawned child cannot import this test module.
    dead = context.Process(target=os._exit, args=(3,))
    dead.start()
    dead.join()
    with pytest.raises(ReplayError, match="died \\(exit code 3\\)"):
        receive_from_process(queue, dead)
    queue.put(("failed", "DataError: the bag is gone", None, None))
    with pytest.raises(ReplayError, match="failed: DataError: the bag is gone"):
        receive_from_process(queue, dead)


def test_a_bag_without_robot_topics_is_refused(tmp_path: Path) -> None:
    from openlamp.errors import DataError

    with pytest.raises(DataError):
        replay_bag(tmp_path / "missing", processes=2)
