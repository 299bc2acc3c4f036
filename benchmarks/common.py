"""Shared helpers of the benchmarks: where the data is, tables, timing, labelled CSAIL graphs."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import gtsam
import numpy as np
from rich.console import Console
from rich.table import Table

from openlamp.core.geometry import translation_of
from openlamp.core.graph import Edge, EdgeKind, PoseGraph

T = TypeVar("T")
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
console = Console(width=170)


def require_data() -> Path:
    """Return the shared data folder or exit with a clear message."""
    if not DATA.is_dir():
        console.print(f"[red]the benchmarks need the shared data folder at {DATA.resolve()}[/]")
        sys.exit(2)
    return DATA


def timed(fn: Callable[..., T], *args: Any, **kwargs: Any) -> tuple[T, float]:
    """Return ``fn(*args, **kwargs)`` and the seconds it took."""
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def table(title: str, columns: list[str], rows: list[list[str]]) -> None:
    """Print a rich table."""
    out = Table(title=title)
    for col in columns:
        out.add_column(col)
    for row in rows:
        out.add_row(*row)
    console.print(out)


def uniform_information_copy(graph: PoseGraph, value: float) -> PoseGraph:
    """Return a copy of ``graph`` whose every information matrix is ``value * I`` (uncalibrated)."""
    copy = PoseGraph()
    for node in graph.nodes():
        copy.add_node(node.key, node.estimate, node.stamp)
    for e in graph.edges:
        info = np.eye(e.information.shape[0]) * value
        copy.add_edge(Edge(e.kind, e.keys, e.measurement, info, e.index, e.stamp, e.source))
    return copy


def true_loop_closures(graph: PoseGraph, truth_file: Path) -> set[int]:
    """Return the ids of loop closures that also appear (same ids, same measurement) in ``truth_file``."""
    truth: dict[tuple[int, int], list[float]] = {}
    for line in truth_file.read_text().splitlines():
        tokens = line.split()
        if tokens and tokens[0].startswith("EDGE"):
            truth.setdefault((int(tokens[1]), int(tokens[2])), []).append(float(tokens[3]))
    out = set()
    for edge_id in graph.edge_ids(EdgeKind.LOOP_CLOSURE):
        edge = graph.edge(edge_id)
        x = float(translation_of(edge.measurement)[0])  # type: ignore[arg-type]
        if any(abs(x - t) < 1e-6 for t in truth.get((edge.keys[0], edge.keys[1]), [])):
            out.add(edge_id)
    return out


def precision_recall(accepted: set[int], candidates: list[int], truth: set[int]) -> tuple[float, float, int]:
    """Return precision, recall and the number of false accepted closures."""
    acc = set(accepted) & set(candidates)
    tp = len(acc & truth)
    fp = len(acc - truth)
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / len(truth) if truth else 1.0
    return precision, recall, fp


def positions(values: gtsam.Values, keys: list[int], dim: int) -> np.ndarray:
    """Return the positions of ``keys`` in ``values`` (poses of dimension ``dim``) as rows."""
    get = values.atPose2 if dim == 2 else values.atPose3
    return np.array([translation_of(get(k)) for k in keys])


def trajectory_deviation(values_a: gtsam.Values, values_b: gtsam.Values, keys: list[int], dim: int) -> float:
    """RMS position difference after a rigid alignment, as a fraction of the path length of ``b``."""
    a, b = positions(values_a, keys, dim), positions(values_b, keys, dim)
    ca, cb = a.mean(0), b.mean(0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.ones(3)
    d[-1] = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = (vt.T * d) @ u.T
    rmse = float(np.sqrt(np.mean(np.sum(((a - ca) @ rot.T - (b - cb)) ** 2, axis=1))))
    length = float(np.sum(np.linalg.norm(np.diff(b, axis=0), axis=1)))
    return rmse / length
