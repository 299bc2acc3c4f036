"""Tests of openlamp.backend.pcm on the labelled CSAIL outliers (one robot and two robots), with honest,
loose and scaled information, incremental against batch, operator exclusions and landmark groups."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import gtsam
import numpy as np
import pytest
from backend_support import FALSE_CLOSURES, TRUE_CLOSURES, precision_recall, with_information
from pydantic import ValidationError
from scipy.stats import chi2

from openlamp.backend.pcm import KeptPcm, PairwiseConsistency, PcmConfig, PcmResult, run_pcm
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import format_key, make_key
from openlamp.io.g2o import read_g2o

GRAPHS = ["csail_single", "csail_two_robots"]
LOOSE = [1.0, 1e4]


@pytest.fixture(params=GRAPHS)
def csail(request: pytest.FixtureRequest) -> PoseGraph:
    return request.getfixturevalue(request.param)


def report(what: str, result: PcmResult, labels: dict[int, bool]) -> tuple[float, float, int, int]:
    precision, recall, tp, fp = precision_recall(result.accepted, labels)
    print(
        f"{what}: precision {precision:.4f}, recall {recall:.4f} ({tp} true, {fp} false accepted), "
        f"threshold {result.threshold:.4g}, noise scale {result.noise_scale:.4g}"
    )
    return precision, recall, tp, fp


def grown(
    graph: PoseGraph, chunks: int, test: str, order: np.random.Generator | None = None
) -> tuple[PcmResult, dict[int, int], PoseGraph]:
    """Feed ``graph`` to PCM as it would grow: nodes and odometry, then the closures in ``chunks`` parts.

    Return the last result, the map from the grown graph's edge ids to ``graph``'s, and the grown graph.
    """
    growing = PoseGraph()
    for node in graph.nodes():
        growing.add_node(node.key, node.estimate, node.stamp)
    original: dict[int, int] = {}
    for edge_id in graph.edge_ids(EdgeKind.ODOMETRY):
        original[growing.add_edge(graph.edge(edge_id))] = edge_id  # type: ignore[index]
    pcm = PairwiseConsistency(growing, PcmConfig(test=test))  # type: ignore[arg-type]
    assert pcm.update().accepted == frozenset()
    closures = graph.edge_ids(EdgeKind.LOOP_CLOSURE)
    if order is not None:
        closures = [int(i) for i in order.permutation(closures)]
    for part in np.array_split(np.array(closures), chunks):
        for edge_id in part:
            original[growing.add_edge(graph.edge(int(edge_id)))] = int(edge_id)  # type: ignore[index]
        result = pcm.update()
    return result, original, growing


def compare_with_batch(test: str, incremental: set[int], batch: set[int], labels: dict[int, bool]) -> None:
    """chi2 must agree exactly; auto re-measures its noise scale only when a group has doubled, so
    its threshold (and a closure at the edge of it) may differ slightly from a single run's."""
    differ = incremental ^ batch
    truth = [labels[i] for i in sorted(differ)]
    print(f"{test}: incremental and batch differ on {sorted(differ)} (true closures: {truth})")
    if test == "chi2":
        assert differ == set()
    else:
        assert len(differ) <= 3
        assert precision_recall(incremental, labels)[0] == 1.0


# ---- the headline: CSAIL with 250 false loop closures ---------------------------------------------


def test_csail_graphs_hold_128_true_and_250_false_loop_closures(
    csail: PoseGraph, label: Callable[[PoseGraph], dict[int, bool]]
) -> None:
    labels = label(csail)
    assert len(labels) == TRUE_CLOSURES + FALSE_CLOSURES
    assert sum(labels.values()) == TRUE_CLOSURES


def test_auto_pcm_keeps_the_true_closures_of_csail_and_no_false_one(
    csail: PoseGraph, label: Callable[[PoseGraph], dict[int, bool]]
) -> None:
    result = run_pcm(csail)
    precision, recall, _, _ = report(f"auto, {len(csail)} nodes", result, label(csail))
    assert result.test == "auto"
    assert precision == 1.0
    assert recall >= 0.95
    assert np.isfinite(result.noise_scale)


