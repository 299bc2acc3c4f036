"""Anchoring a run to a few surveyed points (lamp evaluate): accuracy, the 4.5.3 failure, advice."""

from __future__ import annotations

import itertools
from dataclasses import replace
from functools import cache

import gtsam
import numpy as np
import pytest

from openlamp.core.geometry import pose_from_matrix
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import key_index, make_key
from openlamp.core.noise import pose_covariance
from openlamp.core.records import RobotFix, Session, SurveyedLandmark
from openlamp.errors import DataError
from openlamp.eval.anchoring import (
    AnchorConfig,
    anchor,
    anchor_residuals,
    make_anchors,
    placement_advice,
    pose_keys,
)
from openlamp.eval.corridor_slip import SlipScenario, corridor_slip
from openlamp.eval.evaluate import evaluate, odometry_only, without_closures


@cache
def scenario(honest: bool, slip: float = 0.2, bias: float = 0.0, step_m: float = 1.0) -> SlipScenario:
    return corridor_slip(honest, slip=slip, heading_bias_deg_per_m=bias, step_m=step_m)


def fraction(s: SlipScenario, landmarks: list[SurveyedLandmark], session: Session | None = None) -> float:
    result = evaluate(session or s.session, landmarks, truth=s.truth, advice=0)
    return float(result.summary["robots"]["alpha"]["corrected_vs_truth_fraction"])


def test_uniform_drift_is_corrected_to_a_small_fraction_by_three_landmarks() -> None:
    s = scenario(False, slip=0.0, bias=0.05)
    drifting = without_closures(s.session)  # no loop closure: the heading bias drifts uniformly
    result = evaluate(drifting, s.survey, truth=s.truth, advice=0, k=3)
    entry = result.summary["robots"]["alpha"]
    assert entry["raw_vs_truth_rmse_m"] > 2.0  # the drift is real
    assert entry["corrected_vs_truth_fraction"] < 0.1  # the target: under 25 %
    # The raw error against the corrected graph is a good estimate of the raw error against truth.
    assert entry["raw_error_rmse_m"] == pytest.approx(entry["raw_vs_truth_rmse_m"], rel=0.1)
    # The hold-out estimate is pessimistic (one anchor fewer) but of the right order.
    assert entry["corrected_vs_truth_rmse_m"] < result.summary["kfold"]["kfold_heldout_rmse_m"] < 3.0


def test_thesis_failure_lidar_slip_and_a_loop_closure_bend_the_anchored_map() -> None:
    confident, honest = scenario(False), scenario(True)
    # Confident corridor odometry: the closure spreads the 20 m of slip everywhere, and three
    # anchors away from the corridor cannot undo it.
    assert fraction(confident, confident.survey) > 0.5
    # Honest (stretchy) corridor covariance: the corridor absorbs the slip, anchoring works.
    assert fraction(honest, honest.survey) < 0.6
    raw_confident = evaluate(confident.session, confident.survey, truth=confident.truth, advice=0)
    raw_honest = evaluate(honest.session, honest.survey, truth=honest.truth, advice=0)
    r_c, r_h = raw_confident.summary["robots"]["alpha"], raw_honest.summary["robots"]["alpha"]
    assert r_h["raw_vs_truth_rmse_m"] < 0.1 * r_c["raw_vs_truth_rmse_m"]
    assert r_h["corrected_vs_truth_rmse_m"] < 0.05 * r_c["corrected_vs_truth_rmse_m"]
    # Two more landmarks, one at each end of the corridor, fix it even with confident odometry.
    assert fraction(confident, confident.survey + confident.corridor_ends) < 0.1
    assert fraction(honest, honest.survey + honest.corridor_ends) < 0.15


def test_the_survey_residuals_do_not_show_the_failure_but_the_kfold_does() -> None:
    s = scenario(False)
    result = evaluate(s.session, s.survey, truth=s.truth, advice=0, k=3)
    residuals = result.summary["anchors"]["residual_m"]
    assert max(residuals.values()) < 0.05  # the bent graph meets every anchor
    assert result.summary["kfold"]["kfold_heldout_rmse_m"] > 2.0  # but cannot predict a held-out one
    good = scenario(True)
    check = evaluate(good.session, good.survey + good.corridor_ends, truth=good.truth, advice=0, k=5)
    assert check.summary["kfold"]["kfold_heldout_rmse_m"] < 0.5


