"""What two scans' surfaces hold of a relative pose: the translation directions and rotation axes left free.

A registration's Hessian does not say which way a scene is degenerate (see ``verify``), so the verifier
looks at the surfaces themselves. A translation along ``d`` moves a point off its surface by ``d . n``
(its normal); a rotation about an axis ``a`` through the sensor by ``a . (p x n)``. Where few points
have a component along a direction or axis, the scans hold it weakly, whatever the fit's residual says:
a smooth corridor's axis for the translation, the view axis of a forward-looking lidar in a round drift
for the rotation (its 70 deg cone sees the walls all around that axis, and a roll moves them along
themselves).

Everything here is in the source scan's frame: GTSAM perturbs a Pose3 on the right, so the tangent
space of a closure's covariance is there.
"""

from __future__ import annotations

import numpy as np

from openlamp.core import lie
from openlamp.core.geometry import FloatArray


def translation_observability(normals: FloatArray) -> tuple[FloatArray, FloatArray]:
    """How well the surfaces constrain each principal translation direction: shares and directions.

    The directions are the eigenvectors of the mean normal outer product; each one's share is its
    eigenvalue (the normals' energy along it, all of it summing to 1) over what the normals' tilt lets
    it reach: level normals (walls) are all a level direction can get, vertical ones (floor, ceiling)
    all the vertical can. So the share does not depend on how much floor and ceiling a lidar's
    vertical field of view takes in: a corridor's axis has a share near 0 on a 30 deg VLP-16 and a
    90 deg OS0-128 alike, and the wall across it near 1. The scan's z axis is taken as up.
    """
    n = _finite_rows(np.asarray(normals, dtype=float))
    if len(n) == 0:
        return np.zeros(3), np.eye(3)
    values, vectors = np.linalg.eigh(n.T @ n / len(n))
    values = values / max(float(values.sum()), 1e-12)
    vertical = float(np.mean(n[:, 2] ** 2) / max(float(np.mean((n**2).sum(axis=1))), 1e-12))
    reach = (1.0 - vertical) * (1.0 - vectors[2] ** 2) + vertical * vectors[2] ** 2
    return np.clip(values / np.maximum(reach, 1e-12), 0.0, 1.0), vectors


def rotation_observability(points: FloatArray, normals: FloatArray) -> tuple[FloatArray, FloatArray]:
    """How well the surfaces constrain each principal rotation axis through the sensor: shares and axes.

    A rotation by a small angle about axis ``a`` moves a point off its surface by ``a . (p x n)``
    times the angle, and a translation ``t`` by ``t . n``. What holds a rotation is what the
    translation cannot take up: the lever arms' information with the translation solved out (its
    Schur complement), whose eigenvectors are the axes. Each one's share is its eigenvalue over the
    lever arms' total about the sensor. The points are scaled by their RMS range first: the shares
    compare the axes of one scene and do not depend on its size. A scene seen all around holds every
    axis alike (about a third each); a forward-looking lidar's cone in a round drift holds its view
    axis with a hundredth, and a small patch of wall a few metres ahead holds a tilt little, though
    its lever arms about the sensor are long: a tilt there is mostly a shift of the patch.
    """
    arms, n = _lever_arms(points, normals)
    if len(arms) == 0:
        return np.zeros(3), np.eye(3)
    H_rr, H_rt = arms.T @ arms / len(arms), arms.T @ n / len(arms)
    held = H_rr + H_rt @ _shift_per_turn(n, H_rt)
    values, vectors = np.linalg.eigh(0.5 * (held + held.T))
    return np.clip(values / max(float(np.trace(H_rr)), 1e-12), 0.0, 1.0), vectors


def _lever_arms(points: FloatArray, normals: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The finite rows' lever arms ``p x n`` (``p`` over its RMS range) and their normals."""
    p = np.asarray(points, dtype=float)
    n = np.asarray(normals, dtype=float)
    finite = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(n), axis=1)
    p, n = p[finite], n[finite]
    if len(p) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    scale = max(float(np.sqrt(np.mean((p**2).sum(axis=1)))), 1e-12)
    return np.cross(p / scale, n), n


