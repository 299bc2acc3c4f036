"""SE(3) and SE(2) helpers over gtsam poses, and conversions to arrays and matrices.

Quaternions are always ``quat_wxyz`` unless a name says otherwise; transforms are ``T_target_source``.
"""

from __future__ import annotations

from typing import TypeAlias

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from openlamp.errors import DataError

Pose: TypeAlias = gtsam.Pose2 | gtsam.Pose3
FloatArray: TypeAlias = NDArray[np.float64]


def pose3_from_xyz_quat(values: ArrayLike) -> gtsam.Pose3:
    """Build a Pose3 from ``(x, y, z, qw, qx, qy, qz)``; the quaternion is normalised, not required unit."""
    arr = _finite(values, 7, "pose (x, y, z, qw, qx, qy, qz)")
    quat = arr[3:]
    norm = float(np.linalg.norm(quat))
    if norm < 1e-9:
        raise DataError(f"quaternion {quat.tolist()} has zero length")
    qw, qx, qy, qz = quat / norm
    return gtsam.Pose3(gtsam.Rot3.Quaternion(qw, qx, qy, qz), arr[:3])


def pose_yaml(T: ArrayLike) -> dict[str, list[float]]:
    """A 4x4 pose as the plain lists files carry: ``xyz`` and ``quat_wxyz`` (scipy's sign)."""
    from scipy.spatial.transform import Rotation  # here: its import costs every command 0.3 s

    matrix = np.asarray(T, dtype=float)
    x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
    return {"xyz": [float(v) for v in matrix[:3, 3]], "quat_wxyz": [float(w), float(x), float(y), float(z)]}


def pose3_to_xyz_quat(pose: gtsam.Pose3) -> FloatArray:
    """Return ``(x, y, z, qw, qx, qy, qz)`` of a Pose3, with ``qw >= 0``."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(pose.rotation().matrix(), dtype=float)).as_quat()
    wxyz: FloatArray = np.array([w, x, y, z], dtype=np.float64)
    if wxyz[0] < 0:
        wxyz = -wxyz
    return np.concatenate([np.asarray(pose.translation(), dtype=float), wxyz])


def pose2_from_xyt(values: ArrayLike) -> gtsam.Pose2:
    """Build a Pose2 from ``(x, y, theta)``."""
    arr = _finite(values, 3, "pose (x, y, theta)")
    return gtsam.Pose2(float(arr[0]), float(arr[1]), float(arr[2]))


def pose2_to_xyt(pose: gtsam.Pose2) -> FloatArray:
    """Return ``(x, y, theta)`` of a Pose2."""
    return np.array([pose.x(), pose.y(), pose.theta()], dtype=float)


def pose_from_matrix(matrix: ArrayLike) -> Pose:
    """Build a Pose2 from a 3x3 or a Pose3 from a 4x4 homogeneous matrix (rotation re-orthonormalised)."""
    mat = np.asarray(matrix, dtype=float)
    if mat.shape not in ((3, 3), (4, 4)) or not np.all(np.isfinite(mat)):
        raise DataError(f"expected a finite 3x3 or 4x4 homogeneous matrix, got shape {mat.shape}")
    n = mat.shape[0] - 1
    rot = project_to_rotation(mat[:n, :n])
    if n == 2:
        return gtsam.Pose2(float(mat[0, 2]), float(mat[1, 2]), float(np.arctan2(rot[1, 0], rot[0, 0])))
    return gtsam.Pose3(gtsam.Rot3(rot), mat[:3, 3].copy())


def pose_to_matrix(pose: Pose) -> FloatArray:
    """Return the homogeneous matrix of a Pose2 (3x3) or Pose3 (4x4)."""
    return np.asarray(pose.matrix(), dtype=float)


def checked_transform(matrix: ArrayLike, name: str) -> FloatArray:
    """Return ``matrix`` as a float 4x4 array; raise DataError naming ``name`` if it is not finite 4x4."""
    mat = np.asarray(matrix, dtype=float)
    if mat.shape != (4, 4) or not np.all(np.isfinite(mat)):
        raise DataError(f"{name} must be a finite 4x4 matrix")
    return mat


def project_to_rotation(matrix: ArrayLike) -> FloatArray:
    """Return the rotation matrix nearest to ``matrix`` in the Frobenius norm (determinant +1)."""
    mat = np.asarray(matrix, dtype=float)
    u, _, vt = np.linalg.svd(mat)
    d = np.ones(mat.shape[0])
    d[-1] = np.sign(np.linalg.det(u @ vt)) or 1.0
    return np.asarray((u * d) @ vt, dtype=float)


def tangent_dim(pose: Pose) -> int:
    """Return the tangent dimension of a pose: 3 for SE(2), 6 for SE(3)."""
    return 3 if isinstance(pose, gtsam.Pose2) else 6


def identity_like(pose: Pose) -> Pose:
    """Return the identity of the same group as ``pose``."""
    return gtsam.Pose2() if isinstance(pose, gtsam.Pose2) else gtsam.Pose3()


def pose_is_finite(pose: Pose) -> bool:
    """Return True when every entry of the pose's matrix is finite."""
    return bool(np.all(np.isfinite(pose.matrix())))


def translation_of(pose: Pose) -> FloatArray:
    """Return the translation of a pose as a 3-vector (z = 0 for SE(2))."""
    if isinstance(pose, gtsam.Pose2):
        return np.array([pose.x(), pose.y(), 0.0])
    return np.asarray(pose.translation(), dtype=float)


def rotation_angle(pose: Pose) -> float:
    """Return the rotation angle of a pose in radians, in [0, pi]."""
    if isinstance(pose, gtsam.Pose2):
        return abs(float(np.arctan2(np.sin(pose.theta()), np.cos(pose.theta()))))
    return float(np.linalg.norm(gtsam.Rot3.Logmap(pose.rotation())))


def poses_equal(a: Pose, b: Pose, tol: float = 1e-9) -> bool:
    """Return True when two poses of the same group have matrices within ``tol``."""
    return type(a) is type(b) and bool(np.allclose(a.matrix(), b.matrix(), atol=tol, rtol=0.0))


def _finite(values: ArrayLike, size: int, what: str) -> FloatArray:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.size != size:
        raise DataError(f"{what} needs {size} numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{what} has non-finite values: {arr.tolist()}")
    return arr
