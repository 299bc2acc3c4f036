"""A robot's on-board solves in a worker process (``WorkerSolver``; ``lamp robot --solve-worker``)."""

from __future__ import annotations

import itertools
import operator
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from openlamp.core.messages import GraphUpdate, KeyedScan, SensorMessage
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.io.ros import read_bag
from openlamp.nodes.config import RobotConfig
from openlamp.nodes.robot import RobotLamp, StepOutput
from openlamp.runtime.replay import replay_robots
from openlamp.runtime.workers import WorkerSolver
from openlamp.sim.mission import Mission

JOBS = RobotConfig(inline_solve=False)


def _scans_into(scans: dict[int, np.ndarray]) -> Callable[[str, StepOutput], None]:
    def listen(_: str, out: StepOutput) -> None:
        for scan in out.scans:
            scans[scan.key] = np.asarray(scan.points)

    return listen


def _ate(robot: RobotLamp, mission: Mission) -> float:
    stamps, poses = robot.node_trajectory()
    truth = mission.robots["alpha"].trajectory
    return ate(Trajectory(stamps, poses), truth, align="none", max_diff_s=0.06).rmse


def test_through_the_worker_a_robot_ends_with_the_inline_graph_and_accuracy(
    one_robot_150s_bag: Path, one_robot_150s: Mission
) -> None:
    inline_scans: dict[int, np.ndarray] = {}
    inline = replay_robots(read_bag(one_robot_150s_bag), listener=_scans_into(inline_scans))[0]["alpha"]
    worker_scans: dict[int, np.ndarray] = {}
    with WorkerSolver() as solves:
        worker = replay_robots(
            read_bag(one_robot_150s_bag), config=JOBS, listener=_scans_into(worker_scans), solves=solves
        )[0]["alpha"]
    assert solves.submitted == solves.taken > 3 and solves.failed == 0
    assert worker.solves == inline.solves
    assert worker.node_keys() == inline.node_keys()
    assert [e.identity for e in worker.graph.edges] == [e.identity for e in inline.graph.edges]
    assert worker_scans.keys() == inline_scans.keys()
    assert all(np.array_equal(worker_scans[k], inline_scans[k]) for k in inline_scans)
    inline_ate, worker_ate = _ate(inline, one_robot_150s), _ate(worker, one_robot_150s)
    assert inline_ate < 0.5
    assert worker_ate <= inline_ate * 1.1 + 0.02


def test_a_worker_that_raises_is_counted_and_the_robot_goes_on(one_robot_150s_bag: Path) -> None:
    def first_minute() -> Iterator[SensorMessage]:
        """The mission's first 60 s."""
        messages = iter(read_bag(one_robot_150s_bag))
        first = next(messages)
        return itertools.chain([first], itertools.takewhile(lambda m: m.stamp < first.stamp + 60, messages))

    inline = replay_robots(first_minute(), solve_at_end=False)[0]["alpha"]
    # A worker whose every job raises in the worker process (an AttributeError there).
    with WorkerSolver(run=operator.attrgetter("no_such_field")) as solves:
        robot = replay_robots(first_minute(), config=JOBS, solves=solves, solve_at_end=False)[0]["alpha"]
    assert inline.solves > 1
    assert solves.failed == solves.submitted > 1 and solves.taken == 0
    assert robot.counters.rejected["solve job failed: worker failed: AttributeError"] == solves.failed
    assert robot.solves == 0
    assert robot.node_keys() == inline.node_keys()  # the robot went on making its nodes
    # It kept its estimate: its nodes stay where its odometry put them.
    _, poses = robot.node_trajectory()
    odometry = np.array([T for _, _, T in robot.node_poses()])
    T_map_odom = poses[0] @ np.linalg.inv(odometry[0])
    np.testing.assert_allclose(poses, T_map_odom[None] @ odometry, atol=1e-6)


def test_lamp_robot_with_a_solve_worker_makes_every_item(three_robots_50s_bag: Path, tmp_path: Path) -> None:
    from openlamp.io import wire
    from openlamp.runtime.live_robot import LiveRobot, robot_input
    from openlamp.runtime.outbox import Outbox
    from openlamp.runtime.zenoh_link import ZenohLink
    from openlamp.runtime.zenoh_router import free_local_port

    nowhere = f"tcp/127.0.0.1:{free_local_port()}"  # no base: the outbox keeps everything
    made: dict[bool, list[object]] = {}
    for worker in (False, True):
        with (
            Outbox(tmp_path / f"outbox-{worker}", "alpha") as box,
            ZenohLink("alpha", connect=[nowhere]) as link,
        ):
            robot = LiveRobot("alpha", link, box, rate=1e9)
            robot.run(robot_input(three_robots_50s_bag, "alpha"), solve_worker=worker)
            made[worker] = [wire.decode(payload).body for _, payload in box.unacked()]
            if worker:
                assert robot.solves[0] > 0 and robot.solves[1] == 0
    for items in made.values():
        assert items

    def nodes(items: list[object]) -> list[int]:
        return [n.key for i in items if isinstance(i, GraphUpdate) for n in i.increment.nodes]

    def scans(items: list[object]) -> list[int]:
        return [i.key for i in items if isinstance(i, KeyedScan)]

    assert nodes(made[True]) == nodes(made[False])
    assert scans(made[True]) == scans(made[False])
