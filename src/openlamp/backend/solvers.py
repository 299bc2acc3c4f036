"""Solvers through GTSAM: batch Levenberg-Marquardt and incremental iSAM2."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.backend.deep_stack import deep_stack
from openlamp.backend.factors import Problem, anchor_factor, build_problem, edge_factor
from openlamp.backend.initialization import chordal_initialization
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.errors import SolverError

log = logging.getLogger(__name__)

Progress = Callable[[int, float, float], None]
"""Called after every iteration with (iteration, error before, error after)."""

InitKind = Literal["given", "chordal"]


class SolverConfig(BaseModel):
    """Settings of the batch solver; the tolerances are GTSAM's defaults unless set."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_iterations: int = Field(100, ge=1, le=1_000_000)
    """Levenberg-Marquardt iterations at most per solve."""
    relative_error_tol: float = Field(1e-5, gt=0, le=1.0)
    """A solve stops when an iteration lowers the error by less than this share of it."""
    absolute_error_tol: float = Field(1e-5, ge=0, le=1e12)
    """A solve stops when an iteration lowers the error by less than this."""
    init: InitKind = "chordal"
    """'given' starts from the graph's estimates; 'chordal' from a chordal relaxation (robust)."""


@dataclass(frozen=True)
class SolveResult:
    """What a solve produced: the estimates and how the error went."""

    values: gtsam.Values
    initial_error: float
    final_error: float
    iterations: int
    time_s: float
    problem: Problem


def lm_params(config: SolverConfig, progress: Progress | None = None) -> gtsam.LevenbergMarquardtParams:
    """Return GTSAM LM parameters for ``config``, with the progress callback as iteration hook."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    params.setRelativeErrorTol(config.relative_error_tol)
    params.setAbsoluteErrorTol(config.absolute_error_tol)
    if progress is not None:
        params.iterationHook = progress  # type: ignore[assignment]
    return params


@deep_stack
def optimize_lm(
    graph: PoseGraph,
    edge_ids: Sequence[int] | None = None,
    config: SolverConfig | None = None,
    initial: gtsam.Values | None = None,
    progress: Progress | None = None,
) -> SolveResult:
    """Optimise the chosen edges with Levenberg-Marquardt from the configured start."""
    config = config or SolverConfig()
    start = time.perf_counter()
    if initial is None and config.init == "chordal" and graph.pose_dim is not None:
        initial = chordal_initialization(graph, edge_ids)
    problem = build_problem(graph, edge_ids, initial)
    result = run_lm(problem, config, progress)
    return SolveResult(
        result.values,
        result.initial_error,
        result.final_error,
        result.iterations,
        time.perf_counter() - start,
        problem,
    )


@deep_stack
def run_lm(
    problem: Problem, config: SolverConfig | None = None, progress: Progress | None = None
) -> SolveResult:
    """Run GTSAM's LM on a built problem and check that the result is finite."""
    config = config or SolverConfig()
    start = time.perf_counter()
    initial_error = float(problem.factors.error(problem.initial))
    optimizer = gtsam.LevenbergMarquardtOptimizer(
        problem.factors, problem.initial, lm_params(config, progress)
    )
    try:
        values = optimizer.optimize()
    except RuntimeError as err:
        raise SolverError(f"Levenberg-Marquardt failed: {err}") from None
    final_error = float(problem.factors.error(values))
    if not np.isfinite(final_error):
        raise SolverError("Levenberg-Marquardt produced a non-finite error")
    log.debug("LM: error %.6g -> %.6g in %d iterations", initial_error, final_error, optimizer.iterations())
    return SolveResult(
        values, initial_error, final_error, int(optimizer.iterations()), time.perf_counter() - start, problem
    )


class IncrementalSolver:
    """iSAM2 over a PoseGraph: feed it the edges and nodes added since the last update."""

    def __init__(
        self, graph: PoseGraph, relinearize_threshold: float = 0.01, relinearize_skip: int = 1
    ) -> None:
        params = gtsam.ISAM2Params()
        # QR is slower than Cholesky but survives the nearly singular information matrices of real
        # graphs (CSAIL's odometry), where Cholesky declares the system indeterminate.
        params.setFactorization("QR")
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = relinearize_skip
        self._isam = gtsam.ISAM2(params)
        self._graph = graph
        self._known: set[int] = set()
        self._next_edge = 0
        self._anchored = False
        self.updates = 0

    @deep_stack
    def update(self, extra_iterations: int = 0) -> gtsam.Values:
        """Add every edge the graph gained since the last call (with new nodes) and return estimates."""
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        edges = self._graph.edges
        for edge_id in range(self._next_edge, len(edges)):
            edge = edges[edge_id]
            for key in edge.keys:
                if key not in self._known:
                    self._insert(values, key)
            factors.add(edge_factor(edge, self._graph.pose_dim or 3))
        self._next_edge = len(edges)
        if not self._anchored and self._known:
            # One anchor on the first pose fixes the gauge unless the data has an absolute factor.
            if not any(e.kind == EdgeKind.PRIOR for e in edges):
                first = next(k for k in self._graph.keys() if k in self._known)
                factors.add(anchor_factor(first, self._graph.estimate(first)))  # type: ignore[arg-type]
            self._anchored = True
        try:
            self._isam.update(factors, values)
            for _ in range(extra_iterations):
                self._isam.update()
        except RuntimeError as err:
            raise SolverError(f"iSAM2 update failed: {err}") from None
        self.updates += 1
        return self._isam.calculateEstimate()

    def _insert(self, values: gtsam.Values, key: int) -> None:
        est = self._graph.estimate(key)
        if isinstance(est, gtsam.Pose2 | gtsam.Pose3):
            values.insert(key, est)
        else:
            values.insert(key, np.asarray(est, dtype=float))
        self._known.add(key)

    @deep_stack
    def error(self, values: gtsam.Values | None = None) -> float:
        """Return the graph error of all factors fed so far at ``values`` (the current estimate)."""
        est = self._isam.calculateEstimate() if values is None else values
        return float(self._isam.getFactorsUnsafe().error(est))
