"""Batched SE(2)/SE(3) operations on stacks of homogeneous matrices, in GTSAM's conventions.

Consistency checks evaluate tens of thousands of cycles at once, which is too slow one gtsam
object at a time. These functions take arrays of shape ``(N, d+1, d+1)``. Tangent order follows
GTSAM: ``[omega, v]`` for SE(3), ``[v_x, v_y, omega]`` for SE(2); adjoints match
``Pose3.AdjointMap`` and ``Pose2.AdjointMap``.

The rotation log and exponential, and the slerp of ``interpolate``, are written out in numpy rather
than taken from scipy's ``Rotation``: the front end calls them on one to a few matrices at a time,
thousands of times a second, where building a ``Rotation`` costs more than the arithmetic. They
follow scipy's algorithms (Shepperd's quaternion extraction, scipy's canonical sign at pi), so on
rotation matrices (orthogonal to rounding; scipy would orthogonalise worse ones first) the results
agree with scipy's to rounding.
"""

from __future__ import annotations

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError


def inverse(t: FloatArray) -> FloatArray:
    """Return the inverses of a stack of homogeneous transforms."""
    d = t.shape[-1] - 1
    out = np.zeros_like(t)
    rt = np.swapaxes(t[..., :d, :d], -1, -2)
    out[..., :d, :d] = rt
    out[..., :d, d] = -np.einsum("...ab,...b->...a", rt, t[..., :d, d])
    out[..., d, d] = 1.0
    return out


def tangent_size(t: FloatArray) -> int:
    """Return 3 for SE(2) stacks and 6 for SE(3) stacks."""
    return 3 if t.shape[-1] == 3 else 6


def skew(v: FloatArray) -> FloatArray:
    """Return the skew-symmetric (cross-product) matrices of a stack of 3-vectors."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def adjoint(t: FloatArray) -> FloatArray:
    """Return the adjoint matrices of a stack of transforms (GTSAM's ``AdjointMap``)."""
    if t.shape[-1] == 3:
        out = np.zeros((*t.shape[:-2], 3, 3))
        out[..., :2, :2] = t[..., :2, :2]
        out[..., 0, 2] = t[..., 1, 2]
        out[..., 1, 2] = -t[..., 0, 2]
        out[..., 2, 2] = 1.0
        return out
    rot = t[..., :3, :3]
    out = np.zeros((*t.shape[:-2], 6, 6))
    out[..., :3, :3] = rot
    out[..., 3:, 3:] = rot
    out[..., 3:, :3] = skew(t[..., :3, 3]) @ rot
    return out


def log(t: FloatArray) -> FloatArray:
    """Return the logarithms (tangent vectors) of a stack of transforms."""
    flat = t.reshape(-1, t.shape[-2], t.shape[-1])
    out = _log2(flat) if t.shape[-1] == 3 else _log3(flat)
    return out.reshape(*t.shape[:-2], out.shape[-1])


def _log2(t: FloatArray) -> FloatArray:
    theta = np.arctan2(t[:, 1, 0], t[:, 0, 0])
    small = np.abs(theta) < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)  # sin(theta) / theta
    b = np.where(small, theta / 2.0, (1.0 - np.cos(safe)) / safe)  # (1 - cos(theta)) / theta
    det = a * a + b * b
    x, y = t[:, 0, 2], t[:, 1, 2]
    # V = [[a, -b], [b, a]]; its inverse is [[a, b], [-b, a]] / det.
    vx = (a * x + b * y) / det
    vy = (-b * x + a * y) / det
    return np.stack([vx, vy, theta], axis=-1)


def _log3(t: FloatArray) -> FloatArray:
    omega = so3_log(t[:, :3, :3])
    theta = _norm3(omega)
    # coef = (1 - theta sin(theta) / (2 (1 - cos(theta)))) / theta^2 = (1 - h cot(h)) / theta^2 with
    # h = theta / 2, in fewer calls. It cancels badly for small angles: below 1e-2 rad its series is
    # exact to 1e-16.
    small = theta < 1e-2
    safe = theta + small  # any value away from 0 where the series is used
    half = 0.5 * safe
    coef = (1.0 - half * np.cos(half) / np.sin(half)) / (safe * safe)
    if np.count_nonzero(small):
        theta2 = theta[small] ** 2
        coef[small] = 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0
    # V^-1 v = v - w x v / 2 + coef w x (w x v), with the cross products as skew matrices.
    w = (omega @ _SKEW_MAP).reshape(-1, 3, 3)
    v = t[:, :3, 3:]
    wv = w @ v
    u = v - 0.5 * wv + coef[:, None, None] * (w @ wv)
    return np.concatenate([omega, u[:, :, 0]], axis=-1)