def test_chi2_pcm_keeps_every_true_closure_of_csail_with_honest_covariances(
    csail: PoseGraph, label: Callable[[PoseGraph], dict[int, bool]]
) -> None:
    result = run_pcm(csail, PcmConfig(test="chi2"))
    _, recall, _, _ = report(f"chi2, {len(csail)} nodes", result, label(csail))
    assert recall == 1.0
    assert result.threshold == pytest.approx(float(chi2.ppf(0.999, 3)), rel=1e-12)
    assert np.isnan(result.noise_scale)


@pytest.mark.parametrize("value", LOOSE)
def test_auto_pcm_copes_with_one_loose_uniform_information_value(
    csail: PoseGraph, label: Callable[[PoseGraph], dict[int, bool]], value: float
) -> None:
    loose = with_information(csail, lambda _: np.eye(3) * value)
    result = run_pcm(loose)
    precision, recall, _, _ = report(f"auto, information I*{value:g}", result, label(loose))
    assert precision == 1.0
    assert recall >= 0.95


def test_chi2_pcm_accepts_many_false_closures_when_the_information_is_loose(
    csail: PoseGraph, label: Callable[[PoseGraph], dict[int, bool]]
) -> None:
    # The documented failure mode that 'auto' fixes: chi2 trusts covariances that are far too wide.
    loose = with_information(csail, lambda _: np.eye(3))
    _, _, _, false_accepted = report(
        "chi2, information I*1", run_pcm(loose, PcmConfig(test="chi2")), label(loose)
    )
    assert false_accepted > 10


def test_auto_pcm_decision_does_not_change_when_every_information_matrix_is_scaled(csail: PoseGraph) -> None:
    scaled = with_information(csail, lambda info: info * 37.0)
    plain, times37 = run_pcm(csail), run_pcm(scaled)
    assert times37.accepted == plain.accepted
    assert times37.rejected.keys() == plain.rejected.keys()
    assert times37.threshold == pytest.approx(37.0 * plain.threshold, rel=1e-6)


@pytest.mark.parametrize("test", ["auto", "chi2", "metric"])
def test_every_rejected_closure_has_a_pcm_reason_and_every_closure_a_decision(
    csail: PoseGraph, test: str
) -> None:
    result = run_pcm(csail, PcmConfig(test=test))  # type: ignore[arg-type]
    closures = set(csail.edge_ids(EdgeKind.LOOP_CLOSURE))
    assert result.accepted | result.rejected.keys() == closures
    assert not result.accepted & result.rejected.keys()
    assert result.rejected
    for reason in result.rejected.values():
        assert reason.startswith("pcm: ")
    assert sum(g.candidates for g in result.groups.values()) == len(closures)
    assert sum(g.accepted for g in result.groups.values()) == len(result.accepted)
    assert all(g.exact for g in result.groups.values())


def test_two_robot_csail_has_a_group_for_the_robot_pair_and_one_for_each_robot(
    csail_two_robots: PoseGraph, label: Callable[[PoseGraph], dict[int, bool]]
) -> None:
    labels = label(csail_two_robots)
    result = run_pcm(csail_two_robots)
    assert set(result.groups) == {"0-523", "0-0", "523-523"}

    def group_of(edge_id: int) -> str:
        a, b = sorted(k >= 523 for k in csail_two_robots.edge(edge_id).keys)
        return {(False, False): "0-0", (False, True): "0-523", (True, True): "523-523"}[(a, b)]

    for name, summary in result.groups.items():
        members = [i for i in labels if group_of(i) == name]
        assert summary.candidates == len(members)
        assert summary.accepted == sum(labels[i] for i in members)  # 109, 15 and 4 true closures
    assert result.groups["0-523"].accepted == 109


def test_single_robot_csail_is_one_group(csail_single: PoseGraph) -> None:
    assert list(run_pcm(csail_single).groups) == ["0-0"]


def test_time_of_pcm_on_the_single_robot_csail_graph(csail_single: PoseGraph) -> None:
    for test in ("auto", "chi2"):
        start = time.perf_counter()
        run_pcm(csail_single, PcmConfig(test=test))  # type: ignore[arg-type]
        print(f"run_pcm(test={test!r}) on CSAIL_outliers.g2o: {time.perf_counter() - start:.3f} s")


