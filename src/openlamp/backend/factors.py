"""Turning PoseGraph edges into GTSAM factors, and a subset of a graph into a GTSAM problem."""

from __future__ import annotations

import weakref
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import format_key
from openlamp.core.noise import noise_model, pose_covariance
from openlamp.errors import GraphError

# The gauge anchor is stiff so that it cannot pull against the data: its error at the optimum is ~0.
ANCHOR_SIGMA = 1e-6


UWB_CAUCHY_K = 1.0
"""Cauchy kernel width for UWB ranges, in sigmas of the range."""


def bearing_range_information(relative: FloatArray, information: FloatArray) -> FloatArray:
    """Turn the information of a relative position into that of GTSAM's (bearing, range) error.

    A point seen from a pose is written as a native ``BearingRangeFactor3D`` (GNC cannot use
    Python factors). With bearing ``b``, range ``r`` and ``B`` the tangent basis of ``b``, the
    first-order map from position to (bearing, range) is ``J = [B^T (I - b b^T) / r; b^T]``.
    """
    r = float(np.linalg.norm(relative))
    if r < 1e-9:
        raise GraphError("a relative position of zero length has no bearing")
    b = relative / r
    basis = np.asarray(gtsam.Unit3(b).basis(), dtype=float)
    jac = np.vstack([basis.T @ (np.eye(3) - np.outer(b, b)) / r, b[None, :]])
    jac_inv = np.linalg.inv(jac)
    out = jac_inv.T @ information @ jac_inv
    return np.asarray(0.5 * (out + out.T), dtype=float)


_FACTORS: weakref.WeakKeyDictionary[Edge, tuple[int, gtsam.NonlinearFactor]] = weakref.WeakKeyDictionary()
"""The factor made for each edge: edges are immutable, and a base station re-solving a graph of
50 000 edges after each loop closure spent a tenth of its time making the same factors again."""


def edge_factor(edge: Edge, pose_dim: int = 3) -> gtsam.NonlinearFactor:
    """Return the GTSAM factor of one edge of a graph of SE(``pose_dim``) poses.

    Every factor is a native GTSAM one, so that GNC can clone it. Solvers never change a factor, so
    the one made for an edge is kept and given again as long as the edge lives.
    """
    cached = _FACTORS.get(edge)
    if cached is not None and cached[0] == pose_dim:
        return cached[1]
    factor = _make_factor(edge, pose_dim)
    _FACTORS[edge] = (pose_dim, factor)
    return factor


def _make_factor(edge: Edge, pose_dim: int) -> gtsam.NonlinearFactor:
    model = noise_model(edge.information)
    meas = edge.measurement
    keys = edge.keys
    if isinstance(meas, gtsam.Pose2):
        if edge.kind == EdgeKind.PRIOR:
            return gtsam.PriorFactorPose2(keys[0], meas, model)
        return gtsam.BetweenFactorPose2(keys[0], keys[1], meas, model)
    if isinstance(meas, gtsam.Pose3):
        if edge.kind == EdgeKind.PRIOR:
            return gtsam.PriorFactorPose3(keys[0], meas, model)
        return gtsam.BetweenFactorPose3(keys[0], keys[1], meas, model)
    return _vector_factor(edge, np.asarray(meas, dtype=float).reshape(-1), model, pose_dim)


def _vector_factor(
    edge: Edge, vec: FloatArray, model: gtsam.noiseModel.Base, pose_dim: int
) -> gtsam.NonlinearFactor:
    """The factor of an edge whose measurement is a vector: a fix, a range, an attitude, a sighting."""
    keys = edge.keys
    kind = edge.kind
    if kind == EdgeKind.POSITION_FIX and vec.size == 2:
        return gtsam.PoseTranslationPrior2D(keys[0], vec, model)
    if kind == EdgeKind.POSITION_FIX and vec.size == 3:
        return gtsam.GPSFactor(keys[0], vec, model)
    if kind == EdgeKind.UWB_RANGE and vec.size == 1:
        factory = gtsam.RangeFactor2D if pose_dim == 2 else gtsam.RangeFactor3D
        # Ranges out of line of sight are longer by up to metres: a Cauchy kernel keeps them from
        # bending the graph (they are too many and too cheap to check one by one).
        robust = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(UWB_CAUCHY_K), model
        )
        return factory(keys[0], keys[1], float(vec[0]), robust)
    if pose_dim == 2:
        raise GraphError(f"{edge!r}: a {kind.value} edge needs an SE(3) graph, this one is planar")
    if kind == EdgeKind.ATTITUDE and vec.size == 3:
        # Measured: the world's "down" as seen in the body frame (an IMU at rest).
        return gtsam.AttitudeFactorPose3(
            keys[0], gtsam.Unit3(np.array([0.0, 0.0, -1.0])), model, gtsam.Unit3(vec)
        )
    if kind in (EdgeKind.LANDMARK, EdgeKind.UWB_DROP) and vec.size == 3:
        info = bearing_range_information(vec, edge.information)
        br_model = gtsam.noiseModel.Gaussian.Information(info)
        return gtsam.BearingRangeFactor3D(
            keys[0], keys[1], gtsam.Unit3(vec), float(np.linalg.norm(vec)), br_model
        )
    raise GraphError(f"{edge!r}: no factor for a {kind.value} edge with a {vec.size}-vector measurement")


