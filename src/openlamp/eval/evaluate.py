"""``lamp evaluate`` without the files: anchor a run to its survey and measure it, node by node.

``evaluate`` takes a loaded run (a ``Session``), the surveyed landmarks and fixes, and optionally
true trajectories; it returns an ``Evaluation`` holding the corrected graph, the error of every
node, the k-fold hold-out, the placement advice and the summary that ``EVAL/summary.json`` holds.
Writing it all out (trajectories, map, figures, report) is ``openlamp.runs.evaluation_outputs``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from openlamp.backend.factors import build_problem
from openlamp.backend.solvers import SolverConfig, run_lm
from openlamp.core.geometry import FloatArray
from openlamp.core.graph import Edge, EdgeKind
from openlamp.core.keys import format_key
from openlamp.core.records import RobotFix, Session, SurveyedLandmark, Trajectory
from openlamp.errors import DataError, SolverError
from openlamp.eval.anchoring import (
    Advice,
    AnchorConfig,
    Anchored,
    Anchors,
    KFold,
    RobotErrors,
    anchor,
    anchor_residuals,
    error_stats,
    kfold,
    make_anchors,
    placement_advice,
    robot_errors,
    robot_of_key,
)
from openlamp.eval.truth_scores import truth_at

DEAD_RECKONING = frozenset({EdgeKind.ODOMETRY, EdgeKind.PRIOR, EdgeKind.ATTITUDE, EdgeKind.LANDMARK})
"""What ``--odometry-only`` keeps: the robots' own odometry, their gate priors and attitude, and the
landmark sightings (the survey needs them); no loop closure, UWB range or in-mission fix."""


def reduced(session: Session, drop: Callable[[Edge], bool]) -> Session:
    """The same run with the edges ``drop`` picks left out, re-solved from the run's estimates."""
    out = copy.copy(session)
    out.rejected = set(session.rejected) | {i for i, e in enumerate(session.graph.edges) if drop(e)}
    graph = copy.deepcopy(session.graph)
    problem = build_problem(graph, out.accepted_edges())
    try:
        result = run_lm(problem, SolverConfig(max_iterations=100))
    except SolverError as err:
        raise DataError(f"the reduced run could not be solved: {err}") from None
    graph.update_estimates(result.values)
    out.graph = graph
    return out


def without_closures(session: Session) -> Session:
    """The run with every loop closure left out (``--no-closures``)."""
    return reduced(session, lambda edge: edge.kind == EdgeKind.LOOP_CLOSURE)


def odometry_only(session: Session) -> Session:
    """The run as dead reckoning (``--odometry-only``): drift as odometry alone makes it."""
    return reduced(session, lambda edge: edge.kind not in DEAD_RECKONING)


@dataclass(frozen=True)
class TruthErrors:
    """Per node: how far the original and the corrected estimate are from the true position."""

    raw_m: FloatArray
    corrected_m: FloatArray
    truth_xyz: FloatArray


@dataclass
class Evaluation:
    """Everything ``lamp evaluate`` measured."""

    session: Session
    anchors: Anchors
    anchored: Anchored
    robots: dict[str, RobotErrors]
    truth: dict[str, TruthErrors]
    kfold: KFold | None
    advice: list[Advice]
    landmarks: list[SurveyedLandmark]
    summary: dict[str, Any]


def truth_errors(errors: RobotErrors, truth: Trajectory) -> TruthErrors:
    """Original and corrected position error against a true trajectory at the node stamps."""
    true = truth_at(truth, errors.stamps)[:, :3, 3]
    raw = np.linalg.norm(errors.original[:, :3, 3] - true, axis=1)
    corrected = np.linalg.norm(errors.corrected[:, :3, 3] - true, axis=1)
    return TruthErrors(raw, corrected, true)


def _rmse(values: FloatArray) -> float | None:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if len(v) else None


def landmark_robots(session: Session, anchors: Anchors) -> dict[str, set[str]]:
    """Which robots sighted each surveyed landmark (from the landmark edges of the graph)."""
    keys_of: dict[int, str] = {a.key: a.name for a in anchors.anchors if a.kind == "landmark"}
    out: dict[str, set[str]] = {name: set() for name in keys_of.values()}
    for edge in session.graph.edges:
        if edge.kind != EdgeKind.LANDMARK:
            continue
        for key in edge.keys[1:]:
            if key in keys_of:
                out[keys_of[key]].add(robot_of_key(session, edge.keys[0]))
    return out


def evaluate(
    session: Session,
    landmarks: Sequence[SurveyedLandmark] = (),
    fixes: Sequence[RobotFix] = (),
    truth: Mapping[str, Trajectory] | None = None,
    k: int | None = None,
    advice: int = 3,
    config: AnchorConfig | None = None,
) -> Evaluation:
    """Anchor ``session`` to the survey; measure every node, the hold-out and the placement advice."""
    config = config or AnchorConfig()
    anchors = make_anchors(session, landmarks, fixes, config)
    anchored = anchor(session, anchors, config)
    robots = robot_errors(session, anchored)
    truths: dict[str, TruthErrors] = {}
    unknown_truth = []
    for name, errors in robots.items():
        reference = None if truth is None else truth.get(name)
        if reference is not None:
            truths[name] = truth_errors(errors, reference)
        elif truth is not None:
            unknown_truth.append(name)
    folds = kfold(session, anchors, k, config) if k else None
    picks = placement_advice(session, anchors, anchored, advice) if advice > 0 else []
    summary = _summary(session, anchors, anchored, robots, truths, folds, picks, unknown_truth)
    return Evaluation(session, anchors, anchored, robots, truths, folds, picks, list(landmarks), summary)