# ---- incremental and batch ------------------------------------------------------------------------


@pytest.mark.parametrize("test", ["auto", "chi2"])
def test_pcm_fed_the_two_robot_graph_in_increments_ends_with_the_batch_decision(
    csail_two_robots: PoseGraph, label: Callable[[PoseGraph], dict[int, bool]], test: str
) -> None:
    result, original, _ = grown(csail_two_robots, chunks=4, test=test)
    batch = run_pcm(csail_two_robots, PcmConfig(test=test))  # type: ignore[arg-type]
    print(f"{test}: incremental threshold {result.threshold:.6g}, batch {batch.threshold:.6g}")
    incremental = {original[i] for i in result.accepted}
    assert incremental | {original[i] for i in result.rejected} == set(batch.accepted) | batch.rejected.keys()
    compare_with_batch(test, incremental, set(batch.accepted), label(csail_two_robots))


@pytest.mark.parametrize("test", ["auto", "chi2"])
@pytest.mark.parametrize("chunks", [4, 40])
def test_pcm_fed_shuffled_closures_in_increments_ends_with_the_batch_decision_on_the_same_graph(
    csail_two_robots: PoseGraph, label: Callable[[PoseGraph], dict[int, bool]], test: str, chunks: int
) -> None:
    # With 40 chunks, most updates extend the clique vertex by vertex instead of rebuilding it.
    result, _, growing = grown(csail_two_robots, chunks=chunks, test=test, order=np.random.default_rng(7))
    batch = run_pcm(growing, PcmConfig(test=test))  # type: ignore[arg-type]
    compare_with_batch(test, set(result.accepted), set(batch.accepted), label(growing))


def test_chi2_pcm_decision_does_not_depend_on_the_order_of_the_closures_in_the_graph(
    csail_two_robots: PoseGraph,
) -> None:
    _, original, _ = grown(csail_two_robots, chunks=1, test="chi2", order=np.random.default_rng(7))
    shuffled = PoseGraph()
    for node in csail_two_robots.nodes():
        shuffled.add_node(node.key, node.estimate, node.stamp)
    for edge_id in sorted(original):
        shuffled.add_edge(csail_two_robots.edge(original[edge_id]))
    in_file_order = run_pcm(csail_two_robots, PcmConfig(test="chi2"))
    in_shuffled_order = run_pcm(shuffled, PcmConfig(test="chi2"))
    assert {original[i] for i in in_shuffled_order.accepted} == in_file_order.accepted


# ---- operator decisions and empty graphs ----------------------------------------------------------


def test_exclude_removes_an_accepted_closure_and_restoring_brings_it_back(
    csail_two_robots: PoseGraph,
) -> None:
    pcm = PairwiseConsistency(csail_two_robots)
    before = pcm.update()
    victim = min(before.accepted)
    pcm.exclude(victim)
    after = pcm.result()
    assert victim not in after.accepted
    assert after.rejected[victim] == "excluded by the operator"
    assert after.accepted == before.accepted - {victim}
    pcm.exclude(victim, excluded=False)
    restored = pcm.result()
    assert restored.accepted == before.accepted
    assert restored.rejected == before.rejected


def test_the_kept_metric_core_is_the_fresh_one_and_follows_exclusions(csail_two_robots: PoseGraph) -> None:
    pcm = PairwiseConsistency(csail_two_robots)
    pcm.update()
    group = max(pcm._groups.values(), key=lambda g: len(g.closures))
    core = pcm._metric_core(group)
    assert core == pcm._best_clique(group, metric=True).best and len(core) >= 2
    assert pcm._metric_core(group) is core  # nothing changed: the same core, not searched again
    victim = group.closures[core[0]].edge_id
    pcm.exclude(victim)
    without = pcm._metric_core(group)
    assert without == pcm._best_clique(group, metric=True).best and core[0] not in without
    pcm.exclude(victim, excluded=False)
    assert pcm._metric_core(group) == core


def test_pcm_of_a_graph_without_loop_closures_is_empty(outliers_dir: Path) -> None:
    graph = read_g2o(outliers_dir / "CSAIL_robot1.g2o", outliers_dir / "CSAIL_robot2.g2o")
    assert not graph.edge_ids(EdgeKind.LOOP_CLOSURE)
    for test in ("auto", "chi2", "metric"):
        result = run_pcm(graph, PcmConfig(test=test))  # type: ignore[arg-type]
        assert result.accepted == frozenset()
        assert result.rejected == {}
        assert result.groups == {}


