"""Approximate ground truth from a few surveyed points: anchor the pose graph to them and re-solve.

Underground there is no GPS and no motion capture, but a total station can survey a few landmarks
(artifacts, tags) or a robot's prism at a few moments. Each surveyed point becomes a prior with a
small covariance on the node it belongs to; the run's accepted graph is re-optimised from its own
estimates; the corrected graph is the approximate ground truth, and the difference between the
original and the corrected estimate is the run's error at every node (thesis chapter 4).

How surveyed points reach the graph:

* A landmark id names an artifact of the run (``artifacts`` of a session: the prior goes on every
  landmark key of its cluster, since they are one object), a landmark node key (``A3``), or a pose
  node key (``a120``: a point surveyed where the robot stood at that node).
* A fix ``(robot, stamp, xyz)`` goes on the robot's node nearest in time. The robot moved between
  that node and the fix; the offset is taken from the original trajectory interpolated at the stamp
  (in the node's frame, at most half a node spacing), so the prior is on the node's position plus
  that offset. Fixes farther than ``fix_max_gap_s`` from every node are rejected and counted.

The gauge: a component of the graph with neither a gate prior nor a survey is held at its first
pose (as every solve does); one with a survey gets only a weak prior there, so the survey, not the
start pose, decides where it goes.

How good the approximation is (the thesis left this open): ``kfold`` holds landmarks out in turn
and compares where the corrected graph puts them with where they were surveyed. And where one more
survey point would help most: ``placement_advice`` computes, for candidate nodes along the routes,
how much a prior there would shrink the summed position variance of every node (exact for the
linearised problem: one sparse factorisation, three solves per candidate).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from openlamp.backend.deep_stack import deep_stack
from openlamp.backend.factors import Problem, build_problem, connected_components
from openlamp.backend.solvers import SolverConfig, run_lm
from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_to_matrix
from openlamp.core.keys import format_key, is_landmark, key_index, key_prefix, parse_key
from openlamp.core.noise import pose_covariance
from openlamp.core.records import RobotFix, Session, SurveyedLandmark
from openlamp.errors import DataError, KeyFormatError, SolverError

log = logging.getLogger(__name__)

WEAK_SIGMA_M = 100.0
WEAK_SIGMA_RAD = 1.0


class AnchorConfig(BaseModel):
    """How surveyed points become priors, and how the anchored graph is solved."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sigma_m: float = Field(0.01, gt=0.0, le=1000.0)
    """Standard deviation of a surveyed point that gives none (a total station: millimetres; the
    default leaves room for the prism or tag not being exactly where the node or landmark is)."""
    fix_max_gap_s: float = Field(1.0, gt=0.0, le=86_400.0)
    """A fix farther in time than this from every node of its robot is rejected."""
    max_iterations: int = Field(100, ge=1, le=100_000)


@dataclass(frozen=True)
class Anchor:
    """One prior of the anchored graph: a surveyed point pinned to one node."""

    name: str
    """The landmark id, or ``robot@stamp`` for a fix."""
    kind: str
    """``landmark`` or ``fix``."""
    key: int
    target: FloatArray
    """Where the node's position must go (world, m): the survey, less the offset for a fix."""
    sigma_m: float
    surveyed: FloatArray
    offset: FloatArray = field(default_factory=lambda: np.zeros(3))
    """A fix's offset from its node, in the node's frame (zero for a landmark)."""


@dataclass
class Anchors:
    """The priors made from a survey, and what could not be used, counted by reason."""

    anchors: list[Anchor]
    rejected: Counter[str]

    def landmark_ids(self) -> list[str]:
        """The ids of the surveyed landmarks that were used, sorted."""
        return sorted({a.name for a in self.anchors if a.kind == "landmark"})

    def without(self, names: Iterable[str]) -> Anchors:
        """The same anchors less those named (for a k-fold hold-out)."""
        drop = set(names)
        return Anchors([a for a in self.anchors if a.name not in drop], Counter(self.rejected))


def robot_of_key(session: Session, key: int) -> str:
    """The robot that owns a pose key (its prefix when the session does not name it)."""
    prefix = key_prefix(key)
    return session.robots.get(prefix, prefix or "robot")


