"""Tests of the warm (incremental) path of openlamp.backend.robust: LM from the current estimates,
GNC skipped when every candidate fits, worst-first pruning against GNC's threshold, held verdicts,
and the fall-back to GNC; on CSAIL with 250 labelled false closures and on a small 3D loop."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import gtsam
import numpy as np
import pytest
from backend_support import aligned_rms, path_length, positions_2d, precision_recall

from openlamp.backend import robust
from openlamp.backend.robust import RobustConfig, robust_optimize
from openlamp.backend.solvers import optimize_lm
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key


def copy(graph: PoseGraph) -> PoseGraph:
    """A copy of ``graph`` whose estimates the test may change."""
    return graph.with_information(lambda info: info)


def count_calls(monkeypatch: pytest.MonkeyPatch, name: str) -> list[int]:
    """Count the calls of ``robust.<name>`` from now on (one entry per call)."""
    calls: list[int] = []
    real = getattr(robust, name)

    def counting(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(robust, name, counting)
    return calls


@pytest.fixture
def gnc_calls(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count the calls of GTSAM's GNC inside robust_optimize (one entry per call)."""
    return count_calls(monkeypatch, "gnc_solve")


def two_robots(false_closure: bool = True) -> tuple[PoseGraph, int | None]:
    """Two 3D robots driving parallel 30 m lines 2 m apart, each put in the world by a gate prior.

    Robot A's odometry has a slight heading bias. Candidates: a true closure between A's first and
    last node and, with ``false_closure``, a false inter-robot closure 3 m off. As the only closure
    between the two robots PCM cannot test it against another, but the gate priors disagree with
    it. Returns the graph and the false closure's edge id.
    """
    graph = PoseGraph()
    information = np.diag([1e4, 1e4, 1e4, 400.0, 400.0, 400.0])  # 0.01 rad, 5 cm
    bias = gtsam.Pose3(gtsam.Rot3.Rz(0.002), np.zeros(3))
    truth: dict[int, gtsam.Pose3] = {}
    for first, y, drift in ((0, 0.0, bias), (100, 2.0, gtsam.Pose3())):
        poses = [gtsam.Pose3(gtsam.Rot3(), np.array([float(i), y, 0.0])) for i in range(30)]
        measured = [poses[i].between(poses[i + 1]).compose(drift) for i in range(29)]
        estimate = poses[0]
        for i, pose in enumerate(poses):
            truth[first + i] = pose
            graph.add_node(first + i, estimate)
            if i < 29:
                estimate = estimate.compose(measured[i])
        for i, m in enumerate(measured):
            graph.add_edge(Edge(EdgeKind.ODOMETRY, (first + i, first + i + 1), m, information))
        graph.add_edge(Edge(EdgeKind.PRIOR, (first,), poses[0], np.eye(6) * 1e6))
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (0, 29), truth[0].between(truth[29]), information))
    if not false_closure:
        return graph, None
    off = gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 0.0, 0.0]))
    graph.add_edge(
        Edge(EdgeKind.LOOP_CLOSURE, (20, 125), truth[20].between(truth[125]).compose(off), information)
    )
    return graph, len(graph.edges) - 1


# ---- CSAIL ----------------------------------------------------------------------------------------


def test_a_warm_solve_from_the_last_estimate_keeps_the_same_closures_without_running_gnc(
    csail_single: PoseGraph,
    csail_clean: PoseGraph,
    label: Callable[[PoseGraph], dict[int, bool]],
    gnc_calls: list[int],
) -> None:
    cold = robust_optimize(csail_single)
    assert len(gnc_calls) == 1
    graph = copy(csail_single)
    graph.update_estimates(cold.values)
    warm = robust_optimize(graph, warm=True)
    assert len(gnc_calls) == 1  # the warm solve found every candidate inside the threshold
    assert warm.mode == "pcm+gnc, warm"
    assert set(warm.accepted) == set(cold.accepted)
    precision, recall, _, _ = precision_recall(warm.accepted, label(csail_single))
    assert precision == 1.0 and recall >= 0.95
    keys = sorted(csail_clean.keys())
    clean = positions_2d(optimize_lm(csail_clean).values, keys)
    assert aligned_rms(positions_2d(warm.values, keys), clean) / path_length(clean) < 0.01
    assert all(w == 1.0 for w in warm.gnc_weights.values())


# ---- a small 3D loop ------------------------------------------------------------------------------


