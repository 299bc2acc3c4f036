"""Tests of openlamp.backend.initialization: the chordal start against GTSAM's (InitializePose3 / LAGO),
where GTSAM's fails, the SE-Sync objective against published optima, and disconnected graphs."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import gtsam
import numpy as np
import pytest

from openlamp.backend.factors import build_problem
from openlamp.backend.initialization import chordal_initialization, gtsam_chordal_initialization
from openlamp.backend.objective import sesync_objective, sesync_weighted_graph
from openlamp.backend.solvers import SolveResult, optimize_lm
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.errors import SolverError
from openlamp.io.g2o import read_g2o, read_g2o_information

# Every posegraph but cubicle, where GTSAM's own chordal start fails (tested separately).
GTSAM_START_WORKS = [
    "tinyGrid3D.g2o",
    "smallGrid3D.g2o",
    "MIT.g2o",
    "CSAIL.g2o",
    "intel.g2o",
    "M3500.g2o",
    "sphere2500.g2o",
    "parking-garage.g2o",
]
# Published SE-Sync optima (Rosen et al. 2019), as in ../shared/data/README.md.
PUBLISHED = {"sphere2500.g2o": 1687.0, "parking-garage.g2o": 1.263, "cubicle.g2o": 717.1}
PUBLISHED_2D = {"CSAIL.g2o": 31.70, "intel.g2o": 52.35}


def gtsam_lm_from_gtsam_chordal(graph: PoseGraph) -> float:
    """Return the final error of GTSAM's default LM started from GTSAM's chordal start."""
    problem = build_problem(graph)
    start = gtsam_chordal_initialization(graph)
    result = gtsam.LevenbergMarquardtOptimizer(
        problem.factors, start, gtsam.LevenbergMarquardtParams()
    ).optimize()
    return float(problem.factors.error(result))


# ---- against GTSAM's chordal start ----------------------------------------------------------------


@pytest.mark.parametrize("name", GTSAM_START_WORKS)
def test_chordal_start_and_lm_end_no_higher_than_gtsam_lm_from_gtsams_chordal_start(
    posegraph: Callable[[str], PoseGraph], chordal_lm: Callable[[str], SolveResult], name: str
) -> None:
    ours = chordal_lm(name).final_error
    theirs = gtsam_lm_from_gtsam_chordal(posegraph(name))
    print(f"{name}: openlamp chordal + LM {ours:.10g}, GTSAM chordal + LM {theirs:.10g}")
    assert ours <= (1 + 1e-6) * theirs


def test_chordal_start_takes_mit_to_a_much_lower_minimum_than_the_file_start(
    chordal_lm: Callable[[str], SolveResult], given_lm: Callable[[str], SolveResult]
) -> None:
    from_file = given_lm("MIT.g2o").final_error
    chordal = chordal_lm("MIT.g2o").final_error
    print(f"MIT: LM from the file {from_file:.6g}, from the chordal start {chordal:.6g}")
    assert from_file == pytest.approx(385.1, rel=1e-3)
    assert chordal == pytest.approx(20.6, rel=1e-2)
    assert chordal < from_file / 10


@pytest.mark.slow
def test_gtsam_chordal_start_fails_on_cubicle_with_solver_error(
    posegraph: Callable[[str], PoseGraph],
) -> None:
    with pytest.raises(SolverError, match="Indeterminate linear system"):
        gtsam_chordal_initialization(posegraph("cubicle.g2o"))


@pytest.mark.slow
def test_chordal_start_works_on_cubicle_and_ends_no_higher_than_lm_from_the_file(
    chordal_lm: Callable[[str], SolveResult], given_lm: Callable[[str], SolveResult]
) -> None:
    chordal = chordal_lm("cubicle.g2o").final_error
    from_file = given_lm("cubicle.g2o").final_error
    print(f"cubicle: chordal + LM {chordal:.10g}, LM from the file {from_file:.10g}")
    assert chordal <= (1 + 1e-6) * from_file


# ---- SE-Sync objective ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["sphere2500.g2o", "parking-garage.g2o"])
def test_sesync_objective_of_the_chordal_lm_solution_is_within_5_percent_of_the_published_optimum(
    posegraph: Callable[[str], PoseGraph], chordal_lm: Callable[[str], SolveResult], name: str
) -> None:
    value = sesync_objective(posegraph(name), chordal_lm(name).values)
    print(f"{name}: SE-Sync objective {value:.6g}, published {PUBLISHED[name]}")
    assert value == pytest.approx(PUBLISHED[name], rel=0.05)


@pytest.mark.slow
def test_sesync_objective_of_cubicles_chi2_optimum_is_far_above_the_published_optimum(
    shared_data: Path, posegraph: Callable[[str], PoseGraph], chordal_lm: Callable[[str], SolveResult]
) -> None:
    # Not within 5 %: 5021 of cubicle's 16869 information matrices are indefinite, and the matrices
    # GTSAM factorises instead (openlamp reads those, like gtsam.readG2o) weigh z translation ~1e8
    # times more. The chi2 optimum of that problem (the same from the file and from the chordal
    # start) scores ~2568 with the raw matrices (~3079 with the repaired ones), not 717.1.
    graph = posegraph("cubicle.g2o")
    values = chordal_lm("cubicle.g2o").values
    raw = sesync_objective(
        graph, values, information=read_g2o_information(shared_data / "posegraphs/cubicle.g2o")
    )
    repaired = sesync_objective(graph, values)
    print(
        f"cubicle: SE-Sync objective {raw:.6g} (raw information), {repaired:.6g} (repaired), published 717.1"
    )
    assert raw == pytest.approx(2568.4, rel=1e-3)
    assert repaired == pytest.approx(3078.5, rel=1e-3)
    assert raw > 3 * PUBLISHED["cubicle.g2o"]


@pytest.mark.parametrize(
    "name",
    [
        "CSAIL.g2o",
        "intel.g2o",
        "sphere2500.g2o",
        "parking-garage.g2o",
        pytest.param("cubicle.g2o", marks=pytest.mark.slow),
    ],
)
def test_lm_on_the_sesync_weighted_graph_reaches_the_published_sesync_optimum(
    shared_data: Path, posegraph: Callable[[str], PoseGraph], name: str
) -> None:
    graph = posegraph(name)
    raw = read_g2o_information(shared_data / "posegraphs" / name)
    solved = optimize_lm(sesync_weighted_graph(graph, raw))
    value = sesync_objective(graph, solved.values, information=raw)
    published = {**PUBLISHED, **PUBLISHED_2D}[name]
    print(f"{name}: SE-Sync objective of the SE-Sync-weighted solution {value:.6g}, published {published}")
    assert value == pytest.approx(published, rel=0.05)


# ---- structure ------------------------------------------------------------------------------------


def test_chordal_start_of_a_disconnected_two_robot_graph_keeps_each_robot_at_its_estimate(
    shared_data: Path,
) -> None:
    outliers = shared_data / "outliers"
    graph = read_g2o(outliers / "CSAIL_robot1.g2o", outliers / "CSAIL_robot2.g2o")  # no closures
    values = chordal_initialization(graph)
    assert values.size() == len(graph)
    for root in (0, 523):
        assert values.atPose2(root).equals(graph.estimate(root), 1e-9)  # type: ignore[arg-type]
    result = optimize_lm(graph)
    assert result.problem.anchors == 2
    assert result.final_error < 1e-12


def test_chordal_start_of_two_se3_components_roots_each_at_its_own_pose() -> None:
    rng = np.random.default_rng(0)
    graph = PoseGraph()
    roots = {0: gtsam.Pose3(), 100: gtsam.Pose3(gtsam.Rot3.Expmap([0.3, -0.2, 1.0]), np.array([5.0, -3, 2]))}
    for root, start in roots.items():
        graph.add_node(root, start)
        for i in range(1, 10):
            step = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(scale=0.2, size=3)), rng.normal(size=3))
            graph.add_node(root + i, graph.estimate(root + i - 1).compose(step))  # type: ignore[union-attr]
            graph.add_edge(Edge(EdgeKind.ODOMETRY, (root + i - 1, root + i), step, np.eye(6)))
    values = chordal_initialization(graph)
    for root, start in roots.items():
        assert values.atPose3(root).equals(start, 1e-9)
    # On a spanning tree the relaxation is exact: every odometry edge is met.
    assert build_problem(graph).factors.error(values) < 1e-12


def test_chordal_start_over_the_odometry_alone_fits_every_odometry_edge(
    posegraph: Callable[[str], PoseGraph],
) -> None:
    graph = posegraph("smallGrid3D.g2o")
    odometry = graph.edge_ids(EdgeKind.ODOMETRY)
    values = chordal_initialization(graph, odometry)
    assert build_problem(graph, odometry).factors.error(values) < 1e-9


def test_chordal_start_passes_point_landmarks_through() -> None:
    graph = PoseGraph()
    graph.add_node(0, gtsam.Pose3())
    graph.add_node(1, gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0, 0])))
    graph.add_node(7, np.array([3.0, 4.0, 5.0]))
    graph.add_edge(
        Edge(EdgeKind.ODOMETRY, (0, 1), gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0, 0])), np.eye(6))
    )
    graph.add_edge(Edge(EdgeKind.LANDMARK, (1, 7), np.array([2.0, 4.0, 5.0]), np.eye(3)))
    values = chordal_initialization(graph)
    np.testing.assert_array_equal(values.atPoint3(7), [3.0, 4.0, 5.0])


def test_chordal_start_needs_pose_nodes() -> None:
    graph = PoseGraph()
    graph.add_node(0, np.array([1.0, 2.0, 3.0]))
    with pytest.raises(SolverError, match="chordal initialisation needs a graph with pose nodes"):
        chordal_initialization(graph)
