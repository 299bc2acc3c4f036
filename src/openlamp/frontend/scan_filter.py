"""Scan filtering for keyed scans, and motion compensation (deskewing) of a lidar sweep.

LAMP keeps about 3000 points per keyed scan: enough for GICP loop closures, small enough to send
over a mesh radio and to store thousands of them. A fixed voxel size cannot promise that number: a
narrow tunnel and a large stope give very different counts. So the voxel size is adapted per scan
(bisection on the voxel size, in log space) until the count is close to the target.

The steps, in order: non-finite points are dropped, the range is cropped (the robot's own body and
returns too sparse to register), isolated returns are removed (dust, spray, multipath: a point with fewer
than ``outlier_neighbours`` neighbours within its radius), and the rest is voxel-averaged.

Nothing here is fitted to one lidar. A lidar's returns spread with range: two neighbours at range r
lie about ``alpha * r`` apart, ``alpha`` the sensor's angular spacing, which each scan gives itself
(the median over a sample of its points of the nearest-neighbour distance over the range). So a
point's radius for the isolated-return test is ``outlier_radius_m`` near the sensor and
``outlier_spacings * alpha * r`` beyond: a sparse lidar keeps its walls at 40 m, a dense one its
returns out to the crop, and a lone speck of dust is still alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.messages import PointCloud
from openlamp.errors import DataError

# The voxel search stops once the count is this close to the target (tighter than the 15 % promised,
# so that the promise holds even when the count jumps between two voxel sizes).
_TARGET_TOLERANCE = 0.08
_MAX_VOXEL_STEPS = 16
# Below a millimetre, voxels no longer merge real lidar returns (and integer cell indices grow large).
_MIN_VOXEL_M = 1e-3
# Isolated-point removal sorts points into cubes of this side (in radii), small enough that two
# points in one cube, or in two cubes sharing a face, are surely within the radius (sqrt(6) cube
# sides at most), with a margin for the rounding of the cube indices.
_SUPPORT_CUBE = 0.999 / math.sqrt(6.0)


class ScanFilterConfig(BaseModel):
    """Range crop, outlier removal and adaptive voxel downsampling of a keyed scan (metres)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_range_m: float = Field(0.5, ge=0.0, le=10_000.0)
    """Returns closer than this are the robot itself (or the operator) and are dropped."""
    max_range_m: float | None = Field(100.0, gt=0.0, le=10_000.0)
    """Returns farther than this are dropped (None: none are). Beyond 100 m even a 64-beam lidar's
    returns lie metres apart, too sparse for one inlier distance to serve them and the near surfaces
    alike: on a real VLP-32C pair, keeping its returns out to 200 m cost 8 of 20 true closures."""
    voxel_m: float = Field(0.2, gt=0.0, le=100.0)
    """The first voxel size tried; the size is then adapted to reach ``target_points``."""
    target_points: int = Field(3000, ge=1, le=10_000_000)
    """Points kept per keyed scan (LAMP keeps about 3000)."""
    outlier_neighbours: int = Field(8, ge=0, le=10_000)
    """A point with fewer neighbours than this within ``outlier_radius_m`` is an isolated return."""
    outlier_radius_m: float = Field(1.0, gt=0.0, le=1000.0)
    """The radius in which a point's neighbours are counted (``outlier_neighbours``), near the sensor."""
    outlier_spacings: float | None = Field(5.0, gt=0.0, le=1000.0)
    """Farther out, the radius is this many of the scan's own angular point spacings times the range.

    Eight neighbours along one ring lie within four spacings either side; None keeps the radius fixed."""

    @model_validator(mode="after")
    def _ranges_in_order(self) -> ScanFilterConfig:
        if self.max_range_m is not None and self.max_range_m <= self.min_range_m:
            raise ValueError(f"max_range_m ({self.max_range_m}) must exceed min_range_m ({self.min_range_m})")
        return self


