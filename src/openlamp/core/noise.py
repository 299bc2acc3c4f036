"""Noise: the one place where covariances and information matrices are built and checked.

GTSAM's Pose3 tangent order is [rotation, translation]; Pose2's is [x, y, theta]. Every 6x6 or 3x3
matrix in openlamp is in GTSAM order; ``g2o_information_to_gtsam`` converts from g2o's
[translation, rotation] order for SE(3).
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError

_SE3_G2O_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


def chi2_quantile(probability: float, dof: int) -> float:
    """The chi-square quantile of ``probability`` with ``dof`` degrees of freedom.

    The same numbers as ``scipy.stats.chi2.ppf`` (its own formula), without importing scipy.stats,
    which costs every command half a second of start-up.
    """
    from scipy.special import gammaincinv

    return 2.0 * float(gammaincinv(0.5 * dof, probability))


def _sigmas(value: float | Sequence[float], n: int, what: str) -> FloatArray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise DataError(f"{what} sigmas must be finite and positive, got {arr.tolist()}")
    return arr


def pose_covariance(
    dim: int, rotation_sigma_rad: float | Sequence[float], translation_sigma_m: float | Sequence[float]
) -> FloatArray:
    """Return the diagonal covariance of a pose in GTSAM tangent order for ``dim`` 2 or 3."""
    if dim == 3:
        rot = _sigmas(rotation_sigma_rad, 3, "rotation")
        trans = _sigmas(translation_sigma_m, 3, "translation")
        return np.diag(np.concatenate([rot, trans]) ** 2)
    if dim == 2:
        rot = _sigmas(rotation_sigma_rad, 1, "rotation")
        trans = _sigmas(translation_sigma_m, 2, "translation")
        return np.diag(np.concatenate([trans, rot]) ** 2)
    raise DataError(f"pose dimension must be 2 or 3, got {dim}")


def pose_covariances(rotation_sigma_rad: ArrayLike, translation_sigma_m: ArrayLike) -> FloatArray:
    """Return a stack of diagonal 3-D pose covariances (GTSAM order), one per pair of sigmas."""
    rot = np.atleast_1d(np.asarray(rotation_sigma_rad, dtype=float))
    trans = np.atleast_1d(np.asarray(translation_sigma_m, dtype=float))
    rot, trans = np.broadcast_arrays(rot, trans)
    if (
        not (np.all(np.isfinite(rot)) and np.all(np.isfinite(trans)))
        or np.any(rot <= 0)
        or np.any(trans <= 0)
    ):
        raise DataError("pose sigmas must be finite and positive")
    out = np.zeros((len(rot), 6, 6))
    diagonal = np.arange(6)
    out[:, diagonal, diagonal] = np.repeat(np.stack([rot, trans], axis=1), 3, axis=1) ** 2
    return out


def isotropic_covariance(n: int, sigma: float) -> FloatArray:
    """Return ``sigma^2 I`` of size ``n`` (points, ranges, directions)."""
    return np.eye(n) * float(_sigmas(sigma, 1, "isotropic")[0]) ** 2


def check_information(information: ArrayLike, size: int, what: str = "information matrix") -> FloatArray:
    """Return ``information`` as a symmetric ``size x size`` array; raise DataError if not finite or PSD."""
    info = np.asarray(information, dtype=float)
    if info.shape != (size, size):
        raise DataError(f"{what} must be {size}x{size}, got shape {info.shape}")
    if not np.all(np.isfinite(info)):
        raise DataError(f"{what} has non-finite entries")
    sym: FloatArray = np.asarray(0.5 * (info + info.T), dtype=np.float64)
    if np.linalg.eigvalsh(sym)[0] < -1e-9 * max(1.0, float(np.abs(sym).max())):
        raise DataError(f"{what} is not positive semi-definite")
    return sym


def information_from_covariance(covariance: ArrayLike) -> FloatArray:
    """Return the information matrix (inverse) of a positive-definite covariance."""
    cov = np.asarray(covariance, dtype=float)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1] or not np.all(np.isfinite(cov)):
        raise DataError(f"covariance must be a finite square matrix, got shape {cov.shape}")
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise DataError("covariance is not positive definite") from None
    info = np.linalg.inv(cov)
    return np.asarray(0.5 * (info + info.T), dtype=float)


def covariance_from_information(information: ArrayLike) -> FloatArray:
    """Return the covariance of a positive-definite information matrix."""
    return information_from_covariance(information)


def largest_sigma(covariance: ArrayLike) -> float:
    """The standard deviation along a covariance's most uncertain direction."""
    cov = np.asarray(covariance, dtype=float)
    return float(np.sqrt(max(float(np.linalg.eigvalsh(0.5 * (cov + cov.T)).max()), 0.0)))


