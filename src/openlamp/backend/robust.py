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

Incremental solves (``warm=True``) start LM from the graph's current estimates instead of a chordal
relaxation. In ``pcm+gnc`` mode they skip GNC when that LM leaves every candidate inside GNC's own
inlier threshold: such an estimate is already a fixed point of truncated least squares with every
weight one, which is what GNC would return. When some candidates end outside (closures PCM let
through that the whole graph disagrees with) the one furthest outside is rejected and LM runs
again, until all fit; when ``warm_batch_from`` or more are outside at once they are rejected
together, and those that fit the final estimate are taken back. Only past ``warm_max_prunes``
rounds of rejection does the chordal start and GNC run.
GTSAM's GNC re-runs LM to convergence at every step of its continuation (32 steps, 10 s on a
425-node base-station graph whose warm LM takes 14 ms), so this is what lets a robot and the base
station re-solve after every loop closure. A cold solve (``warm=False``) is the full GNC.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.backend.deep_stack import deep_stack
from openlamp.backend.factors import build_problem, edge_factor
from openlamp.backend.initialization import chordal_initialization
from openlamp.backend.marginals import CliqueMarginals
from openlamp.backend.pcm import CANDIDATE_KINDS, PcmConfig, PcmResult, run_pcm
from openlamp.backend.solvers import Progress, SolverConfig, SolveResult, lm_params, run_lm
from openlamp.core.geometry import FloatArray
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.core.noise import chi2_quantile
from openlamp.errors import SolverError

log = logging.getLogger(__name__)

RobustMode = Literal["none", "pcm", "gnc", "pcm+gnc"]
ROBUST_MODES: tuple[RobustMode, ...] = ("none", "pcm", "gnc", "pcm+gnc")


class GncConfig(BaseModel):
    """Settings of GTSAM's GNC: truncated least squares with the chi-square inlier threshold."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    loss: Literal["tls", "gm"] = "tls"
    """GNC's robust loss: truncated least squares (tls) or Geman-McClure (gm)."""
    inlier_probability: float = Field(0.99, gt=0.5, lt=1.0)
    """The chi-square probability whose quantile is a candidate's inlier threshold."""
    weight_threshold: float = Field(0.5, gt=0.0, lt=1.0)
    """A candidate whose final GNC weight is below this is rejected."""


class RobustConfig(BaseModel):
    """Settings of the robust back-end: the mode and its parts."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: RobustMode = "pcm+gnc"
    """Outlier rejection of loop closures: none, pcm, gnc or pcm+gnc (PCM first, then GNC)."""
    pcm: PcmConfig = Field(default_factory=PcmConfig)
    """The pairwise consistency check (PCM) of the loop closures."""
    gnc: GncConfig = Field(default_factory=GncConfig)
    """GTSAM's graduated non-convexity over the closures PCM kept."""
    solver: SolverConfig = Field(default_factory=SolverConfig)
    """The batch solver (Levenberg-Marquardt) and where it starts."""
    warm_max_prunes: int = Field(10, ge=0, le=1_000_000)
    """A warm ``pcm+gnc`` solve prunes at most this many times (then runs GNC instead)."""
    warm_batch_from: int = Field(5, ge=2, le=1_000_000)
    """When this many candidates fail a warm solve's tests at once, they are pruned together."""

    @property
    def uses_pcm(self) -> bool:
        """Whether the mode runs PCM (and so can take a decision made by a kept one)."""
        return self.mode in ("pcm", "pcm+gnc")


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


