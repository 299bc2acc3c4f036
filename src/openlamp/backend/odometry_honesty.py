"""How honest the odometry's covariance is, from the robot's own data (no ground truth).

A robot has two kinds of independent measurement of a relative pose that its odometry also gives:

- its accepted **loop closures**: node j registered onto an earlier node i of the same robot, against
  the odometry chain from i to j (``chain_checks``);
- **registrations of consecutive keyed scans**: node j onto node j - 1, against the one odometry edge
  (``chain_check``, fed by the caller), composed into **windows** of travel (``window_checks``).

Each is a ``ChainCheck``: the chain's transform and covariance, the measured transform and its
covariance. ``odometry_honesty`` finds the factors by which the odometry's rotation and translation
sigmas would have to be multiplied for the discrepancies to be consistent: the median NEES of the
informative checks equals the chi-square median of three degrees of freedom, as
``eval.truth_scores.odometry_consistency`` does with the truth over 20 m windows.

How, and why so:

- **Rotation first.** A rotation error of the chain moves its translation (the lever arm): over a
  200 m loop, half a degree of heading is metres. So the rotation factor comes first, from the
  rotation blocks alone (the chain's rotation covariance does not depend on its translation sigmas);
  the translation NEES then uses the chain covariance with its rotation part scaled by that factor
  (``ChainCheck.chain_covariance`` keeps the parts apart), so an honest rotation is not absorbed into
  the translation factor, nor a dishonest one.
- **Only informative checks.** A check tells something of a block only where the odometry's own part
  of the covariance dominates the rest: the measurement's, and for the translation the scaled
  rotation's lever arm. A check enters a block's estimate when, in every direction, the odometry's
  part at the current factor is at least ``informative_ratio`` times the rest; selection and factor
  are iterated from factor 1 until they agree. Counting every check instead, a closure stretched
  along a corridor (5 m of sigma) or a long loop dominated by its lever arm sits below the median
  whatever the factor and drags it down: loop closures then gave translation factors of 0.01 to 0.16
  on simulated robots whose truth said 1.8 to 6.7. The rotation is judged direction by direction: a
  closure that keeps its guess's roll (a lidar looking along a round drift holds it weakly, and says
  so in its covariance) still checks the heading and the pitch, its NEES over those directions taken
  as the chi-square(3) value of the same quantile. The translation stays all or nothing: its
  closures are informative across the track, where the odometry errs least.
- **Loop closures mostly for the rotation, windows of consecutive registrations for the translation.**
  The slow translation errors of the simulated odometry (what makes 20 m of travel 1.5 to 8 times
  worse than its sigmas say) are along the track: scale drift, wheel over-run, lidar slip. On a route
  that goes out and comes back the same way they cancel, and along weakly constrained directions a
  closure's registration stays near its guess, which is the odometry's. So loop closures see the
  rotation, and the translation only now and then (6 of 18 simulated robots). Consecutive
  registrations see the scale error step by step; composed over 20 m with the odometry's own rotations
  (``window_checks``), a window compares the sum of the translation increments, and neither source's
  heading drift enters. A registration one step long sees only the white part of the error: with a
  scale drift that made 20 m windows 3.9 times worse than their sigma, single steps said 1.6.
- **Window length.** Slow errors make the factor grow with the window; the truth's is measured over
  20 m, so are the windows (``WINDOW_M``). Loop closures are as long as the loops are.
- **Robust.** A few false closures sit in the upper half of the NEES whatever the factor, and the
  median hardly moves; checks with non-finite or indefinite covariances are skipped and counted.

The registrations' covariance must be their own (the Hessian's), not floored for loop closures: with
the 0.08 m floor twenty steps carry 0.36 m of sigma per axis, and a window would be informative only
beyond a factor of ten. The Hessian's covariance is itself too small (3 to 5 times on the simulated
scans), which makes the windows alone 1.3 times too pessimistic.

Measured on simulated missions (the mine and the tunnels, 2 robots for 300 s with seeds 0, 7 and 11,
3 robots for 600 s with seed 7: 18 robots, replayed with the sources' raw sigmas; against the truth's
factor over 20 m windows with its rotation factor applied): from a robot's accepted loop closures and
its 20 m windows, the translation factor was estimated for 17
robots, 1.03 times the truth's in geometric mean, within a factor 2 for 15 (the worst 2.9, where the
truth said 1.5), against truths of 1.5 to 8.1; the rotation factor for 14, 0.85 times the truth's
(0.5 to 0.9), within a factor 2 for all. The demo's hand-tuned 4 was within a factor 2 for 12.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_to_matrix
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.core.keys import is_landmark, key_index, key_prefix
from openlamp.core.noise import chi2_quantile, covariance_from_information, is_positive_semidefinite
from openlamp.errors import DataError, GraphError

log = logging.getLogger(__name__)

CHI2_3_MEDIAN = 2.366
"""Median of a chi-square variable with 3 degrees of freedom (as ``eval.truth_scores``)."""
WINDOW_M = 20.0
"""Travel of a window of consecutive registrations: the truth's window (``odometry_consistency``)."""
MIN_PAIRS = 5
"""Fewest informative checks behind a factor: the median of five chi-square(3) values is within
0.63 to 1.42 times the factor nine times in ten."""
_FACTOR_RANGE = (1e-2, 1e2)