def pose_keys(session: Session) -> dict[str, list[int]]:
    """Each robot's pose keys in key (time) order."""
    out: dict[str, list[int]] = {}
    for node in session.graph.nodes():
        if isinstance(node.estimate, gtsam.Pose3):
            out.setdefault(robot_of_key(session, node.key), []).append(node.key)
    return {robot: sorted(keys, key=key_index) for robot, keys in sorted(out.items())}


def _pose(session: Session, key: int) -> FloatArray:
    estimate = session.graph.estimate(key)
    if not isinstance(estimate, gtsam.Pose3):
        raise DataError(f"node {format_key(key)} is not an SE(3) pose")
    return pose_to_matrix(estimate)


def _landmark_keys(session: Session, ident: str) -> list[int]:
    """The nodes a surveyed point's id names: an artifact's landmarks, a landmark node or a pose node.

    A pose node stands for a point surveyed where the robot stood at that node (a tag under it, or
    its prism measured while it waited), which is how a g2o file without landmarks can be anchored.
    """
    if ident in session.artifacts:
        return list(session.artifacts[ident][1])
    try:
        key = parse_key(ident)
    except KeyFormatError:
        return []
    if key not in session.graph:
        return []
    estimate = session.graph.estimate(key)
    if isinstance(estimate, gtsam.Pose3) or (isinstance(estimate, np.ndarray) and is_landmark(key)):
        return [key]
    return []


def make_anchors(
    session: Session,
    landmarks: Sequence[SurveyedLandmark] = (),
    fixes: Sequence[RobotFix] = (),
    config: AnchorConfig | None = None,
) -> Anchors:
    """Turn surveyed landmarks and fixes into priors on the session's nodes; count what cannot be used."""
    config = config or AnchorConfig()
    anchors: list[Anchor] = []
    rejected: Counter[str] = Counter()
    for item in landmarks:
        keys = _landmark_keys(session, item.id)
        if not keys:
            rejected[f"landmark {item.id}: no artifact, landmark or pose node of the run has this id"] += 1
            continue
        sigma = item.sigma_m or config.sigma_m
        for key in keys:
            anchors.append(Anchor(item.id, "landmark", key, np.asarray(item.xyz, float), sigma, item.xyz))
    by_robot = pose_keys(session)
    stamped = _stamped_poses(session, by_robot)
    for fix in fixes:
        name = f"{fix.robot}@{fix.stamp:.3f}"
        if fix.robot not in by_robot:
            rejected[f"fix: unknown robot {fix.robot!r}"] += 1
            continue
        if fix.robot not in stamped:
            rejected[f"fix for {fix.robot}: its nodes carry no stamps (a g2o file has none)"] += 1
            continue
        stamps, keys, poses = stamped[fix.robot]
        nearest = int(np.argmin(np.abs(stamps - fix.stamp)))
        if abs(stamps[nearest] - fix.stamp) > config.fix_max_gap_s:
            rejected[f"fix for {fix.robot}: no node within {config.fix_max_gap_s} s of the stamp"] += 1
            continue
        at_fix = lie.interpolate(stamps, poses, np.array([fix.stamp]))[0]
        node = poses[nearest]
        offset = node[:3, :3].T @ (at_fix[:3, 3] - node[:3, 3])
        target = np.asarray(fix.xyz, float) - node[:3, :3] @ offset
        sigma = fix.sigma_m or config.sigma_m
        anchors.append(Anchor(name, "fix", keys[nearest], target, sigma, np.asarray(fix.xyz, float), offset))
    for reason, count in rejected.items():
        log.warning("%s (%d)", reason, count)
    return Anchors(anchors, rejected)


def _stamped_poses(
    session: Session, by_robot: dict[str, list[int]]
) -> dict[str, tuple[FloatArray, list[int], FloatArray]]:
    """Per robot with stamped pose nodes: their stamps in order, their keys and their poses."""
    stamped: dict[str, tuple[FloatArray, list[int], FloatArray]] = {}
    for robot, keys in by_robot.items():
        with_stamp = [k for k in keys if session.graph.node(k).stamp is not None]
        if with_stamp:
            stamps = np.array([session.graph.node(k).stamp for k in with_stamp], dtype=float)
            order = np.argsort(stamps, kind="stable")
            ordered = [with_stamp[i] for i in order]
            stamped[robot] = (stamps[order], ordered, np.stack([_pose(session, k) for k in ordered]))
    return stamped


