"""Tests of openlamp.backend.robust on CSAIL with 250 labelled false loop closures: which closures each
mode keeps, how far its trajectory lands from the clean solution, reasons, counts and configuration."""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np
import pytest
from backend_support import aligned_rms, path_length, positions_2d, precision_recall, with_information
from pydantic import ValidationError

from openlamp.backend.robust import ROBUST_MODES, RobustConfig, RobustResult, robust_optimize
from openlamp.backend.solvers import optimize_lm
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key

ROBUST = ["pcm", "gnc", "pcm+gnc"]


@pytest.fixture(scope="module")
def clean_positions(csail_clean: PoseGraph) -> np.ndarray:
    """The 2D positions of LM on the clean CSAIL.g2o, in key order."""
    return positions_2d(optimize_lm(csail_clean).values, sorted(csail_clean.keys()))


@pytest.fixture(scope="module")
def loose_csail(csail_single: PoseGraph) -> PoseGraph:
    """CSAIL_outliers.g2o with every information matrix replaced by the identity."""
    return with_information(csail_single, lambda _: np.eye(3))


@pytest.fixture(scope="module")
def solve(csail_single: PoseGraph, loose_csail: PoseGraph) -> Callable[[str, str], RobustResult]:
    """Return robust_optimize of the 'honest' or 'loose' graph by mode, each solved once."""
    graphs = {"honest": csail_single, "loose": loose_csail}
    cache: dict[tuple[str, str], RobustResult] = {}

    def run(which: str, mode: str) -> RobustResult:
        if (which, mode) not in cache:
            cache[which, mode] = robust_optimize(graphs[which], RobustConfig(mode=mode))  # type: ignore[arg-type]
        return cache[which, mode]

    return run


def relative_error(result: RobustResult, clean: np.ndarray) -> float:
    """RMS of the aligned 2D position differences over the clean trajectory's path length."""
    keys = sorted(result.values.keys())
    return aligned_rms(positions_2d(result.values, keys), clean) / path_length(clean)


def summary(
    which: str, mode: str, result: RobustResult, labels: dict[int, bool], clean: np.ndarray
) -> tuple[float, float, int, float]:
    precision, recall, _, fp = precision_recall(result.accepted, labels)
    error = relative_error(result, clean)
    print(
        f"{which} {mode}: precision {precision:.4f}, recall {recall:.4f}, {fp} false kept, "
        f"trajectory error {100 * error:.4g} % of the path, {result.time_s:.2f} s"
    )
    return precision, recall, fp, error


# ---- CSAIL with honest covariances ----------------------------------------------------------------


@pytest.mark.parametrize("mode", ROBUST)
def test_robust_mode_keeps_the_true_closures_and_lands_within_1_percent_of_the_clean_solution(
    csail_single: PoseGraph,
    label: Callable[[PoseGraph], dict[int, bool]],
    clean_positions: np.ndarray,
    solve: Callable[[str, str], RobustResult],
    mode: str,
) -> None:
    result = solve("honest", mode)
    precision, recall, _, error = summary("honest", mode, result, label(csail_single), clean_positions)
    assert result.mode == mode
    assert precision == 1.0
    assert recall >= 0.95
    assert error < 0.01


def test_trusting_every_closure_lands_far_from_the_clean_solution(
    csail_single: PoseGraph,
    label: Callable[[PoseGraph], dict[int, bool]],
    clean_positions: np.ndarray,
    solve: Callable[[str, str], RobustResult],
) -> None:
    result = solve("honest", "none")
    _, _, false_kept, error = summary("honest", "none", result, label(csail_single), clean_positions)
    assert false_kept == 250
    assert result.rejected == {}
    assert result.pcm is None
    assert error > 0.01


# ---- CSAIL with one loose information value -------------------------------------------------------


def test_pcm_gnc_with_loose_information_still_keeps_only_true_closures_within_1_percent(
    loose_csail: PoseGraph,
    label: Callable[[PoseGraph], dict[int, bool]],
    clean_positions: np.ndarray,
    solve: Callable[[str, str], RobustResult],
) -> None:
    result = solve("loose", "pcm+gnc")
    precision, recall, _, error = summary("loose", "pcm+gnc", result, label(loose_csail), clean_positions)
    assert precision == 1.0
    assert recall >= 0.95
    assert error < 0.01


