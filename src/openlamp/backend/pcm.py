"""Pairwise consistency maximisation (PCM, Mangelson et al. 2018) for loop closures and landmarks.

Each loop closure is checked against the odometry path between its ends (when both ends lie on
one trajectory), and every two loop closures of a group are checked through the cycle

    a_i --odometry--> a_k --z_q--> b_l --odometry--> b_j --z_p^-1--> a_i

which uses only each trajectory's own odometry, so it never assumes that two robots share a frame.
The largest mutually consistent set of each group (a maximum clique) is kept. Groups are pairs of
trajectories (robots) and landmarks.

Three tests decide whether a cycle is consistent:

``chi2``
    squared Mahalanobis distance of the cycle error, covariances propagated along the path,
    against a chi-square quantile. Right when the graph's covariances are honest.
``metric``
    Kimera-RPGO's test: the cycle's translation and rotation error per node under fixed bounds
    (0.05 m, 0.005 rad). Indifferent to covariances, but strict: it loses true closures.
``auto`` (default)
    the noise scale is measured from the data first. The metric test, which needs no
    covariances, finds a consistent core in each group; the median squared Mahalanobis distance
    of the core's cycles tells how large real errors are compared with what the covariances claim.
    Cycles are then accepted up to ``auto_ratio`` times that median. Scaling every information
    matrix by any factor leaves the decision unchanged, so graphs whose information values are one
    loose number are handled like graphs with honest covariances. Without a core large enough to
    measure (fewer than ``min_calibration_pairs`` pairs) it falls back to ``chi2``.

The consistency graph is incremental: ``update()`` takes only the edges the graph gained, computes
the pairs of each new closure against its group and extends the clique. The noise scale is
measured again only when a group has doubled since the last measurement.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import gtsam
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from openlamp.backend.clique import IncrementalClique
from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import format_key, is_landmark
from openlamp.core.noise import chi2_quantile

log = logging.getLogger(__name__)

TestKind = Literal["auto", "chi2", "metric"]
IndexArray = NDArray[np.intp]
CANDIDATE_KINDS = frozenset({EdgeKind.LOOP_CLOSURE, EdgeKind.LANDMARK})
_CHUNK = 20_000
_MAX_MEASURE_ROUNDS = 6


class PcmConfig(BaseModel):
    """Settings of the pairwise consistency check."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    test: TestKind = "auto"
    """The consistency test: auto (a threshold from the noise measured in the data), chi2 or metric."""
    confidence: float = Field(0.999, gt=0.5, lt=1.0)
    """Chi-square quantile of the ``chi2`` test (and of ``auto`` when it cannot measure)."""
    auto_ratio: float = Field(70.0, gt=1.0, le=1e9)
    """``auto`` accepts cycles up to this many times the core's median squared distance."""
    auto_agreement: float = Field(0.99, gt=0.5, le=1.0)
    """``auto`` also keeps a chi-square-consistent closure that agrees with this share of its clique."""
    odometry_check: bool = True
    """Also check each closure against the odometry between its two nodes, alone."""
    metric_translation_m: float = Field(0.05, gt=0, le=1000.0)
    """Kimera-RPGO's bound on the cycle's translation error per node."""
    metric_rotation_rad: float = Field(0.005, gt=0, le=3.15)
    """Kimera-RPGO's bound on the cycle's rotation error per node."""
    min_calibration_pairs: int = Field(20, ge=3, le=1_000_000)
    """``auto`` measures the noise from a consistent core of at least this many pairs, else uses chi2."""