def filter_scan(points: FloatArray, config: ScanFilterConfig | None = None) -> FloatArray:
    """Return the scan cleaned and voxel-downsampled to about ``config.target_points`` points (float64).

    A scan that has no more than the target (within the tolerance) after cleaning is returned whole,
    in its original order. The result is deterministic: the same input gives the same output.
    """
    config = config or ScanFilterConfig()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataError(f"a scan must be an (N, 3) array of points, got shape {pts.shape}")
    # Column by column, the same sums in the same order as np.linalg.norm(pts, axis=1), several times
    # faster. A non-finite point has a NaN or infinite range, which the crop drops.
    x, y, z = pts.T
    distance = np.sqrt(x * x + y * y + z * z)
    keep = distance >= config.min_range_m
    if config.max_range_m is not None:
        keep &= distance <= config.max_range_m
    if config.max_range_m is None or not math.isfinite(config.max_range_m):
        keep &= np.isfinite(pts).all(axis=1)
    # take() of the kept rows is several times faster than boolean indexing of a 2-D array.
    pts = pts.take(np.flatnonzero(keep), axis=0)
    spread = 0.0
    if config.outlier_spacings is not None and config.outlier_neighbours > 0:
        # Measured before the fine grid below, which would hide the spacing of the near returns.
        spread = config.outlier_spacings * angular_spacing(pts)
    if len(pts) > 4 * config.target_points:
        # A fine voxel grid first: the same surfaces, a third of the points, so the neighbour
        # search that finds isolated returns costs a third (it dominated a robot's step).
        pts = voxel_downsample(pts, 0.5 * config.voxel_m)
    pts = remove_isolated(pts, config.outlier_neighbours, config.outlier_radius_m, spread)
    if len(pts) <= config.target_points * (1.0 + _TARGET_TOLERANCE):
        return np.ascontiguousarray(pts)
    return _adaptive_voxel(pts, config.voxel_m, config.target_points)


