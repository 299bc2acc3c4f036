"""Labels, precision/recall and aligned trajectory errors used to score robust back-ends."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.errors import DataError
from openlamp.eval.alignment import aligned_rms, path_length
from openlamp.eval.outliers import label_loop_closures, precision_recall
from openlamp.io.g2o import read_g2o


def test_csail_outlier_file_has_128_true_and_250_false_loop_closures(shared_data: Path) -> None:
    outliers = shared_data / "outliers"
    graph = read_g2o(outliers / "CSAIL_outliers.g2o")
    labels = label_loop_closures(graph, read_g2o(outliers / "CSAIL_interrobot_loop_closures.g2o"))
    assert sum(labels.values()) == 128
    assert len(labels) - sum(labels.values()) == 250


def test_a_closure_with_the_same_keys_but_another_measurement_is_labelled_false() -> None:
    graph, truth = PoseGraph(), PoseGraph()
    for g in (graph, truth):
        for k in range(3):
            g.add_node(k, gtsam.Pose2(float(k), 0.0, 0.0))
    truth.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (0, 2), gtsam.Pose2(2.0, 0.0, 0.0), np.eye(3)))
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (0, 2), gtsam.Pose2(2.0, 0.0, 0.0), np.eye(3)))
    graph.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (0, 2), gtsam.Pose2(2.5, 0.0, 0.0), np.eye(3), index=1))
    assert label_loop_closures(graph, truth) == {0: True, 1: False}


def test_precision_and_recall_count_true_and_false_accepted_closures() -> None:
    labels = {0: True, 1: True, 2: False, 3: True}
    score = precision_recall([0, 2, 3, 99], labels)
    assert (score.true_positives, score.false_positives) == (2, 1)
    assert score.precision == pytest.approx(2 / 3)
    assert score.recall == pytest.approx(2 / 3)
    assert precision_recall([], labels).precision == 1.0


def test_aligned_rms_is_zero_for_a_rotated_and_shifted_copy_and_sees_real_differences() -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 3)) * 10
    rot = gtsam.Rot3.Ypr(0.7, -0.2, 0.4).matrix()
    moved = points @ rot.T + np.array([5.0, -3.0, 2.0])
    assert aligned_rms(moved, points) == pytest.approx(0.0, abs=1e-9)
    noisy = points + rng.normal(scale=0.1, size=points.shape)
    assert 0.05 < aligned_rms(noisy, points) < 0.2
    assert path_length(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]])) == pytest.approx(6.0)


def test_aligned_rms_rejects_point_sets_of_different_shapes() -> None:
    with pytest.raises(DataError, match="two equal"):
        aligned_rms(np.zeros((5, 3)), np.zeros((4, 3)))