def _robot_summary(
    errors: RobotErrors, truth: TruthErrors | None, heldout: list[float] | None
) -> dict[str, Any]:
    total = errors.total_m
    entry: dict[str, Any] = {
        "nodes": len(errors.keys),
        "distance_m": float(errors.distance_m[-1]) if len(errors.keys) else 0.0,
        "raw_error_rmse_m": _rmse(total),
        "raw_error_m": error_stats(total),
        "horizontal_m": error_stats(errors.horizontal_m),
        "vertical_m": error_stats(np.abs(errors.error_xyz[:, 2])),
        "heading_deg": error_stats(np.abs(errors.heading_deg)),
    }
    if truth is not None:
        raw, corrected = _rmse(truth.raw_m), _rmse(truth.corrected_m)
        entry["raw_vs_truth_rmse_m"] = raw
        entry["corrected_vs_truth_rmse_m"] = corrected
        entry["corrected_vs_truth_fraction"] = (
            corrected / raw if raw is not None and corrected is not None and raw > 0 else None
        )
    if heldout is not None:
        entry["kfold_heldout_rmse_m"] = _rmse(np.array(heldout)) if heldout else None
    return entry


def _summary(
    session: Session,
    anchors: Anchors,
    anchored: Anchored,
    robots: dict[str, RobotErrors],
    truths: dict[str, TruthErrors],
    folds: KFold | None,
    picks: list[Advice],
    unknown_truth: list[str],
) -> dict[str, Any]:
    seen_by = landmark_robots(session, anchors)
    heldout_of: dict[str, list[float]] = {name: [] for name in robots}
    if folds is not None:
        for name, error in zip(folds.ids, folds.errors_m, strict=True):
            for robot in seen_by.get(name, ()):
                if robot in heldout_of and np.isfinite(error):
                    heldout_of[robot].append(float(error))
    out: dict[str, Any] = {"robots": {}}
    for name, errors in robots.items():
        out["robots"][name] = _robot_summary(
            errors, truths.get(name), heldout_of[name] if folds is not None else None
        )
    # Overall: every node of every robot pooled.
    pooled = RobotErrors(
        "all",
        tuple(k for e in robots.values() for k in e.keys),
        np.concatenate([e.stamps for e in robots.values()]),
        np.concatenate([e.original for e in robots.values()]),
        np.concatenate([e.corrected for e in robots.values()]),
    )
    overall = _robot_summary(
        pooled,
        TruthErrors(
            np.concatenate([truths[n].raw_m for n in truths]),
            np.concatenate([truths[n].corrected_m for n in truths]),
            np.concatenate([truths[n].truth_xyz for n in truths]),
        )
        if truths
        else None,
        None,
    )
    overall["distance_m"] = float(sum(e.distance_m[-1] for e in robots.values() if len(e.keys)))
    if folds is not None:
        overall["kfold_heldout_rmse_m"] = folds.rmse_m
    out["overall"] = overall
    residuals = anchor_residuals(anchors, anchored)
    out["anchors"] = {
        "landmarks": len(anchors.landmark_ids()),
        "fixes": len({a.name for a in anchors.anchors if a.kind == "fix"}),
        "rejected": dict(anchors.rejected),
        "residual_m": residuals,
        "residual_rms_m": _rmse(np.array(list(residuals.values()))),
    }
    out["solve"] = {
        "initial_error": anchored.initial_error,
        "final_error": anchored.final_error,
        "iterations": anchored.iterations,
    }
    if folds is not None:
        out["kfold"] = {
            "k": max(folds.fold) + 1,
            "heldout_m": {name: float(e) for name, e in zip(folds.ids, folds.errors_m, strict=True)},
            "kfold_heldout_rmse_m": folds.rmse_m,
        }
        if truths:
            out["kfold"]["fold_corrected_vs_truth_rmse_m"] = [
                _fold_truth_rmse(session, solved, truths) for solved in folds.solves
            ]
    out["advice"] = [
        {
            "robot": a.robot,
            "key": format_key(a.key),
            "x": float(a.position[0]),
            "y": float(a.position[1]),
            "z": float(a.position[2]),
            "distance_m": a.distance_m,
            "sigma_before_m": a.sigma_before_m,
            "sigma_after_m": a.sigma_after_m,
            "node_sigma_m": a.node_sigma_m,
        }
        for a in picks
    ]
    if unknown_truth:
        out["truth_missing_for"] = unknown_truth
    return out


def _fold_truth_rmse(session: Session, solved: Anchored, truths: dict[str, TruthErrors]) -> float | None:
    """RMSE against the truth of one k-fold solve (fewer anchors than the full one)."""
    errors = robot_errors(session, solved)
    parts = []
    for name, item in errors.items():
        if name in truths:
            parts.append(np.linalg.norm(item.corrected[:, :3, 3] - truths[name].truth_xyz, axis=1))
    return _rmse(np.concatenate(parts)) if parts else None


def corrected_points(xyz: FloatArray, robots: Mapping[str, RobotErrors], chunk: int = 200_000) -> FloatArray:
    """Move map points with the correction of the nearest original node (any robot).

    The map holds voxel centroids, not which scan made them; the nearest node is the one whose
    correction is closest to the scan's, since the correction varies slowly along a route.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(xyz, dtype=float)
    if not len(points) or not robots:
        return points.copy()
    original = np.concatenate([r.original for r in robots.values()])
    corrected = np.concatenate([r.corrected for r in robots.values()])
    correction = corrected @ np.linalg.inv(original)
    tree = cKDTree(original[:, :3, 3])
    out = np.empty_like(points)
    for start in range(0, len(points), chunk):
        part = points[start : start + chunk]
        _, nearest = tree.query(part)
        T = correction[nearest]
        out[start : start + chunk] = np.einsum("nij,nj->ni", T[:, :3, :3], part) + T[:, :3, 3]
    return out