def angular_spacing(points: FloatArray, sample: int = 1000) -> float:
    """The scan's own angular point spacing (radians): the median, over an evenly spread sample of its
    points, of the distance to the nearest other point over the range (0 for fewer than two points)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.0
    chosen = np.unique(np.linspace(0, len(pts) - 1, min(len(pts), sample)).astype(np.intp))
    ranges = np.sqrt((pts[chosen] ** 2).sum(axis=1))
    # A whole sweep for a thousand queries: larger leaves build a tenth faster; the distances found
    # are the same whatever the tree's shape.
    tree = cKDTree(pts, balanced_tree=False, compact_nodes=False, leafsize=64)
    nearest = tree.query(pts[chosen], k=[2])[0][:, 0]
    usable = np.isfinite(nearest) & (ranges > 0)
    return float(np.median(nearest[usable] / ranges[usable])) if usable.any() else 0.0


def remove_isolated(points: FloatArray, neighbours: int, radius_m: float, spread: float = 0.0) -> FloatArray:
    """Return the points that have at least ``neighbours`` other points within their radius.

    A point's radius is ``radius_m``, or ``spread`` times its range where that is larger (a lidar's
    returns spread with range). The same points as the k-nearest-neighbour test (the
    ``neighbours + 1``-th nearest, the point itself being the first, closer than the radius) on every
    point, which it runs only where a count in a grid cannot already tell (see ``surely_supported``:
    a point supported within ``radius_m`` is within any larger radius).
    """
    from scipy.spatial import cKDTree

    if neighbours <= 0 or len(points) == 0:
        return points
    if len(points) <= neighbours:
        return points[:0]
    pts = np.asarray(points, dtype=np.float64)
    keep = surely_supported(pts, neighbours + 1, radius_m)
    rest = np.flatnonzero(~keep)
    if len(rest):
        # The k-th nearest neighbour (the point itself is the first hit) tells the same as counting the
        # whole ball, at a fixed cost per point: near the sensor a 1 m ball holds thousands of returns.
        # The tree's shape changes its speed, never the distances it finds; this one builds fastest.
        tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
        if spread > 0.0:
            radius = np.maximum(radius_m, spread * np.sqrt((pts[rest] ** 2).sum(axis=1)))
            widest = float(radius.max())
            far, _ = tree.query(pts[rest], k=[neighbours + 1], distance_upper_bound=widest)
            keep[rest] = far[:, 0] < radius
        else:
            far, _ = tree.query(pts[rest], k=[neighbours + 1], distance_upper_bound=radius_m)
            keep[rest] = np.isfinite(far[:, 0])
    return np.asarray(points.take(np.flatnonzero(keep), axis=0), dtype=np.float64)


def surely_supported(points: FloatArray, count: int, radius_m: float) -> np.ndarray:
    """Flag points that surely have ``count`` points (themselves included) closer than ``radius_m``.

    Points are sorted into cubes of ``_SUPPORT_CUBE * radius_m``: every point of a cube and of its six
    face neighbours lies within the radius of each point of the cube, so a cube whose points and its
    face neighbours' reach ``count`` supports all its points. On a lidar scan that settles about nine
    points in ten; the others are left (False) for the exact test. The face neighbours are found as
    neighbours in three sort orders of the cube indices, with no search.
    """
    side = _SUPPORT_CUBE * radius_m
    scaled = np.floor(np.ascontiguousarray(points.T) / side)
    lo, hi = scaled.min(axis=1), scaled.max(axis=1)
    span = hi - lo + 3  # a free layer on each side: a neighbour index never wraps into the next row
    # Far from the origin (in cubes), rounding of the cube indices would eat the margin; and the three
    # indices must fit one integer. Then (or for non-finite points) let the exact test decide.
    if not (np.abs(scaled).max() < 2.0**40 and float(span[0]) * float(span[1]) * float(span[2]) < 2.0**62):
        return np.zeros(len(points), dtype=bool)
    cx, cy, cz = (scaled - (lo - 1)[:, None]).astype(np.int64)
    sx, sy, sz = span.astype(np.int64).tolist()
    key = (cx * sy + cy) * sz + cz
    order = np.argsort(key)
    ordered = key[order]
    first = np.empty(len(key), dtype=bool)
    first[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    starts = np.flatnonzero(first)
    counts = np.diff(starts, append=len(key))
    cube_of = np.empty(len(key), dtype=np.intp)
    cube_of[order] = np.cumsum(first) - 1
    owner = order[starts]
    ux, uy, uz = cx[owner], cy[owner], cz[owner]
    support = counts.copy()
    # Each cube index as one integer with z, y then x last: face neighbours along that axis are
    # consecutive integers, so consecutive after sorting (the cubes are already sorted for z).
    for cubes, sort in (
        (ordered[starts], False),
        ((ux * sz + uz) * sy + uy, True),
        ((uy * sz + uz) * sx + ux, True),
    ):
        rank = np.argsort(cubes) if sort else np.arange(len(cubes))
        sorted_cubes = cubes[rank]
        pairs = np.flatnonzero(sorted_cubes[1:] - sorted_cubes[:-1] == 1)
        below, above = rank[pairs], rank[pairs + 1]
        support[below] += counts[above]
        support[above] += counts[below]
    supported: np.ndarray = (support >= count)[cube_of]
    return supported


def _cell_keys(points_t: FloatArray, voxel_m: float) -> np.ndarray | None:
    """One integer per voxel of each point (ordered as the voxels' x, y, z indices), or None when the
    cloud is too wide for one integer per cell. ``points_t`` is the (3, N) transpose of the points."""
    # In place where it can: each (3, N) temporary of a whole scan costs a fresh, page-faulted block.
    cells = points_t / voxel_m
    np.floor(cells, out=cells)
    if cells.dtype != np.float64:  # float32 indices are exact, their differences need not be
        cells = cells.astype(np.float64)
    lo = cells.min(axis=1)
    span = cells.max(axis=1) - lo + 1
    size = float(span[0]) * float(span[1]) * float(span[2])
    if not size < 2.0**62:
        return None
    cells -= lo[:, None]
    # Smaller integers sort faster; the keys (and so the voxel order) are the same either way.
    cx, cy, cz = cells.astype(np.int32 if size < 2.0**31 else np.int64)
    keys: np.ndarray = cx * int(span[1])
    keys += cy
    keys *= int(span[2])
    keys += cz
    return keys


def voxel_downsample(points: FloatArray, voxel_m: float) -> FloatArray:
    """Return the centroid of the points in each occupied voxel, in voxel order (deterministic)."""
    if voxel_m <= 0.0 or not np.isfinite(voxel_m):
        raise DataError(f"voxel size must be a positive number of metres, got {voxel_m}")
    if len(points) == 0:
        return np.empty((0, 3))
    # In the points' own precision: float32 points are divided in float32, as they always were.
    points_t = np.ascontiguousarray(np.asarray(points).T)
    keys = _cell_keys(points_t, voxel_m)
    if keys is None:  # a cloud so wide for its voxel that one integer per cell would overflow
        cells = np.floor(points / voxel_m).astype(np.int64)
        _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
    else:
        # np.unique's own steps, without its overhead: sort, mark the first of each run, number them.
        order = np.argsort(keys)
        ordered = keys[order]
        first = np.empty(len(keys), dtype=bool)
        first[0] = True
        np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
        counts = np.diff(np.flatnonzero(first), append=len(keys))
        group = np.cumsum(first)
        group -= 1
        inverse = np.empty(len(keys), dtype=np.intp)
        inverse[order] = group
    # bincount adds each voxel's points in their input order, whatever the sort did with ties.
    sums = np.stack([np.bincount(inverse, weights=coordinate) for coordinate in points_t], axis=1)
    return np.asarray(sums / counts[:, None], dtype=np.float64)


def voxel_count(points: FloatArray, points_t: FloatArray, voxel_m: float) -> int:
    """How many voxels of side ``voxel_m`` the points occupy: len(voxel_downsample(...)), cheaper."""
    keys = _cell_keys(points_t, voxel_m)
    if keys is None:
        return len(voxel_downsample(points, voxel_m))
    ordered = np.sort(keys)
    return 1 + int(np.count_nonzero(ordered[1:] != ordered[:-1]))


def _adaptive_voxel(points: FloatArray, start_m: float, target: int) -> FloatArray:
    """Search the voxel size whose downsampled count is closest to ``target``.

    The count falls as the voxel grows (not strictly: the grid's alignment makes it jitter), so a
    bracket is grown from ``start_m`` and then halved in log space, keeping the best size seen. The
    search only counts voxels; the centroids are computed once, for the size it settles on.
    """
    low, high = target * (1.0 - _TARGET_TOLERANCE), target * (1.0 + _TARGET_TOLERANCE)
    points_t = np.ascontiguousarray(points.T)
    # too_fine: a voxel size that leaves too many points; too_coarse: one that leaves too few.
    too_fine: float | None = None
    too_coarse: float | None = None
    best: tuple[float, int] | None = None  # (voxel size, count)
    voxel = max(start_m, _MIN_VOXEL_M)
    for _ in range(_MAX_VOXEL_STEPS):
        count = voxel_count(points, points_t, voxel)
        if best is None or _closer(count, best[1], target):
            best = (voxel, count)
        if low <= count <= high:
            return voxel_downsample(points, voxel)
        if count > high:
            too_fine = voxel
        else:
            too_coarse = voxel
        if too_fine is not None and too_coarse is not None:
            voxel = float(np.sqrt(too_fine * too_coarse))
        elif too_fine is not None:
            voxel = too_fine * 2.0
        else:
            assert too_coarse is not None
            voxel = too_coarse / 2.0
            if voxel < _MIN_VOXEL_M:
                break
    assert best is not None
    return voxel_downsample(points, best[0])


def _closer(count: int, best: int, target: int) -> bool:
    """Whether ``count`` is nearer to ``target`` than ``best``; a tie goes to the larger count."""
    return abs(count - target) < abs(best - target) or (
        abs(count - target) == abs(best - target) and count > best
    )


def unique_times(times: FloatArray) -> tuple[FloatArray, np.ndarray]:
    """np.unique(times, return_inverse=True), the same arrays, faster on a sweep's firing times.

    A sweep lists its points ring by ring (or column by column), so its times are a few ascending
    runs: a stable sort (a merge of runs) orders them several times faster than np.unique's.
    """
    order = np.argsort(times, kind="stable")
    ordered = times[order]
    first = np.empty(len(times), dtype=bool)
    first[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    inverse = np.empty(len(times), dtype=np.intp)
    inverse[order] = np.cumsum(first) - 1
    return ordered[first], inverse


def deskew(cloud: PointCloud, T_start_at: Callable[[FloatArray], FloatArray]) -> FloatArray:
    """Return the sweep's points moved into the sensor frame at ``cloud.stamp`` (motion-compensated).

    Point ``i`` was measured in the sensor frame at its firing time ``cloud.stamp + cloud.time_s[i]``.
    ``T_start_at(times)`` is called once with the distinct firing times (absolute stamps, seconds,
    ascending) and must return, for each, the (4, 4) pose ``T_start_point`` of the sensor at that time
    in the sensor frame at the sweep's start (from odometry, for instance).
    """
    pts = np.asarray(cloud.points, dtype=np.float64)
    offsets = np.asarray(cloud.time_s, dtype=np.float64).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataError(f"a point cloud must hold (N, 3) points, got shape {pts.shape}")
    if offsets.shape[0] != pts.shape[0]:
        raise DataError(f"a point cloud has {pts.shape[0]} points but {offsets.shape[0]} firing times")
    if not np.all(np.isfinite(offsets)):
        raise DataError("a point cloud has non-finite firing times")
    if len(pts) == 0:
        return np.empty((0, 3))
    # A sweep has one firing time per azimuth column (about 1800), so the poses (an interpolation in
    # the caller, typically) are asked for once per column rather than once per point.
    unique, inverse = unique_times(offsets)
    poses = np.asarray(T_start_at(float(cloud.stamp) + unique), dtype=np.float64)
    if poses.shape != (len(unique), 4, 4):
        raise DataError(
            f"T_start_at returned shape {poses.shape} for {len(unique)} times; expected ({len(unique)}, 4, 4)"
        )
    if not np.all(np.isfinite(poses)):
        raise DataError("T_start_at returned non-finite poses")
    # take() of contiguous rows is several times cheaper than fancy-indexing slices of the (4, 4)
    # stack; the products and sums are the same.
    rotations = poses[:, :3, :3].reshape(-1, 9).take(inverse, axis=0).reshape(-1, 3, 3)
    moved = np.einsum("nij,nj->ni", rotations, pts)
    moved += poses[:, :3, 3].take(inverse, axis=0)  # in place: one large array fewer to allocate
    return np.asarray(moved, dtype=np.float64)


def deskew_by_odometry(
    cloud: PointCloud,
    T_start: FloatArray,
    odom_stamps: Sequence[float],
    odom_poses: Sequence[FloatArray],
    T_base_lidar: FloatArray | None = None,
) -> FloatArray:
    """The sweep's points in the base frame at its start (odometry pose ``T_start``), motion undone.

    The odometry path (``odom_stamps``, ``odom_poses``: T_odom_base, ascending) is interpolated at
    each firing time; ``T_base_lidar`` first moves the points into the base frame, which it tracks.
    """
    if T_base_lidar is not None:
        R, t = T_base_lidar[:3, :3], T_base_lidar[:3, 3]
        cloud = replace(cloud, points=np.asarray(cloud.points, dtype=np.float64) @ R.T + t)
    if not len(cloud.points):
        return np.zeros((0, 3))
    inverse_start = lie.inverse(np.asarray(T_start, dtype=float)[None])[0]
    stamps = np.asarray(odom_stamps, dtype=float)
    lo = max(0, int(np.searchsorted(stamps, cloud.stamp)) - 1)
    hi = int(np.searchsorted(stamps, cloud.stamp + 0.25)) + 1
    window_stamps, window_poses = stamps[lo:hi], np.asarray(odom_poses[lo:hi])

    def T_start_at(times: FloatArray) -> FloatArray:
        poses = lie.interpolate(window_stamps, window_poses, np.atleast_1d(times))
        return np.asarray(inverse_start[None] @ poses, dtype=float)

    return deskew(cloud, T_start_at)
