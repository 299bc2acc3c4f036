"""Turning PoseGraph edges into GTSAM factors, and a subset of a graph into a GTSAM problem."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import format_key
from openlamp.core.noise import noise_model, pose_covariance
from openlamp.errors import GraphError

# The gauge anchor is stiff so that it cannot pull against the data: its error at the optimum is ~0.
ANCHOR_SIGMA = 1e-6


def _relative_point_error(
    measured: FloatArray, this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[FloatArray] | None
) -> FloatArray:
    """Error of a point seen from a pose: ``T_world_pose^-1 * p_world - measured``."""
    pose_key, point_key = this.keys()
    pose = values.atPose3(pose_key)
    point = values.atPoint3(point_key)
    h_pose = np.zeros((3, 6), order="F")
    h_point = np.zeros((3, 3), order="F")
    local = pose.transformTo(point, h_pose, h_point)
    if jacobians is not None:
        jacobians[0] = h_pose
        jacobians[1] = h_point
    return np.asarray(local, dtype=float) - measured


def _position_error_2d(
    measured: FloatArray, this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[FloatArray] | None
) -> FloatArray:
    """Error of a planar position fix: ``t_world_pose - measured``."""
    pose = values.atPose2(this.keys()[0])
    if jacobians is not None:
        c, s = np.cos(pose.theta()), np.sin(pose.theta())
        jacobians[0] = np.array([[c, -s, 0.0], [s, c, 0.0]])
    return np.array([pose.x(), pose.y()]) - measured


def edge_factor(edge: Edge) -> gtsam.NonlinearFactor:
    """Return the GTSAM factor of one edge."""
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
    vec = np.asarray(meas, dtype=float).reshape(-1)
    if edge.kind == EdgeKind.UWB_RANGE:
        return gtsam.RangeFactor3D(keys[0], keys[1], float(vec[0]), model)
    if edge.kind == EdgeKind.ATTITUDE:
        # Measured: the gravity direction ("down" in the world, nZ) as seen in the body frame.
        return gtsam.AttitudeFactorPose3(
            keys[0], gtsam.Unit3(vec), model, gtsam.Unit3(np.array([0.0, 0.0, -1.0]))
        )
    if edge.kind == EdgeKind.POSITION_FIX:
        if vec.size == 2:
            return gtsam.CustomFactor(model, [keys[0]], partial(_position_error_2d, vec))
        return gtsam.GPSFactor(keys[0], vec, model)
    if edge.kind in (EdgeKind.LANDMARK, EdgeKind.UWB_DROP) and vec.size == 3:
        return gtsam.CustomFactor(model, list(keys), partial(_relative_point_error, vec))
    raise GraphError(f"{edge!r}: no factor for a {edge.kind.value} edge with a {vec.size}-vector measurement")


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
    owners: list[int] = []
    for edge_id in ids:
        factors.add(edge_factor(graph.edge(edge_id)))
        owners.append(edge_id)
    values = graph.values() if initial is None else initial
    if anchor:
        absolute = {graph.edge(i).keys[0] for i in ids if len(graph.edge(i).keys) == 1}
        for component in connected_components(graph, ids):
            if absolute.intersection(component):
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