def _shift_per_turn(normals: FloatArray, H_rt: FloatArray) -> FloatArray:
    """The scaled translation that best undoes a unit rotation's move off the surfaces (3 x 3).

    A translation direction the normals hardly reach (a corridor's axis) takes no part: the
    translation's own test handles it, and its near-zero information would turn noise into metres."""
    values, vectors = np.linalg.eigh(normals.T @ normals / len(normals))
    inverse = np.where(values > 1e-3 * max(float(values.max()), 1e-12), 1.0 / np.maximum(values, 1e-300), 0.0)
    return np.asarray(-((vectors * inverse) @ vectors.T) @ H_rt.T, dtype=float)


def placed_in_source(
    target_points: FloatArray, target_normals: FloatArray, T_target_source: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The target's points and normals moved into the source's frame by ``T_target_source``."""
    R, t = T_target_source[:3, :3], T_target_source[:3, 3]
    return (np.asarray(target_points) - t) @ R, np.asarray(target_normals) @ R


def weakness(shares: FloatArray, share: float) -> FloatArray:
    """How free each direction is, from 0 (its share at ``share`` or more) to 1 (a share of 0)."""
    return np.asarray(np.clip((share - shares) / share, 0.0, 1.0), dtype=float)


def stretch(vectors: FloatArray, free: FloatArray, sigma: float) -> FloatArray:
    """The extra covariance along ``vectors`` as free as ``free`` says (``sigma`` where fully free)."""
    return np.asarray((vectors * (sigma * free) ** 2) @ vectors.T, dtype=float)


def rotation_floor(shares: FloatArray, axes: FloatArray, share: float, floor_rad: float) -> FloatArray:
    """The rotation floor's extra covariance along axes held by less than ``share``.

    The floor (``GicpConfig.min_sigma_deg``) is what a registration's rotation is worth about an
    axis the surfaces hold well; about one holding a fraction ``f`` of that share it is worth
    ``1/sqrt(f)`` of it, as information grows with the points' lever arms squared. So a forward-
    looking lidar's closures say honestly that their roll is loose (a Mid-70's accepted closures in
    a simulated mine were 1 to 3 deg off about the view axis against a 0.5 deg floor), and a 360 deg
    lidar's are unchanged.
    """
    factor = share / np.maximum(np.asarray(shares, dtype=float), share * 1e-4)
    extra = floor_rad**2 * np.clip(factor - 1.0, 0.0, None)
    return np.asarray((axes * extra) @ axes.T, dtype=float)


def keep_guess_along(T: FloatArray, guess: FloatArray, vectors: FloatArray, share: FloatArray) -> FloatArray:
    """``T_target_source`` moved towards ``guess`` along source-frame ``vectors``, by ``share`` of each."""
    R = T[:3, :3]
    moved = vectors.T @ (R.T @ (T[:3, 3] - guess[:3, 3]))
    out = np.array(T, dtype=float)
    out[:3, 3] -= R @ (vectors @ (np.asarray(share, dtype=float) * moved))
    return out


def keep_guess_about(T: FloatArray, guess: FloatArray, axes: FloatArray, share: FloatArray) -> FloatArray:
    """``T_target_source`` turned towards ``guess`` about source-frame ``axes`` through the sensor, by
    ``share`` of each (the sensor's place, ``T``'s translation, stays)."""
    R_guess = np.asarray(guess[:3, :3], dtype=float)
    turn = lie.so3_log((R_guess.T @ T[:3, :3])[None])[0]  # T = guess * exp(turn): in the source frame
    turn = turn - axes @ (np.asarray(share, dtype=float) * (axes.T @ turn))
    out = np.array(T, dtype=float)
    out[:3, :3] = R_guess @ lie.so3_exp(turn[None])[0]
    return out


def guess_kept(covariance: FloatArray, axes: FloatArray, share: FloatArray) -> FloatArray:
    """The extra rotation covariance of a closure that kept ``share`` of its guess about ``axes``.

    What is kept is the estimate's own, not a measurement: the closure's information about such an
    axis is what is left of the registration's, ``(1 - share)`` of it in sigma, so that neither the
    back-end nor the odometry's calibration counts the estimate twice."""
    kept = np.clip(np.asarray(share, dtype=float), 0.0, 0.99)
    along = np.einsum("ik,ij,jk->k", axes, covariance, axes)
    return np.asarray((axes * (along * (1.0 / (1.0 - kept) ** 2 - 1.0))) @ axes.T, dtype=float)


def _finite_rows(a: FloatArray) -> FloatArray:
    """The rows of ``a`` with no NaN or infinity."""
    return a[np.all(np.isfinite(a), axis=1)]