def test_gnc_alone_with_loose_information_keeps_false_closures(
    loose_csail: PoseGraph,
    label: Callable[[PoseGraph], dict[int, bool]],
    clean_positions: np.ndarray,
    solve: Callable[[str, str], RobustResult],
) -> None:
    result = solve("loose", "gnc")
    _, _, false_kept, error = summary("loose", "gnc", result, label(loose_csail), clean_positions)
    assert false_kept > 10
    assert error > 0.01


# ---- bookkeeping ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("which", "mode"), [("honest", m) for m in ROBUST_MODES] + [("loose", "pcm+gnc")])
def test_every_rejected_closure_has_a_reason_and_the_candidate_counts_add_up(
    csail_single: PoseGraph, solve: Callable[[str, str], RobustResult], which: str, mode: str
) -> None:
    result = solve(which, mode)
    closures = set(csail_single.edge_ids(EdgeKind.LOOP_CLOSURE))
    for edge_id, reason in result.rejected.items():
        assert edge_id in closures
        assert reason.startswith(("pcm: ", "gnc: "))
    assert not set(result.accepted) & result.rejected.keys()
    assert closures <= set(result.accepted) | result.rejected.keys()
    assert set(csail_single.edge_ids(EdgeKind.ODOMETRY)) <= set(result.accepted)
    counts = result.candidate_counts(csail_single)
    assert counts["total"] == len(closures) == 378
    assert counts["accepted"] + counts["rejected"] == counts["total"]
    assert counts["accepted"] == len(set(result.accepted) & closures)
    assert result.candidate_counts(csail_single, EdgeKind.LANDMARK) == {
        "total": 0,
        "accepted": 0,
        "rejected": 0,
    }


@pytest.mark.parametrize("mode", ["gnc", "pcm+gnc"])
def test_gnc_rejections_are_the_candidates_with_low_final_weight(
    solve: Callable[[str, str], RobustResult], mode: str
) -> None:
    result = solve("honest", mode)
    threshold = RobustConfig().gnc.weight_threshold
    # Weights exist for the candidates GNC saw: all of them for 'gnc', PCM's survivors for 'pcm+gnc'.
    assert result.gnc_weights
    assert not result.gnc_weights.keys() & {i for i, r in result.rejected.items() if r.startswith("pcm: ")}
    for edge_id, weight in result.gnc_weights.items():
        assert (edge_id in result.rejected) == (weight < threshold)
        if weight < threshold:
            assert result.rejected[edge_id].startswith("gnc: final weight")


def test_robust_result_is_finite_and_covers_every_node(
    csail_single: PoseGraph, solve: Callable[[str, str], RobustResult]
) -> None:
    result = solve("honest", "pcm+gnc")
    assert result.values.size() == len(csail_single)
    assert np.isfinite(result.solve.final_error)
    assert result.solve.final_error < result.solve.initial_error
    assert result.pcm is not None
    assert result.time_s > 0


def test_robust_config_rejects_an_unknown_mode() -> None:
    with pytest.raises(ValidationError, match="'none', 'pcm', 'gnc' or 'pcm\\+gnc'"):
        RobustConfig(mode="ransac")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"loss": "huber"}, "'tls' or 'gm'"),
        ({"inlier_probability": 1.0}, "less than 1"),
        ({"weight_threshold": 0.0}, "greater than 0"),
    ],
)
def test_gnc_config_rejects_bad_settings(settings: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        RobustConfig(gnc=settings)  # type: ignore[arg-type]


def test_robust_config_rejects_unknown_settings() -> None:
    with pytest.raises(ValidationError, match="Extra inputs are not permitted"):
        RobustConfig(modes="pcm")  # type: ignore[call-arg]


def test_gnc_runs_on_a_graph_with_a_point_landmark() -> None:
    graph = PoseGraph()
    landmark = make_key("A", 0)
    step = gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([1.0, 0.0, 0.0]))
    pose = gtsam.Pose3()
    for i in range(5):
        graph.add_node(i, pose)
        if i:
            graph.add_edge(Edge(EdgeKind.ODOMETRY, (i - 1, i), step, np.eye(6)))
        pose = pose.compose(step)
    point = np.array([2.0, 3.0, 0.0])
    graph.add_node(landmark, point)
    for i in (0, 2, 4):
        seen = graph.estimate(i).transformTo(point)  # type: ignore[union-attr]
        graph.add_edge(Edge(EdgeKind.LANDMARK, (i, landmark), seen, np.eye(3)))
    result = robust_optimize(graph, RobustConfig(mode="gnc"))
    assert result.rejected == {}
