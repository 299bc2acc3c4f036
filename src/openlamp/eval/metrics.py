"""Trajectory metrics with evo's definitions: absolute (ATE/APE) and relative (RPE) pose errors.

The definitions follow evo (github.com/MichaelGrupp/evo) so that numbers can be compared with
published ones: poses are matched by timestamp, the estimate is aligned to the reference with
Umeyama's method, the ATE is the translation error of each aligned pose, and the RPE compares the
motion between pairs of poses picked along the estimate's path.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from openlamp.core.geometry import FloatArray
from openlamp.core.records import Trajectory
from openlamp.errors import DataError

IndexArray = NDArray[np.intp]

ALIGN_MODES: tuple[str, ...] = ("se3", "sim3", "none", "origin")
DELTA_UNITS: tuple[str, ...] = ("m", "frames")
PARTS: tuple[str, ...] = ("trans", "rot")

# Singular values of the cross-covariance below this fraction of the largest one count as zero:
# relative, unlike evo's absolute machine epsilon, so that the test does not depend on the units.
_RANK_TOLERANCE = 1e-12


@dataclass(frozen=True)
class MetricResult:
    """Per-pose (or per-pair) errors of a metric and their statistics, as evo reports them."""

    errors: FloatArray
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    count: int

    @classmethod
    def from_errors(cls, errors: ArrayLike) -> MetricResult:
        """Return the statistics of ``errors`` (std is the population one, as numpy and evo use)."""
        e = np.asarray(errors, dtype=float).reshape(-1)
        if e.size == 0:
            raise DataError("no errors to summarise")
        if not np.all(np.isfinite(e)):
            raise DataError("a metric produced non-finite errors")
        squared = float(np.sum(e**2))
        return cls(
            errors=e,
            rmse=float(np.sqrt(squared / e.size)),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            sse=squared,
            count=int(e.size),
        )

    def to_dict(self, with_errors: bool = False) -> dict[str, Any]:
        """Return the statistics as plain JSON-ready values (and the errors when asked)."""
        out: dict[str, Any] = {
            "rmse": self.rmse,
            "mean": self.mean,
            "median": self.median,
            "std": self.std,
            "min": self.min,
            "max": self.max,
            "sse": self.sse,
            "count": self.count,
        }
        if with_errors:
            out["errors"] = [float(v) for v in self.errors]
        return out


def _check_finite(trajectory: Trajectory, name: str) -> None:
    # Trajectory validates itself on creation, but its arrays can still be changed in place.
    if not (np.all(np.isfinite(trajectory.poses)) and np.all(np.isfinite(trajectory.stamps))):
        raise DataError(f"the {name} trajectory has NaN or infinite poses or stamps")


def _nearest(sorted_stamps: FloatArray, order: IndexArray, queries: FloatArray) -> IndexArray:
    """Return, for each query, the original index of the nearest stamp (the first one on ties)."""
    n = len(sorted_stamps)
    right = np.clip(np.searchsorted(sorted_stamps, queries, side="left"), 0, n - 1)
    left = np.clip(right - 1, 0, n - 1)
    # Several equal stamps: take the first of the run, as evo's argmin over the raw array does.
    left = np.searchsorted(sorted_stamps, sorted_stamps[left], side="left")
    take_left = np.abs(sorted_stamps[left] - queries) <= np.abs(sorted_stamps[right] - queries)
    return np.asarray(order[np.where(take_left, left, right)], dtype=np.intp)


def associate(
    est: Trajectory, ref: Trajectory, max_diff_s: float = 0.01, by_index: bool = False
) -> tuple[IndexArray, IndexArray]:
    """Return matching indices ``(est_idx, ref_idx)`` of poses whose stamps differ by <= max_diff_s."""
    _check_finite(est, "estimated")
    _check_finite(ref, "reference")
    if by_index:
        # KITTI files without times: poses correspond line by line or not at all.
        if len(est) != len(ref):
            raise DataError(
                f"without timestamps the trajectories must have as many poses ({len(est)} estimated, "
                f"{len(ref)} reference); give times files"
            )
        idx = np.arange(len(est), dtype=np.intp)
        return idx, idx.copy()
    if not (np.isfinite(max_diff_s) and max_diff_s >= 0):
        raise DataError(f"max_diff_s must be a finite number >= 0, got {max_diff_s}")
    # evo walks the shorter trajectory and looks up each of its stamps in the longer one
    # (the estimate when both are equally long).
    est_short = len(est) <= len(ref)
    short, long = (est, ref) if est_short else (ref, est)
    order = np.argsort(long.stamps, kind="stable")
    found = _nearest(long.stamps[order], order, short.stamps)
    diffs = np.abs(long.stamps[found] - short.stamps)
    short_idx = np.flatnonzero(diffs <= max_diff_s)
    long_idx, diffs = found[short_idx], diffs[short_idx]
    # One-to-one: when several poses pick the same partner, keep the closest (then the first), so no
    # pose is counted twice; evo can repeat a pair here.
    keep = np.lexsort((short_idx, diffs, long_idx))
    first = np.ones(len(keep), dtype=bool)
    first[1:] = long_idx[keep][1:] != long_idx[keep][:-1]
    chosen = np.sort(keep[first])
    short_idx, long_idx = short_idx[chosen], long_idx[chosen]
    if len(short_idx) == 0:
        raise DataError(
            f"no timestamps in common within {max_diff_s} s: estimate spans "
            f"{est.stamps.min():.6f} to {est.stamps.max():.6f} s, reference "
            f"{ref.stamps.min():.6f} to {ref.stamps.max():.6f} s"
        )
    est_idx, ref_idx = (short_idx, long_idx) if est_short else (long_idx, short_idx)
    return np.asarray(est_idx, dtype=np.intp), np.asarray(ref_idx, dtype=np.intp)


def umeyama(
    src_points: ArrayLike, dst_points: ArrayLike, with_scale: bool = False
) -> tuple[FloatArray, FloatArray, float]:
    """Return ``(R, t, s)`` minimising sum ||dst - (s R src + t)||^2 over (N, d) points (Umeyama 1991)."""
    x = np.asarray(src_points, dtype=float)
    y = np.asarray(dst_points, dtype=float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[0] < 2:
        raise DataError(f"umeyama needs two equal (N, d) point sets with N >= 2, got {x.shape}, {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise DataError("umeyama got NaN or infinite points")
    n, dim = x.shape
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    with np.errstate(over="ignore", invalid="ignore"):
        var_x = float(np.sum(xc**2)) / n
        cov = yc.T @ xc / n
    # LAPACK's SVD of a matrix holding inf never returns: overflowing coordinates stop here.
    if not (np.isfinite(var_x) and np.all(np.isfinite(cov))):
        raise DataError("umeyama: the points are too far apart to align (their squares overflow)")
    u, d, vt = np.linalg.svd(cov)
    # A unique rotation needs rank >= d - 1: points on a line (or one point) leave a free rotation.
    if d[0] <= 0.0 or np.count_nonzero(d > _RANK_TOLERANCE * d[0]) < dim - 1:
        raise DataError(
            "degenerate alignment: the points are identical or collinear, so no unique rotation exists"
        )
    sign = np.ones(dim)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign[-1] = -1.0  # a reflection is the best orthogonal fit; take the best proper rotation
    rotation = (u * sign) @ vt
    scale = float(np.sum(d * sign) / var_x) if with_scale else 1.0
    translation = mean_y - scale * rotation @ mean_x
    return np.asarray(rotation, dtype=float), np.asarray(translation, dtype=float), scale


def _inverse(poses: FloatArray) -> FloatArray:
    """Return the inverses of rigid (N, 4, 4) transforms, using R^T as evo does."""
    out = np.zeros_like(poses)
    rt = np.transpose(poses[:, :3, :3], (0, 2, 1))
    out[:, :3, :3] = rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", rt, poses[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def align(est: Trajectory, ref: Trajectory, mode: str = "se3") -> Trajectory:
    """Return ``est`` moved onto ``ref`` (matched pose by pose): se3, sim3, none or origin."""
    if mode not in ALIGN_MODES:
        raise DataError(f"unknown alignment {mode!r}: use one of {', '.join(ALIGN_MODES)}")
    if len(est) != len(ref):
        raise DataError(f"alignment needs matched trajectories, got {len(est)} and {len(ref)} poses")
    _check_finite(est, "estimated")
    _check_finite(ref, "reference")
    if mode == "none":
        return est
    if mode == "origin":
        # Make the first poses coincide, as evo's align_origin does.
        transform = ref.poses[0] @ _inverse(est.poses[:1])[0]
        return Trajectory(est.stamps.copy(), np.einsum("ij,njk->nik", transform, est.poses))
    rotation, translation, scale = umeyama(est.positions, ref.positions, with_scale=mode == "sim3")
    poses = est.poses.copy()
    poses[:, :3, :3] = np.einsum("ij,njk->nik", rotation, est.poses[:, :3, :3])
    poses[:, :3, 3] = scale * est.positions @ rotation.T + translation
    return Trajectory(est.stamps.copy(), poses)


# ``ate`` and ``rpe`` take a parameter named ``align``, which hides the function inside them.
_align = align


def _matched(
    est: Trajectory, ref: Trajectory, max_diff_s: float, by_index: bool
) -> tuple[Trajectory, Trajectory]:
    est_idx, ref_idx = associate(est, ref, max_diff_s, by_index)
    return (
        Trajectory(est.stamps[est_idx], est.poses[est_idx]),
        Trajectory(ref.stamps[ref_idx], ref.poses[ref_idx]),
    )


def ate(
    est: Trajectory,
    ref: Trajectory,
    align: str = "se3",
    max_diff_s: float = 0.01,
    by_index: bool = False,
) -> MetricResult:
    """Return the translation APE (ATE) of ``est`` against ``ref`` after the chosen alignment, in m."""
    est_m, ref_m = _matched(est, ref, max_diff_s, by_index)
    if len(est_m) < 2:
        raise DataError(f"the ATE needs at least 2 matched poses, got {len(est_m)}")
    aligned = _align(est_m, ref_m, align)
    return MetricResult.from_errors(np.linalg.norm(aligned.positions - ref_m.positions, axis=1))


def pair_indices(trajectory: Trajectory, delta: float, unit: str = "m") -> list[tuple[int, int]]:
    """Return evo's consecutive index pairs ``delta`` metres of path (or ``delta`` poses) apart."""
    if unit not in DELTA_UNITS:
        raise DataError(f"unknown delta unit {unit!r}: use one of {', '.join(DELTA_UNITS)}")
    if not (np.isfinite(delta) and delta > 0):
        raise DataError(f"delta must be a finite number > 0, got {delta}")
    if unit == "frames":
        if delta != int(delta):
            raise DataError(f"a delta in frames must be a whole number, got {delta}")
        ids = list(range(0, len(trajectory), int(delta)))
    else:
        # evo's filter_pairs_by_path without all_pairs: walk the path and emit a pose each time
        # the length travelled since the last emitted one (or the start) reaches delta; the first
        # pose itself is not emitted.
        steps = np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1)
        ids = []
        travelled = 0.0
        for i, step in enumerate(steps.tolist(), start=1):
            travelled += step
            if travelled >= delta:
                ids.append(i)
                travelled = 0.0
    return list(itertools.pairwise(ids))


