"""Scoring against a mission's truth: closure errors, artifact matching, error along the route."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.geometry import pose_from_matrix
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import key_index, make_key
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.eval.truth_scores import (
    closure_error,
    error_along,
    odometry_consistency,
    score_artifacts,
    truth_at,
)


def _pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def test_a_closure_equal_to_the_truth_has_no_error_and_a_wrong_one_is_false() -> None:
    a, b = _pose(1, 2, 10), _pose(4, 3, 40)
    true = lie.inverse(a[None])[0] @ b
    ok = closure_error(true, a, b)
    assert ok.translation_m < 1e-9 and ok.rotation_deg < 1e-4 and not ok.is_false()
    off = closure_error(true @ _pose(0.0, 1.5, 0.0), a, b)
    assert off.translation_m == pytest.approx(1.5) and off.is_false()
    turned = closure_error(true @ _pose(0, 0, 6.0), a, b)
    assert turned.rotation_deg == pytest.approx(6.0) and turned.is_false()
    assert not turned.is_false(max_deg=7.0)


def test_a_closure_error_is_measured_in_sigmas_of_its_own_covariance() -> None:
    a, b = _pose(1, 2, 10), _pose(4, 3, 40)
    true = lie.inverse(a[None])[0] @ b
    # Stretched along b's x (a corridor), tight across it; GTSAM order, rotation first.
    covariance = np.diag([1e-4, 1e-4, 1e-4, 4.0**2, 0.08**2, 0.08**2])
    along = closure_error(true @ _pose(1.5, 0.0, 0.0), a, b)
    assert along.is_false() and along.within_sigmas(covariance) == pytest.approx(1.5 / 4.0)
    across = closure_error(true @ _pose(0.0, 0.3, 0.0), a, b)
    assert not across.is_false() and across.within_sigmas(covariance) == pytest.approx(0.3 / 0.08)
    assert np.isnan(across.within_sigmas(np.zeros((6, 6))))  # a singular covariance says nothing


def test_artifacts_are_matched_one_to_one_within_class_and_radius() -> None:
    truth = [
        ("drill", np.array([0.0, 0, 0])),
        ("drill", np.array([3.0, 0, 0])),
        ("gas", np.array([10.0, 0, 0])),
    ]
    reported = [
        ("drill", np.array([0.5, 0, 0])),
        ("drill", np.array([0.6, 0, 0])),  # a second report of the first drill: matched to the other
        ("gas", np.array([10.0, 7.0, 0])),  # right class, too far
        ("backpack", np.array([3.0, 0, 0])),  # wrong class where a drill is
    ]
    score = score_artifacts(reported, truth)
    assert score.total == 3 and score.reported == 4 and score.within == 2
    assert sorted(round(e, 3) for e in score.errors_m) == [0.5, 2.4]
    assert score.mean_error_m == pytest.approx((0.5 + 2.4) / 2)
    empty = score_artifacts([], truth)
    assert empty.within == 0 and np.isnan(empty.mean_error_m)
    with pytest.raises(DataError):
        score_artifacts(reported, truth, radius_m=0.0)


def test_truth_is_interpolated_inside_its_span_and_unknown_outside() -> None:
    stamps = np.array([0.0, 1.0, 2.0])
    poses = np.stack([_pose(0, 0, 0), _pose(1, 0, 0), _pose(2, 0, 90)])
    truth = Trajectory(stamps, poses)
    out = truth_at(truth, np.array([0.5, 1.5, 10.0]))
    assert out[0, 0, 3] == pytest.approx(0.5)
    assert out[1, 0, 3] == pytest.approx(1.5)
    assert np.all(np.isnan(out[2]))


def test_error_along_the_route_grows_with_a_drifting_estimate() -> None:
    stamps = np.linspace(0, 10, 11)
    truth = Trajectory(stamps, np.stack([_pose(t, 0, 0) for t in stamps]))
    drifting = Trajectory(stamps, np.stack([_pose(t, 0.1 * t, 0) for t in stamps]))
    distance, error = error_along(drifting, truth)
    np.testing.assert_allclose(distance, stamps)
    np.testing.assert_allclose(error, 0.1 * stamps, atol=1e-9)


# ---- odometry consistency ---------------------------------------------------------------------------


STEP_COV = np.diag([1e-6, 1e-6, 4e-6, 0.01**2, 0.004**2, 0.002**2])  # per 1 m step: rotation, then xyz


def _odometry_chain(
    noise_scale: float,
    steps: int = 2000,
    seed: int = 0,
    gap_at: int | None = None,
    rotation_scale: float | None = None,
) -> tuple[PoseGraph, list[int], Trajectory]:
    """A winding route of 1 m steps and its odometry, truly ``noise_scale`` x as noisy as it claims
    (its rotation ``rotation_scale`` x, the same by default)."""
    rng = np.random.default_rng(seed)
    truth = [np.eye(4)]
    for i in range(steps):
        truth.append(truth[-1] @ _pose(1.0, 0.0, 8.0 * np.sin(i / 15.0)))
    graph = PoseGraph()
    keys = [make_key("a", i) for i in range(steps + 1)]
    for key, T in zip(keys, truth, strict=True):
        graph.add_node(key, pose_from_matrix(T), stamp=float(key_index(key)))
    chol = np.linalg.cholesky(STEP_COV)
    for i in range(steps):
        if i == gap_at:
            continue
        true_step = lie.inverse(truth[i][None])[0] @ truth[i + 1]
        turn = noise_scale if rotation_scale is None else rotation_scale
        xi = np.r_[np.full(3, turn), np.full(3, noise_scale)] * (chol @ rng.normal(size=6))
        measured = true_step @ gtsam.Pose3.Expmap(xi).matrix()
        info = np.linalg.inv(STEP_COV)
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (keys[i], keys[i + 1]), pose_from_matrix(measured), info))
    return graph, keys, Trajectory(np.arange(steps + 1, dtype=float), np.array(truth))


@pytest.mark.parametrize("scale", [1.0, 2.0, 0.5])
def test_odometry_consistency_finds_how_far_off_the_odometry_covariance_is(scale: float) -> None:
    graph, keys, truth = _odometry_chain(scale)
    result = odometry_consistency(graph, keys, truth, window_m=20.0)
    assert 90 <= result.windows <= 100  # 20 m windows of about 1 m steps
    assert len(result.at_m) == result.windows and np.all(np.diff(result.at_m) >= 20.0)
    assert result.at_m[-1] <= 2000.0 * 1.01
    assert result.sigma_scale == pytest.approx(scale, rel=0.2)
    assert result.rotation_sigma_scale == pytest.approx(scale, rel=0.2)
    if scale == 1.0:
        assert 0.0 <= result.share_beyond_95 <= 0.12


def test_odometry_consistency_tells_a_rotation_sigma_too_large_from_a_translation_sigma_too_small() -> None:
    # The simulated sources' pattern: the translation error 2.5 times its sigma, the rotation's 0.5.
    graph, keys, truth = _odometry_chain(2.5, rotation_scale=0.5)
    result = odometry_consistency(graph, keys, truth, window_m=20.0)
    assert len(result.rotation_nees) == result.windows
    assert result.rotation_sigma_scale == pytest.approx(0.5, rel=0.2)
    # Over 20 m most of the composed translation sigma is the heading's lever arm, which is too wide
    # here: the translation measures overconfident, though by less than its own 2.5.
    assert 1.1 < result.sigma_scale < 2.5


def test_odometry_consistency_restarts_its_window_at_a_gap_and_where_the_truth_ends() -> None:
    graph, keys, truth = _odometry_chain(1.0, steps=100, gap_at=30)
    # 0-30 holds one window of 20 m; 31-100 holds three; the last partial one is left out.
    split = odometry_consistency(graph, keys, truth)
    assert split.windows == 4
    assert split.at_m[1] - split.at_m[0] > 20.0  # the distance goes on across the gap
    short = Trajectory(truth.stamps[:50], truth.poses[:50])
    assert odometry_consistency(graph, keys, short).windows == 1  # 31-49 is under 20 m
    none = odometry_consistency(graph, keys[:10], truth)
    assert none.windows == 0 and np.isnan(none.sigma_scale) and np.isnan(none.share_beyond_95)
    with pytest.raises(DataError, match="positive"):
        odometry_consistency(graph, keys, truth, window_m=0.0)