@dataclass
class _Chain:
    """One trajectory's odometry: cumulative poses and prefix sums of transported covariances."""

    keys: list[int]
    poses: list[FloatArray]  # P_m = T_root_m
    sums: list[FloatArray]  # S_m = sum over edges up to m of Ad(P) cov Ad(P)^T
    _stacked: tuple[FloatArray, FloatArray] | None = None

    def append(self, key: int, pose: FloatArray, cov_sum: FloatArray) -> None:
        """Extend the chain by one node."""
        self.keys.append(key)
        self.poses.append(pose)
        self.sums.append(cov_sum)
        self._stacked = None

    def arrays(self) -> tuple[FloatArray, FloatArray]:
        """Return poses and sums as stacked arrays (cached until the chain grows)."""
        if self._stacked is None:
            self._stacked = (np.stack(self.poses), np.stack(self.sums))
        return self._stacked


@dataclass
class _Closure:
    """A candidate oriented from its group's first trajectory to its second."""

    edge_id: int
    chain_a: int
    pos_a: int
    chain_b: int
    pos_b: int
    z: FloatArray  # homogeneous T_a_b
    cov: FloatArray  # of z, right perturbation, GTSAM tangent order
    point: bool = False  # a point landmark sighting: only z's translation is measured


@dataclass
class _Group:
    name: str
    closures: list[_Closure] = field(default_factory=list)
    d2: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    metric_ok: FloatArray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    clique: IncrementalClique = field(default_factory=IncrementalClique)
    measured_size: int = 0
    metric_core: tuple[tuple[int, frozenset[int]], tuple[int, ...]] | None = None
    """The last metric core and what it was found for (closure count, excluded edges)."""
    _arrays: dict[str, Any] | None = None

    def arrays(self) -> dict[str, Any]:
        """Return the closures' fields as arrays (cached until the group grows)."""
        if self._arrays is None or len(self._arrays["pos_a"]) != len(self.closures):
            cl = self.closures
            self._arrays = {
                "chain_a": np.array([c.chain_a for c in cl], dtype=np.intp),
                "chain_b": np.array([c.chain_b for c in cl], dtype=np.intp),
                "pos_a": np.array([c.pos_a for c in cl], dtype=np.intp),
                "pos_b": np.array([c.pos_b for c in cl], dtype=np.intp),
                "z": np.stack([c.z for c in cl]),
                "cov": np.stack([c.cov for c in cl]),
            }
        return self._arrays


@dataclass(frozen=True)
class GroupSummary:
    """The outcome of one group: how many candidates, how many kept, and whether it is proven."""

    candidates: int
    accepted: int
    exact: bool


@dataclass(frozen=True)
class PcmResult:
    """Accepted candidate edge ids, rejected ones with their reason, and the threshold used."""

    accepted: frozenset[int]
    rejected: dict[int, str]
    groups: dict[str, GroupSummary]
    test: str
    threshold: float
    """Squared-distance threshold in force (``nan`` for the metric test)."""
    noise_scale: float
    """Median squared distance of consistent cycles over the chi-square median (1 = honest)."""