def _anchor_factor(anchor: Anchor, graph_estimate: object) -> gtsam.NonlinearFactor:
    model = gtsam.noiseModel.Isotropic.Sigma(3, anchor.sigma_m)
    if isinstance(graph_estimate, gtsam.Pose3):
        return gtsam.GPSFactor(anchor.key, anchor.target, model)
    return gtsam.PriorFactorPoint3(anchor.key, anchor.target, model)


def anchored_problem(session: Session, anchors: Anchors, initial: gtsam.Values | None = None) -> Problem:
    """The run's accepted graph plus one prior per anchor, with a weak gauge where a survey decides."""
    graph = session.graph
    accepted = session.accepted_edges()
    problem = build_problem(graph, accepted, initial)
    anchored = {a.key for a in anchors.anchors}
    component_of: dict[int, int] = {}
    for index, component in enumerate(connected_components(graph, accepted)):
        for key in component:
            component_of[key] = index
    surveyed = {component_of[k] for k in anchored if k in component_of}
    factors = gtsam.NonlinearFactorGraph()
    owners = []
    weak = gtsam.noiseModel.Gaussian.Covariance(pose_covariance(3, WEAK_SIGMA_RAD, WEAK_SIGMA_M))
    for i, owner in enumerate(problem.edge_of_factor):
        factor = problem.factors.at(i)
        if owner < 0 and component_of.get(factor.keys()[0]) in surveyed:
            key = factor.keys()[0]
            factor = gtsam.PriorFactorPose3(key, problem.initial.atPose3(key), weak)
        factors.add(factor)
        owners.append(owner)
    for anchor in anchors.anchors:
        if not problem.initial.exists(anchor.key):
            continue
        factors.add(_anchor_factor(anchor, graph.estimate(anchor.key)))
        owners.append(-2)
    return Problem(factors, problem.initial, tuple(owners))


@dataclass(frozen=True)
class Anchored:
    """The corrected graph: every node's corrected estimate (4x4 poses, 3-vector points)."""

    corrected: dict[int, FloatArray]
    initial_error: float
    final_error: float
    iterations: int
    problem: Problem
    values: gtsam.Values

    def position(self, key: int) -> FloatArray:
        """The corrected position of a pose or point node."""
        value = self.corrected[key]
        return value[:3, 3] if value.ndim == 2 else value


def anchor(session: Session, anchors: Anchors, config: AnchorConfig | None = None) -> Anchored:
    """Re-optimise the run's accepted graph with the survey priors; raise DataError when there are none."""
    config = config or AnchorConfig()
    if not anchors.anchors:
        raise DataError("nothing to anchor to: no surveyed landmark or fix matched the run")
    problem = anchored_problem(session, anchors)
    try:
        result = run_lm(problem, SolverConfig(max_iterations=config.max_iterations))
    except SolverError as err:
        raise DataError(f"the anchored graph could not be solved: {err}") from None
    corrected: dict[int, FloatArray] = {}
    for key in session.graph.keys():
        if not result.values.exists(key):
            continue
        estimate = session.graph.estimate(key)
        if isinstance(estimate, gtsam.Pose3):
            corrected[key] = pose_to_matrix(result.values.atPose3(key))
        else:
            corrected[key] = np.asarray(result.values.atPoint3(key), dtype=float)
    return Anchored(
        corrected, result.initial_error, result.final_error, result.iterations, problem, result.values
    )


def anchor_residuals(anchors: Anchors, anchored: Anchored) -> dict[str, float]:
    """Per surveyed point: distance (m) between the survey and where the corrected graph puts it."""
    out: dict[str, list[float]] = {}
    for a in anchors.anchors:
        if a.key not in anchored.corrected:
            continue
        value = anchored.corrected[a.key]
        where = value[:3, 3] + value[:3, :3] @ a.offset if value.ndim == 2 else value
        out.setdefault(a.name, []).append(float(np.linalg.norm(where - a.surveyed)))
    return {name: float(np.mean(v)) for name, v in out.items()}


