"""Helpers shared by the back-end tests: real-data tables, ground-truth labels, graph copies, metrics."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import gtsam
import numpy as np
import pytest

from openlamp.backend.factors import anchor_factor
from openlamp.core.graph import Edge, EdgeKind, PoseGraph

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


# ---- CSAIL ground truth ---------------------------------------------------------------------------


def read_true_closures(path: Path) -> list[tuple[int, int, np.ndarray]]:
    """Return (from, to, [x, y, theta]) of every EDGE_SE2 line of the file of true loop closures."""
    closures = []
    for line in path.read_text().splitlines():
        tokens = line.split()
        if tokens and tokens[0] == "EDGE_SE2":
            closures.append((int(tokens[1]), int(tokens[2]), np.array([float(t) for t in tokens[3:6]])))
    return closures


def closure_labels(graph: PoseGraph, truth: list[tuple[int, int, np.ndarray]]) -> dict[int, bool]:
    """Label every loop closure of ``graph``: True iff the same ids and measurement are in ``truth``."""
    by_keys: dict[tuple[int, int], list[np.ndarray]] = {}
    for a, b, z in truth:
        by_keys.setdefault((a, b), []).append(z)
    labels = {}
    for edge_id in graph.edge_ids(EdgeKind.LOOP_CLOSURE):
        edge = graph.edge(edge_id)
        meas = edge.measurement
        xyt = np.array([meas.x(), meas.y(), meas.theta()])  # type: ignore[union-attr]
        labels[edge_id] = any(
            np.allclose(xyt, z, rtol=0.0, atol=1e-6)
            for z in by_keys.get(edge.keys, [])  # type: ignore[arg-type]
        )
    return labels


def precision_recall(accepted: Iterable[int], labels: dict[int, bool]) -> tuple[float, float, int, int]:
    """Return precision, recall, true positives and false positives of the accepted loop closures."""
    kept = set(accepted) & set(labels)
    tp = sum(1 for i in kept if labels[i])
    fp = len(kept) - tp
    positives = sum(labels.values())
    precision = tp / len(kept) if kept else 1.0
    return precision, tp / positives, tp, fp


def with_information(graph: PoseGraph, change: Callable[[np.ndarray], np.ndarray]) -> PoseGraph:
    """Return a copy of ``graph`` (same nodes, edges and edge ids) with every information matrix changed."""
    copy = PoseGraph()
    for node in graph.nodes():
        copy.add_node(node.key, node.estimate, node.stamp)
    for edge in graph.edges:
        copy.add_edge(
            Edge(edge.kind, edge.keys, edge.measurement, change(edge.information), edge.index, edge.stamp)
        )
    return copy


# ---- trajectory metric ----------------------------------------------------------------------------


def positions_2d(values: gtsam.Values, keys: list[int]) -> np.ndarray:
    return np.array([[values.atPose2(k).x(), values.atPose2(k).y()] for k in keys])


def path_length(points: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def aligned_rms(points: np.ndarray, reference: np.ndarray) -> float:
    """Return the RMS position difference after the best rigid 2D alignment (Kabsch, no scale)."""
    p = points - points.mean(axis=0)
    q = reference - reference.mean(axis=0)
    u, _, vt = np.linalg.svd(p.T @ q)
    fix = np.diag([1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    rotation = (u @ fix @ vt).T
    return float(np.sqrt(np.mean(np.sum((p @ rotation.T - q) ** 2, axis=1))))