def _shepperd(r: FloatArray) -> FloatArray:
    """4 q q^T (q = [x, y, z, w]) of a rotation matrix: every row is q up to scale (Shepperd's method)."""
    trace = np.trace(r)
    k = np.empty((4, 4))
    k[:3, :3] = r + r.T - (trace - 1.0) * np.eye(3)
    k[:3, 3] = k[3, :3] = [r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]
    k[3, 3] = 1.0 + trace
    return k


def _quaternion_matrix(p: FloatArray) -> FloatArray:
    """The rotation matrix of a unit quaternion ``q = [x, y, z, w]`` from the products ``p = q q^T``."""
    (xx, xy, xz, xw), (_, yy, yz, yw), (_, _, zz, zw), (_, _, _, ww) = p
    return np.array(
        [
            [xx - yy - zz + ww, 2 * (xy - zw), 2 * (xz + yw)],
            [2 * (xy + zw), -xx + yy - zz + ww, 2 * (yz - xw)],
            [2 * (xz - yw), 2 * (yz + xw), -xx - yy + zz + ww],
        ]
    )


# Both maps are written once for one matrix and applied to whole stacks as one product each: the
# front end calls them on one to a few rotations at a time, where every numpy call costs about a
# microsecond whatever its size. _shepperd is affine in the matrix entries, _quaternion_matrix is
# linear in the entries of q q^T.
_SHEPPERD_0 = _shepperd(np.zeros((3, 3))).reshape(16)
_SHEPPERD_MAP = np.stack([_shepperd(e.reshape(3, 3)).reshape(16) - _SHEPPERD_0 for e in np.eye(9)])
_QUATERNION_MAP = np.stack([_quaternion_matrix(e.reshape(4, 4)).reshape(9) for e in np.eye(16)])
# skew(v).flat is linear in v too.
_SKEW_MAP = skew(np.eye(3)).reshape(3, 9)
# Guards 0 / 0 at the identity (the numerator is then 0 too); far below any angle that matters.
_TINY = 1e-300


def rotation_to_quaternion(rotations: FloatArray) -> FloatArray:
    """Return quaternions ``[x, y, z, w]`` of a stack of rotation matrices, not normalised (sign free)."""
    k = (rotations.reshape(-1, 9) @ _SHEPPERD_MAP + _SHEPPERD_0).reshape(-1, 4, 4)
    # The row of the largest diagonal entry divides by the largest component: no cancellation.
    q: FloatArray = k[np.arange(len(k)), k.diagonal(0, 1, 2).argmax(1)]
    return q.reshape(*rotations.shape[:-2], 4)


def quaternion_to_rotation(quaternions: FloatArray) -> FloatArray:
    """Return the rotation matrices of a stack of unit quaternions ``[x, y, z, w]``."""
    q = quaternions.reshape(-1, 4)
    products = (q[:, :, None] * q[:, None, :]).reshape(-1, 16)
    rotations: FloatArray = (products @ _QUATERNION_MAP).reshape(*quaternions.shape[:-1], 3, 3)
    return rotations


def _norm3(v: FloatArray) -> FloatArray:
    """Norms of the rows of an (N, 3) array (hypot: no reduction call, no overflow)."""
    return np.asarray(np.hypot(np.hypot(v[:, 0], v[:, 1]), v[:, 2]), dtype=float)


def _polar(q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Half the rotation angle (in [0, pi/2]) of quaternions ``[x, y, z, w]`` (any scale), and the
    signed norm of their ``xyz``: ``xyz / signed`` is the rotation axis, in scipy's canonical sign."""
    xyz, w = q[:, :3], q[:, 3]
    norm = _norm3(xyz)
    # atan2(|xyz|, |w|) needs no unit quaternion; the floor on the norm only guards 0 / 0 at the
    # identity (where xyz is 0 too).
    half = np.asarray(np.arctan2(norm, np.abs(w)), dtype=float)
    signed = np.copysign(np.maximum(norm, _TINY), w)
    # The sign: w >= 0, and at w == 0 (exactly pi) the first non-zero of x, y, z positive.
    if np.count_nonzero(w) < len(w):
        at_pi = np.flatnonzero(w == 0)
        lead = [next((float(c) for c in row if c != 0), 0.0) for row in xyz[at_pi]]
        signed[at_pi] = np.copysign(signed[at_pi], lead)
    return half, signed


def so3_log(rotations: FloatArray) -> FloatArray:
    """Return the rotation vectors (axis times angle in [0, pi]) of a stack of rotation matrices."""
    q = rotation_to_quaternion(rotations).reshape(-1, 4)
    half, signed = _polar(q)
    # angle / |xyz| stays accurate as the angle goes to 0: a ratio, no difference to cancel.
    rotvecs: FloatArray = (2.0 * half / signed)[:, None] * q[:, :3]
    return rotvecs.reshape(*rotations.shape[:-2], 3)


def so3_exp(rotvecs: FloatArray) -> FloatArray:
    """Return the rotation matrices of a stack of rotation vectors (axis times angle)."""
    v = rotvecs.reshape(-1, 3)
    angle = _norm3(v)
    half = 0.5 * angle
    # q = [sin(angle / 2) v / angle, cos(angle / 2)]: a ratio without cancellation down to the identity.
    scale = np.sin(half)
    scale /= np.maximum(angle, _TINY)
    q = np.empty((len(v), 4))
    np.multiply(v, scale[:, None], out=q[:, :3])
    np.cos(half, out=q[:, 3])
    return quaternion_to_rotation(q).reshape(*rotvecs.shape[:-1], 3, 3)


def translation_norm(t: FloatArray) -> FloatArray:
    """Return the norms of the translations of a stack of transforms."""
    d = t.shape[-1] - 1
    return np.asarray(np.linalg.norm(t[..., :d, d], axis=-1), dtype=float)


def rotation_angle(t: FloatArray) -> FloatArray:
    """Return the rotation angles (radians, in [0, pi]) of a stack of transforms."""
    d = t.shape[-1] - 1
    if d == 2:
        return np.asarray(np.abs(np.arctan2(t[..., 1, 0], t[..., 0, 0])), dtype=float)
    trace = np.trace(t[..., :3, :3], axis1=-2, axis2=-1)
    return np.asarray(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)), dtype=float)


