"""The SE-Sync objective (Rosen et al., IJRR 2019), to score a solution against published optima.

``f = sum kappa ||R_j - R_i R_ij||_F^2 + tau ||t_j - t_i - R_i t_ij||^2`` over relative-pose edges,
with isotropic weights from each edge's information: in 2D ``tau = 2 / tr(inv(I_tt))`` and
``kappa = I_thth``; in 3D ``tau = 3 / tr(inv(I_tt))`` and ``kappa = 3 / (2 tr(inv(I_RR)))``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import gtsam
import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import PoseGraph


def sesync_objective(
    graph: PoseGraph,
    values: gtsam.Values,
    edge_ids: Sequence[int] | None = None,
    information: Sequence[FloatArray] | None = None,
) -> float:
    """Return the SE-Sync objective of ``values`` over the chosen relative-pose edges.

    ``information`` overrides the edges' matrices (one per edge of the graph), for example with a
    file's raw matrices where openlamp had to repair indefinite ones.
    """
    ids = range(len(graph.edges)) if edge_ids is None else edge_ids
    total = 0.0
    for edge_id in ids:
        edge = graph.edge(edge_id)
        meas = edge.measurement
        if len(edge.keys) != 2 or not isinstance(meas, gtsam.Pose2 | gtsam.Pose3):
            continue
        info = edge.information if information is None else information[edge_id]
        xi: gtsam.Pose2 | gtsam.Pose3
        xj: gtsam.Pose2 | gtsam.Pose3
        if isinstance(meas, gtsam.Pose2):
            xi, xj = values.atPose2(edge.keys[0]), values.atPose2(edge.keys[1])
            tau = 2.0 / float(np.trace(np.linalg.inv(info[:2, :2])))
            kappa = float(info[2, 2])
        else:
            xi, xj = values.atPose3(edge.keys[0]), values.atPose3(edge.keys[1])
            tau = 3.0 / float(np.trace(np.linalg.inv(info[3:, 3:])))
            kappa = 3.0 / (2.0 * float(np.trace(np.linalg.inv(info[:3, :3]))))
        mi, mj, mij = (np.asarray(p.matrix(), dtype=float) for p in (xi, xj, meas))
        d = mi.shape[0] - 1
        ri, ti, rj, tj = mi[:d, :d], mi[:d, d], mj[:d, :d], mj[:d, d]
        rot_res = rj - ri @ mij[:d, :d]
        trans_res = tj - ti - ri @ mij[:d, d]
        total += kappa * float(np.sum(rot_res**2)) + tau * float(trans_res @ trans_res)
    return total


def sesync_weighted_graph(graph: PoseGraph, information: Sequence[FloatArray] | None = None) -> PoseGraph:
    """Return a copy of ``graph`` whose edges carry SE-Sync's isotropic weights.

    Its GTSAM error is, to first order, the SE-Sync objective (``||R - I||_F^2 ~ 2 theta^2``, so
    the rotation information is ``4 kappa`` and the translation information ``2 tau``). Solving it
    checks a solver against published SE-Sync optima on graphs whose anisotropic information makes
    the two objectives disagree (cubicle.g2o). ``information`` overrides as in ``sesync_objective``.
    """
    out = PoseGraph()
    for node in graph.nodes():
        out.add_node(node.key, node.estimate, node.stamp)
    for edge_id, edge in enumerate(graph.edges):
        meas = edge.measurement
        info = edge.information if information is None else information[edge_id]
        if isinstance(meas, gtsam.Pose3) and len(edge.keys) == 2:
            tau = 3.0 / float(np.trace(np.linalg.inv(info[3:, 3:])))
            kappa = 3.0 / (2.0 * float(np.trace(np.linalg.inv(info[:3, :3]))))
            info = np.diag([4 * kappa] * 3 + [2 * tau] * 3)
        elif isinstance(meas, gtsam.Pose2) and len(edge.keys) == 2:
            tau = 2.0 / float(np.trace(np.linalg.inv(info[:2, :2])))
            info = np.diag([2 * tau, 2 * tau, 4 * float(info[2, 2])])
        out.add_edge(replace(edge, information=info))
    return out
