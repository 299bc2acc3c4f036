"""A robot's on-board solve as a job: a snapshot to solve elsewhere, and its result taken back late.

With ``RobotConfig.inline_solve`` False the robot does not solve inside ``step``. When a solve is
due it offers a ``SolveJob`` (``RobotLamp.solve_job``): a copy of its graph with the aliases, the
warm and recheck switches and the solver's carried state (verdicts, settled candidates, kept PCM).
Whoever runs the job (a worker process, ``runtime.workers.WorkerSolver``; or ``run_solve`` in this
process) hands the ``SolveResult`` back between steps (``RobotLamp.take_solve``). Meanwhile the
robot goes on making nodes and closures, so when the result arrives:

- the snapshot's nodes take the solved estimates;
- every node made since is moved by the correction the solve gave the odometry frame (``C`` below),
  which re-anchors a pose node through its odometry from the newest solved node, and carries a
  landmark or beacon placed from those poses along with them;
- the verdicts name only edges of the snapshot (ids are positions in an append-only graph, so they
  hold in the robot's graph); edges added since have none yet, and the kept PCM, having seen only
  the snapshot's edges, is handed the newer ones at the next solve.

The solve itself is ``GraphSolver.solve``, the same as inline, on a ``GraphSolver`` rebuilt in the
worker from the job; what the robot does after a solve (verdicts into its closure records, search
poses, artifact association) is its own ``_solved``, the same for both.
"""

from __future__ import annotations

import copy
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from openlamp.backend.pcm import KeptPcm
from openlamp.backend.robust import RobustConfig
from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_from_matrix, pose_to_matrix
from openlamp.core.graph import Estimate, PoseGraph
from openlamp.mapping.artifact_table import AssociationConfig
from openlamp.nodes.solve import GraphSolver

__all__ = ["OneRobot", "SolveJob", "SolveResult", "run_solve"]


@dataclass(frozen=True)
class OneRobot:
    """``robot_of`` of a robot's solver: every key of its graph is its own (picklable, for a worker)."""

    name: str

    def __call__(self, key: int) -> str:
        """The robot of ``key``: this one."""
        return self.name


@dataclass(frozen=True, eq=False)
class SolveJob:
    """One on-board solve, self-contained: nothing in it is shared with the robot that made it."""

    seq: int
    """The robot's count of jobs: only the result of the job it is waiting for is taken."""
    robot: str
    graph: PoseGraph
    aliases: dict[int, int]
    warm: bool
    recheck: bool
    robust: RobustConfig
    association: AssociationConfig
    keep_pcm: bool
    pcm: KeptPcm
    rejected_edges: dict[int, str]
    settled: set[int]
    newest: int
    """The newest pose node of the snapshot, which the robot's odometry frame is anchored to."""
    T_odom_newest: FloatArray
    """Its fused odometry pose."""


@dataclass(frozen=True, eq=False)
class SolveResult:
    """What a solve of a ``SolveJob`` gives back (``estimates`` None: the solve failed, nothing changes)."""

    seq: int
    estimates: dict[int, Estimate] | None
    rejected_edges: dict[int, str] = field(default_factory=dict)
    settled: set[int] = field(default_factory=set)
    pcm: KeptPcm | None = None
    failures: Counter[str] = field(default_factory=Counter)
    """The solver's count of failed solves (``solve failed: <error type>``), added to the robot's."""


def make_job(
    seq: int, graph: PoseGraph, solver: GraphSolver, newest: int, T_odom_newest: FloatArray
) -> SolveJob:
    """A snapshot of ``graph`` and of what ``solver`` carries, to be solved elsewhere (warm, with recheck)."""
    return SolveJob(
        seq,
        solver.name,
        graph.aliased({}),  # a copy: nodes and edges are immutable, the containers are new
        dict(solver.aliases),
        True,
        True,
        solver.robust,
        solver.association,
        solver.keep_pcm,
        copy.deepcopy(solver.pcm),
        dict(solver.rejected_edges),
        set(solver.settled),
        newest,
        np.array(T_odom_newest, dtype=float),
    )


def run_solve(job: SolveJob) -> SolveResult:
    """Solve the job's graph as the robot would have inline (in a worker process, or here)."""
    failures: Counter[str] = Counter()
    solver = GraphSolver(
        job.robot,
        job.robust,
        job.association,
        keep_pcm=job.keep_pcm,
        failures=failures,
        robot_of=OneRobot(job.robot),
    )
    solver.pcm = job.pcm
    solver.rejected_edges = dict(job.rejected_edges)
    solver.settled = set(job.settled)
    solver.aliases = dict(job.aliases)
    graph = job.graph
    if solver.solve(graph, job.aliases, warm=job.warm, recheck=job.recheck) is None:
        return SolveResult(job.seq, None, failures=failures)
    estimates = {key: graph.estimate(key) for key in graph.keys()}
    return SolveResult(job.seq, estimates, solver.rejected_edges, solver.settled, solver.pcm, failures)


def apply_result(
    job: SolveJob, result: SolveResult, graph: PoseGraph, solver: GraphSolver, T_map_odom: FloatArray
) -> FloatArray:
    """Write a successful result into the robot's ``graph`` and ``solver``; return the new T_map_odom.

    ``T_map_odom`` is the correction the robot's nodes made since the snapshot were placed with.
    """
    assert result.estimates is not None and result.pcm is not None
    graph.update_estimates(result.estimates)
    newest = pose_to_matrix(graph.estimate(job.newest))  # type: ignore[arg-type]
    T_map_odom_new = np.asarray(newest @ lie.inverse(job.T_odom_newest[None])[0], dtype=float)
    C = T_map_odom_new @ lie.inverse(np.asarray(T_map_odom)[None])[0]
    moved: dict[int, Estimate] = {}
    for key in graph.keys():
        if key in result.estimates:
            continue
        estimate = graph.estimate(key)
        if isinstance(estimate, np.ndarray):
            moved[key] = C[:3, :3] @ estimate + C[:3, 3]
        else:
            moved[key] = pose_from_matrix(C @ pose_to_matrix(estimate))
    if moved:
        graph.update_estimates(moved)
    solver.rejected_edges = dict(result.rejected_edges)
    solver.settled = set(result.settled)
    solver.pcm = result.pcm
    solver.aliases = dict(job.aliases)
    solver.solves += 1
    return T_map_odom_new
