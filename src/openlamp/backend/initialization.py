"""Initial values for hard problems: odometry chaining and a chordal relaxation.

The chordal relaxation (Carlone et al. 2015; what ``gtsam.InitializePose3`` and LAGO do) first
solves for rotations as unconstrained matrices, ``R_j ~ R_i R_ij`` in the least-squares sense,
projects them onto SO(d), then solves the translations linearly given the rotations. Ours anchors
every connected component at its current estimate, so a graph that GTSAM's version declares
indeterminate (cubicle.g2o) still gets a start.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from openlamp.backend.factors import Problem, build_problem, connected_components
from openlamp.core.geometry import FloatArray
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.errors import SolverError

log = logging.getLogger(__name__)

_MIN_WEIGHT_RATIO = 1e-6


def _rotation_translation(pose: gtsam.Pose2 | gtsam.Pose3) -> tuple[FloatArray, FloatArray]:
    mat = np.asarray(pose.matrix(), dtype=float)
    d = mat.shape[0] - 1
    return mat[:d, :d], mat[:d, d]


def _precisions(information: FloatArray, d: int) -> tuple[float, float]:
    """Isotropic rotation and translation precisions of an information matrix (SE-Sync's kappa, tau)."""
    if d == 3:
        rot, trans = information[:3, :3], information[3:, 3:]
    else:
        rot, trans = information[2:, 2:], information[:2, :2]

    def iso(block: FloatArray) -> float:
        try:
            return float(block.shape[0] / np.trace(np.linalg.inv(block)))
        except np.linalg.LinAlgError:
            return float(np.trace(block) / block.shape[0])

    return max(iso(rot), 0.0), max(iso(trans), 0.0)


@dataclass(frozen=True)
class _Relative:
    """The relative-pose edges of a chordal problem as arrays over pose indices."""

    rotations: FloatArray  # (m, d, d) measured R_ij
    translations: FloatArray  # (m, d) measured t_ij
    kappa: FloatArray  # (m,) isotropic rotation precisions
    tau: FloatArray  # (m,) isotropic translation precisions
    src: NDArray[np.int64]
    dst: NDArray[np.int64]


def chordal_initialization(graph: PoseGraph, edge_ids: Sequence[int] | None = None) -> gtsam.Values:
    """Return pose estimates from a chordal relaxation of the chosen relative-pose edges."""
    dim = graph.pose_dim
    if dim is None:
        raise SolverError("chordal initialisation needs a graph with pose nodes")
    ids = list(range(len(graph.edges))) if edge_ids is None else list(edge_ids)
    pose_keys = [k for k in graph.keys() if isinstance(graph.estimate(k), gtsam.Pose2 | gtsam.Pose3)]
    index = {k: i for i, k in enumerate(pose_keys)}
    rel_ids = [
        i
        for i in ids
        if len(graph.edge(i).keys) == 2
        and isinstance(graph.edge(i).measurement, gtsam.Pose2 | gtsam.Pose3)
        and all(k in index for k in graph.edge(i).keys)
        and graph.edge(i).kind != EdgeKind.PRIOR
    ]
    roots = []
    for component in connected_components(graph, rel_ids):
        pose_component = [k for k in component if k in index]
        if pose_component:
            roots.append(pose_component[0])
    rel = _relative(graph, rel_ids, index, dim)
    root_idx = np.array([index[r] for r in roots], dtype=np.int64)
    root_poses = [_rotation_translation(graph.estimate(r)) for r in roots]  # type: ignore[arg-type]
    big = float(np.sqrt(rel.kappa.max(initial=1.0))) * 1e3
    rotations = _chordal_rotations(
        rel, len(pose_keys), dim, root_idx, np.stack([r for r, _ in root_poses]), big
    )
    translations = _chordal_translations(rel, rotations, root_idx, [t for _, t in root_poses], big)
    values = gtsam.Values()
    for i, key in enumerate(pose_keys):
        if dim == 2:
            theta = float(np.arctan2(rotations[i][1, 0], rotations[i][0, 0]))
            values.insert(key, gtsam.Pose2(float(translations[i, 0]), float(translations[i, 1]), theta))
        else:
            values.insert(key, gtsam.Pose3(gtsam.Rot3(rotations[i]), translations[i].copy()))
    for key in graph.keys():
        if key not in index:
            values.insert(key, np.asarray(graph.estimate(key), dtype=float))
    return values


def _relative(graph: PoseGraph, rel_ids: list[int], index: dict[int, int], d: int) -> _Relative:
    """The chosen edges' measurements and weights (floored at a millionth of the largest)."""
    m = len(rel_ids)
    meas_r = np.empty((m, d, d))
    meas_t = np.empty((m, d))
    kappa = np.empty(m)
    tau = np.empty(m)
    src = np.empty(m, dtype=np.int64)
    dst = np.empty(m, dtype=np.int64)
    for e, edge_id in enumerate(rel_ids):
        edge = graph.edge(edge_id)
        meas_r[e], meas_t[e] = _rotation_translation(edge.measurement)  # type: ignore[arg-type]
        kappa[e], tau[e] = _precisions(edge.information, d)
        src[e], dst[e] = index[edge.keys[0]], index[edge.keys[1]]
    kappa = np.maximum(kappa, _MIN_WEIGHT_RATIO * max(float(kappa.max(initial=1.0)), 1e-12))
    tau = np.maximum(tau, _MIN_WEIGHT_RATIO * max(float(tau.max(initial=1.0)), 1e-12))
    return _Relative(meas_r, meas_t, kappa, tau, src, dst)


def _chordal_rotations(
    rel: _Relative, n: int, d: int, root_idx: NDArray[np.int64], root_rot: FloatArray, big: float
) -> FloatArray:
    """Rotations as unconstrained matrices in one sparse least-squares problem, projected onto SO(d).

    Row k of R_j equals row k of R_i times R_ij: one system with d right-hand sides; each component's
    root is held at its current rotation by rows of weight ``big``.
    """
    m = len(rel.kappa)
    rows, cols, vals = [], [], []
    for e in range(m):
        w = np.sqrt(rel.kappa[e])
        base = e * d
        for a in range(d):
            rows.append(base + a)
            cols.append(rel.dst[e] * d + a)
            vals.append(w)
            for b in range(d):
                rows.append(base + a)
                cols.append(rel.src[e] * d + b)
                vals.append(-w * rel.rotations[e][b, a])
    n_rows = m * d
    for r, ridx in enumerate(root_idx):
        for a in range(d):
            rows.append(n_rows + r * d + a)
            cols.append(ridx * d + a)
            vals.append(big)
    a_mat = sp.csr_matrix((vals, (rows, cols)), shape=(n_rows + len(root_idx) * d, n * d))
    rhs = np.zeros((a_mat.shape[0], d))
    for r in range(len(root_idx)):
        # Row k of the root's rotation, component a, goes into column k.
        rhs[n_rows + r * d : n_rows + (r + 1) * d, :] = big * root_rot[r].T
    rot_rows = _least_squares(a_mat, rhs)  # (n*d, d): entry [i*d + a, k] = R_i[k, a]
    rotations = np.empty((n, d, d))
    for i in range(n):
        block = rot_rows[i * d : (i + 1) * d, :].T
        u, _, vt = np.linalg.svd(block)
        fix = np.ones(d)
        fix[-1] = np.sign(np.linalg.det(u @ vt)) or 1.0
        rotations[i] = (u * fix) @ vt
    return rotations


def _chordal_translations(
    rel: _Relative, rotations: FloatArray, root_idx: NDArray[np.int64], root_t: list[FloatArray], big: float
) -> FloatArray:
    """Translations given the rotations: t_j - t_i = R_i t_ij, one incidence matrix for every coordinate."""
    m, n, d = len(rel.tau), len(rotations), rotations.shape[1]
    w = np.sqrt(rel.tau)
    inc = sp.csr_matrix(
        (np.concatenate([w, -w]), (np.concatenate([np.arange(m)] * 2), np.concatenate([rel.dst, rel.src]))),
        shape=(m, n),
    )
    anchor_rows = sp.csr_matrix(
        (np.full(len(root_idx), big), (np.arange(len(root_idx)), root_idx)), shape=(len(root_idx), n)
    )
    t_mat = sp.vstack([inc, anchor_rows]).tocsr()
    t_rhs = np.zeros((m + len(root_idx), d))
    t_rhs[:m] = w[:, None] * np.einsum("eab,eb->ea", rotations[rel.src], rel.translations)
    for r, t in enumerate(root_t):
        t_rhs[m + r] = big * t
    return _least_squares(t_mat, t_rhs)


def _least_squares(a_mat: sp.csr_matrix, rhs: FloatArray) -> FloatArray:
    normal = (a_mat.T @ a_mat).tocsc()
    try:
        factor = spla.splu(normal)
    except RuntimeError as err:
        raise SolverError(f"chordal relaxation is singular: {err}") from None
    out = factor.solve(np.asarray(a_mat.T @ rhs))
    if not np.all(np.isfinite(out)):
        raise SolverError("chordal relaxation produced non-finite values")
    return np.asarray(out, dtype=float)


def gtsam_chordal_initialization(graph: PoseGraph, edge_ids: Sequence[int] | None = None) -> gtsam.Values:
    """Return GTSAM's own chordal start (``InitializePose3`` in 3D, LAGO in 2D), for comparison."""
    problem = build_problem(graph, edge_ids)
    try:
        if graph.pose_dim == 2:
            return gtsam.lago.initialize(_diagonal_pose2_factors(graph, problem))
        return gtsam.InitializePose3.initialize(problem.factors)
    except (RuntimeError, ValueError) as err:
        raise SolverError(f"GTSAM's chordal initialisation failed: {err}") from None


def _diagonal_pose2_factors(graph: PoseGraph, problem: Problem) -> gtsam.NonlinearFactorGraph:
    """LAGO accepts only diagonal noise: keep each edge's marginal sigmas, drop correlations."""
    factors = gtsam.NonlinearFactorGraph()
    for i, owner in enumerate(problem.edge_of_factor):
        if owner < 0:
            factors.add(problem.factors.at(i))
            continue
        edge = graph.edge(owner)
        if not isinstance(edge.measurement, gtsam.Pose2) or len(edge.keys) != 2:
            continue
        sigmas = np.sqrt(np.diag(np.linalg.pinv(edge.information)))
        model = gtsam.noiseModel.Diagonal.Sigmas(np.maximum(sigmas, 1e-9))
        factors.add(gtsam.BetweenFactorPose2(edge.keys[0], edge.keys[1], edge.measurement, model))
    return factors
