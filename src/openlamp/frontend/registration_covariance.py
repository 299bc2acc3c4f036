"""How sure a lidar odometry's registration is, and where the scene leaves it unsure.

The covariance of a registered sweep from the point-to-plane Hessian of an even sample of its points
(their planes from 40 neighbours each), and the translation directions that too few of those planes
face (a smooth corridor's axis). ``frontend.lidar_odometry`` uses both for every sweep.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from openlamp.core.geometry import FloatArray

_PLANE_NEIGHBOURS = 40
"""Neighbours of a plane: enough to reach past a far point's own scan line, whose few nearest
neighbours lie on one line and leave its "normal" free to point anywhere across the line (along a
corridor, too), faking information there."""


def sampled_planes(points: FloatArray, count: int, tree: Any = None) -> tuple[FloatArray, FloatArray]:
    """An even sample of ``count`` of the points and each one's plane normal (its neighbourhood's
    direction of least spread). ``tree``: small_gicp's KdTree of exactly these points, if built."""
    pts = np.asarray(points, dtype=float)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        pts, tree = pts[finite], None
    k = min(_PLANE_NEIGHBOURS, len(pts))
    if k < 3:
        return pts, np.zeros_like(pts)
    chosen = np.unique(np.linspace(0, len(pts) - 1, min(count, len(pts))).astype(np.intp))
    if tree is None:
        from scipy.spatial import cKDTree

        _, neighbours = cKDTree(pts).query(pts[chosen], k)
    else:
        neighbours, _ = tree.batch_knn_search(pts[chosen], k)
        neighbours = neighbours.astype(np.intp)
    # The scatter about each neighbourhood's mean, as sums: sum(p p^T) - k m m^T.
    around = pts[neighbours]
    mean = around.mean(axis=1)
    scatter = np.swapaxes(around, 1, 2) @ around - k * mean[:, :, None] * mean[:, None, :]
    _, vectors = np.linalg.eigh(scatter)
    return pts[chosen], np.asarray(vectors[:, :, 0], dtype=float)


def plane_hessian(points: FloatArray, normals: FloatArray) -> FloatArray:
    """The point-to-plane Gauss-Newton Hessian ``sum J^T J`` (6x6, GTSAM order, local frame) of points
    on planes with these normals: each residual is a point's distance along its normal."""
    J = np.concatenate([np.cross(points, normals), normals], axis=1)
    return np.asarray(J.T @ J, dtype=float)


def registration_covariance(hessian: FloatArray, error: float, inliers: int, correlated: float) -> FloatArray:
    """The 6x6 covariance (GTSAM order, local frame) of a registered pose, from a point-to-plane Hessian.

    ``hessian`` is ``plane_hessian`` of the sweep's points; ``error`` is small_gicp's final error, half
    the summed Mahalanobis squares of its correspondences, whose shape covariances are flattened to
    unit planes of thickness 1e-3 (so a residual along the normal is weighed by 1 / 2e-3). The residual
    variance along the normals is then at most ``2e-3 * 2 error / (inliers - 6)`` (the a-posteriori
    variance factor; at most, since the error also holds in-plane parts), and the covariance is that
    over the Hessian. Sweep points that share a map voxel share that voxel's error, so their evidence
    is counted ``correlated`` times over (the sweep points a map voxel holds): the covariance is
    multiplied by it. It leaves out the map's own error (the sweeps before): it is the pose's
    uncertainty given the map. A direction that few surfaces face has little information, so its
    variance is large: the covariance grows as the scene degenerates.
    """
    H = 0.5 * (np.asarray(hessian, dtype=float) + np.asarray(hessian, dtype=float).T)
    variance = max(2e-3 * 2.0 * error / max(inliers - 6, 1), 1e-12)
    values, vectors = np.linalg.eigh(H)
    # A numerically singular direction gets the largest eigenvalue over 1e12: finite, and huge.
    values = np.maximum(values, max(float(values[-1]), 1e-12) * 1e-12)
    cov = (vectors / values) @ vectors.T * variance * correlated
    return np.asarray(0.5 * (cov + cov.T), dtype=float)


def weak_translation_directions(normals: FloatArray, min_share: float) -> FloatArray:
    """Unit translation directions that less than ``min_share`` of the surface faces ((k, 3)): the
    eigenvectors of the normals' scatter whose eigenvalue, over the point count, is below it."""
    n = np.asarray(normals, dtype=float)
    if len(n) == 0:
        return np.eye(3)
    values, vectors = np.linalg.eigh(n.T @ n / len(n))
    return np.asarray(vectors[:, values < min_share].T, dtype=float)