@dataclass(frozen=True)
class Problem:
    """A GTSAM factor graph built from chosen edges, with the edge id of every factor (-1: anchor)."""

    factors: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    edge_of_factor: tuple[int, ...]

    @property
    def anchors(self) -> int:
        """Return how many gauge anchors were added."""
        return sum(1 for e in self.edge_of_factor if e < 0)


def connected_components(graph: PoseGraph, edge_ids: Iterable[int]) -> list[list[int]]:
    """Return the node keys of each connected component of the chosen edges (isolated nodes alone)."""
    parent = {k: k for k in graph.keys()}

    def find(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for edge_id in edge_ids:
        keys = graph.edge(edge_id).keys
        for other in keys[1:]:
            a, b = find(keys[0]), find(other)
            if a != b:
                parent[max(a, b)] = min(a, b)
    groups: dict[int, list[int]] = {}
    for key in graph.keys():
        groups.setdefault(find(key), []).append(key)
    return list(groups.values())


def build_problem(
    graph: PoseGraph,
    edge_ids: Sequence[int] | None = None,
    initial: gtsam.Values | None = None,
    anchor: bool = True,
) -> Problem:
    """Build the factor graph of the chosen edges (all by default).

    With ``anchor``, every connected component without an absolute factor gets a stiff prior on its
    first pose at its current estimate, so the system is never indeterminate.
    """
    ids = list(range(len(graph.edges))) if edge_ids is None else list(edge_ids)
    factors = gtsam.NonlinearFactorGraph()
    owners: list[int] = list(ids)
    pose_dim = graph.pose_dim or 3
    # Only a full prior, or position fixes on enough nodes, fixes the gauge; attitude alone leaves
    # position and heading free. One pass over the edges gathers what the anchors need too.
    priors: set[int] = set()
    fixes: set[int] = set()
    touched: set[int] = set()
    for edge_id in ids:
        edge = graph.edge(edge_id)
        factors.add(edge_factor(edge, pose_dim))
        touched.update(edge.keys)
        if edge.kind == EdgeKind.PRIOR:
            priors.add(edge.keys[0])
        elif edge.kind == EdgeKind.POSITION_FIX:
            fixes.add(edge.keys[0])
    values = graph.values() if initial is None else initial
    if anchor:
        needed_fixes = 2 if graph.pose_dim == 2 else 3
        for component in connected_components(graph, ids):
            if len(component) == 1 and component[0] not in touched and not _is_pose(graph, component[0]):
                # A landmark whose every sighting was rejected: nothing constrains it, so it is
                # left out of the problem and keeps its estimate.
                if values.exists(component[0]):
                    values = gtsam.Values(values)
                    values.erase(component[0])
                continue
            members = set(component)
            if priors & members or len(fixes & members) >= needed_fixes:
                continue
            root = next((k for k in component if _is_pose(graph, k)), None)
            if root is None:
                raise GraphError(
                    f"component of {format_key(component[0])} has no pose node and no absolute factor"
                )
            pose = values.atPose2(root) if graph.pose_dim == 2 else values.atPose3(root)
            factors.add(anchor_factor(root, pose))
            owners.append(-1)
    return Problem(factors, values, tuple(owners))


def _is_pose(graph: PoseGraph, key: int) -> bool:
    return isinstance(graph.estimate(key), gtsam.Pose2 | gtsam.Pose3)


def anchor_factor(key: int, pose: gtsam.Pose2 | gtsam.Pose3) -> gtsam.NonlinearFactor:
    """Return the stiff prior that fixes the gauge of a component at ``pose``."""
    if isinstance(pose, gtsam.Pose2):
        model = gtsam.noiseModel.Gaussian.Covariance(pose_covariance(2, ANCHOR_SIGMA, ANCHOR_SIGMA))
        return gtsam.PriorFactorPose2(key, pose, model)
    model = gtsam.noiseModel.Gaussian.Covariance(pose_covariance(3, ANCHOR_SIGMA, ANCHOR_SIGMA))
    return gtsam.PriorFactorPose3(key, pose, model)