def test_pcm_of_kimera_ordered_graph_has_only_the_trajectory_group(outliers_dir: Path) -> None:
    # ordered.g2o declares landmark vertices u0..u2 but no edge touches them.
    graph = read_g2o(outliers_dir / "ordered.g2o")
    assert [k for k in graph.keys() if k >> 56] == [make_key("u", i) for i in range(3)]
    result = run_pcm(graph)
    assert set(result.groups) == {"0-0"}
    assert result.groups["0-0"].candidates == len(graph.edge_ids(EdgeKind.LOOP_CLOSURE)) == 17
    print(f"ordered.g2o: {len(result.accepted)} of 17 loop closures accepted")
    assert all(reason.startswith("pcm: ") for reason in result.rejected.values())


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"test": "bayes"}, "'auto', 'chi2' or 'metric'"),
        ({"confidence": 1.0}, "less than 1"),
        ({"confidence": 0.5}, "greater than 0.5"),
        ({"auto_ratio": 1.0}, "greater than 1"),
        ({"min_calibration_pairs": 2}, "greater than or equal to 3"),
        ({"tests": "chi2"}, "Extra inputs are not permitted"),
    ],
)
def test_pcm_config_rejects_bad_settings(settings: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        PcmConfig(**settings)  # type: ignore[arg-type]


# ---- landmark groups ------------------------------------------------------------------------------

BEACON = make_key("u", 0)
SIGHTINGS = [2, 6, 10, 14, 18]
CORRUPTED = 14  # the sighting from pose 14 is 3 m off


def landmark_graph(point: bool) -> tuple[PoseGraph, dict[int, int]]:
    """A 20-pose SE(3) chain that sees one landmark from 5 poses; return it and sighting edge ids by pose."""
    rng = np.random.default_rng(3)

    def noisy(pose: gtsam.Pose3, rot: float, trans: float) -> gtsam.Pose3:
        return pose.compose(
            gtsam.Pose3.Expmap(np.concatenate([rng.normal(0, rot, 3), rng.normal(0, trans, 3)]))
        )

    def info(rot: float, trans: float) -> np.ndarray:
        return np.diag([rot**-2] * 3 + [trans**-2] * 3)

    truth = [
        gtsam.Pose3(
            gtsam.Rot3.Rz(0.15 * i), np.array([10 * np.cos(0.15 * i), 10 * np.sin(0.15 * i), 0.1 * i])
        )
        for i in range(20)
    ]
    landmark = gtsam.Pose3(gtsam.Rot3.Rz(0.4), np.array([3.0, 4.0, 1.0]))
    graph = PoseGraph()
    for i, pose in enumerate(truth):
        graph.add_node(i, pose)
    graph.add_node(BEACON, landmark.translation() if point else landmark)
    for i in range(19):
        step = noisy(truth[i].between(truth[i + 1]), 0.002, 0.01)
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (i, i + 1), step, info(0.002, 0.01)))
    sightings = {}
    for i in SIGHTINGS:
        if point:
            seen = truth[i].transformTo(landmark.translation()) + rng.normal(0, 0.05, 3)
            if i == CORRUPTED:
                seen = seen + np.array([3.0, 0.0, 0.0])
            edge = Edge(EdgeKind.LANDMARK, (i, BEACON), seen, np.eye(3) / 0.05**2)
        else:
            seen = noisy(truth[i].between(landmark), 0.01, 0.05)
            if i == CORRUPTED:
                seen = seen.compose(gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 0.0, 0.0])))
            edge = Edge(EdgeKind.LANDMARK, (i, BEACON), seen, info(0.01, 0.05))
        sightings[i] = graph.add_edge(edge)
    return graph, sightings  # type: ignore[return-value]


