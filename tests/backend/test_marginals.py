"""CliqueMarginals: factors' joint marginal covariances swept from the Bayes tree where asked,
checked against GTSAM's Marginals on real pose graphs and on a graph with landmarks."""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np
import pytest

from openlamp.backend import robust
from openlamp.backend.factors import build_problem
from openlamp.backend.marginals import CliqueMarginals
from openlamp.backend.solvers import SolverConfig, SolveResult, run_lm
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key
from openlamp.errors import SolverError


def gtsam_joint(marginals: gtsam.Marginals, keys: list[int]) -> np.ndarray:
    block = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
    return np.block([[block.at(a, b) for b in keys] for a in keys])


def solved(graph: PoseGraph) -> SolveResult:
    return run_lm(build_problem(graph, list(range(len(graph.edges))), graph.values()), SolverConfig())


def loop_with_landmarks() -> PoseGraph:
    """A 3D square loop of 40 poses with a closure, a gate prior, and two landmarks seen often."""
    graph = PoseGraph()
    rng = np.random.default_rng(1)
    information = np.diag([2500.0, 2500.0, 2500.0, 100.0, 100.0, 100.0])
    poses = []
    for i in range(40):
        side, step = divmod(i, 10)
        yaw = side * np.pi / 2
        corner = [np.array([0, 0]), np.array([10, 0]), np.array([10, 10]), np.array([0, 10])][side]
        xy = corner + step * np.array([np.cos(yaw), np.sin(yaw)])
        poses.append(gtsam.Pose3(gtsam.Rot3.Rz(yaw), np.array([*xy, 0.1 * np.sin(i)])))
    for i, pose in enumerate(poses):
        graph.add_node(i, pose.compose(gtsam.Pose3.Expmap(rng.normal(0, 0.02, 6))))
    graph.add_edge(Edge(EdgeKind.PRIOR, (0,), poses[0], np.eye(6) * 1e4, source="fiducial"))
    for i in range(39):
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (i, i + 1), poses[i].between(poses[i + 1]), information))
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (39, 0), poses[39].between(poses[0]), information))
    for n, where in enumerate((np.array([5.0, -2.0, 1.0]), np.array([12.0, 6.0, 0.5]))):
        landmark = make_key("L", n)
        graph.add_node(landmark, where + rng.normal(0, 0.1, 3))
        for i, pose in enumerate(poses):
            if np.linalg.norm(pose.translation() - where) < 7.0:
                graph.add_edge(
                    Edge(EdgeKind.LANDMARK, (i, landmark), pose.transformFrom(where), np.eye(3) * 100.0)
                )
    return graph


def test_every_factors_joint_covariance_matches_gtsam_with_landmarks() -> None:
    solve = solved(loop_with_landmarks())
    sweep = CliqueMarginals(solve.problem.factors, solve.values)
    reference = gtsam.Marginals(solve.problem.factors, solve.values)
    sizes = set()
    # Backwards, so that early questions start from unswept leaves and later ones meet swept parts.
    for i in reversed(range(solve.problem.factors.size())):
        keys = [int(k) for k in solve.problem.factors.at(i).keys()]
        mine, theirs = sweep.joint(keys), gtsam_joint(reference, keys)
        sizes.add(mine.shape[0])
        np.testing.assert_allclose(mine, theirs, rtol=1e-9, atol=1e-12 * np.abs(theirs).max())
    assert sizes == {6, 9, 12}  # priors, landmark sightings (pose and point), odometry and closures
    # Keys that share no clique (no factor joins them) are asked of the tree, as GTSAM would.
    far = [5, make_key("L", 1), 31]
    np.testing.assert_allclose(sweep.joint(far), gtsam_joint(reference, far), rtol=1e-9, atol=1e-14)
    with pytest.raises(SolverError, match="not in the problem"):
        sweep.joint([12345])


@pytest.mark.parametrize("name", ["sphere2500.g2o", "parking-garage.g2o", "intel.g2o"])
def test_joint_covariances_match_gtsam_on_real_pose_graphs(
    name: str, given_lm: Callable[[str], SolveResult]
) -> None:
    solve = given_lm(name)
    sweep = CliqueMarginals(solve.problem.factors, solve.values)
    reference = gtsam.Marginals(solve.problem.factors, solve.values)
    count = solve.problem.factors.size()
    for i in range(0, count, max(1, count // 150)):
        keys = [int(k) for k in solve.problem.factors.at(i).keys()]
        theirs = gtsam_joint(reference, keys)
        # parking-garage is ill-conditioned (its covariances span 8 decades): 1e-6 of the largest.
        np.testing.assert_allclose(sweep.joint(keys), theirs, rtol=1e-6, atol=1e-6 * np.abs(theirs).max())


def test_a_singular_problem_is_a_solver_error() -> None:
    factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    factors.add(gtsam.BetweenFactorPose3(0, 1, gtsam.Pose3(), gtsam.noiseModel.Unit.Create(6)))
    values.insert(0, gtsam.Pose3())
    values.insert(1, gtsam.Pose3())
    with pytest.raises(SolverError, match="cannot be eliminated"):  # no prior: nothing fixes the frame
        CliqueMarginals(factors, values)


def test_a_question_sweeps_only_the_cliques_on_its_path_to_the_root() -> None:
    solve = solved(loop_with_landmarks())
    marginals = CliqueMarginals(solve.problem.factors, solve.values)
    tree = marginals._tree
    total = len(
        {int(tree[k].conditional().firstFrontalKey()) for k in range(40)}
        | {int(tree[make_key("L", n)].conditional().firstFrontalKey()) for n in range(2)}
    )
    clique, depth = tree[39], 1
    while not clique.isRoot():
        clique, depth = clique.parent(), depth + 1
    marginals.joint([39])
    assert marginals.cliques_swept == depth < total
    marginals.joint([39])  # kept: asking again sweeps nothing
    assert marginals.cliques_swept == depth
    for key in range(40):
        marginals.joint([key])
    assert marginals.cliques_swept <= total


def test_the_leave_one_out_verdict_is_the_same_with_the_sweep_and_with_gtsam(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    graph = loop_with_landmarks()
    # A false sighting the graph bends for: landmark 0 seen 3 m from where it is.
    pose = graph.node(20).estimate
    graph.add_edge(
        Edge(
            EdgeKind.LANDMARK,
            (20, make_key("L", 0)),
            pose.transformTo(np.array([8.0, 9.0, 0.0])),
            np.eye(3) * 100.0,
        )  # type: ignore[union-attr]
    )
    solve = solved(graph)
    fresh = [
        (i, owner, robust.tls_limit(0.99, solve.problem.factors.at(i).dim()))
        for i, owner in enumerate(solve.problem.edge_of_factor)
        if owner >= 0 and graph.edge(owner).kind in (EdgeKind.LANDMARK, EdgeKind.LOOP_CLOSURE)
    ]
    swept = robust.leave_one_out(solve, fresh)
    reference = gtsam.Marginals(solve.problem.factors, solve.values)
    monkeypatch.setattr(
        robust, "joint_covariances", lambda solve: lambda keys: gtsam_joint(reference, list(keys))
    )
    asked = robust.leave_one_out(solve, fresh)
    # The same candidates, worst first, by the same gains to 0.1.
    assert [(owner, why) for _, owner, why in swept] == [(owner, why) for _, owner, why in asked]
    assert swept
