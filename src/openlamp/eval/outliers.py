"""Scoring outlier rejection against labelled loop closures."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import gtsam
import numpy as np

from openlamp.core.graph import EdgeKind, PoseGraph


def label_loop_closures(graph: PoseGraph, truth: PoseGraph, tol: float = 1e-6) -> dict[int, bool]:
    """Label each loop closure of ``graph`` True when ``truth`` has one with the same keys and measurement."""
    by_keys: dict[tuple[int, ...], list[np.ndarray]] = {}
    for edge in truth.edges:
        if isinstance(edge.measurement, gtsam.Pose2 | gtsam.Pose3):
            by_keys.setdefault(edge.keys, []).append(np.asarray(edge.measurement.matrix()))
    labels = {}
    for edge_id in graph.edge_ids(EdgeKind.LOOP_CLOSURE):
        edge = graph.edge(edge_id)
        matrix = np.asarray(edge.measurement.matrix())  # type: ignore[union-attr]
        labels[edge_id] = any(np.allclose(matrix, m, rtol=0.0, atol=tol) for m in by_keys.get(edge.keys, []))
    return labels


@dataclass(frozen=True)
class PrecisionRecall:
    """How many accepted closures are true (precision) and how many true ones were accepted (recall)."""

    precision: float
    recall: float
    true_positives: int
    false_positives: int


def precision_recall(accepted: Iterable[int], labels: dict[int, bool]) -> PrecisionRecall:
    """Score the accepted edge ids against labels (edges without a label are ignored)."""
    kept = set(accepted) & set(labels)
    tp = sum(1 for i in kept if labels[i])
    positives = sum(labels.values())
    precision = tp / len(kept) if kept else 1.0
    recall = tp / positives if positives else 1.0
    return PrecisionRecall(precision, recall, tp, len(kept) - tp)