# ------------------------------------------------------------------------------------------ checks
def _split(covariance: FloatArray) -> FloatArray:
    """6x6 covariances (..., 6, 6) as rotation, translation and cross parts (..., 3, 6, 6) summing to them."""
    cov = np.asarray(covariance, dtype=float)
    parts = np.zeros((*cov.shape[:-2], 3, 6, 6))
    parts[..., 0, :3, :3] = cov[..., :3, :3]
    parts[..., 1, 3:, 3:] = cov[..., 3:, 3:]
    parts[..., 2, :3, 3:] = cov[..., :3, 3:]
    parts[..., 2, 3:, :3] = cov[..., 3:, :3]
    return parts


def _checked_pose(T: FloatArray, what: str) -> FloatArray:
    arr = np.asarray(T, dtype=float)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise DataError(f"{what} must be a finite 4x4 transform, got shape {arr.shape}")
    return arr


def _checked_covariance(cov: FloatArray, what: str) -> FloatArray:
    arr = np.asarray(cov, dtype=float)
    if arr.shape != (6, 6) or not np.all(np.isfinite(arr)):
        raise DataError(f"{what} must be a finite 6x6 covariance (rotation first), got {arr.shape}")
    sym: FloatArray = 0.5 * (arr + arr.T)
    if not is_positive_semidefinite(sym):
        raise DataError(f"{what} is not positive semi-definite")
    return sym


@dataclass(frozen=True)
class ChainCheck:
    """An odometry chain from node i to node j against an independent measurement of ``T_i_j``.

    Both covariances are in frame j (right perturbations, rotation first, as GTSAM's). The chain's is
    kept as its rotation, translation and cross parts, so that the two blocks' sigmas can be scaled
    apart: ``chain_covariance(r, t)`` is what the chain's covariance would be had every odometry edge's
    rotation sigmas been ``r`` times and its translation sigmas ``t`` times larger.
    """

    T_chain: FloatArray
    chain_parts: FloatArray
    """(3, 6, 6): rotation, translation and cross parts of the chain's covariance."""
    T_measured: FloatArray
    measured_covariance: FloatArray
    travelled_m: float
    keys: tuple[int, int] | None = None
    """(i, j), when known: ``window_checks`` joins checks whose keys meet."""

    def error(self) -> tuple[FloatArray, FloatArray]:
        """The chain's rotation (rad) and translation (m) error against the measurement, in frame j."""
        off = lie.inverse(self.T_measured[None])[0] @ self.T_chain
        return lie.log(off[None])[0, :3], np.asarray(off[:3, 3], dtype=float)

    def chain_covariance(self, rotation_factor: float = 1.0, translation_factor: float = 1.0) -> FloatArray:
        """The chain's covariance with the odometry's rotation and translation sigmas scaled."""
        r, t = float(rotation_factor), float(translation_factor)
        parts = self.chain_parts
        out: FloatArray = r * r * parts[0] + t * t * parts[1] + r * t * parts[2]
        return out