def test_a_closure_the_graph_disagrees_with_is_pruned_by_its_residual_like_gnc_rejects_it(
    gnc_calls: list[int],
) -> None:
    graph, false_id = two_robots()
    assert false_id is not None
    warm = robust_optimize(graph, warm=True)
    assert not gnc_calls
    assert false_id not in warm.accepted
    assert warm.rejected[false_id].startswith("gnc threshold: leaving it out lowers the cost by")
    assert len(graph.edges) - 2 in warm.accepted  # the true closure stays
    cold = robust_optimize(graph)
    assert len(gnc_calls) == 1
    assert cold.rejected[false_id].startswith("gnc: final weight")
    assert set(cold.accepted) == set(warm.accepted)
    for key in graph.keys():
        a, b = warm.values.atPose3(key), cold.values.atPose3(key)
        assert np.linalg.norm(a.translation() - b.translation()) < 1e-3


def test_beyond_the_prune_limit_a_warm_solve_falls_back_to_gnc(gnc_calls: list[int]) -> None:
    graph, false_id = two_robots()
    result = robust_optimize(graph, RobustConfig(warm_max_prunes=0), warm=True)
    assert len(gnc_calls) == 1
    assert result.mode == "pcm+gnc"
    assert result.rejected[false_id].startswith("gnc: final weight")  # type: ignore[index]


def test_a_held_verdict_stays_in_a_warm_solve_and_is_judged_again_in_a_cold_one(
    gnc_calls: list[int],
) -> None:
    graph, _ = two_robots(false_closure=False)
    true_id = len(graph.edges) - 1
    held = {true_id: "gnc: final weight 0.00 (below 0.5)"}
    warm = robust_optimize(graph, warm=True, held=held)
    assert warm.rejected == held
    assert true_id not in warm.accepted
    # Without the closure the second lap drifts: the held verdict really left it out of the solve.
    drift = np.linalg.norm(warm.values.atPose3(29).translation() - np.array([29.0, 0.0, 0.0]))
    assert drift > 0.5
    cold = robust_optimize(graph, held=held)
    assert true_id in cold.accepted and cold.rejected == {}
    assert len(gnc_calls) == 1


def test_held_ids_that_are_no_longer_candidates_are_ignored() -> None:
    graph, _ = two_robots(false_closure=False)
    result = robust_optimize(graph, warm=True, held={0: "gnc: odometry is never a candidate"})
    assert result.rejected == {}
    assert 0 in result.accepted


def test_a_warm_pcm_solve_trusts_what_pcm_kept(gnc_calls: list[int]) -> None:
    graph, false_id = two_robots()
    result = robust_optimize(graph, RobustConfig(mode="pcm"), warm=True)
    assert result.mode == "pcm, warm"
    assert false_id in result.accepted
    assert not gnc_calls and result.gnc_weights == {}


def test_the_leave_one_out_gain_is_what_removing_the_closure_really_saves() -> None:
    graph, false_id = two_robots()
    assert false_id is not None
    every = list(range(len(graph.edges)))
    config = RobustConfig()
    with_it = robust.warm_solve(graph, every, every[:-2], config.model_copy(update={"mode": "pcm"}), None, {})
    without = robust.warm_solve(
        graph, every[:-1], every[:-2], config.model_copy(update={"mode": "pcm"}), None, {}
    )
    assert with_it is not None and without is not None
    saved = with_it[0].final_error - without[0].final_error
    index = with_it[0].problem.edge_of_factor.index(false_id)
    [(_, worst, why)] = robust.leave_one_out(with_it[0], [(index, false_id, 1e-9)])
    assert worst == false_id
    gain = float(why.split("by ")[1].split(",")[0])
    assert saved > 20.0
    assert gain == pytest.approx(saved, rel=0.1)  # exact for a linear problem; this one is nearly so


def test_a_settled_closure_skips_the_leave_one_out_test(gnc_calls: list[int]) -> None:
    graph, false_id = two_robots()
    result = robust_optimize(graph, warm=True, settled={false_id})  # type: ignore[arg-type]
    assert false_id in result.accepted  # its own residual is small: the graph bent for it
    assert not gnc_calls


def test_a_recheck_takes_back_a_held_closure_that_fits_and_keeps_out_one_that_does_not(
    gnc_calls: list[int],
) -> None:
    graph, false_id = two_robots()
    assert false_id is not None
    true_id = false_id - 1
    held = {true_id: "gnc: final weight 0.00 (below 0.5)", false_id: "gnc: final weight 0.00 (below 0.5)"}
    result = robust_optimize(graph, warm=True, held=held, recheck=True)
    assert true_id in result.accepted and true_id not in result.rejected
    assert false_id not in result.accepted and result.rejected[false_id] == held[false_id]
    drift = np.linalg.norm(result.values.atPose3(29).translation() - np.array([29.0, 0.0, 0.0]))
    assert drift < 0.05  # the closure taken back is in the solve
    assert not gnc_calls


