"""Scoring a run against a mission's ground truth: loop closures, artifacts, error along the route.

These need true poses at the nodes' stamps, which a simulated mission has (and a surveyed real one
has at a few points only; see ``lamp evaluate`` for that case).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_to_matrix
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.core.noise import compose_covariance, covariance_from_information
from openlamp.core.records import Trajectory
from openlamp.errors import DataError

ARTIFACT_RADIUS_M = 5.0
"""DARPA's scoring radius: a report counts when it lies this close to a true artifact of its class."""


def truth_at(truth: Trajectory, stamps: FloatArray, max_gap_s: float = 0.5) -> FloatArray:
    """True poses at ``stamps`` (interpolated); NaN where the truth does not cover a stamp."""
    stamps = np.asarray(stamps, dtype=float)
    out = np.full((len(stamps), 4, 4), np.nan)
    inside = (stamps >= truth.stamps[0] - max_gap_s) & (stamps <= truth.stamps[-1] + max_gap_s)
    if inside.any():
        clipped = np.clip(stamps[inside], truth.stamps[0], truth.stamps[-1])
        out[inside] = lie.interpolate(truth.stamps, truth.poses, clipped)
    return out


@dataclass(frozen=True)
class ClosureError:
    """How far one loop closure's measured relative pose is from the truth."""

    translation_m: float
    rotation_deg: float
    translation: tuple[float, float, float] | None = None
    """The translation error in the second node's frame, where the closure's covariance lives."""

    def within_sigmas(self, covariance: FloatArray) -> float:
        """How many standard deviations of ``covariance`` (6x6, rotation first) the translation error is."""
        if self.translation is None:
            return float("nan")
        block = np.asarray(covariance, dtype=float)[3:, 3:]
        t = np.asarray(self.translation)
        try:
            return float(np.sqrt(max(float(t @ np.linalg.solve(block, t)), 0.0)))
        except np.linalg.LinAlgError:
            return float("nan")

    def is_false(self, max_m: float = 1.0, max_deg: float = 5.0) -> bool:
        """Whether the closure is wrong by more than ``max_m`` or ``max_deg`` (NaN: unknown, not false)."""
        return bool(self.translation_m > max_m or self.rotation_deg > max_deg)


def closure_error(T_measured: FloatArray, T_true_a: FloatArray, T_true_b: FloatArray) -> ClosureError:
    """Error of a measured ``T_a_b`` against the true poses of a and b in one frame."""
    true = lie.inverse(np.asarray(T_true_a)[None])[0] @ np.asarray(T_true_b)
    error = lie.inverse(true[None])[0] @ np.asarray(T_measured)
    angle = float(np.degrees(lie.rotation_angle(error[None])[0]))
    t = error[:3, 3]
    return ClosureError(float(np.linalg.norm(t)), angle, (float(t[0]), float(t[1]), float(t[2])))


def closure_errors(
    closures: Sequence[tuple[int, int, FloatArray]],
    stamp_of: Callable[[int], float],
    truth_of: Callable[[int], Trajectory | None],
) -> list[ClosureError | None]:
    """Errors of (a, b, T_a_b) closures; None where a node's truth is unknown."""
    out: list[ClosureError | None] = []
    for a, b, T in closures:
        ta, tb = truth_of(a), truth_of(b)
        if ta is None or tb is None:
            out.append(None)
            continue
        pa = truth_at(ta, np.array([stamp_of(a)]))[0]
        pb = truth_at(tb, np.array([stamp_of(b)]))[0]
        if not (np.all(np.isfinite(pa)) and np.all(np.isfinite(pb))):
            out.append(None)
            continue
        out.append(closure_error(T, pa, pb))
    return out


CHI2_3_MEDIAN = 2.366
"""Median of a chi-square variable with 3 degrees of freedom (a 3D error in its own covariance)."""
CHI2_3_95 = 7.815
"""Its 95th percentile."""


def _sigma_scale(nees: tuple[float, ...]) -> float:
    """The factor on the sigmas that would bring the median NEES to an honest one's (NaN without any)."""
    return float(np.sqrt(np.median(nees) / CHI2_3_MEDIAN)) if nees else float("nan")


@dataclass(frozen=True)
class OdometryConsistency:
    """How a robot's odometry edges' covariance compares with their true error over windows of travel.

    Each window composes consecutive odometry edges over ``window_m`` of travel; its NEES is the
    true translation error squared in units of the composed covariance. An honest covariance gives
    a median near ``CHI2_3_MEDIAN``; ``sigma_scale`` is the factor its sigmas would need.
    ``rotation_nees`` and ``rotation_sigma_scale`` are the same for the rotation: the two can be
    wrong by different factors (the simulated sources' rotation sigmas are too large, their
    translation sigmas too small).
    """

    window_m: float
    nees: tuple[float, ...]
    at_m: tuple[float, ...] = ()
    """Odometry travel from the first node to the end of each window (for a plot along the route)."""
    rotation_nees: tuple[float, ...] = ()

    @property
    def windows(self) -> int:
        """How many windows the truth covered."""
        return len(self.nees)

    @property
    def nees_median(self) -> float:
        """The median NEES (NaN without a window)."""
        return float(np.median(self.nees)) if self.nees else float("nan")

    @property
    def sigma_scale(self) -> float:
        """By how much the odometry sigmas are too small (above 1) or too large (below 1)."""
        return _sigma_scale(self.nees)

    @property
    def rotation_sigma_scale(self) -> float:
        """By how much the odometry's rotation sigmas are too small (above 1) or too large (below 1)."""
        return _sigma_scale(self.rotation_nees)

    @property
    def share_beyond_95(self) -> float:
        """Share of windows beyond the 95th percentile of an honest covariance (0.05 expected)."""
        return float(np.mean(np.asarray(self.nees) > CHI2_3_95)) if self.nees else float("nan")