def rpe(
    est: Trajectory,
    ref: Trajectory,
    delta: float = 10.0,
    unit: str = "m",
    align: str = "none",
    part: str = "trans",
    max_diff_s: float = 0.01,
    by_index: bool = False,
) -> MetricResult:
    """Return the RPE over pairs ``delta`` apart on the estimate's path: metres, or degrees for rot."""
    if part not in PARTS:
        raise DataError(f"unknown part {part!r}: use one of {', '.join(PARTS)}")
    est_m, ref_m = _matched(est, ref, max_diff_s, by_index)
    if len(est_m) < 2:
        raise DataError(f"the RPE needs at least 2 matched poses, got {len(est_m)}")
    aligned = _align(est_m, ref_m, align)
    pairs = pair_indices(aligned, delta, unit)
    if not pairs:
        raise DataError(
            f"delta {delta:g} {unit} gives no pose pairs on the estimate ({len(aligned)} matched poses); "
            "use a smaller delta"
        )
    i, j = (np.array(p, dtype=np.intp) for p in zip(*pairs, strict=True))
    # E = (ref_i^-1 ref_j)^-1 (est_i^-1 est_j): the estimate's motion seen from the reference's.
    ref_rel = _inverse(ref_m.poses[i]) @ ref_m.poses[j]
    est_rel = _inverse(aligned.poses[i]) @ aligned.poses[j]
    error = _inverse(ref_rel) @ est_rel
    if part == "trans":
        values = np.linalg.norm(error[:, :3, 3], axis=1)
    else:
        values = np.degrees(Rotation.from_matrix(error[:, :3, :3]).magnitude())
    return MetricResult.from_errors(values)