def compose_chain(steps: FloatArray, covariances: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``T_i_j`` and its covariance parts (3, 6, 6) from consecutive steps (n, 4, 4) and covariances.

    The parts are composed apart (composition is linear in the steps' covariances), so that
    ``ChainCheck.chain_covariance`` can scale each odometry edge's rotation and translation sigmas.
    """
    steps = np.asarray(steps, dtype=float)
    covs = np.asarray(covariances, dtype=float)
    if steps.ndim != 3 or steps.shape[1:] != (4, 4) or covs.shape != (len(steps), 6, 6):
        raise DataError(
            f"a chain needs (n, 4, 4) steps and (n, 6, 6) covariances, got {steps.shape}, {covs.shape}"
        )
    cumulative = np.empty((len(steps) + 1, 4, 4))
    cumulative[0] = np.eye(4)
    for k, step in enumerate(steps):
        cumulative[k + 1] = cumulative[k] @ step
    T = cumulative[-1]
    # Step k's noise reaches frame j through Ad(T_{k+1,j}^-1) = Ad(T_j^-1 T_{k+1}).
    ad = lie.adjoint(lie.inverse(T[None]) @ cumulative[1:])
    parts = np.einsum("nab,npbc,ndc->pad", ad, _split(covs), ad)
    return T, np.asarray(parts, dtype=float)


def chain_check(
    T_chain: FloatArray,
    chain_covariance: FloatArray,
    T_measured: FloatArray,
    measured_covariance: FloatArray,
    travelled_m: float,
    keys: tuple[int, int] | None = None,
) -> ChainCheck:
    """A ChainCheck from an odometry chain and a measurement of the same ``T_i_j``.

    For a registration of consecutive keyed scans, ``T_chain`` and ``chain_covariance`` are the
    odometry edge's (a 6x6 covariance, split into its blocks: exact for one edge); a longer chain
    passes the (3, 6, 6) parts of ``compose_chain``. Raises DataError on a non-finite transform, a
    covariance that is not finite and positive semi-definite, or a negative distance.
    """
    T_c = _checked_pose(T_chain, "the chain's transform")
    T_m = _checked_pose(T_measured, "the measured transform")
    cov = np.asarray(chain_covariance, dtype=float)
    if cov.shape == (3, 6, 6):
        if not np.all(np.isfinite(cov)):
            raise DataError("the chain's covariance parts must be finite")
        _checked_covariance(cov.sum(axis=0), "the chain's covariance")
        parts = cov.copy()
    else:
        parts = _split(_checked_covariance(cov, "the chain's covariance"))
    measured = _checked_covariance(measured_covariance, "the measured covariance")
    if not (np.isfinite(travelled_m) and travelled_m >= 0.0):
        raise DataError(f"the travelled distance must be finite and not negative, got {travelled_m}")
    return ChainCheck(T_c, parts, T_m, measured, float(travelled_m), keys)


# ------------------------------------------------------------------------------- from a pose graph
@dataclass(frozen=True)
class _Trajectory:
    """One robot's pose keys in travel order with its odometry edges (a missing edge: ``ok`` False)."""

    index: dict[int, int]
    steps: FloatArray
    covariances: FloatArray
    ok: np.ndarray


def _trajectories(graph: PoseGraph, keys: Sequence[int] | None) -> dict[str, _Trajectory]:
    """Every robot's pose keys (or just ``keys``, in their order) with its odometry steps."""
    if keys is not None:
        groups = {key_prefix(keys[0]) if keys else "": list(keys)}
    else:
        by_prefix: dict[str, list[int]] = {}
        for node in graph.nodes():
            if isinstance(node.estimate, gtsam.Pose3) and not is_landmark(node.key):
                by_prefix.setdefault(key_prefix(node.key), []).append(node.key)
        groups = {p: sorted(ks, key=key_index) for p, ks in by_prefix.items()}
    out = {}
    for prefix, ordered in groups.items():
        n = max(len(ordered) - 1, 0)
        steps, covs, ok = np.tile(np.eye(4), (n, 1, 1)), np.zeros((n, 6, 6)), np.zeros(n, dtype=bool)
        for i in range(n):
            eid = graph.find_edge(EdgeKind.ODOMETRY, (ordered[i], ordered[i + 1]))
            if eid is None:
                continue
            edge = graph.edge(eid)
            try:
                covs[i] = covariance_from_information(edge.information)
            except DataError:  # an edge GTSAM repairs: the chain cannot say what it claims
                continue
            steps[i] = pose_to_matrix(edge.measurement)  # type: ignore[arg-type]
            ok[i] = True
        out[prefix] = _Trajectory({k: i for i, k in enumerate(ordered)}, steps, covs, ok)
    return out


def chain_checks(
    graph: PoseGraph, closure_edge_ids: Iterable[int], keys: Sequence[int] | None = None
) -> list[ChainCheck]:
    """The odometry chain of each loop closure between two nodes of one robot against the closure.

    ``keys``: one robot's pose keys in travel order (``RobotLamp.node_keys()``); without them every
    robot's keys are taken from the graph, ordered by index. A closure between two robots, with a key
    outside ``keys``, across a missing odometry edge or with an information matrix that is not
    positive definite gives no check (logged at debug level). Raises GraphError for an edge that is
    not a loop closure, DataError for a planar graph.
    """
    if graph.pose_dim == 2:
        raise DataError("odometry honesty needs an SE(3) graph, this one is planar")
    robots = _trajectories(graph, keys)
    out = []
    for edge_id in closure_edge_ids:
        edge = graph.edge(edge_id)
        if edge.kind != EdgeKind.LOOP_CLOSURE:
            raise GraphError(f"edge {edge_id} ({edge!r}) is not a loop closure")
        check = _closure_check(edge.keys, edge.measurement, edge.information, robots)
        if check is None:
            log.debug("no odometry check for %r", edge)
        else:
            out.append(check)
    return out


def _closure_check(
    keys: tuple[int, ...], measurement: Any, information: FloatArray, robots: dict[str, _Trajectory]
) -> ChainCheck | None:
    a, b = keys
    robot = robots.get(key_prefix(a))
    if key_prefix(a) != key_prefix(b) or robot is None or a not in robot.index or b not in robot.index:
        return None
    try:
        cov = covariance_from_information(information)
    except DataError:
        return None
    T = pose_to_matrix(measurement)
    i, j = robot.index[a], robot.index[b]
    if i > j:  # the closure measures T_a_b with a the later node: turn it round
        ad = lie.adjoint(T[None])[0]
        T, cov, i, j, a, b = lie.inverse(T[None])[0], ad @ cov @ ad.T, j, i, b, a
    if i == j or not robot.ok[i:j].all():
        return None
    T_chain, parts = compose_chain(robot.steps[i:j], robot.covariances[i:j])
    travelled = float(np.linalg.norm(robot.steps[i:j, :3, 3], axis=1).sum())
    return chain_check(T_chain, parts, T, cov, travelled, (a, b))


# -------------------------------------------------------------------------------------- windows
def window_checks(steps: Sequence[ChainCheck], window_m: float = WINDOW_M) -> list[ChainCheck]:
    """Consecutive step checks (odometry edge against registration) composed over windows of travel.

    Both sides of a window share the odometry's rotations: the measured side is made of steps with
    the odometry's rotation and the registration's translation. So the window compares the sum of
    the translation increments only, and neither the odometry's nor the registrations' heading drift
    enters it (over 20 m, 0.5 deg of registration error per step would be 0.2 m of lever arm); its
    covariances are the steps' translation blocks, composed. A window ends once its steps have
    travelled ``window_m``; a step whose keys do not follow on from the last one's starts a new window;
    a shorter rest is left out.
    """
    if not window_m > 0.0:
        raise DataError(f"the window must be positive, got {window_m} m")
    out: list[ChainCheck] = []
    run: list[ChainCheck] = []
    travelled = 0.0
    for check in steps:
        if run and not _follows(run[-1], check):
            run, travelled = [], 0.0
        run.append(check)
        travelled += check.travelled_m
        if travelled >= window_m:
            out.append(_window(run, travelled))
            run, travelled = [], 0.0
    return out


def _follows(last: ChainCheck, check: ChainCheck) -> bool:
    return last.keys is None or check.keys is None or last.keys[1] == check.keys[0]


def _translation_only(covariance: FloatArray) -> FloatArray:
    out = np.zeros((len(covariance), 6, 6))
    out[:, 3:, 3:] = covariance[:, 3:, 3:]
    return out


def _window(run: list[ChainCheck], travelled: float) -> ChainCheck:
    chain = np.array([c.T_chain for c in run])
    measured = chain.copy()
    measured[:, :3, 3] = [c.T_measured[:3, 3] for c in run]
    T_chain, parts = compose_chain(chain, _translation_only(np.array([c.chain_parts[1] for c in run])))
    T_measured, measured_parts = compose_chain(
        measured, _translation_only(np.array([c.measured_covariance for c in run]))
    )
    first, last = run[0].keys, run[-1].keys
    keys = (first[0], last[1]) if first is not None and last is not None else None
    return ChainCheck(T_chain, parts, T_measured, measured_parts.sum(axis=0), travelled, keys)


# ------------------------------------------------------------------------------------ estimation
@dataclass(frozen=True)
class OdometryHonesty:
    """By how much the odometry's sigmas are too small (above 1) or too large (below 1), per block.

    A factor is None when fewer than the minimum of checks were informative about it (``reason``
    says which); ``pairs`` is how many checks could be evaluated, ``skipped`` how many could not
    (non-finite or indefinite covariances).
    """

    translation_factor: float | None
    rotation_factor: float | None
    pairs: int
    translation_pairs: int = 0
    """Informative checks behind ``translation_factor``."""
    rotation_pairs: int = 0
    """Informative checks behind ``rotation_factor``."""
    skipped: int = 0
    reason: str = ""

    @property
    def enough(self) -> bool:
        """Whether both factors were estimated."""
        return self.translation_factor is not None and self.rotation_factor is not None

    def summary(self) -> dict[str, Any]:
        """The entry for summary.json (``odometry_self_estimate``)."""
        return {
            "translation_factor": self.translation_factor,
            "rotation_factor": self.rotation_factor,
            "pairs": self.pairs,
            "translation_pairs": self.translation_pairs,
            "rotation_pairs": self.rotation_pairs,
            "skipped": self.skipped,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class _Block:
    """One block (rotation or translation) of every check: errors, the odometry's parts, the measurement's.

    ``by_direction``: a check is judged on the directions where it is informative (the rotation's:
    a closure that holds its roll weakly still says what the heading drifted), not only where it is
    so in every direction (the translation's, whose closures are informative across the track while
    the odometry's errors lie along it).
    """

    error: FloatArray  # (n, 3)
    own: FloatArray  # (n, 3, 3): the odometry's covariance of this block, at factor 1
    cross: FloatArray  # (n, 3, 3): times the factor (the rotation-translation cross part)
    lever: FloatArray  # (n, 3, 3): the scaled rotation's lever arm, which the factor does not change
    measured: FloatArray  # (n, 3, 3)
    by_direction: bool = False

    def chain(self, factor: float) -> FloatArray:
        """The chain's covariance of this block with the odometry's sigmas of this block times ``factor``."""
        out: FloatArray = factor * factor * self.own + factor * self.cross + self.lever
        return out

    def _whitened(self, factor: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Each check's odometry part in the rest's whitened frame: its eigenvalues, eigenvectors, and
        the whitening (``rest^-1/2``); the rest is the measurement's covariance and, for the
        translation, the rotation's lever arm."""
        rest = factor * self.cross + self.lever + self.measured
        values, vectors = np.linalg.eigh(0.5 * (rest + np.swapaxes(rest, 1, 2)))
        inverse_sqrt = np.where(values > 1e-300, 1.0 / np.sqrt(np.maximum(values, 1e-300)), 0.0)
        whiten = np.einsum("nij,nj,nkj->nik", vectors, inverse_sqrt, vectors)
        own = whiten @ (factor * factor * self.own) @ whiten
        ratios, axes = np.linalg.eigh(0.5 * (own + np.swapaxes(own, 1, 2)))
        return ratios, axes, whiten

    def held(self, factor: float, ratio: float) -> np.ndarray:
        """(n, 3): which of each check's whitened directions its own scaled part holds ``ratio`` times
        the rest (the directions are the same at every factor for a block without a cross part)."""
        ratios, _, _ = self._whitened(factor)
        return np.asarray(ratios >= ratio * (1.0 - 1e-9), dtype=bool)

    def informative(self, factor: float, ratio: float, held: np.ndarray | None = None) -> np.ndarray:
        """Checks whose own scaled part is at least ``ratio`` times the rest: in every direction, or
        (``by_direction``) in at least one; ``held``: the directions' verdicts, when already known.

        Where the rest dominates a direction, the NEES there hardly depends on the factor.
        """
        own = factor * factor * self.own
        scale = np.maximum(np.trace(own, axis1=1, axis2=2), 1e-300)[:, None, None]
        # a direction the chain claims nothing of (a block it does not carry) cannot be judged
        definite = np.linalg.eigvalsh(own / scale)[:, 0] > 1e-12
        held = self.held(factor, ratio) if held is None else held
        some = held.any(axis=1) if self.by_direction else held.all(axis=1)
        return np.asarray(some & definite, dtype=bool)

    def median_nees(self, factor: float, use: np.ndarray, held: np.ndarray | None = None) -> float:
        """The median NEES of the checks in ``use`` with the odometry's sigmas times ``factor``.

        With ``held`` (``by_direction``: the directions chosen at the selection's factor, (n, 3)),
        each check's NEES over those directions, as the chi-square(3) value of the same quantile (so
        that one median compares checks of 1, 2 and 3 directions).
        """
        S = self.chain(factor)[use] + self.measured[use]
        e = self.error[use]
        if held is None:
            return float(np.median(np.einsum("na,na->n", e, np.linalg.solve(S, e[..., None])[..., 0])))
        ratios, axes, whiten = (part[use] for part in self._whitened(factor))
        chosen = held[use]
        # In the whitened frame the rest is the identity: along eigenvector k the total is ratio_k + 1.
        along = np.einsum("nik,ni->nk", axes, np.einsum("nij,nj->ni", whiten, e))
        nees = np.where(chosen, along**2 / (ratios + 1.0), 0.0).sum(axis=1)
        medians = np.array([_CHI2_MEDIANS[k] for k in chosen.sum(axis=1)])
        return float(np.median(nees * (CHI2_3_MEDIAN / medians)))


_CHI2_MEDIANS = {0: 1.0, 1: chi2_quantile(0.5, 1), 2: chi2_quantile(0.5, 2), 3: CHI2_3_MEDIAN}
"""The chi-square medians of 1, 2 and 3 degrees of freedom (0: a check with none is never used)."""


@dataclass(frozen=True)
class _Rows:
    """The usable checks' errors and covariances as arrays, and how many checks were not usable."""

    rotation_error: FloatArray  # (n, 3)
    translation_error: FloatArray  # (n, 3)
    parts: FloatArray  # (n, 3, 6, 6): the chains' rotation, translation and cross parts
    measured: FloatArray  # (n, 6, 6)
    skipped: int

    def rotation(self) -> _Block:
        """The rotation block (the chain's rotation covariance does not depend on the translation)."""
        zero = np.zeros((len(self.parts), 3, 3))
        rotation = self.parts[:, 0, :3, :3]
        return _Block(self.rotation_error, rotation, zero, zero, self.measured[:, :3, :3], by_direction=True)

    def translation(self, rotation_factor: float) -> _Block:
        """The translation block, with ``rotation_factor`` on the rotation's lever arm."""
        r = float(rotation_factor)
        return _Block(
            self.translation_error,
            self.parts[:, 1, 3:, 3:],
            r * self.parts[:, 2, 3:, 3:],
            r * r * self.parts[:, 0, 3:, 3:],
            self.measured[:, 3:, 3:],
        )


def _rows(checks: Sequence[ChainCheck]) -> _Rows:
    """The usable checks (``_usable``) as arrays, each check's error computed once."""
    good = [c for c in checks if _usable(c)]
    errors = [c.error() for c in good]
    return _Rows(
        np.array([e[0] for e in errors]).reshape(-1, 3),
        np.array([e[1] for e in errors]).reshape(-1, 3),
        np.array([c.chain_parts for c in good]).reshape(-1, 3, 6, 6),
        np.array([c.measured_covariance for c in good]).reshape(-1, 6, 6),
        len(checks) - len(good),
    )


def _usable(check: ChainCheck) -> bool:
    """Whether a check's transforms and covariances are finite and of the right shapes, and its
    covariances positive semi-definite (a check built without ``chain_check`` may be anything)."""
    arrays = [np.asarray(a, dtype=float) for a in (check.T_chain, check.T_measured)]
    parts = np.asarray(check.chain_parts, dtype=float)
    measured = np.asarray(check.measured_covariance, dtype=float)
    shapes = [a.shape for a in arrays] == [(4, 4), (4, 4)] and parts.shape == (3, 6, 6)
    if not (shapes and measured.shape == (6, 6)):
        return False
    if not all(np.all(np.isfinite(a)) for a in (*arrays, parts, measured)):
        return False
    return all(is_positive_semidefinite(0.5 * (c + c.T)) for c in (parts.sum(axis=0), measured))


def _solve(block: _Block, use: np.ndarray, held: np.ndarray | None) -> float:
    """The factor that brings the median NEES of ``use`` to the chi-square(3) median (bisection in log)."""
    lo, hi = np.log(_FACTOR_RANGE[0]), np.log(_FACTOR_RANGE[1])
    if block.median_nees(float(np.exp(lo)), use, held) <= CHI2_3_MEDIAN:
        return float(np.exp(lo))
    if block.median_nees(float(np.exp(hi)), use, held) >= CHI2_3_MEDIAN:
        return float(np.exp(hi))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if block.median_nees(float(np.exp(mid)), use, held) > CHI2_3_MEDIAN:
            lo = mid
        else:
            hi = mid
    return float(np.exp(0.5 * (lo + hi)))


def _factor(block: _Block, min_pairs: int, ratio: float) -> tuple[float | None, int]:
    """The factor of one block and how many informative checks it rests on (None: too few).

    Which checks are informative depends on the factor, so the two are iterated from factor 1 until
    they agree: a large factor makes more checks informative, and starting from a few of them lets
    it grow there. Where no check is informative the factor doubles until one is. The result is
    the factor of the last selection, and it needs ``min_pairs`` informative checks.
    """
    factor = 1.0
    seen: set[bytes] = set()
    for _ in range(60):
        held = block.held(factor, ratio)
        use = block.informative(factor, ratio, held)
        if not use.any():
            if factor >= _FACTOR_RANGE[1]:
                return None, 0
            factor = min(2.0 * factor, _FACTOR_RANGE[1])
            continue
        new = _solve(block, use, held if block.by_direction else None)
        selection = use.tobytes()
        converged = abs(np.log(new / factor)) < 1e-4
        factor = new
        if converged or selection in seen:  # agreed, or the selection cycles
            break
        seen.add(selection)
    use = block.informative(factor, ratio)
    used = int(use.sum())
    return (factor if used >= min_pairs else None), used


def odometry_honesty(
    checks: Sequence[ChainCheck], min_pairs: int = MIN_PAIRS, informative_ratio: float = 1.0
) -> OdometryHonesty:
    """The factors the odometry's rotation and translation sigmas need, from ``checks``.

    Rotation first, from the checks informative about the rotation (loop closures; windows carry
    none); then translation, with the rotation factor on the chain's lever arm (1 when the rotation
    has no estimate). Each factor brings the median NEES of its informative checks to the
    chi-square(3) median; the module's docstring gives the choices, their reasons and the measured
    accuracy.
    """
    if min_pairs < 1:
        raise DataError(f"min_pairs must be at least 1, got {min_pairs}")
    if not informative_ratio > 0.0:
        raise DataError(f"informative_ratio must be positive, got {informative_ratio}")
    rows = _rows(checks)
    skipped, pairs = rows.skipped, len(rows.parts)
    reasons = []
    rotation_factor, rotation_pairs = _factor(rows.rotation(), min_pairs, informative_ratio)
    if rotation_factor is None:
        reasons.append(f"rotation: {rotation_pairs} informative checks of {pairs}, {min_pairs} needed")
    translation = rows.translation(1.0 if rotation_factor is None else rotation_factor)
    translation_factor, translation_pairs = _factor(translation, min_pairs, informative_ratio)
    if translation_factor is None:
        reasons.append(f"translation: {translation_pairs} informative checks of {pairs}, {min_pairs} needed")
    return OdometryHonesty(
        translation_factor,
        rotation_factor,
        pairs,
        translation_pairs,
        rotation_pairs,
        skipped,
        "; ".join(reasons),
    )