def odometry_consistency(
    graph: PoseGraph, keys: Sequence[int], truth: Trajectory, window_m: float = 20.0
) -> OdometryConsistency:
    """Compare the odometry edges along ``keys`` (one robot's pose nodes, in order) with the truth.

    Windows end where an odometry edge is missing (a gap in the chain) or the truth does not cover
    a node; a window shorter than ``window_m`` at the end is left out.
    """
    if not window_m > 0.0:
        raise DataError(f"the window must be positive, got {window_m} m")
    if graph.pose_dim == 2:
        raise DataError("odometry consistency needs an SE(3) graph, this one is planar")
    keys = list(keys)
    stamps = np.array([graph.node(k).stamp if graph.node(k).stamp is not None else np.nan for k in keys])
    true = truth_at(truth, stamps)
    nees: list[float] = []
    rotation_nees: list[float] = []
    at: list[float] = []
    start, T, cov, travelled, along = 0, np.eye(4), np.zeros((6, 6)), 0.0, 0.0
    for i in range(len(keys) - 1):
        eid = graph.find_edge(EdgeKind.ODOMETRY, (keys[i], keys[i + 1]))
        if eid is None or not np.all(np.isfinite(true[i + 1])) or not np.all(np.isfinite(true[start])):
            start, T, cov, travelled = i + 1, np.eye(4), np.zeros((6, 6)), 0.0
            continue
        edge = graph.edge(eid)
        step = pose_to_matrix(edge.measurement)  # type: ignore[arg-type]
        cov = compose_covariance(cov, step, covariance_from_information(edge.information))
        T = T @ step
        length = float(np.linalg.norm(step[:3, 3]))
        travelled += length
        along += length
        if travelled < window_m:
            continue
        reference = lie.inverse(true[start][None])[0] @ true[i + 1]
        off = lie.inverse(reference[None])[0] @ T  # in the window's last frame, as ``cov``
        error = off[:3, 3]
        nees.append(float(error @ np.linalg.solve(cov[3:, 3:], error)))
        turn = lie.log(off[None])[0, :3]
        rotation_nees.append(float(turn @ np.linalg.solve(cov[:3, :3], turn)))
        at.append(along)
        start, T, cov, travelled = i + 1, np.eye(4), np.zeros((6, 6)), 0.0
    return OdometryConsistency(float(window_m), tuple(nees), tuple(at), tuple(rotation_nees))


@dataclass(frozen=True)
class ArtifactScore:
    """Reported artifacts matched one to one with the true ones of the same class."""

    total: int
    reported: int
    within: int
    """True artifacts with a matched report within the radius."""
    errors_m: tuple[float, ...]
    """Error of every matched pair within the radius."""
    matches: tuple[tuple[int, int, float], ...]
    """(report index, truth index, error) of every match within the radius."""

    @property
    def mean_error_m(self) -> float:
        """Mean error of the matches within the radius (NaN when there is none)."""
        return float(np.mean(self.errors_m)) if self.errors_m else float("nan")


def score_artifacts(
    reported: Sequence[tuple[str, FloatArray]],
    truth: Sequence[tuple[str, FloatArray]],
    radius_m: float = ARTIFACT_RADIUS_M,
) -> ArtifactScore:
    """Match reports to true artifacts (same class, one to one, least total error) and count hits."""
    if radius_m <= 0:
        raise DataError(f"the scoring radius must be positive, got {radius_m}")
    big = 1e9
    cost = np.full((len(reported), len(truth)), big)
    for i, (label, xyz) in enumerate(reported):
        for j, (true_label, true_xyz) in enumerate(truth):
            if label == true_label:
                cost[i, j] = float(np.linalg.norm(np.asarray(xyz) - np.asarray(true_xyz)))
    matches = []
    if cost.size:
        rows, cols = linear_sum_assignment(cost)
        pairs = zip(rows, cols, strict=True)
        matches = [(int(i), int(j), float(cost[i, j])) for i, j in pairs if cost[i, j] <= radius_m]
    errors = tuple(m[2] for m in matches)
    return ArtifactScore(len(truth), len(reported), len(matches), errors, tuple(matches))


def error_along(estimate: Trajectory, truth: Trajectory) -> tuple[FloatArray, FloatArray]:
    """Distance travelled (true, metres) and position error at each estimated pose the truth covers."""
    true = truth_at(truth, estimate.stamps)
    ok = np.all(np.isfinite(true[:, :3, 3]), axis=1)
    true_xyz = true[ok, :3, 3]
    error = np.linalg.norm(estimate.positions[ok] - true_xyz, axis=1)
    steps = np.linalg.norm(np.diff(true_xyz, axis=0), axis=1)
    distance = np.concatenate([[0.0], np.cumsum(steps)])
    return distance, error