def test_placement_advice_points_at_the_unobserved_end_of_the_corridor() -> None:
    s = scenario(False)
    anchors = make_anchors(s.session, s.survey)
    solved = anchor(s.session, anchors)
    advice = placement_advice(s.session, anchors, solved, count=2)
    first, last = s.corridor
    index = key_index(advice[0].key)
    assert first + (last - first) // 2 <= index <= last + 10, (index, s.corridor)
    assert advice[0].sigma_after_m < advice[0].sigma_before_m
    assert advice[1].sigma_before_m == pytest.approx(advice[0].sigma_after_m)
    assert advice[1].sigma_after_m < advice[1].sigma_before_m


def _position_variance(
    problem_factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys: list[int]
) -> float:
    marginals = gtsam.Marginals(problem_factors, values)
    return float(sum(np.trace(marginals.marginalCovariance(k)[3:, 3:]) for k in keys))


def test_placement_advice_is_the_exact_variance_reduction_and_the_best_candidate() -> None:
    s = scenario(False, step_m=4.0)
    anchors = make_anchors(s.session, s.survey)
    solved = anchor(s.session, anchors)
    sigma = 0.05
    advice = placement_advice(s.session, anchors, solved, count=1, spacing_m=0.0, sigma_m=sigma)[0]
    keys = [k for ks in pose_keys(s.session).values() for k in ks]
    before = _position_variance(solved.problem.factors, solved.values, keys)
    assert advice.sigma_before_m == pytest.approx(np.sqrt(before / len(keys)), rel=1e-6)

    def after(key: int) -> float:
        factors = gtsam.NonlinearFactorGraph(solved.problem.factors)
        model = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
        factors.add(gtsam.GPSFactor(key, solved.values.atPose3(key).translation(), model))
        return _position_variance(factors, solved.values, keys)

    assert advice.sigma_after_m == pytest.approx(np.sqrt(after(advice.key) / len(keys)), rel=1e-6)
    best = after(advice.key)
    rng = np.random.default_rng(1)
    for key in rng.choice(keys, 12, replace=False).tolist():
        assert after(key) >= best - 1e-9


def _straight_line(stamps: bool = True) -> Session:
    """A robot driving +x at 1 m/s, one node a second, its estimates 2 % short of the truth."""
    graph = PoseGraph()
    keys = [make_key("a", i) for i in range(30)]
    info = np.linalg.inv(pose_covariance(3, 0.001, 0.02))
    for i, key in enumerate(keys):
        T = np.eye(4)
        T[0, 3] = 0.98 * i
        graph.add_node(key, pose_from_matrix(T), float(i) if stamps else None)
    prior = np.linalg.inv(pose_covariance(3, 0.001, 0.001))
    graph.add_edge(Edge(EdgeKind.PRIOR, (keys[0],), pose_from_matrix(np.eye(4)), prior))
    for a, b in itertools.pairwise(keys):
        step = np.eye(4)
        step[0, 3] = 0.98
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (a, b), pose_from_matrix(step), info))
    return Session(graph, {"a": "alpha"})