@deep_stack
def robust_optimize(
    graph: PoseGraph,
    config: RobustConfig | None = None,
    progress: Progress | None = None,
    warm: bool = False,
    held: Mapping[int, str] | None = None,
    settled: Collection[int] = (),
    recheck: bool = False,
    doubtful: Collection[int] = (),
    pcm: PcmResult | None = None,
) -> RobustResult:
    """Reject false loop closures of ``graph`` by the configured mode and optimise the rest.

    ``warm`` starts from the graph's current estimates and skips GNC when it would change nothing
    (see the module docstring); the result then says ``mode="<mode>, warm"``. ``held`` are edge ids
    an earlier GNC rejected, with its reasons: a warm solve keeps them out (and rejected) instead of
    running GNC again to reject them again; a cold solve judges them afresh. ``settled`` are
    candidates an earlier solve accepted: a warm solve checks only their residual. ``recheck``
    lets a warm solve take back the held candidates that fit the estimate it found without them.
    ``doubtful`` are edge ids of kinds otherwise trusted (a robot's gate prior) that are judged like
    candidates by GNC and the warm tests (PCM does not test them). ``pcm`` is a PCM decision already
    made over this graph's candidates (an incremental ``PairwiseConsistency`` the caller keeps);
    without it PCM runs afresh.
    """
    config = config or RobustConfig()
    start = time.perf_counter()
    doubt = set(doubtful)
    candidates = [i for i, e in enumerate(graph.edges) if e.kind in CANDIDATE_KINDS or i in doubt]
    trusted = [i for i, e in enumerate(graph.edges) if e.kind not in CANDIDATE_KINDS and i not in doubt]
    rejected: dict[int, str] = {}
    pcm_result: PcmResult | None = None
    kept = list(candidates)
    if config.uses_pcm:
        pcm_result = pcm if pcm is not None else run_pcm(graph, config.pcm)
        rejected.update(pcm_result.rejected)
        kept = [i for i in candidates if i not in pcm_result.rejected]
        log.info("pcm kept %d of %d candidates", len(kept), len(candidates))
    used = sorted(trusted + kept)
    if warm and config.mode in ("pcm", "pcm+gnc", "none"):
        held = {i: why for i, why in (held or {}).items() if i in kept}
        warm_used = [i for i in used if i not in held]
        shortcut = warm_solve(graph, warm_used, trusted, config, progress, rejected, set(settled))
        if shortcut is not None and recheck and held:
            # A held closure that would cost less than its threshold in the estimate made without
            # it is one GNC would keep: those are taken back and the warm solve runs again.
            back = edges_that_fit(graph, list(held), shortcut[0], config)
            if back:
                held = {i: why for i, why in held.items() if i not in back}
                # What the first warm solve pruned stays out: its verdict is in ``rejected``.
                warm_used = sorted([i for i in warm_used if i not in rejected] + back)
                shortcut = warm_solve(graph, warm_used, trusted, config, progress, rejected, set(settled))
        if shortcut is not None:
            solve, weights = shortcut
            rejected.update(held)
            return RobustResult(
                solve.values,
                tuple(i for i in warm_used if i not in rejected),
                rejected,
                solve,
                f"{config.mode}, warm",
                pcm_result,
                weights,
                time.perf_counter() - start,
            )
    if config.mode in ("gnc", "pcm+gnc"):
        # GNC starts from the trusted edges alone for 'gnc' (the outliers would spoil a chordal
        # start), and from the PCM-accepted set for 'pcm+gnc'.
        init_edges = trusted if config.mode == "gnc" else used
        initial = _initial(graph, init_edges, config.solver)
        # GNC keeps doubtful edges as known inliers: with a wrong gate prior and the closures that
        # contradict it, its continuation can give up every one of them (only the warm tests,
        # which prune one at a time, judge them).
        solve, weights = gnc_solve(graph, used, sorted(set(trusted) | doubt), initial, config, progress)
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


def held_verdicts(rejected: Mapping[int, str]) -> dict[int, str]:
    """The rejections a later warm solve keeps (``held``): GNC's and the warm tests', not PCM's.

    PCM's verdicts are not held, because PCM runs afresh in every solve anyway.
    """
    return {edge_id: why for edge_id, why in rejected.items() if why.startswith("gnc")}


_SOLE_LEVERAGE = 1.0 - 1e-6
"""A direction whose leverage is above this is fixed by the one measurement alone."""


@functools.lru_cache(maxsize=64)
def tls_limit(probability: float, dim: int) -> float:
    """GNC's inlier threshold on a factor's error: half the chi-square quantile (GTSAM's 0.5 error)."""
    return 0.5 * chi2_quantile(probability, dim)