def interpolate(stamps: FloatArray, poses: FloatArray, query: FloatArray) -> FloatArray:
    """Return SE(3) poses at ``query`` times: translation linear, rotation slerped, clamped at the ends."""
    stamps = np.asarray(stamps, dtype=float)
    poses = np.asarray(poses, dtype=float)
    query = np.atleast_1d(np.asarray(query, dtype=float))
    n = len(stamps)
    if n != len(poses) or n == 0:
        raise DataError(f"interpolation needs one stamp per pose, got {n} and {len(poses)}")
    if n == 1:
        return np.repeat(poses[:1], len(query), axis=0)
    # Ufuncs rather than np.clip / np.where (the same arithmetic): most calls ask for one or two
    # times, where those wrappers' overhead was a good part of the cost.
    q = np.minimum(np.maximum(query, stamps[0]), stamps[-1])
    # side="right" of q >= stamps[0] is at least 1: only the top needs clamping.
    j = np.minimum(stamps.searchsorted(q, side="right"), n - 1)
    i = j - 1
    before = stamps.take(i)
    span = stamps.take(j) - before
    # span is 0 only for repeated stamps, where q - before is 0 too: f = 0 there, as it should be.
    f = (q - before) / np.maximum(span, _TINY)
    # take: a row copy, several times cheaper than fancy indexing for a few rows.
    start, end = poses.take(i, axis=0), poses.take(j, axis=0)
    if len(q) <= n:
        return interpolate_between(start, end, f)
    # Many queries in few segments (a sweep's firing times): one relative rotation per segment.
    rotations = poses[:, :3, :3]
    relative = rotation_to_quaternion(rotations[:-1].transpose(0, 2, 1) @ rotations[1:])
    half, signed = _polar(relative)
    return _interpolated(start, end, f, relative.take(i, axis=0), half.take(i), signed.take(i))


def interpolate_between(start: FloatArray, end: FloatArray, fraction: FloatArray) -> FloatArray:
    """Return poses ``fraction`` of the way from ``start`` to ``end`` (translation linear, rotation slerped).

    ``start`` and ``end`` are stacks of SE(3) poses of the same length, one fraction each.
    """
    rotations = start[:, :3, :3]
    relative = rotation_to_quaternion(rotations.transpose(0, 2, 1) @ end[:, :3, :3])
    return _interpolated(start, end, fraction, relative, *_polar(relative))


def _interpolated(
    start: FloatArray,
    end: FloatArray,
    fraction: FloatArray,
    relative: FloatArray,
    half: FloatArray,
    signed: FloatArray,
) -> FloatArray:
    """Poses ``fraction`` of the way from ``start`` to ``end``, given the quaternion of R_start^T R_end
    and its ``_polar`` form: R_start exp(f log(R_start^T R_end)), as the quaternion power q^f."""
    f = fraction[:, None]
    part = fraction * half
    q = np.empty((len(fraction), 4))
    np.multiply(relative[:, :3], (np.sin(part) / signed)[:, None], out=q[:, :3])
    np.cos(part, out=q[:, 3])
    out = np.empty((len(fraction), 4, 4))
    out[:, 3] = (0.0, 0.0, 0.0, 1.0)
    np.matmul(start[:, :3, :3], quaternion_to_rotation(q), out=out[:, :3, :3])
    translation = out[:, :3, 3]
    np.multiply(start[:, :3, 3], 1 - f, out=translation)
    translation += f * end[:, :3, 3]  # (1 - f) t_start + f t_end, written in place
    return out