def test_the_only_sighting_of_a_landmark_is_never_pruned_by_its_leverage(gnc_calls: list[int]) -> None:
    graph, _ = two_robots(false_closure=False)
    landmark = make_key("A", 0)
    seen = np.array([2.0, 1.5, 0.3])
    graph.add_node(landmark, graph.estimate(10).transformFrom(seen))  # type: ignore[union-attr]
    graph.add_edge(Edge(EdgeKind.LANDMARK, (10, landmark), seen + 0.2, np.eye(3) * 100.0))
    sighting = len(graph.edges) - 1
    result = robust_optimize(graph, warm=True)
    # Alone it fixes the landmark (leverage one): leaving it out would cost nothing, not 0 / 0.
    assert sighting in result.accepted and sighting not in result.rejected
    assert not gnc_calls


def laps(false_closures: int, seed: int = 3) -> tuple[PoseGraph, list[int], set[int]]:
    """Three laps of a 20 x 10 m loop (a pose a metre, noisy odometry, a gate prior), a true closure
    to the first lap every third pose of the later ones, and ``false_closures`` closures 2.5 m off
    spread over them. Returns the graph, its trusted edge ids and the false closures' ids."""
    rng = np.random.default_rng(seed)
    corners = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 10.0], [0.0, 10.0], [0.0, 0.0]])
    lap = []
    for a, b in itertools.pairwise(corners):
        steps = int(np.linalg.norm(b - a))
        yaw = float(np.arctan2(*(b - a)[::-1]))
        lap += [
            gtsam.Pose3(gtsam.Rot3.Rz(yaw), np.array([*(a + (b - a) * k / steps), 0.0])) for k in range(steps)
        ]
    truth = lap * 3
    graph = PoseGraph()
    odometry = np.diag([1e4, 1e4, 1e4, 2500.0, 2500.0, 2500.0])  # 0.01 rad, 2 cm per metre
    steps = [
        truth[i].between(truth[i + 1]).compose(gtsam.Pose3.Expmap(rng.normal(0, [0.01] * 3 + [0.02] * 3)))
        for i in range(len(truth) - 1)
    ]
    estimate = truth[0]
    for i in range(len(truth)):
        graph.add_node(i, estimate)
        if i < len(steps):
            estimate = estimate.compose(steps[i])
    trusted = []
    for i, step in enumerate(steps):
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (i, i + 1), step, odometry))
        trusted.append(len(graph.edges) - 1)
    graph.add_edge(Edge(EdgeKind.PRIOR, (0,), truth[0], np.eye(6) * 1e6))
    trusted.append(len(graph.edges) - 1)
    closure = np.diag([2500.0] * 3 + [400.0] * 3)  # 0.02 rad, 5 cm
    later = list(range(len(lap) + 1, len(truth), 3))
    wrong = set(later[:: max(1, len(later) // max(false_closures, 1))][:false_closures])
    false = set()
    off = gtsam.Pose3(gtsam.Rot3(), np.array([2.5, 0.0, 0.0]))
    for i in later:
        z = truth[i % len(lap)].between(truth[i])
        graph.add_edge(
            Edge(EdgeKind.LOOP_CLOSURE, (i % len(lap), i), z.compose(off) if i in wrong else z, closure)
        )
        if i in wrong:
            false.add(len(graph.edges) - 1)
    return graph, trusted, false


@pytest.mark.parametrize("false_closures", [2, 7])
def test_many_failures_at_once_are_pruned_together_and_few_one_at_a_time(
    false_closures: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    graph, trusted, false = laps(false_closures)
    every = list(range(len(graph.edges)))
    runs = count_calls(monkeypatch, "run_lm")
    verdicts = {}
    for batch_from in (5, 1000):  # the default, and never together
        runs.clear()
        rejected: dict[int, str] = {}
        config = RobustConfig(warm_batch_from=batch_from)
        assert robust.warm_solve(copy(graph), every, trusted, config, None, rejected) is not None
        verdicts[batch_from] = (set(rejected), len(runs))
    assert verdicts[5][0] == verdicts[1000][0] == false  # the same verdicts either way: every false one
    if false_closures >= 5:
        assert verdicts[5][1] <= 3 < false_closures <= verdicts[1000][1]  # one LM for the batch
    else:
        assert verdicts[5][1] == verdicts[1000][1] == false_closures + 1  # one at a time


def test_the_batch_prune_takes_back_the_true_closures_it_pruned_with_the_false_ones(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    graph, trusted, false = laps(7)
    # A tight threshold: with the false ones in, the true closures around them are bent out of it in
    # the first round and pruned together with them.
    every = list(range(len(graph.edges)))
    taken_back: list[int] = []
    real = robust.edges_that_fit

    def recording(*args: Any, **kwargs: Any) -> list[int]:
        back = real(*args, **kwargs)
        taken_back.extend(back)
        return back

    monkeypatch.setattr(robust, "edges_that_fit", recording)
    rejected: dict[int, str] = {}
    strict = RobustConfig(gnc=robust.GncConfig(inlier_probability=0.6))
    assert robust.warm_solve(copy(graph), every, trusted, strict, None, rejected) is not None
    assert false <= set(rejected)
    assert taken_back and not set(taken_back) & false  # true closures came back, no false one


def test_addition_costs_match_gtsams_marginals_for_edges_whose_ends_share_no_clique() -> None:
    graph, _, false = laps(3)
    kept = [i for i in range(len(graph.edges)) if i not in false]
    solve = robust.run_lm(robust.build_problem(graph, kept), robust.SolverConfig())
    costs = robust.addition_costs(graph, sorted(false), solve)
    reference = gtsam.Marginals(solve.problem.factors, solve.values)
    tree = solve.problem.factors.linearize(solve.values).eliminateMultifrontal()
    apart = 0
    for edge_id in sorted(false):
        factor = robust.edge_factor(graph.edge(edge_id), 3)
        keys = [int(k) for k in factor.keys()]
        apart += not any(set(keys) <= {int(j) for j in tree[k].conditional().keys()} for k in keys)
        block = reference.jointMarginalCovariance(gtsam.KeyVector(keys))
        P = np.block([[block.at(a, b) for b in keys] for a in keys])
        A, b = factor.linearize(solve.values).jacobian()
        expected = 0.5 * float(b @ np.linalg.solve(np.eye(len(b)) + A @ P @ A.T, b))
        assert costs[edge_id][0] == pytest.approx(expected, rel=1e-6)
        assert costs[edge_id][1] == 6
        assert expected > 100.0  # 2.5 m off: far above any threshold
    assert apart  # the case GTSAM would have walked the tree for


# ---- doubtful gate priors -------------------------------------------------------------------------


def two_robots_met(b_yaw_deg: float, b_shift_m: float) -> tuple[PoseGraph, int, dict[int, gtsam.Pose3]]:
    """``two_robots`` without the false closure, three true closures between the robots, and robot
    B's gate prior turned by ``b_yaw_deg`` about its start and shifted by ``b_shift_m`` (its own
    odometry and estimates follow the wrong prior, as a robot's would). Returns the graph, B's prior
    id and the true poses."""
    graph, _ = two_robots(false_closure=False)
    truth = {
        k: gtsam.Pose3(gtsam.Rot3(), np.array([float(k % 100), 0.0 if k < 100 else 2.0, 0.0]))
        for k in graph.keys()
    }
    wrong = gtsam.Pose3(gtsam.Rot3.Rz(np.radians(b_yaw_deg)), np.array([b_shift_m, 0.0, 0.0]))
    out = PoseGraph()
    for node in graph.nodes():
        estimate = node.estimate
        if node.key >= 100:
            start = truth[100]
            estimate = start.compose(wrong).compose(start.between(estimate))  # type: ignore[arg-type]
        out.add_node(node.key, estimate)
    prior_b = -1
    for edge in graph.edges:
        if edge.kind == EdgeKind.PRIOR and edge.keys[0] == 100:
            edge = Edge(
                EdgeKind.PRIOR, (100,), truth[100].compose(wrong), edge.information, source="fiducial"
            )
            prior_b = out.add_edge(edge) or -1
        else:
            out.add_edge(edge)
    information = np.diag([1e4, 1e4, 1e4, 400.0, 400.0, 400.0])
    for a in (5, 15, 25):
        out.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a, 100 + a), truth[a].between(truth[100 + a]), information))
    return out, prior_b, truth


def b_error(result: Any, truth: dict[int, gtsam.Pose3]) -> float:
    """Largest position error of robot B's nodes in the world frame."""
    return max(
        float(np.linalg.norm(result.values.atPose3(k).translation() - truth[k].translation()))
        for k in truth
        if k >= 100
    )


@pytest.mark.parametrize("yaw, shift", [(35.0, 5.0), (20.0, 0.0)])
def test_a_gate_prior_its_closures_contradict_is_rejected_when_doubtful(yaw: float, shift: float) -> None:
    graph, prior_b, truth = two_robots_met(yaw, shift)
    trusted = robust_optimize(copy(graph), warm=True)
    assert prior_b not in trusted.rejected and b_error(trusted, truth) > 1.0  # the map between the priors
    doubted = robust_optimize(copy(graph), warm=True, doubtful=[prior_b])
    assert prior_b in doubted.rejected and "gnc threshold" in doubted.rejected[prior_b]
    assert b_error(doubted, truth) < 0.2
    assert doubted.candidate_counts(graph)["accepted"] == 4  # every closure kept
    # GNC keeps doubtful edges as known inliers (its continuation could drop them and every closure).
    cold = robust_optimize(copy(graph), doubtful=[prior_b])
    assert prior_b not in cold.rejected


def test_a_right_gate_prior_is_kept_when_doubtful() -> None:
    graph, prior_b, truth = two_robots_met(0.0, 0.0)
    result = robust_optimize(copy(graph), warm=True, doubtful=[prior_b])
    assert prior_b not in result.rejected and b_error(result, truth) < 0.2


def robots_met(wrong_robot: int, yaw_deg: float = 25.0, robots: int = 3) -> tuple[PoseGraph, list[int]]:
    """``robots`` robots on parallel 30 m lines 2 m apart (keys 0.., 100.., 200..), each with a gate
    prior, three true closures between every two robots, and robot ``wrong_robot``'s prior (and so
    its dead-reckoned estimates) turned by ``yaw_deg`` about its start. Returns the graph and the
    priors' edge ids, in robot order."""
    information = np.diag([1e4, 1e4, 1e4, 400.0, 400.0, 400.0])
    truth = {
        100 * r + i: gtsam.Pose3(gtsam.Rot3(), np.array([float(i), 2.0 * r, 0.0]))
        for r in range(robots)
        for i in range(30)
    }
    wrong = gtsam.Pose3(gtsam.Rot3.Rz(np.radians(yaw_deg)), np.zeros(3))
    graph = PoseGraph()
    priors = []
    for r in range(robots):
        start = truth[100 * r]
        reported = start.compose(wrong) if r == wrong_robot else start
        for i in range(30):
            graph.add_node(100 * r + i, reported.compose(start.between(truth[100 * r + i])))
            if i:
                step = truth[100 * r + i - 1].between(truth[100 * r + i])
                graph.add_edge(Edge(EdgeKind.ODOMETRY, (100 * r + i - 1, 100 * r + i), step, information))
        priors.append(
            graph.add_edge(Edge(EdgeKind.PRIOR, (100 * r,), reported, np.eye(6) * 1e6, source="fiducial"))
        )
    for r in range(robots):
        for q in range(r + 1, robots):
            for i in (5, 15, 25):
                a, b = 100 * r + i, 100 * q + i
                graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a, b), truth[a].between(truth[b]), information))
    return graph, [p or -1 for p in priors]