class PairwiseConsistency:
    """Incremental PCM over a PoseGraph: call ``update()`` whenever the graph has grown."""

    def __init__(self, graph: PoseGraph, config: PcmConfig | None = None) -> None:
        self.graph = graph
        self.config = config or PcmConfig()
        self._planar = (graph.pose_dim or 3) == 2
        self._k = 3 if self._planar else 6
        self._chi2 = chi2_quantile(self.config.confidence, self._k)
        self._threshold = self._chi2
        self._noise_scale = float("nan")
        self._chains: list[_Chain] = []
        self._where: dict[int, tuple[int, int]] = {}  # key -> (chain, position)
        self._groups: dict[str, _Group] = {}
        self._odometry_d2: dict[int, float] = {}
        self._odometry_metric: dict[int, bool] = {}
        self._next_edge = 0
        self._excluded: set[int] = set()

    def __getstate__(self) -> dict[str, object]:
        """Its state without the graph it last checked: a copy for a worker process need not carry the
        whole graph, since ``KeptPcm.decide`` sets ``graph`` before every ``update``."""
        state = self.__dict__.copy()
        state["graph"] = None
        return state

    # ---- public ----------------------------------------------------------------------------------
    @property
    def threshold(self) -> float:
        """Return the squared-distance threshold in force."""
        return self._threshold

    def update(self) -> PcmResult:
        """Take the edges the graph gained since the last call and return the current decision."""
        edges = self.graph.edges
        new = range(self._next_edge, len(edges))
        self._next_edge = len(edges)
        self._extend_chains([i for i in new if edges[i].kind == EdgeKind.ODOMETRY])
        fresh: dict[str, list[_Closure]] = {}
        for edge_id in new:
            edge = edges[edge_id]
            if edge.kind in CANDIDATE_KINDS and (
                isinstance(edge.measurement, gtsam.Pose2 | gtsam.Pose3) or self._is_point_sighting(edge)
            ):
                name, closure = self._prepare(edge_id, edge)
                fresh.setdefault(name, []).append(closure)
        for name, closures in fresh.items():
            self._add_to_group(self._groups.setdefault(name, _Group(name)), closures)
        if self.config.test == "auto" and any(
            len(g.closures) >= 2 * max(g.measured_size, 1) for g in self._groups.values()
        ):
            self._measure_noise()
        return self.result()

    def exclude(self, edge_id: int, excluded: bool = True) -> None:
        """Force a candidate out of (or back into) consideration, for operator decisions."""
        if excluded:
            self._excluded.add(edge_id)
        else:
            self._excluded.discard(edge_id)
        for group in self._groups.values():
            if any(c.edge_id == edge_id for c in group.closures):
                self._rebuild_clique(group)

    def result(self) -> PcmResult:
        """Return accepted and rejected candidates with reasons, per group."""
        accepted: set[int] = set()
        rejected: dict[int, str] = {}
        groups: dict[str, GroupSummary] = {}
        for group in self._groups.values():
            members = set(group.clique.best)
            for idx, closure in enumerate(group.closures):
                if idx in members:
                    accepted.add(closure.edge_id)
                else:
                    rejected[closure.edge_id] = self._reason(group, idx, members)
            groups[group.name] = GroupSummary(len(group.closures), len(members), group.clique.exact)
        threshold = float("nan") if self.config.test == "metric" else self._threshold
        return PcmResult(
            frozenset(accepted), rejected, groups, self.config.test, threshold, self._noise_scale
        )

    # ---- chains ----------------------------------------------------------------------------------
    def _extend_chains(self, odometry: Sequence[int]) -> None:
        edges = self.graph.edges
        for edge_id in sorted(odometry, key=lambda i: tuple(sorted(edges[i].keys))):
            edge = edges[edge_id]
            a, b = edge.keys
            z = np.asarray(edge.measurement.matrix(), dtype=float)  # type: ignore[union-attr]
            cov = _edge_cov(edge.information)
            if b in self._where and a not in self._where:
                a, b = b, a
                z, cov = _invert(z, cov)
            if b in self._where:
                continue  # both ends known: a second path, not part of a chain
            chain_id, pos = self._locate(a)
            chain = self._chains[chain_id]
            if pos != len(chain.keys) - 1:
                continue  # a branch: keep chains simple (its far end starts its own chain later)
            pose = chain.poses[-1] @ z
            ad = lie.adjoint(pose)
            chain.append(b, pose, chain.sums[-1] + ad @ cov @ ad.T)
            self._where[b] = (chain_id, len(chain.keys) - 1)

    def _locate(self, key: int) -> tuple[int, int]:
        where = self._where.get(key)
        if where is None:
            size = 3 if self._planar else 4
            self._chains.append(_Chain([key], [np.eye(size)], [np.zeros((self._k, self._k))]))
            where = self._where[key] = (len(self._chains) - 1, 0)
        return where

    def _relative(self, chain_id: int, i: IndexArray, j: IndexArray) -> tuple[FloatArray, FloatArray]:
        """Relative poses T_i_j along one chain and their covariances, for index arrays.

        With P the cumulative poses and S the prefix sums, cov(T_i_j) = Ad(P_j)^-1 (S_hi - S_lo)
        Ad(P_j)^-T, whichever way the chain is walked: O(1) per pair.
        """
        poses, sums = self._chains[chain_id].arrays()
        pj = poses[j]
        rel = lie.inverse(poses[i]) @ pj
        between = sums[np.maximum(i, j)] - sums[np.minimum(i, j)]
        return rel, _sandwich(lie.adjoint(lie.inverse(pj)), between)

    def _along(self, chains: IndexArray, i: IndexArray, j: IndexArray) -> tuple[FloatArray, FloatArray]:
        size = 3 if self._planar else 4
        rel = np.zeros((chains.size, size, size))
        cov = np.zeros((chains.size, self._k, self._k))
        for chain_id in np.unique(chains):
            sel = chains == chain_id
            rel[sel], cov[sel] = self._relative(int(chain_id), i[sel], j[sel])
        return rel, cov

    # ---- candidates ------------------------------------------------------------------------------
    def _is_point_sighting(self, edge: Edge) -> bool:
        return (
            edge.kind == EdgeKind.LANDMARK
            and not self._planar
            and np.asarray(edge.measurement).size == 3
            and is_landmark(edge.keys[1])
        )

    def _prepare(self, edge_id: int, edge: Edge) -> tuple[str, _Closure]:
        a, b = edge.keys
        if self._is_point_sighting(edge):
            # A point seen from a pose: kept as a pose with no rotation and its position
            # covariance in the translation block; only positions are compared (see _point_stats).
            z = np.eye(4)
            z[:3, 3] = np.asarray(edge.measurement, dtype=float)
            cov = np.zeros((6, 6))
            cov[3:, 3:] = _edge_cov(edge.information)
            (ca, pa), (cb, pb) = self._locate(a), self._locate(b)
            return f"landmark {format_key(b)}", _Closure(edge_id, ca, pa, cb, pb, z, cov, point=True)
        z = np.asarray(edge.measurement.matrix(), dtype=float)  # type: ignore[union-attr]
        cov = _edge_cov(edge.information)
        if edge.kind == EdgeKind.LANDMARK:
            # All sightings of one landmark form a group; the landmark plays the second robot.
            if is_landmark(a):
                a, b = b, a
                z, cov = _invert(z, cov)
            (ca, pa), (cb, pb) = self._locate(a), self._locate(b)
            return f"landmark {format_key(b)}", _Closure(edge_id, ca, pa, cb, pb, z, cov)
        (ca, pa), (cb, pb) = self._locate(a), self._locate(b)
        if (ca, pa) > (cb, pb):
            ca, pa, cb, pb = cb, pb, ca, pa
            z, cov = _invert(z, cov)
        name = f"{self._chain_name(ca)}-{self._chain_name(cb)}"
        return name, _Closure(edge_id, ca, pa, cb, pb, z, cov)

    def _chain_name(self, chain_id: int) -> str:
        return format_key(self._chains[chain_id].keys[0])

    def _add_to_group(self, group: _Group, closures: list[_Closure]) -> None:
        old = len(group.closures)
        group.closures.extend(closures)
        n = len(group.closures)
        d2 = np.full((n, n), np.inf)
        ok = np.zeros((n, n), dtype=bool)
        d2[:old, :old] = group.d2
        ok[:old, :old] = group.metric_ok
        rows, cols = np.nonzero(np.tril(np.ones((n, n), dtype=bool), -1)[old:])
        rows = rows + old
        for start in range(0, rows.size, _CHUNK):
            r, c = rows[start : start + _CHUNK], cols[start : start + _CHUNK]
            dist, metric = self._pair_stats(group, r, c)
            d2[r, c] = d2[c, r] = dist
            ok[r, c] = ok[c, r] = metric
        group.d2, group.metric_ok = d2, ok
        for closure in closures:
            self._odometry_stats(closure)
        if n - old > max(8, old // 4):
            self._rebuild_clique(group)
            return
        for idx in range(old, n):
            row = self._consistent_row(group, idx)[:idx]
            neighbours = [int(j) for j in np.flatnonzero(row) if self._usable(group, int(j))]
            group.clique.add(neighbours, eligible=self._usable(group, idx))

    # ---- statistics ------------------------------------------------------------------------------
    def _cycle(
        self, group: _Group, rows: IndexArray, cols: IndexArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Cycle transforms, the odometry and loop-closure parts of their covariances, node counts
        and checkability, for pairs (p=rows, q=cols)."""
        arr = group.arrays()
        p_chain_a: IndexArray = arr["chain_a"][rows]
        p_chain_b: IndexArray = arr["chain_b"][rows]
        checkable = (p_chain_a == arr["chain_a"][cols]) & (p_chain_b == arr["chain_b"][cols])
        i: IndexArray = arr["pos_a"][rows]
        j: IndexArray = arr["pos_b"][rows]
        # Pairs that share no trajectory (two robots seeing one landmark) close no cycle.
        k = np.where(checkable, arr["pos_a"][cols], i).astype(np.intp)
        l_ = np.where(checkable, arr["pos_b"][cols], j).astype(np.intp)
        x1, s1 = self._along(p_chain_a, i, k)
        x3, s3 = self._along(p_chain_b, l_, j)
        zq, zp = arr["z"][cols], arr["z"][rows]
        x4 = lie.inverse(zp)
        tail3 = x3 @ x4
        tail2 = zq @ tail3
        cycle = x1 @ tail2
        ad_zp = lie.adjoint(zp)  # = Ad(x4)^-1
        odometry = _sandwich(lie.adjoint(lie.inverse(tail2)), s1) + _sandwich(ad_zp, s3)
        closures = _sandwich(lie.adjoint(lie.inverse(tail3)), arr["cov"][cols]) + _sandwich(
            ad_zp, arr["cov"][rows]
        )
        nodes = (np.abs(i - k) + np.abs(j - l_) + 2).astype(float)
        return cycle, odometry, closures, nodes, checkable

    def _point_stats(
        self, group: _Group, rows: IndexArray, cols: IndexArray
    ) -> tuple[FloatArray, FloatArray]:
        """Two sightings of one point from one trajectory: ``T_i_k p_k`` must equal ``p_i``."""
        arr = group.arrays()
        chains = arr["chain_a"][rows]
        checkable = chains == arr["chain_a"][cols]
        i = arr["pos_a"][rows]
        k = np.where(checkable, arr["pos_a"][cols], i).astype(np.intp)
        x, cov_x = self._along(chains, i, k)
        rot = x[:, :3, :3]
        p_i, p_k = arr["z"][rows][:, :3, 3], arr["z"][cols][:, :3, 3]
        seen_k = np.einsum("nab,nb->na", rot, p_k)
        err = x[:, :3, 3] + seen_k - p_i
        # Right perturbation [w, v] of T_i_k moves R p + t by R (-[p]x w + v).
        jac = np.concatenate([-rot @ lie.skew(p_k), rot], axis=2)
        cov = (
            _sandwich(jac, cov_x) + _sandwich(rot, arr["cov"][cols][:, 3:, 3:]) + arr["cov"][rows][:, 3:, 3:]
        )
        d2 = _mahalanobis(err, cov)
        nodes = np.abs(i - k) + 2.0
        metric = np.linalg.norm(err, axis=1) / nodes < self.config.metric_translation_m
        return np.where(checkable, d2, 0.0), np.where(checkable, metric, True)

    def _pair_stats(self, group: _Group, rows: IndexArray, cols: IndexArray) -> tuple[FloatArray, FloatArray]:
        if group.closures[0].point:
            return self._point_stats(group, rows, cols)
        cycle, odometry, closures, nodes, checkable = self._cycle(group, rows, cols)
        # The first-order distance of a cycle depends a little on where the cycle starts; the
        # mean of both starts makes the decision independent of the order of the closures.
        back, odometry_b, closures_b, _, _ = self._cycle(group, cols, rows)
        d2 = 0.5 * (
            _mahalanobis(lie.log(cycle), odometry + closures)
            + _mahalanobis(lie.log(back), odometry_b + closures_b)
        )
        metric = self._metric(cycle, nodes)
        return np.where(checkable, d2, 0.0), np.where(checkable, metric, True)

    def _metric(self, cycle: FloatArray, nodes: FloatArray) -> FloatArray:
        return np.asarray(
            (lie.translation_norm(cycle) / nodes < self.config.metric_translation_m)
            & (lie.rotation_angle(cycle) / nodes < self.config.metric_rotation_rad),
            dtype=bool,
        )

    def _odometry_stats(self, closure: _Closure) -> None:
        """Check a closure whose ends lie on one chain against the odometry between them."""
        if closure.chain_a != closure.chain_b:
            return
        x, cov_x = self._relative(closure.chain_a, np.array([closure.pos_a]), np.array([closure.pos_b]))
        err = lie.inverse(x) @ closure.z[None]
        cov = _sandwich(lie.adjoint(lie.inverse(err)), cov_x) + closure.cov[None]
        self._odometry_d2[closure.edge_id] = float(_mahalanobis(lie.log(err), cov)[0])
        nodes = np.array([abs(closure.pos_b - closure.pos_a) + 1.0])
        self._odometry_metric[closure.edge_id] = bool(self._metric(err, nodes)[0])

    # ---- decisions -------------------------------------------------------------------------------
    def _consistent_row(self, group: _Group, idx: int) -> FloatArray:
        if self.config.test == "metric":
            return np.asarray(group.metric_ok[idx], dtype=bool)
        return np.asarray(group.d2[idx] <= self._threshold, dtype=bool)

    def _odometry_ok(self, edge_id: int, metric: bool = False, threshold: float | None = None) -> bool:
        if not self.config.odometry_check or edge_id not in self._odometry_d2:
            return True
        if metric or self.config.test == "metric":
            return self._odometry_metric[edge_id]
        return self._odometry_d2[edge_id] <= (self._threshold if threshold is None else threshold)

    def _usable(self, group: _Group, idx: int, metric: bool = False, threshold: float | None = None) -> bool:
        edge_id = group.closures[idx].edge_id
        return edge_id not in self._excluded and self._odometry_ok(edge_id, metric, threshold)

    def _best_clique(
        self, group: _Group, metric: bool = False, threshold: float | None = None
    ) -> IncrementalClique:
        """Maximum clique of a group under the metric test or a squared-distance threshold."""
        n = len(group.closures)
        usable = np.array([self._usable(group, i, metric, threshold) for i in range(n)], dtype=bool)
        if metric or self.config.test == "metric":
            consistent = np.asarray(group.metric_ok, dtype=bool)
        else:
            consistent = group.d2 <= (self._threshold if threshold is None else threshold)
        consistent = consistent & usable[:, None] & usable[None, :]
        clique = IncrementalClique()
        clique.adj = _bitset_rows(consistent)
        clique.recompute(_bitset_rows(usable[None, :])[0])
        return clique

    def _rebuild_clique(self, group: _Group) -> None:
        group.clique = self._best_clique(group)

    def _admit_agreeing(self, group: _Group) -> None:
        """Add to the ``auto`` clique the chi-square members that agree with nearly all of it.

        A graph whose covariances are honest but uneven (odometry far more conservative than the
        closures, as in intel.g2o) spreads its true cycles over decades of squared distance, wider
        than one measured scale admits. Such a closure is in the chi-square clique and consistent,
        at the measured threshold, with at least ``auto_agreement`` of the measured clique. A false
        closure that only loose covariances let into the chi-square clique agrees with few.
        """
        core = np.array(group.clique.best, dtype=np.intp)
        if core.size < 2:
            return
        wide = self._best_clique(group, threshold=max(self._chi2, self._threshold)).best
        extra = np.array(sorted(set(wide) - set(core.tolist())), dtype=np.intp)
        if extra.size == 0:
            return
        agree = np.mean(group.d2[np.ix_(extra, core)] <= self._threshold, axis=1)
        admitted = extra[agree >= self.config.auto_agreement]
        if admitted.size:
            group.clique.best = tuple(sorted({*core.tolist(), *admitted.tolist()}))

    def _reason(self, group: _Group, idx: int, members: set[int]) -> str:
        edge_id = group.closures[idx].edge_id
        if edge_id in self._excluded:
            return "excluded by the operator"
        if not self._odometry_ok(edge_id):
            if self.config.test == "metric":
                return "pcm: inconsistent with the odometry between its ends (metric test)"
            return (
                f"pcm: inconsistent with the odometry between its ends "
                f"(d2 {self._odometry_d2[edge_id]:.3g} > {self._threshold:.3g})"
            )
        row = self._consistent_row(group, idx)
        agree = sum(1 for m in members if row[m])
        return (
            f"pcm: not in the largest consistent set of group {group.name} "
            f"(consistent with {agree} of its {len(members)} members)"
        )

    # ---- noise scale -----------------------------------------------------------------------------
    def _measure_noise(self) -> None:
        """Measure the real noise scale and set the ``auto`` threshold.

        The metric cores give a first, covariance-free sample of consistent cycles. Because the
        metric bounds are strict, that sample misses the wider half of a graph's true closures, so
        the measurement is repeated on the cliques it admits until the median stops growing.
        """
        for group in self._groups.values():
            group.measured_size = len(group.closures)
        cores = {g.name: self._metric_core(g) for g in self._groups.values()}
        values = self._core_values(cores)
        if values.size < self.config.min_calibration_pairs:
            log.info("pcm auto: %d consistent pairs are too few to measure; using chi2", values.size)
            self._threshold, self._noise_scale = self._chi2, float("nan")
            for group in self._groups.values():
                self._rebuild_clique(group)
            return
        median = float(np.median(values))
        for _ in range(_MAX_MEASURE_ROUNDS):
            self._threshold = self.config.auto_ratio * median
            for group in self._groups.values():
                self._rebuild_clique(group)
            grown = float(
                np.median(self._core_values({g.name: g.clique.best for g in self._groups.values()}))
            )
            if grown <= median * 1.05:
                break
            median = grown
        for group in self._groups.values():
            self._admit_agreeing(group)
        self._noise_scale = median / chi2_quantile(0.5, self._k)
        log.info("pcm auto: noise scale %.3g, threshold %.3g", self._noise_scale, self._threshold)

    def _metric_core(self, group: _Group) -> tuple[int, ...]:
        """The group's largest metrically consistent set, found again only when the group changed.

        The metric test of a pair never changes once made, so the core depends only on the group's
        closures (which only grow) and the excluded ones; most measurements follow one group's growth.
        """
        key = (len(group.closures), frozenset(self._excluded))
        if group.metric_core is None or group.metric_core[0] != key:
            group.metric_core = (key, self._best_clique(group, metric=True).best)
        return group.metric_core[1]

    def _core_values(self, cores: dict[str, tuple[int, ...]]) -> FloatArray:
        """Squared distances of the checkable pairs within each group's core."""
        samples = [np.zeros(0)]
        for name, members in cores.items():
            core = np.array(members, dtype=int)
            if core.size >= 2:
                sub = self._groups[name].d2[np.ix_(core, core)]
                values = sub[np.triu_indices(core.size, 1)]
                samples.append(values[values > 0])  # 0 marks pairs that close no cycle
        return np.concatenate(samples)


def _edge_cov(information: FloatArray) -> FloatArray:
    """Return an edge's covariance (pseudo-inverse for a singular information matrix)."""
    try:
        cov = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(information)
    return np.asarray(0.5 * (cov + cov.T), dtype=float)


def _invert(z: FloatArray, cov: FloatArray) -> tuple[FloatArray, FloatArray]:
    ad = lie.adjoint(z)
    return lie.inverse(z), np.asarray(ad @ cov @ ad.T, dtype=float)


def _sandwich(a: FloatArray, s: FloatArray) -> FloatArray:
    return np.asarray(a @ s @ np.swapaxes(a, -1, -2), dtype=float)


def _mahalanobis(err: FloatArray, cov: FloatArray) -> FloatArray:
    # A relative jitter keeps exactly singular cycles (zero-covariance paths) solvable.
    scale = np.trace(cov, axis1=-2, axis2=-1)[..., None, None] / cov.shape[-1]
    cov = cov + 1e-12 * np.maximum(scale, 1e-300) * np.eye(cov.shape[-1])
    try:
        sol = np.linalg.solve(cov, err[..., None])[..., 0]
    except np.linalg.LinAlgError:
        sol = np.einsum("nab,nb->na", np.linalg.pinv(cov), err)
    return np.asarray(np.sum(err * sol, axis=-1), dtype=float)


def _bitset_rows(flags: NDArray[np.bool_]) -> list[int]:
    """Each row of a boolean matrix as an integer whose bit j is the row's column j."""
    # Packed eight columns to a byte, least significant first: one bytes-to-int per row instead
    # of one shift per set bit (a PCM of a few hundred closures made 75 000 such masks).
    packed = np.packbits(np.asarray(flags, dtype=bool), axis=1, bitorder="little")
    return [int.from_bytes(row.tobytes(), "little") for row in packed]


class KeptPcm:
    """One ``PairwiseConsistency`` kept between the solves of a growing graph.

    Each ``decide`` hands it only the edges the graph gained since. It starts afresh when it could
    not follow: when asked to (a periodic full solve), when the graph has fewer edges than it has
    seen, or when a landmark whose sightings it has grouped is given another canonical key by the
    artifact association (its sightings would belong in another group).
    """

    def __init__(self, config: PcmConfig | None = None) -> None:
        """Keep PCM with ``config``; nothing is built until the first ``decide``."""
        self.config = config or PcmConfig()
        self.builds = 0
        self._pcm: PairwiseConsistency | None = None
        self._canonical: dict[int, int] = {}  # landmark key seen -> the key it was grouped under
        self._edges = 0

    def reset(self) -> None:
        """Forget everything: the next ``decide`` builds PCM afresh."""
        self._pcm, self._canonical, self._edges = None, {}, 0

    def decide(
        self, graph: PoseGraph, solved: PoseGraph, aliases: Mapping[int, int], afresh: bool = False
    ) -> PcmResult:
        """PCM's decision over ``solved``: ``graph`` with ``aliases`` applied (the same edge ids)."""
        if (
            self._pcm is None
            or afresh
            or len(solved.edges) < self._edges
            or any(aliases.get(k, k) != canonical for k, canonical in self._canonical.items())
        ):
            self.reset()
            self._pcm = PairwiseConsistency(solved, self.config)
            self.builds += 1
        # ``solved`` carries the canonical keys; ``graph`` (same ids) the original ones.
        for edge in graph.edges[self._edges : len(solved.edges)]:
            if edge.kind == EdgeKind.LANDMARK:
                for key in edge.keys:
                    if is_landmark(key):
                        self._canonical[key] = aliases.get(key, key)
        self._edges = len(solved.edges)
        self._pcm.graph = solved
        return self._pcm.update()


def run_pcm(graph: PoseGraph, config: PcmConfig | None = None) -> PcmResult:
    """Run PCM once over every loop closure and landmark edge of ``graph``."""
    return PairwiseConsistency(graph, config).update()
