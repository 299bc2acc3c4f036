"""Helpers shared by the back-end tests: real-data tables, ground-truth labels, graph copies, metrics."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import gtsam
import numpy as np
import pytest

from openlamp.backend.factors import anchor_factor
from openlamp.core.graph import PoseGraph
from openlamp.eval.alignment import aligned_rms, path_length
from openlamp.eval.outliers import precision_recall as eval_precision_recall

# file, is3D: every graph of ../shared/data/posegraphs (cubicle runs for more than 10 s).
POSEGRAPHS = [
    pytest.param("tinyGrid3D.g2o", True, id="tinyGrid3D"),
    pytest.param("smallGrid3D.g2o", True, id="smallGrid3D"),
    pytest.param("MIT.g2o", False, id="MIT"),
    pytest.param("CSAIL.g2o", False, id="CSAIL"),
    pytest.param("intel.g2o", False, id="intel"),
    pytest.param("M3500.g2o", False, id="M3500"),
    pytest.param("sphere2500.g2o", True, id="sphere2500"),
    pytest.param("parking-garage.g2o", True, id="parking-garage"),
    pytest.param("cubicle.g2o", True, id="cubicle", marks=pytest.mark.slow),
]

TRUE_CLOSURES = 128
FALSE_CLOSURES = 250


def gtsam_lm_final_error(path: Path, is3d: bool, graph: PoseGraph) -> float:
    """Return the final error of GTSAM's own reader and default LM, anchored like openlamp.

    CSAIL.g2o has no VERTEX lines, so GTSAM reads no values; then openlamp's chained start is used.
    """
    factors, values = gtsam.readG2o(str(path), is3d)
    if values.size() == 0:
        values = graph.values()
    first = min(graph.keys())
    pose = values.atPose3(first) if is3d else values.atPose2(first)
    factors.add(anchor_factor(first, pose))
    result = gtsam.LevenbergMarquardtOptimizer(factors, values, gtsam.LevenbergMarquardtParams()).optimize()
    return float(factors.error(result))


# ---- CSAIL ground truth and trajectory metric: thin wrappers of the library's evaluation helpers ---


def precision_recall(accepted: Iterable[int], labels: dict[int, bool]) -> tuple[float, float, int, int]:
    """Return precision, recall, true positives and false positives of the accepted loop closures."""
    score = eval_precision_recall(accepted, labels)
    return score.precision, score.recall, score.true_positives, score.false_positives


def with_information(graph: PoseGraph, change: Callable[[np.ndarray], np.ndarray]) -> PoseGraph:
    """Return a copy of ``graph`` (same nodes, edges and edge ids) with every information matrix changed."""
    return graph.with_information(change)


def positions_2d(values: gtsam.Values, keys: list[int]) -> np.ndarray:
    """Return the planar positions of ``keys``."""
    return np.array([[values.atPose2(k).x(), values.atPose2(k).y()] for k in keys])


__all__ = ["aligned_rms", "path_length", "positions_2d", "precision_recall", "with_information"]