def worst_error(result: Any, graph: PoseGraph, robot: int) -> float:
    """Largest position error of one robot's nodes in the world frame of the right gates."""
    return max(
        float(np.linalg.norm(result.values.atPose3(k).translation() - [k % 100, 2.0 * (k // 100), 0.0]))
        for k in graph.keys()
        if k // 100 == robot
    )


@pytest.mark.parametrize("wrong_robot", [0, 2])
def test_with_three_robots_the_priors_that_agree_outvote_a_wrong_one_even_the_first(wrong_robot: int) -> None:
    graph, priors = robots_met(wrong_robot)
    result = robust_optimize(copy(graph), warm=True, doubtful=priors)
    assert set(result.rejected) == {priors[wrong_robot]}, result.rejected
    for robot in range(3):
        assert worst_error(result, graph, robot) < 0.2, robot
    assert result.candidate_counts(graph)["accepted"] == 9  # every closure kept


def test_the_last_doubtful_prior_is_never_pruned() -> None:
    # Two robots whose priors are both doubtful and disagree by 25 deg: one goes, and the one left
    # is the only measurement of the map's frame (leverage one), so leaving it out gains nothing.
    graph, priors = robots_met(1, robots=2)
    result = robust_optimize(copy(graph), warm=True, doubtful=priors)
    assert len(set(priors) & set(result.rejected)) == 1
    kept = next(p for p in priors if p not in result.rejected)
    assert np.isfinite(result.values.atPose3(graph.edge(kept).keys[0]).translation()).all()