def g2o_information_to_gtsam(information: ArrayLike) -> FloatArray:
    """Reorder a 6x6 SE(3) information matrix from g2o's [t, R] order to GTSAM's [R, t]."""
    info = np.asarray(information, dtype=float)
    return np.asarray(info[np.ix_(_SE3_G2O_TO_GTSAM, _SE3_G2O_TO_GTSAM)], dtype=float)


def gtsam_information_to_g2o(information: ArrayLike) -> FloatArray:
    """Reorder a 6x6 SE(3) information matrix from GTSAM's [R, t] order to g2o's [t, R]."""
    info = np.asarray(information, dtype=float)
    inverse = np.argsort(_SE3_G2O_TO_GTSAM)
    return np.asarray(info[np.ix_(inverse, inverse)], dtype=float)


def noise_model(information: ArrayLike) -> gtsam.noiseModel.Base:
    """Return the GTSAM Gaussian noise model of an information matrix."""
    info = np.asarray(information, dtype=float)
    return gtsam.noiseModel.Gaussian.Information(info)


def is_positive_semidefinite(information: ArrayLike) -> bool:
    """Return True when a symmetric matrix has no eigenvalue below a small relative tolerance."""
    info = np.asarray(information, dtype=float)
    return bool(np.linalg.eigvalsh(info)[0] >= -1e-9 * max(1.0, float(np.abs(info).max())))


def effective_information(information: ArrayLike) -> FloatArray:
    """Return the information GTSAM really optimises with: ``R^T R`` of its Cholesky factor ``R``.

    For a positive-definite matrix this is the matrix itself. For an indefinite one (real files
    have them, e.g. cubicle.g2o) GTSAM's factorisation quietly repairs it; using the repaired
    matrix everywhere keeps the solver, the robust back-end and written files in agreement.
    """
    info = np.asarray(information, dtype=float)
    if is_positive_semidefinite(info):
        return info
    if np.any(np.diag(info) < 0):
        raise DataError(f"information matrix has a negative diagonal entry: {np.diag(info).tolist()}")
    if np.count_nonzero(info - np.diag(np.diag(info))) == 0:
        raise DataError("information matrix is diagonal but not positive semi-definite")
    r = np.asarray(gtsam.noiseModel.Gaussian.Information(info).R(), dtype=float)
    repaired: FloatArray = r.T @ r
    if not np.all(np.isfinite(repaired)):
        raise DataError("information matrix is indefinite and cannot be repaired")
    return np.asarray(repaired, dtype=float)


def scale_sigmas(covariance: ArrayLike, rotation: float, translation: float) -> FloatArray:
    """A 6x6 GTSAM-order covariance with its rotation sigmas times ``rotation`` and its translation
    sigmas times ``translation`` (the correlations kept)."""
    widen = np.r_[np.full(3, float(rotation)), np.full(3, float(translation))]
    scaled: FloatArray = np.asarray(covariance, dtype=float) * np.outer(widen, widen)
    return scaled


def compose_covariance(cov_a: ArrayLike, T_b: ArrayLike, cov_b: ArrayLike) -> FloatArray:
    """Covariance of ``T_a @ T_b`` from theirs (right perturbations, first order)."""
    ad = lie.adjoint(lie.inverse(np.asarray(T_b, dtype=float)[None]))[0]
    a = np.asarray(cov_a, dtype=float)
    return np.asarray(ad @ a @ ad.T + np.asarray(cov_b, dtype=float), dtype=float)
