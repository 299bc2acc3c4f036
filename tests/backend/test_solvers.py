"""Tests of openlamp.backend.solvers: LM against GTSAM's own LM on the real benchmarks, the iteration hook,
iSAM2 fed incrementally, and the errors a failing solve raises."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path

import gtsam
import numpy as np
import pytest
from backend_support import POSEGRAPHS, gtsam_lm_final_error
from pydantic import ValidationError

from openlamp.backend.factors import build_problem
from openlamp.backend.solvers import IncrementalSolver, SolverConfig, SolveResult, optimize_lm, run_lm
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.errors import DataError, SolverError


def two_pose_graph(measurement: gtsam.Pose2, information: np.ndarray) -> PoseGraph:
    graph = PoseGraph()
    graph.add_node(0, gtsam.Pose2())
    graph.add_node(1, gtsam.Pose2(1.0, 0.0, 0.0))
    graph.add_edge(Edge(EdgeKind.ODOMETRY, (0, 1), measurement, information))
    return graph


# ---- the known answer: GTSAM's own LM -------------------------------------------------------------


@pytest.mark.parametrize(("name", "is3d"), POSEGRAPHS)
def test_lm_from_the_file_values_reaches_the_final_error_of_gtsams_own_lm(
    shared_data: Path,
    posegraph: Callable[[str], PoseGraph],
    given_lm: Callable[[str], SolveResult],
    name: str,
    is3d: bool,
) -> None:
    graph = posegraph(name)
    ours = given_lm(name)
    theirs = gtsam_lm_final_error(shared_data / "posegraphs" / name, is3d, graph)
    print(f"{name}: openlamp {ours.final_error:.10g}, gtsam {theirs:.10g} in {ours.iterations} iterations")
    assert ours.final_error == pytest.approx(theirs, rel=1e-6)
    assert ours.final_error < ours.initial_error
    assert ours.problem.anchors == 1
    assert ours.values.size() == len(graph)


def test_lm_over_the_odometry_alone_of_mit_fits_every_edge_exactly(
    posegraph: Callable[[str], PoseGraph],
) -> None:
    graph = posegraph("MIT.g2o")
    result = optimize_lm(graph, graph.edge_ids(EdgeKind.ODOMETRY), SolverConfig(init="given"))
    assert result.final_error < 1e-12  # a spanning tree has a zero-error solution
    assert result.values.size() == len(graph)


# ---- the iteration hook ---------------------------------------------------------------------------


def test_progress_hook_is_called_once_per_iteration_with_int_and_two_float_errors(
    posegraph: Callable[[str], PoseGraph],
) -> None:
    calls: list[tuple[object, ...]] = []
    result = optimize_lm(
        posegraph("MIT.g2o"), config=SolverConfig(init="given"), progress=lambda *args: calls.append(args)
    )
    assert len(calls) == result.iterations > 1
    for args in calls:
        assert len(args) == 3
        assert isinstance(args[0], int)
        assert isinstance(args[1], float)
        assert isinstance(args[2], float)
    assert [c[0] for c in calls] == list(range(1, result.iterations + 1))


def test_progress_hook_reports_errors_that_decrease_from_the_initial_to_the_final_error(
    posegraph: Callable[[str], PoseGraph],
) -> None:
    calls: list[tuple[int, float, float]] = []
    result = optimize_lm(
        posegraph("MIT.g2o"), config=SolverConfig(init="given"), progress=lambda *args: calls.append(args)
    )
    before = [c[1] for c in calls]
    after = [c[2] for c in calls]
    assert all(a <= b for b, a in zip(before, after, strict=True))
    assert all(a2 <= a1 for a1, a2 in itertools.pairwise(after))
    assert before[1:] == after[:-1]  # each iteration starts where the last one ended
    assert before[0] == pytest.approx(result.initial_error, rel=1e-12)
    assert after[-1] == pytest.approx(result.final_error, rel=1e-12)


# ---- iSAM2 ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["MIT.g2o", "intel.g2o", "CSAIL.g2o", "smallGrid3D.g2o"])
def test_isam2_fed_fifty_edges_at_a_time_ends_within_one_percent_of_batch_lm(
    posegraph: Callable[[str], PoseGraph], given_lm: Callable[[str], SolveResult], name: str
) -> None:
    full = posegraph(name)
    growing = PoseGraph()
    solver = IncrementalSolver(growing)
    edges = full.edges
    for start in range(0, len(edges), 50):
        for edge in edges[start : start + 50]:
            for key in edge.keys:
                if key not in growing:
                    growing.add_node(key, full.estimate(key))
            growing.add_edge(edge)
        estimate = solver.update()
    after_last_chunk = solver.error()
    # One iSAM2 update is one relinearised Gauss-Newton step: MIT.g2o lists all its loop closures
    # last, and the step that takes them in from the chained odometry lands far off (~3.7e9);
    # a few more updates without new edges converge.
    solver.update(extra_iterations=10)
    final = solver.error()
    batch = given_lm(name).final_error
    print(f"{name}: iSAM2 {after_last_chunk:.6g} after the last chunk, {final:.6g} converged, LM {batch:.6g}")
    assert solver.updates == len(range(0, len(edges), 50)) + 1
    assert estimate.size() == len(full)
    assert abs(final - batch) <= 0.01 * batch


def test_isam2_error_is_the_error_of_every_factor_fed_so_far(posegraph: Callable[[str], PoseGraph]) -> None:
    graph = posegraph("tinyGrid3D.g2o")
    solver = IncrementalSolver(graph)
    estimate = solver.update()
    problem = build_problem(graph)  # the same edges and the same anchor on the first pose
    assert solver.error() == pytest.approx(float(problem.factors.error(estimate)), rel=1e-9)
    assert solver.error(graph.values()) == pytest.approx(
        float(problem.factors.error(graph.values())), rel=1e-9
    )


def test_an_edge_with_zero_information_is_rejected_before_it_can_leave_a_node_unconstrained() -> None:
    with pytest.raises(DataError, match="carries no information"):
        two_pose_graph(gtsam.Pose2(1.0, 0.0, 0.0), np.zeros((3, 3)))


# ---- failures and configuration -------------------------------------------------------------------


def test_lm_raises_solver_error_when_the_start_is_not_finite() -> None:
    graph = two_pose_graph(gtsam.Pose2(1.0, 0.0, 0.0), np.eye(3))
    initial = gtsam.Values()
    initial.insert(0, gtsam.Pose2())
    initial.insert(1, gtsam.Pose2(np.nan, 0.0, 0.0))
    with pytest.raises(SolverError, match="non-finite error"):
        optimize_lm(graph, initial=initial)


def test_lm_raises_solver_error_when_the_error_overflows() -> None:
    graph = two_pose_graph(gtsam.Pose2(1e300, 0.0, 0.0), np.eye(3) * 1e300)
    with pytest.raises(SolverError, match="non-finite error"):
        optimize_lm(graph, config=SolverConfig(init="given"))
    with pytest.raises(SolverError, match="non-finite error"):
        run_lm(build_problem(graph))


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"max_iterations": 0}, "greater than or equal to 1"),
        ({"relative_error_tol": 0.0}, "greater than 0"),
        ({"absolute_error_tol": -1.0}, "greater than or equal to 0"),
        ({"init": "odometry"}, "'given' or 'chordal'"),
        ({"max_iteration": 5}, "Extra inputs are not permitted"),
    ],
)
def test_solver_config_rejects_bad_settings(settings: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        SolverConfig(**settings)  # type: ignore[arg-type]


def test_solver_config_limits_the_iterations(posegraph: Callable[[str], PoseGraph]) -> None:
    result = optimize_lm(posegraph("MIT.g2o"), config=SolverConfig(init="given", max_iterations=2))
    assert result.iterations == 2
