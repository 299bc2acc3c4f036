"""A robot's on-board solve as a job (``inline_solve`` False): held out while the robot goes on, then
taken back late, on the one-robot mission."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_to_matrix
from openlamp.core.graph import EdgeKind
from openlamp.core.keys import RobotRegistry
from openlamp.core.messages import SensorMessage
from openlamp.io.ros import read_bag
from openlamp.nodes.config import RobotConfig
from openlamp.nodes.outputs import StepOutput
from openlamp.nodes.robot import RobotLamp
from openlamp.nodes.robot_solve import SolveJob, SolveResult, run_solve
from openlamp.runtime.replay import replay_robots

HOLD_STEPS = 300
"""Steps (of 0.1 s) the first job with a loop closure in it is held out: 30 s of the mission."""


def _ticks(messages: Iterator[SensorMessage], robot: RobotLamp) -> Iterator[tuple[float, StepOutput]]:
    """The robot fed ``messages`` and stepped every 0.1 s of their clock, as the replay does."""
    next_step = None
    for message in messages:
        if next_step is None:
            next_step = message.stamp + 0.1
        while message.stamp >= next_step:
            yield next_step, robot.step(next_step)
            next_step += 0.1
        robot.handle(message)


@dataclass
class Held:
    """What happened around the held job."""

    robot: RobotLamp
    job: SolveJob
    result: SolveResult
    outputs: list[StepOutput] = field(default_factory=list)
    offered_while_out: int = 0
    messages_before: int = 0
    messages_after: int = 0
    nodes_before: int = 0
    nodes_after: int = 0
    poses_before: dict[int, FloatArray] = field(default_factory=dict)
    points_before: dict[int, FloatArray] = field(default_factory=dict)
    taken: bool = False
    after: dict[int, FloatArray] = field(default_factory=dict)
    """Every node's estimate right after the result was taken (a pose as a matrix)."""
    settled_after: set[int] = field(default_factory=set)
    rejected_after: dict[int, str] = field(default_factory=dict)
    T_map_odom_after: FloatArray | None = None
    verdicts_after: dict[int, bool] = field(default_factory=dict)
    """Closure edge id -> accepted, right after the result was taken."""
    next_job: SolveJob | None = None
    next_result: SolveResult | None = None


@pytest.fixture(scope="module")
def held(one_robot_150s_bag: Path) -> Held:
    """The mission's robot, its solves run at once but for the first job with a loop closure in it,
    held out for ``HOLD_STEPS`` steps and then taken back; then the next job, solved at once."""
    robot = RobotLamp(RobotRegistry().add_default("alpha"), RobotConfig(inline_solve=False))
    state: Held | None = None
    held_for = 0
    for _, out in _ticks(iter(read_bag(one_robot_150s_bag)), robot):
        if state is not None and not state.taken:
            state.outputs.append(out)
            held_for += 1
            state.offered_while_out += robot.solve_job() is not None
            if held_for < HOLD_STEPS:
                continue
            state.messages_after = robot.counters.messages.total()
            state.nodes_after = len(robot.node_keys())
            graph = robot.graph
            new = [k for k in graph.keys() if k not in state.job.graph]
            state.poses_before = {k: robot_pose(robot, k) for k in new if k in robot.node_keys()}
            state.points_before = {k: np.array(graph.estimate(k)) for k in new if k not in state.poses_before}
            state.taken = robot.take_solve(state.job, state.result)
            state.after = {k: _matrix(graph.estimate(k)) for k in graph.keys()}
            state.settled_after = set(robot.solver.settled)
            state.rejected_after = dict(robot.rejected_edges)
            pose = robot.current_pose()
            state.T_map_odom_after = None if pose is None else pose.T_map_odom
            state.verdicts_after = {
                r.edge_id: r.accepted for r in robot.loop_closures if r.edge_id is not None
            }
            continue
        job = robot.solve_job()
        if job is None:
            continue
        if state is None and job.graph.edge_ids(EdgeKind.LOOP_CLOSURE):
            state = Held(robot, job, run_solve(job))
            state.messages_before = robot.counters.messages.total()
            state.nodes_before = len(robot.node_keys())
            continue
        result = run_solve(job)
        if state is not None and state.taken and state.next_job is None:
            state.next_job, state.next_result = job, result
        robot.take_solve(job, result)
    assert state is not None and state.taken
    return state


def robot_pose(robot: RobotLamp, key: int) -> FloatArray:
    """A pose node's estimate as a matrix."""
    return pose_to_matrix(robot.graph.estimate(key))  # type: ignore[arg-type]


def _matrix(estimate: object) -> FloatArray:
    """A pose as a 4x4 matrix, a point as itself."""
    return np.array(estimate) if isinstance(estimate, np.ndarray) else pose_to_matrix(estimate)  # type: ignore[arg-type]