# --------------------------------------------------------------------------------------------------
# Error at every node


def _yaw(poses: FloatArray) -> FloatArray:
    return np.asarray(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]), dtype=float)


def _pitch(poses: FloatArray) -> FloatArray:
    return np.asarray(np.arcsin(np.clip(-poses[:, 2, 0], -1.0, 1.0)), dtype=float)


def _wrap(angle: FloatArray) -> FloatArray:
    return np.asarray((angle + np.pi) % (2 * np.pi) - np.pi, dtype=float)


@dataclass(frozen=True)
class RobotErrors:
    """One robot's nodes: original and corrected poses, and the original's error at each."""

    robot: str
    keys: tuple[int, ...]
    stamps: FloatArray
    """Node stamps (NaN where a node has none)."""
    original: FloatArray
    corrected: FloatArray

    @property
    def distance_m(self) -> FloatArray:
        """Distance travelled to each node along the corrected trajectory."""
        steps = np.linalg.norm(np.diff(self.corrected[:, :3, 3], axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    @property
    def error_xyz(self) -> FloatArray:
        """Original minus corrected position (world frame), per axis."""
        return np.asarray(self.original[:, :3, 3] - self.corrected[:, :3, 3], dtype=float)

    @property
    def horizontal_m(self) -> FloatArray:
        """Horizontal position error."""
        return np.asarray(np.hypot(self.error_xyz[:, 0], self.error_xyz[:, 1]), dtype=float)

    @property
    def total_m(self) -> FloatArray:
        """Position error magnitude."""
        return np.asarray(np.linalg.norm(self.error_xyz, axis=1), dtype=float)

    @property
    def heading_deg(self) -> FloatArray:
        """Original minus corrected heading (yaw), degrees."""
        return np.degrees(_wrap(_yaw(self.original) - _yaw(self.corrected)))

    def rates(self) -> dict[str, FloatArray]:
        """Yaw rate, pitch rate (deg/s) and speed (m/s) at each node, from the corrected poses."""
        n = len(self.keys)
        if n < 2 or not np.all(np.isfinite(self.stamps)):
            return {}
        dt = np.diff(self.stamps)
        dt = np.where(dt > 1e-6, dt, np.nan)
        yaw = np.degrees(np.diff(np.unwrap(_yaw(self.corrected)))) / dt
        pitch = np.degrees(np.diff(_pitch(self.corrected))) / dt
        speed = np.linalg.norm(np.diff(self.corrected[:, :3, 3], axis=0), axis=1) / dt
        pad = np.array([np.nan])
        return {
            "yaw rate (deg/s)": np.concatenate([pad, yaw]),
            "pitch rate (deg/s)": np.concatenate([pad, pitch]),
            "speed (m/s)": np.concatenate([pad, speed]),
        }


def robot_errors(session: Session, anchored: Anchored) -> dict[str, RobotErrors]:
    """Per robot, the original and corrected pose of every node the anchored solve holds."""
    out = {}
    for robot, keys in pose_keys(session).items():
        keys = [k for k in keys if k in anchored.corrected]
        if not keys:
            continue
        stamps = np.array(
            [np.nan if session.graph.node(k).stamp is None else session.graph.node(k).stamp for k in keys],
            dtype=float,
        )
        original = np.stack([_pose(session, k) for k in keys])
        corrected = np.stack([anchored.corrected[k] for k in keys])
        out[robot] = RobotErrors(robot, tuple(keys), stamps, original, corrected)
    return out


def error_stats(values: FloatArray) -> dict[str, float | int]:
    """RMSE, mean, median, max and last value of an error series (finite values only)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return {"count": 0}
    return {
        "rmse": float(np.sqrt(np.mean(v**2))),
        "mean": float(np.mean(v)),
        "median": float(np.median(v)),
        "max": float(np.max(v)),
        "final": float(v[-1]),
        "count": len(v),
    }


# --------------------------------------------------------------------------------------------------
# How good is the approximation: k-fold hold-out of landmarks


@dataclass(frozen=True)
class KFold:
    """Each surveyed landmark's prediction error when it was left out of the anchoring."""

    ids: tuple[str, ...]
    fold: tuple[int, ...]
    surveyed: FloatArray
    predicted: FloatArray
    """Where the graph anchored to the other folds puts each landmark (NaN: that solve failed)."""
    solves: tuple[Anchored, ...]

    @property
    def errors_m(self) -> FloatArray:
        """Distance between prediction and survey per landmark."""
        return np.asarray(np.linalg.norm(self.predicted - self.surveyed, axis=1), dtype=float)

    @property
    def rmse_m(self) -> float:
        """RMSE of the held-out prediction errors."""
        e = self.errors_m[np.isfinite(self.errors_m)]
        return float(np.sqrt(np.mean(e**2))) if len(e) else float("nan")


def kfold(
    session: Session,
    anchors: Anchors,
    k: int,
    config: AnchorConfig | None = None,
    landmarks: Sequence[SurveyedLandmark] = (),
) -> KFold:
    """Hold out the surveyed landmarks in ``k`` folds (sorted ids, round robin) and predict each."""
    ids = anchors.landmark_ids()
    if k < 2:
        raise DataError(f"--kfold needs K >= 2, got {k}")
    if len(ids) < k:
        raise DataError(
            f"--kfold {k} needs at least {k} surveyed landmarks that match the run, got {len(ids)}"
        )
    surveyed = {a.name: a.surveyed for a in anchors.anchors if a.kind == "landmark"}
    fold_of = {name: i % k for i, name in enumerate(ids)}
    predicted = np.full((len(ids), 3), np.nan)
    solves = []
    for f in range(k):
        held = [name for name in ids if fold_of[name] == f]
        rest = anchors.without(held)
        if not rest.anchors:
            raise DataError("a k-fold solve has no anchors left: survey more landmarks or lower K")
        solved = anchor(session, rest, config)
        solves.append(solved)
        for name in held:
            keys = [a.key for a in anchors.anchors if a.name == name and a.key in solved.corrected]
            if keys:
                predicted[ids.index(name)] = np.mean([solved.position(key) for key in keys], axis=0)
    return KFold(
        tuple(ids),
        tuple(fold_of[name] for name in ids),
        np.array([surveyed[name] for name in ids], dtype=float),
        predicted,
        tuple(solves),
    )


# --------------------------------------------------------------------------------------------------
# Where one more surveyed point would help most


@dataclass(frozen=True)
class Advice:
    """A place to survey one more point, and what it would buy."""

    key: int
    robot: str
    position: FloatArray
    distance_m: float
    sigma_before_m: float
    """RMS position standard deviation over all pose nodes before this point (and earlier picks)."""
    sigma_after_m: float
    """The same after adding a surveyed point here."""
    node_sigma_m: float
    """This node's own position standard deviation before the point."""


def _columns(session: Session, keys: Sequence[int]) -> tuple[dict[int, int], int]:
    """Column of each key's block in GTSAM's sparse Jacobian (keys in sorted order), and the width."""
    offset, out = 0, {}
    for key in sorted(keys):
        out[key] = offset
        offset += 6 if isinstance(session.graph.estimate(key), gtsam.Pose3) else 3
    return out, offset


def _spaced_candidates(
    errors: Mapping[str, RobotErrors], cols: Mapping[int, int], spacing_m: float, max_candidates: int
) -> list[tuple[str, int, float]]:
    """(robot, key, distance) of nodes at least ``spacing_m`` apart along each robot, thinned evenly."""
    candidates: list[tuple[str, int, float]] = []
    for robot, item in errors.items():
        last = -np.inf
        for key, d in zip(item.keys, item.distance_m, strict=True):
            if d - last >= spacing_m and key in cols:
                candidates.append((robot, key, float(d)))
                last = d
    if len(candidates) > max_candidates:
        pick = np.linspace(0, len(candidates) - 1, max_candidates).round().astype(int)
        candidates = [candidates[i] for i in pick]
    return candidates


def _best_pick(
    solver: Any,
    candidates: list[tuple[str, int, float]],
    cols: Mapping[int, int],
    n: int,
    translation: NDArray[np.int64],
    sigma: float,
) -> tuple[float, str, int, float, float] | None:
    """The candidate whose surveyed point would shrink the summed position variance most.

    Returned as (reduction, robot, key, distance, the node's own position sigma); None without one.
    """
    best = None
    for robot, key, d in candidates:
        c = cols[key] + 3
        unit = np.zeros((n, 3))
        unit[c : c + 3, :] = np.eye(3)
        x = solver.solve(unit)
        block = x[c : c + 3]
        gain = np.linalg.inv(block + sigma**2 * np.eye(3))
        cross = x[translation]
        reduction = float(np.sum((cross @ gain) * cross))
        if best is None or reduction > best[0]:
            best = (reduction, robot, key, d, float(np.sqrt(np.trace(block))))
    return best


@deep_stack
def _summed_position_variance(anchored: Anchored, keys: Sequence[int]) -> float:
    """The summed position variance of the pose ``keys`` in the anchored solution (m^2).

    On the deep stack: GTSAM's Bayes tree of a long chain recurses as deep as the chain is long,
    building it and freeing it, so the tree is made and dropped here (``backend.deep_stack``).
    """
    marginals = gtsam.Marginals(anchored.problem.factors, anchored.values)
    total = float(sum(np.trace(marginals.marginalCovariance(k)[3:, 3:]) for k in keys))
    del marginals
    return total


def placement_advice(
    session: Session,
    anchors: Anchors,
    anchored: Anchored,
    count: int = 3,
    spacing_m: float = 5.0,
    sigma_m: float | None = None,
    max_candidates: int = 400,
) -> list[Advice]:
    """Greedy best places for ``count`` more surveyed points among nodes ``spacing_m`` apart.

    A point at node c with noise s shrinks the covariance of everything by
    ``S[:, c] (S[c, c] + s^2 I)^-1 S[c, :]`` (S: the linearised anchored problem's covariance);
    the score is the trace of that over every pose node's position. After each pick the prior is
    added and the problem factorised again.
    """
    sigma = sigma_m or (anchors.anchors[0].sigma_m if anchors.anchors else 0.01)
    linear = anchored.problem.factors.linearize(anchored.values)
    keys = list(linear.keyVector())
    cols, n = _columns(session, keys)
    triplets = linear.sparseJacobian_()
    rows, columns = triplets[0].astype(int) - 1, triplets[1].astype(int) - 1
    keep = columns < n  # the last column is the right-hand side
    jac = sp.csc_matrix((triplets[2][keep], (rows[keep], columns[keep])), shape=(int(rows.max()) + 1, n))
    hessian = (jac.T @ jac).tocsc()
    errors = robot_errors(session, anchored)
    pose_cols = [cols[k] + 3 for r in errors.values() for k in r.keys if k in cols]
    translation = np.array([c + i for c in pose_cols for i in range(3)])
    candidates = _spaced_candidates(errors, cols, spacing_m, max_candidates)
    advice: list[Advice] = []
    node_keys = [k for r in errors.values() for k in r.keys if k in cols]
    try:
        # The summed position variance once, from GTSAM's Bayes tree (cheap); after each pick it
        # drops by exactly the pick's reduction, since the prior added is the one scored.
        total = _summed_position_variance(anchored, node_keys)
    except RuntimeError:
        log.warning("placement advice: the anchored problem is singular; no advice")
        return advice
    for _ in range(count):
        # Symmetric positive definite: a symmetric ordering and no pivoting keep the fill low.
        solver = spla.splu(
            hessian, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
        taken = {a.key for a in advice}
        best = _best_pick(solver, [c for c in candidates if c[1] not in taken], cols, n, translation, sigma)
        if best is None:
            break
        reduction, robot, key, d, own = best
        after = max(total - reduction, 0.0)
        advice.append(
            Advice(
                key,
                robot,
                anchored.position(key),
                d,
                float(np.sqrt(total / len(node_keys))),
                float(np.sqrt(after / len(node_keys))),
                own,
            )
        )
        total = after
        c = cols[key] + 3
        bump = sp.csc_matrix(
            (np.full(3, sigma**-2), (np.arange(c, c + 3), np.arange(c, c + 3))), shape=(n, n)
        )
        hessian = (hessian + bump).tocsc()
    return advice