def test_a_fix_between_nodes_goes_on_the_nearest_node_with_the_interpolated_offset() -> None:
    session = _straight_line()
    fix = RobotFix("alpha", 20.4, np.array([20.4, 0.0, 0.0]))
    anchors = make_anchors(session, [], [fix])
    (a,) = anchors.anchors
    assert key_index(a.key) == 20
    np.testing.assert_allclose(a.offset, [0.4 * 0.98, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(a.target, [20.4 - 0.4 * 0.98, 0.0, 0.0], atol=1e-9)
    solved = anchor(session, anchors)
    assert anchor_residuals(anchors, solved)[a.name] < 0.01
    # The start is held by its prior, the fix stretches the line: node 20 moves to about 20 m.
    assert solved.position(a.key)[0] == pytest.approx(20.4 - 0.4 * 0.98, abs=0.05)


def test_fixes_that_cannot_be_placed_are_counted_and_the_rest_is_used() -> None:
    session = _straight_line()
    fixes = [
        RobotFix("alpha", 10.0, np.array([10.0, 0.0, 0.0])),
        RobotFix("zulu", 10.0, np.array([10.0, 0.0, 0.0])),
        RobotFix("alpha", 500.0, np.array([10.0, 0.0, 0.0])),
    ]
    landmarks = [SurveyedLandmark("A99", np.zeros(3)), SurveyedLandmark("not-a-key", np.zeros(3))]
    anchors = make_anchors(session, landmarks, fixes, AnchorConfig(fix_max_gap_s=1.0))
    assert len(anchors.anchors) == 1
    reasons = " | ".join(anchors.rejected)
    assert "unknown robot 'zulu'" in reasons and "no node within 1.0 s" in reasons
    assert sum(anchors.rejected.values()) == 4
    assert "no artifact, landmark or pose node" in reasons


def test_a_pose_key_as_landmark_id_anchors_where_the_robot_stood() -> None:
    session = _straight_line(stamps=False)  # as read from a g2o file
    anchors = make_anchors(session, [SurveyedLandmark("a29", np.array([29.0, 0.0, 0.0]))])
    solved = anchor(session, anchors)
    assert solved.position(make_key("a", 29))[0] == pytest.approx(29.0, abs=0.01)
    assert solved.position(make_key("a", 10))[0] == pytest.approx(10.0, abs=0.05)


def test_fixes_on_a_graph_without_stamps_are_refused_and_nothing_left_is_a_clear_error() -> None:
    session = _straight_line(stamps=False)
    anchors = make_anchors(session, [], [RobotFix("alpha", 3.0, np.zeros(3))])
    assert not anchors.anchors and "carry no stamps" in next(iter(anchors.rejected))
    with pytest.raises(DataError, match="nothing to anchor to"):
        anchor(session, anchors)
    with pytest.raises(DataError, match="--kfold 3 needs at least 3 surveyed landmarks"):
        evaluate(_straight_line(), [], [RobotFix("alpha", 3.0, np.array([3.0, 0, 0]))], k=3)


def test_a_session_without_any_survey_nearby_keeps_its_gauge_and_moves_only_where_told() -> None:
    # Two robots, one surveyed: the other robot's component keeps its own (stiff) anchor.
    session = _straight_line()
    graph = session.graph
    info = np.linalg.inv(pose_covariance(3, 0.001, 0.02))
    for i in range(5):
        T = np.eye(4)
        T[0, 3], T[1, 3] = float(i), 10.0
        graph.add_node(make_key("b", i), pose_from_matrix(T), float(i))
    for i in range(4):
        step = np.eye(4)
        step[0, 3] = 1.0
        graph.add_edge(
            Edge(EdgeKind.ODOMETRY, (make_key("b", i), make_key("b", i + 1)), pose_from_matrix(step), info)
        )
    session = replace(session, robots={"a": "alpha", "b": "bravo"})
    result = evaluate(session, [], [RobotFix("alpha", 29.0, np.array([29.0, 0.0, 0.0]))], advice=0)
    assert result.summary["robots"]["bravo"]["raw_error_rmse_m"] < 1e-6
    assert result.summary["robots"]["alpha"]["raw_error_m"]["max"] == pytest.approx(29 * 0.02, abs=0.02)


def test_odometry_only_keeps_dead_reckoning_and_landmark_sightings() -> None:
    s = scenario(True)
    dead = odometry_only(s.session)
    kinds = {dead.graph.edge(i).kind for i in dead.accepted_edges()}
    assert kinds == {EdgeKind.ODOMETRY, EdgeKind.PRIOR, EdgeKind.LANDMARK}
    assert s.session.accepted_edges() != dead.accepted_edges()
    # The original session is untouched.
    assert EdgeKind.LOOP_CLOSURE in {s.session.graph.edge(i).kind for i in s.session.accepted_edges()}