def test_the_robot_goes_on_while_its_solve_is_out(held: Held) -> None:
    made = held.nodes_after - held.nodes_before
    assert made > 50  # a node a metre, 30 s of travel
    assert held.messages_after - held.messages_before > 1000  # every message was handled
    scans = sum(len(out.scans) for out in held.outputs)
    poses = set(held.robot.node_keys())
    sent = sum(1 for out in held.outputs for n in out.graph.nodes if n.key in poses)
    assert scans == sent == made  # each node sent, and its keyed scan
    assert all(out.pose is not None for out in held.outputs)  # the pose every step
    # Closures came in meanwhile, so a solve was due: none was offered while the job was out.
    closures = [i for i in held.robot.graph.edge_ids(EdgeKind.LOOP_CLOSURE) if i >= len(held.job.graph.edges)]
    assert closures
    assert held.offered_while_out == 0


def test_nodes_made_meanwhile_follow_the_solved_graph_through_their_odometry(held: Held) -> None:
    robot, job, after = held.robot, held.job, held.after
    odometry = {key: T for key, _, T in robot.node_poses()}
    assert len(held.poses_before) > 50
    T_newest = after[job.newest]
    inv_odom = lie.inverse(job.T_odom_newest[None])[0]
    moved = []
    for key, before in held.poses_before.items():
        solved = lie.inverse(T_newest[None])[0] @ after[key]
        np.testing.assert_allclose(solved, inv_odom @ odometry[key], atol=1e-6)
        moved.append(np.linalg.norm(after[key][:3, 3] - before[:3, 3]))
    assert min(moved) > 1e-3  # the solve did move them: they were not left where they were
    # Landmarks and beacons placed from those poses moved with them, rigidly.
    first = next(iter(held.poses_before))
    C = after[first] @ lie.inverse(held.poses_before[first][None])[0]
    assert held.points_before
    for key, before in held.points_before.items():
        np.testing.assert_allclose(after[key], C[:3, :3] @ before + C[:3, 3], atol=1e-6)
    # The robot's correction is the solved newest node's, so its next nodes and pose follow too.
    assert held.T_map_odom_after is not None
    np.testing.assert_allclose(held.T_map_odom_after, T_newest @ inv_odom, atol=1e-9)


def test_the_snapshot_s_nodes_take_the_solved_estimates_and_the_solver_its_state(held: Held) -> None:
    job, result = held.job, held.result
    assert result.estimates is not None
    for key in job.graph.keys():
        np.testing.assert_allclose(held.after[key], _matrix(result.estimates[key]), atol=1e-9)
    assert held.settled_after == result.settled
    assert held.rejected_after == result.rejected_edges
    assert result.rejected_edges and all(i < len(job.graph.edges) for i in result.rejected_edges)
    # The closure records of the snapshot carry its verdicts.
    for edge_id, accepted in held.verdicts_after.items():
        if edge_id in result.rejected_edges:
            assert not accepted


def test_closures_added_meanwhile_keep_their_verdicts_and_are_judged_by_the_next_solve(held: Held) -> None:
    job = held.job
    late = [i for i in held.verdicts_after if i >= len(job.graph.edges)]
    # GICP's verdicts: the late result judged none of them.
    assert late and all(held.verdicts_after[i] for i in late)
    assert not set(late) & set(held.rejected_after)
    assert held.next_job is not None and held.next_result is not None
    assert set(late) <= set(held.next_job.graph.edge_ids(EdgeKind.LOOP_CLOSURE))  # none lost
    # True closures: the next solve, which saw them, accepted them.
    assert not set(late) & set(held.next_result.rejected_edges)
    assert set(late) <= held.next_result.settled


def test_a_result_not_waited_for_changes_nothing(held: Held) -> None:
    robot = held.robot
    before = robot.solves
    assert not robot.take_solve(held.job, held.result)  # taken already: stale now
    assert robot.solves == before
    assert robot.counters.rejected["solve result: not the job the robot waits for"] >= 1


def test_jobs_solved_at_once_are_the_inline_robot_exactly(one_robot_150s_bag: Path) -> None:
    inline = replay_robots(read_bag(one_robot_150s_bag))[0]["alpha"]
    jobs = replay_robots(read_bag(one_robot_150s_bag), config=RobotConfig(inline_solve=False))[0]["alpha"]
    assert jobs.solves == inline.solves > 3
    assert [e.identity for e in jobs.graph.edges] == [e.identity for e in inline.graph.edges]
    assert jobs.rejected_edges == inline.rejected_edges
    for key in inline.node_keys():
        np.testing.assert_allclose(robot_pose(jobs, key), robot_pose(inline, key), atol=1e-9)