@pytest.mark.parametrize("test", ["auto", "chi2"])
def test_pcm_rejects_the_corrupted_sighting_of_a_landmark_and_keeps_the_others(test: str) -> None:
    graph, sightings = landmark_graph(point=False)
    result = run_pcm(graph, PcmConfig(test=test))  # type: ignore[arg-type]
    assert set(result.groups) == {"landmark u0"}
    assert result.accepted == {sightings[i] for i in SIGHTINGS if i != CORRUPTED}
    assert set(result.rejected) == {sightings[CORRUPTED]}
    assert result.rejected[sightings[CORRUPTED]].startswith("pcm: not in the largest consistent set")


def test_pcm_rejects_the_corrupted_sighting_of_a_point_landmark_and_keeps_the_others() -> None:
    graph, sightings = landmark_graph(point=True)
    for test in ("auto", "chi2", "metric"):
        result = run_pcm(graph, PcmConfig(test=test))  # type: ignore[arg-type]
        assert set(result.groups) == {"landmark u0"}
        assert result.accepted == {sightings[i] for i in SIGHTINGS if i != CORRUPTED}, test
        assert set(result.rejected) == {sightings[CORRUPTED]}


# ---- KeptPcm --------------------------------------------------------------------------------------


def test_kept_pcm_follows_a_growing_graph_and_starts_afresh_when_a_grouped_landmark_moves() -> None:
    graph = PoseGraph()
    rng = np.random.default_rng(3)
    information = np.diag([2500.0, 2500.0, 2500.0, 100.0, 100.0, 100.0])
    pose = gtsam.Pose3()
    graph.add_node(0, pose)
    landmarks = [make_key("L", 0), make_key("L", 1)]
    for n, key in enumerate(landmarks):
        graph.add_node(key, np.array([3.0 + 4.0 * n, 2.0, 0.0]))
    kept = KeptPcm()
    decisions = []
    for i in range(1, 13):
        step = gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([1.0, 0.0, 0.0]))
        pose = pose.compose(step)
        graph.add_node(i, pose)
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (i - 1, i), step, information))
        key = landmarks[i % 2]
        seen = pose.transformTo(np.asarray(graph.estimate(key)) + rng.normal(0, 0.05, 3))
        graph.add_edge(Edge(EdgeKind.LANDMARK, (i, key), seen, np.eye(3) * 100.0))
        decisions.append(kept.decide(graph, graph, {}))
    assert kept.builds == 1
    assert decisions[-1].accepted == run_pcm(graph).accepted
    # Two landmarks found to be one object: the kept groups cannot follow, so PCM starts afresh.
    aliases = {landmarks[1]: landmarks[0]}
    merged = graph.aliased(aliases)
    decision = kept.decide(graph, merged, aliases)
    assert kept.builds == 2 and decision.accepted == run_pcm(merged).accepted
    assert list(decision.groups) == [f"landmark {format_key(landmarks[0])}"]
    kept.decide(graph, merged, aliases)
    assert kept.builds == 2  # nothing changed since
    kept.decide(graph, merged, aliases, afresh=True)
    assert kept.builds == 3


def test_a_kept_pcm_pickles_without_its_graph_and_goes_on_where_it_was() -> None:
    import pickle

    graph = PoseGraph()
    information = np.diag([2500.0, 2500.0, 2500.0, 100.0, 100.0, 100.0])
    pose = gtsam.Pose3()
    graph.add_node(0, pose)
    kept = KeptPcm()
    for i in range(1, 40):
        step = gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([1.0, 0.0, 0.0]))
        pose = pose.compose(step)
        graph.add_node(i, pose)
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (i - 1, i), step, information))
        if i > 5 and i % 3 == 0:  # a true closure back five nodes
            back = graph.estimate(i - 5).between(pose)  # type: ignore[union-attr]
            graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (i - 5, i), back, information))
        if i == 20:
            kept.decide(graph, graph, {})
    # A copy for a worker holds the PCM's state, not the graph it last checked (the caller's to give).
    copied = pickle.loads(pickle.dumps(kept))
    assert copied._pcm is not None and copied._pcm.graph is None
    assert len(pickle.dumps(kept)) < len(pickle.dumps((kept, graph))) - len(pickle.dumps(graph)) / 2
    # Handed the grown graph, the copy decides as the original does, without starting afresh.
    assert copied.decide(graph, graph, {}).accepted == kept.decide(graph, graph, {}).accepted
    assert copied.builds == kept.builds == 1