def warm_solve(
    graph: PoseGraph,
    used: list[int],
    trusted: list[int],
    config: RobustConfig,
    progress: Progress | None,
    rejected: dict[int, str],
    settled: Collection[int] = (),
) -> tuple[SolveResult, dict[int, float]] | None:
    """LM over ``used`` from the current estimates, pruning candidates GNC would reject.

    In ``pcm+gnc`` mode a candidate is pruned (into ``rejected``) when it ends outside GNC's
    inlier threshold, or when leaving it out would lower the least-squares cost by more than that
    threshold (GNC's truncated cost would then rather call it an outlier, even if the rest of the
    graph bent to make its own residual small). The worst is pruned first and LM runs again from
    where it stopped, because dropping the worst often brings the rest back; when
    ``warm_batch_from`` or more fail at once they are pruned together. Beyond ``warm_max_prunes``
    rounds of pruning it gives up (None) and the caller runs GNC. Once nothing more is pruned,
    the pruned candidates that fit the final estimate (``edges_that_fit``) are taken back, once each, and
    the loop goes on. Candidates in ``settled``
    (accepted by an earlier solve) skip the leave-one-out test, which needs marginal covariances.
    """
    check = config.mode == "pcm+gnc"
    trusted_set = set(trusted)
    kept = list(used)
    values = graph.values()
    pruned: dict[int, str] = {}
    taken_back: set[int] = set()
    rounds = 0
    while True:
        try:
            solve = run_lm(build_problem(graph, kept, values), config.solver, progress)
        except SolverError:
            return None
        if not check:
            return solve, {}
        scored = _score_candidates(solve, trusted_set, settled, config)
        if scored is None:
            return None
        outside, fresh, weights = scored
        failing = sorted(outside, key=lambda f: (-f[0], f[1]))
        if not failing and fresh:
            failing = leave_one_out(solve, fresh)
        if not failing:
            # Worst-first can prune a good candidate that the real outlier had pulled (the closure
            # nearest a wrong gate prior): those that fit the final estimate are taken back, once.
            back = edges_that_fit(graph, [i for i in pruned if i not in taken_back], solve, config)
            if not back:
                rejected.update(pruned)
                return solve, weights
            _take_back(back, pruned, taken_back, kept)
            values = solve.values
            continue
        if rounds >= config.warm_max_prunes:
            return None
        rounds += 1
        # One outlier drags its neighbours out with it, so a few failures go one at a time. Many at
        # once (a full solve of a large graph, where 1 % of true closures fall outside a 99 %
        # threshold by chance) go together: one LM per candidate there was a minute at 50 000
        # poses, and the take-back above returns those that fit once the rest is gone.
        for _, owner, why in failing if len(failing) >= config.warm_batch_from else failing[:1]:
            pruned[owner] = why
            kept.remove(owner)
        values = solve.values


def _take_back(back: list[int], pruned: dict[int, str], taken_back: set[int], kept: list[int]) -> None:
    """Return pruned candidates to the solve (``kept`` stays sorted); each is taken back once only."""
    taken_back.update(back)
    for edge_id in back:
        del pruned[edge_id]
    kept[:] = sorted(kept + back)


def _score_candidates(
    solve: SolveResult, trusted: set[int], settled: Collection[int], config: RobustConfig
) -> tuple[list[tuple[float, int, str]], list[tuple[int, int, float]], dict[int, float]] | None:
    """Each candidate's residual against GNC's inlier threshold after a warm solve.

    Returns the candidates outside it (error / limit, edge id, why), those not settled yet (factor
    index, edge id, limit) for the leave-one-out test, and a weight of 1 for every candidate; None
    when an error is not finite.
    """
    outside: list[tuple[float, int, str]] = []
    fresh: list[tuple[int, int, float]] = []
    weights: dict[int, float] = {}
    for index, owner in enumerate(solve.problem.edge_of_factor):
        if owner < 0 or owner in trusted:
            continue
        factor = solve.problem.factors.at(index)
        limit = tls_limit(config.gnc.inlier_probability, factor.dim())
        error = float(factor.error(solve.values))
        if not np.isfinite(error):
            return None
        if error > limit:
            why = f"gnc threshold: error {error:.1f} above {limit:.1f} after a warm solve"
            outside.append((error / limit, owner, why))
        if owner not in settled:
            fresh.append((index, owner, limit))
        weights[owner] = 1.0
    return outside, fresh, weights


def edges_that_fit(
    graph: PoseGraph, edge_ids: list[int], solve: SolveResult, config: RobustConfig
) -> list[int]:
    """The edges (not in ``solve``) that adding to it would cost less than GNC's inlier threshold.

    A closure that corrects drift has a large residual, but the drift is uncertain too
    (``addition_costs``). TLS keeps a closure whose cost is below its threshold.
    """
    probability = config.gnc.inlier_probability
    costs = addition_costs(graph, edge_ids, solve)
    return [i for i, (cost, dim) in costs.items() if cost <= tls_limit(probability, dim)]