def segment_drift_percent(
    est_poses: FloatArray, ref_poses: FloatArray, lengths_m: tuple[float, ...], step: int = 1
) -> float:
    """KITTI's relative translation error in percent of distance: over every segment of each length
    (from every ``step``-th pose, along the reference's path), the translation error of the estimate's
    motion seen from the reference's, over the segment's length, averaged; NaN when no segment fits.

    ``est_poses`` and ``ref_poses`` are matched (N, 4, 4) stacks, each in its own frame.
    """
    est, ref = np.asarray(est_poses, dtype=float), np.asarray(ref_poses, dtype=float)
    if est.shape != ref.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise DataError(f"drift needs two matched (N, 4, 4) stacks, got {est.shape} and {ref.shape}")
    travelled = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1))]
    errors: list[float] = []
    for length in lengths_m:
        for i in range(0, len(ref), max(1, step)):
            j = int(np.searchsorted(travelled, travelled[i] + length))
            if j >= len(ref):
                break
            ref_rel = _inverse(ref[i][None])[0] @ ref[j]
            est_rel = _inverse(est[i][None])[0] @ est[j]
            error = _inverse(ref_rel[None])[0] @ est_rel
            errors.append(float(np.linalg.norm(error[:3, 3])) / length)
    return 100.0 * float(np.mean(errors)) if errors else math.nan
