"""The robust back-end: reject false loop closures, then optimise what is left.

Modes:

``none``
    every edge is trusted.
``pcm``
    pairwise consistency maximisation (``pcm.py``) picks the loop closures; LM optimises them from
    a chordal start over the accepted edges.
``gnc``
    GTSAM's graduated non-convexity (``GncLMOptimizer``, truncated least squares) with odometry,
    priors and anchors as known inliers: the configuration of LAMP 2.0 and Kimera-RPGO, kept as
    the baseline.
``pcm+gnc`` (default)
    PCM first, then GNC over the survivors, which catches the rare false closure that is
    consistent with a whole group.

Every rejected candidate keeps the reason it was rejected.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.backend.factors import build_problem
from openlamp.backend.initialization import chordal_initialization
from openlamp.backend.pcm import CANDIDATE_KINDS, PcmConfig, PcmResult, run_pcm
from openlamp.backend.solvers import Progress, SolverConfig, SolveResult, lm_params, run_lm
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.errors import SolverError

log = logging.getLogger(__name__)

RobustMode = Literal["none", "pcm", "gnc", "pcm+gnc"]
ROBUST_MODES: tuple[RobustMode, ...] = ("none", "pcm", "gnc", "pcm+gnc")


class GncConfig(BaseModel):
    """Settings of GTSAM's GNC: truncated least squares with the chi-square inlier threshold."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    loss: Literal["tls", "gm"] = "tls"
    inlier_probability: float = Field(0.99, gt=0.5, lt=1.0)
    weight_threshold: float = Field(0.5, gt=0.0, lt=1.0)
    """A candidate whose final GNC weight is below this is rejected."""


class RobustConfig(BaseModel):
    """Settings of the robust back-end: the mode and its parts."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: RobustMode = "pcm+gnc"
    pcm: PcmConfig = Field(default_factory=PcmConfig)
    gnc: GncConfig = Field(default_factory=GncConfig)
    solver: SolverConfig = Field(default_factory=SolverConfig)


@dataclass(frozen=True)
class RobustResult:
    """The optimised estimates, which edges were used, and why the others were rejected."""

    values: gtsam.Values
    accepted: tuple[int, ...]
    rejected: dict[int, str]
    solve: SolveResult
    mode: str
    pcm: PcmResult | None = None
    gnc_weights: dict[int, float] = field(default_factory=dict)
    time_s: float = 0.0

    def candidate_counts(self, graph: PoseGraph, kind: EdgeKind = EdgeKind.LOOP_CLOSURE) -> dict[str, int]:
        """Return ``{total, accepted, rejected}`` for the candidates of one kind."""
        ids = graph.edge_ids(kind)
        rejected = sum(1 for i in ids if i in self.rejected)
        return {"total": len(ids), "accepted": len(ids) - rejected, "rejected": rejected}


def robust_optimize(
    graph: PoseGraph, config: RobustConfig | None = None, progress: Progress | None = None
) -> RobustResult:
    """Reject false loop closures of ``graph`` by the configured mode and optimise the rest."""
    config = config or RobustConfig()
    start = time.perf_counter()
    candidates = [i for i, e in enumerate(graph.edges) if e.kind in CANDIDATE_KINDS]
    trusted = [i for i, e in enumerate(graph.edges) if e.kind not in CANDIDATE_KINDS]
    rejected: dict[int, str] = {}
    pcm_result: PcmResult | None = None
    kept = list(candidates)
    if config.mode in ("pcm", "pcm+gnc"):
        pcm_result = run_pcm(graph, config.pcm)
        rejected.update(pcm_result.rejected)
        kept = [i for i in candidates if i not in pcm_result.rejected]
        log.info("pcm kept %d of %d candidates", len(kept), len(candidates))
    used = sorted(trusted + kept)
    if config.mode in ("gnc", "pcm+gnc"):
        # GNC starts from the trusted edges alone for 'gnc' (the outliers would spoil a chordal
        # start), and from the PCM-accepted set for 'pcm+gnc'.
        init_edges = trusted if config.mode == "gnc" else used
        initial = _initial(graph, init_edges, config.solver)
        solve, weights = _gnc(graph, used, trusted, initial, config, progress)
        gnc_initial_error = solve.initial_error
        for edge_id, weight in weights.items():
            if weight < config.gnc.weight_threshold:
                rejected[edge_id] = f"gnc: final weight {weight:.2f} (below {config.gnc.weight_threshold})"
        accepted = tuple(i for i in used if i not in rejected)
        # TLS leaves inlier weights just below one; a last LM over the accepted set is the optimum.
        solve = run_lm(build_problem(graph, accepted, solve.values), config.solver, progress)
        solve = SolveResult(
            solve.values, gnc_initial_error, solve.final_error, solve.iterations, solve.time_s, solve.problem
        )
    else:
        weights = {}
        initial = _initial(graph, used, config.solver)
        problem = build_problem(graph, used, initial)
        solve = run_lm(problem, config.solver, progress)
        accepted = tuple(used)
    return RobustResult(
        solve.values, accepted, rejected, solve, config.mode, pcm_result, weights, time.perf_counter() - start
    )


def _initial(graph: PoseGraph, edge_ids: list[int], solver: SolverConfig) -> gtsam.Values:
    if solver.init == "chordal" and graph.pose_dim is not None:
        return chordal_initialization(graph, edge_ids)
    return graph.values()


def _gnc(
    graph: PoseGraph,
    used: list[int],
    trusted: list[int],
    initial: gtsam.Values,
    config: RobustConfig,
    progress: Progress | None,
) -> tuple[SolveResult, dict[int, float]]:
    start = time.perf_counter()
    problem = build_problem(graph, used, initial)
    trusted_set = set(trusted)
    known = [i for i, owner in enumerate(problem.edge_of_factor) if owner < 0 or owner in trusted_set]
    params = gtsam.GncLMParams(lm_params(config.solver, progress))
    params.setLossType(gtsam.GncLossType.TLS if config.gnc.loss == "tls" else gtsam.GncLossType.GM)
    params.setKnownInliers(known)
    initial_error = float(problem.factors.error(initial))
    try:
        optimizer = gtsam.GncLMOptimizer(problem.factors, initial, params)
        optimizer.setInlierCostThresholdsAtProbability(config.gnc.inlier_probability)
        values = optimizer.optimize()
    except RuntimeError as err:
        raise SolverError(f"GNC failed: {err}") from None
    weights_vec = np.asarray(optimizer.getWeights(), dtype=float)
    weights = {
        owner: float(weights_vec[i])
        for i, owner in enumerate(problem.edge_of_factor)
        if owner >= 0 and owner not in trusted_set
    }
    final_error = float(problem.factors.error(values))
    solve = SolveResult(values, initial_error, final_error, 0, time.perf_counter() - start, problem)
    return solve, weights