def addition_costs(
    graph: PoseGraph, edge_ids: Sequence[int], solve: SolveResult
) -> dict[int, tuple[float, int]]:
    """What adding each edge (not in ``solve``) would raise its least-squares cost by, with its dimension.

    Adding measurement c raises the cost by 0.5 b'(I + A P A')^-1 b, with b its whitened residual
    and A its whitened Jacobian at the estimate, and P the joint marginal covariance of its
    variables. Edges with a variable the solve does not have are left out.

    The problem is eliminated with each asked edge in it at a negligible weight (``_FAINT``), so
    that its variables meet in one clique (``CliqueMarginals`` answers at once); otherwise GTSAM
    walks the tree between them, which took about a second per edge at 50 000 poses.
    """
    dim = graph.pose_dim or 3
    asked = [
        (edge_id, factor)
        for edge_id, factor in ((i, edge_factor(graph.edge(i), dim)) for i in edge_ids)
        if all(solve.values.exists(k) for k in factor.keys())
    ]
    if not asked:
        return {}
    augmented = gtsam.NonlinearFactorGraph()
    augmented.push_back(solve.problem.factors)
    for edge_id, _ in asked:
        edge = graph.edge(edge_id)
        augmented.add(edge_factor(replace(edge, information=np.asarray(edge.information) * _FAINT), dim))
    try:
        joint = CliqueMarginals(augmented, solve.values).joint
    except SolverError:
        return {}
    costs = {}
    for edge_id, factor in asked:
        H, b = _leverage(joint, factor, solve.values)
        costs[edge_id] = (0.5 * float(b @ np.linalg.solve(np.eye(len(b)) + H, b)), int(factor.dim()))
    return costs


_FAINT = 1e-12
"""The weight of an asked edge in ``edges_that_fit``'s elimination: it joins its variables in one clique
and moves their covariance by about this share, far below what the test can tell."""


JointCovariance = Callable[[list[int]], FloatArray]
"""The joint marginal covariance of some variables of a solved problem, in the order given."""


def joint_covariances(solve: SolveResult) -> JointCovariance:
    """Joint marginal covariances of ``solve``'s variables, swept from its Bayes tree where asked."""
    return CliqueMarginals(solve.problem.factors, solve.values).joint


def _leverage(
    joint: JointCovariance, factor: gtsam.NonlinearFactor, values: gtsam.Values
) -> tuple[FloatArray, FloatArray]:
    """A factor's leverage A P A' (symmetric) and whitened residual b at ``values``.

    A is its whitened Jacobian and P the joint marginal covariance of its variables.
    """
    A, b = factor.linearize(values).jacobian()
    H = A @ joint([int(k) for k in factor.keys()]) @ A.T
    return 0.5 * (H + H.T), np.asarray(b, dtype=float)


def leave_one_out(solve: SolveResult, fresh: list[tuple[int, int, float]]) -> list[tuple[float, int, str]]:
    """The candidates whose removal would lower the cost beyond their threshold, worst first.

    Each comes as (gain over its threshold, edge id, why).

    Deleting measurement c from a least-squares problem lowers the cost by 0.5 e'(I - H)^-1 e, with
    e its whitened residual and H = A P A' its leverage (A its whitened Jacobian, P the joint
    marginal covariance of its variables): a closure the graph had to bend for has a small e and a
    leverage near one.
    """
    try:
        joint = joint_covariances(solve)
    except SolverError:
        return []
    failing: list[tuple[float, int, str]] = []
    for index, owner, limit in fresh:
        H, b = _leverage(joint, solve.problem.factors.at(index), solve.values)
        leverage, axes = np.linalg.eigh(H)
        # Where the leverage is one the measurement alone fixes that direction (the only sighting of
        # a landmark): leaving it out frees the direction and costs nothing there, and the formula's
        # 0 / 0 would be noise.
        free = leverage < _SOLE_LEVERAGE
        projected = axes[:, free].T @ b
        gain = 0.5 * float(np.sum(projected**2 / (1.0 - leverage[free])))
        if gain > limit:
            why = f"gnc threshold: leaving it out lowers the cost by {gain:.1f}, above {limit:.1f}"
            failing.append((gain / limit, owner, why))
    return sorted(failing, key=lambda f: (-f[0], f[1]))


def _initial(graph: PoseGraph, edge_ids: list[int], solver: SolverConfig) -> gtsam.Values:
    if solver.init == "chordal" and graph.pose_dim is not None:
        return chordal_initialization(graph, edge_ids)
    return graph.values()


@deep_stack
def gnc_solve(
    graph: PoseGraph,
    used: list[int],
    trusted: list[int],
    initial: gtsam.Values,
    config: RobustConfig,
    progress: Progress | None,
) -> tuple[SolveResult, dict[int, float]]:
    """GTSAM's GNC over the edges ``used`` from ``initial``, the ``trusted`` ones known inliers; the
    solve and the final GNC weight of every other edge (1 kept, 0 rejected)."""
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
