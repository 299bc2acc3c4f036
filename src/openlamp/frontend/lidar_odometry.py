"""openlamp's own lidar(-inertial) odometry: sweeps and IMU readings in, poses with covariance out.

For a robot whose recording has clouds but no odometry topic. Each sweep is registered to a local map
of the sweeps before it (scan-to-submap, small_gicp's VGICP against its incremental Gaussian voxel
map), at the sensor's rate. The steps of one sweep:

1. **Prediction** of the motion since the previous sweep: the rotation from the integrated gyro when
   the IMU covers the interval, else from the last motion (constant velocity); the translation from
   the last motion's velocity.
2. **Deskewing**: the sweep is voxelised once as measured (each voxel's mean point and mean firing
   time, ``PointCloud.time_s``), and every voxel mean is moved into the sensor frame at the sweep's
   start (its stamp) under a constant twist over the sweep (the gyro's mean rate and the predicted
   velocity). A sweep whose registration corrected the prediction by more than its voxel is deskewed
   again with the registered motion and registered again (the fine stage, from the first result).
3. **Registration** of the deskewed, voxelised sweep to the fine map from the predicted pose; where
   that fails, or the scene was degenerate, first to a coarse map with a correspondence distance that
   adapts to how wrong the recent predictions were (the idea of KISS-ICP: three sigmas of the recent
   model error, where a model error is the largest displacement the prediction's error makes on a
   point of the sweep), never below the fine map's voxel.
4. **Covariance** from the registration's Hessian (see ``registration_covariance``) and **failure
   signs**: the registration did not converge, too small a share of the sweep found a correspondence,
   or directions that the surfaces leave unconstrained (a smooth corridor's axis). The fusion gets a
   failed sweep's pose with a covariance as large as the correspondence distance, which its blow-up
   check reads as a lost track, and the degenerate directions (``OdometryFusion.set_degeneracy``).

Nothing is fitted to one lidar: the voxel of a sweep is the one that leaves it ``target_points``
points (found on the first sweep that has enough, kept for the map's life since a voxel map has one
resolution), the map's voxel is a fixed number of those, and the displacement of a rotation error is
measured at the sweep's own largest range.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.messages import Imu, Odometry, PointCloud, SensorMessage
from openlamp.errors import DataError
from openlamp.frontend.registration_covariance import (
    plane_hessian,
    registration_covariance,
    sampled_planes,
    weak_translation_directions,
)

# Voxel search bounds: below a millimetre voxels stop merging returns; above 100 m nothing is left.
_MIN_VOXEL_M, _MAX_VOXEL_M = 1e-3, 100.0
_VOXEL_STEPS = 14


class LidarOdometryConfig(BaseModel):
    """Settings of the lidar odometry (metres, seconds); the defaults hold for any lidar."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    target_points: int = Field(3000, ge=100, le=1_000_000)
    """Points of a voxelised sweep that the registration uses; the voxel that gives them on the first
    sweep is the odometry's voxel (the registration's cost is about proportional to them)."""
    map_voxels: float = Field(3.0, ge=1.0, le=20.0)
    """The map's voxel in sweep voxels: a map voxel gathers several sweep points to shape its Gaussian."""
    min_range_m: float = Field(0.5, ge=0.0, le=100.0)
    """Returns closer than this are the robot itself and are dropped (as the keyed-scan filter does)."""
    neighbours: int = Field(10, ge=5, le=100)
    """Neighbours of a sweep point that shape its covariance."""
    plane_points: int = Field(300, ge=10, le=100_000)
    """Sweep points whose planes (from their 40 nearest neighbours) give the covariance's shape and
    the degeneracy check; an even sample, since the directions the surfaces face need no more."""
    max_iterations: int = Field(20, ge=1, le=200)
    """Gauss-Newton iterations of one registration."""
    model_error_window: int = Field(100, ge=1, le=100_000)
    """Recent sweeps whose model errors set the adaptive correspondence distance."""
    threshold_sigmas: float = Field(3.0, gt=0.0, le=100.0)
    """The correspondence distance in sigmas of the recent model error."""
    map_horizon_sweeps: int = Field(100, ge=1, le=100_000)
    """Map voxels that no sweep has touched for this many sweeps are forgotten (the local map)."""
    min_inlier_share: float = Field(0.3, gt=0.0, le=1.0)
    """A registration in which fewer of the sweep's points found a correspondence has failed."""
    min_facing_share: float = Field(0.03, gt=0.0, lt=1.0 / 3.0)
    """A translation direction that less than this share of the sweep's surface faces is degenerate
    (about ten of the 300 sampled planes' worth): a third faces each axis of a box room, a few hundredths
    or less the axis of a smooth corridor."""
    deskew: bool = True
    """Undo the motion during the sweep from the per-point times (off: for comparison)."""
    use_imu: bool = True
    """Predict the rotation from the gyro when the IMU covers the interval (off: constant velocity)."""


@dataclass(frozen=True)
class LidarOdometryEstimate:
    """One sweep's pose in the odometry frame (the first sweep's), its covariance and failure signs."""

    stamp: float
    T_odom_lidar: FloatArray  # 4x4, at the sweep's start
    covariance: FloatArray  # 6x6, GTSAM order, of this pose given the map (local frame)
    converged: bool
    inliers: int
    points: int
    threshold_m: float
    weak_directions: FloatArray  # (k, 3) unit translation directions in the lidar frame
    sweep: tuple[FloatArray, FloatArray, FloatArray] = field(repr=False)
    """The sweep's points, their firing times and the twist that deskews them (``deskewed``)."""
    jumped: bool = False
    """The registration moved the sweep from the prediction farther than a correspondence reaches."""

    @property
    def deskewed(self) -> FloatArray:
        """The sweep's points at its start, lidar frame (N, 3); made when asked for (the registration
        itself deskews the voxel means only)."""
        return deskew_constant_twist(*self.sweep)

    @property
    def inlier_share(self) -> float:
        """The share of the voxelised sweep that found a correspondence in the map."""
        return self.inliers / self.points if self.points else 0.0

    def healthy(self, min_inlier_share: float) -> bool:
        """Whether the registration found enough correspondences and did not jump. One that ran out of
        iterations (not converged) is kept: it is close, its last steps small but above the tolerance."""
        return not self.jumped and self.inlier_share >= min_inlier_share


@dataclass
class _Frame:
    stamp: float
    pose: FloatArray  # T_odom_lidar


def voxel_for_count(points: FloatArray, target: int) -> float:
    """The voxel size (m) whose voxel grid leaves about ``target`` of ``points`` (bisection in log space)."""
    import small_gicp

    pts = np.ascontiguousarray(points, dtype=np.float64)
    lo, hi = math.log(_MIN_VOXEL_M), math.log(_MAX_VOXEL_M)
    for _ in range(_VOXEL_STEPS):
        mid = 0.5 * (lo + hi)
        if small_gicp.voxelgrid_sampling(pts, math.exp(mid)).size() > target:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def voxel_means(points: FloatArray, times: FloatArray, voxel_m: float) -> tuple[FloatArray, FloatArray]:
    """The mean point and mean firing time of each voxel of ``voxel_m`` that holds points."""
    cells = np.floor(points * (1.0 / voxel_m)).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    # np.unique's inverse, in voxel-key order, without its extra passes: sort once, number the runs.
    order = np.argsort(key)
    ordered = key[order]
    starts = np.empty(len(key), dtype=bool)
    starts[:1] = True
    np.not_equal(ordered[1:], ordered[:-1], out=starts[1:])
    inverse = np.empty(len(key), dtype=np.intp)
    inverse[order] = np.cumsum(starts) - 1
    count = int(np.count_nonzero(starts))
    counts = np.bincount(inverse, minlength=count)
    means = np.empty((count, 3))
    for axis in range(3):
        means[:, axis] = np.bincount(inverse, points[:, axis], count) / counts
    return means, np.bincount(inverse, times, count) / counts


def model_error_m(T_error: FloatArray, max_range_m: float) -> float:
    """The largest displacement a pose error makes on a point within ``max_range_m`` (m)."""
    angle = float(lie.rotation_angle(T_error[None])[0])
    return float(np.linalg.norm(T_error[:3, 3])) + 2.0 * max_range_m * math.sin(0.5 * angle)


class LidarOdometry:
    """Sweeps and IMU readings of one robot in, one estimate per accepted sweep out (a state machine).

    ``add_imu`` buffers a reading; ``add_cloud`` registers a sweep and returns its estimate, or None
    when it is rejected (counted in ``rejected`` by reason). Readings are in the lidar's frame
    (``gyro_in_lidar`` turns base-frame readings into it). Feed the IMU readings up to the end of a
    sweep before the sweep for the best prediction (``lidar_odometry_messages`` does).
    """

    def __init__(self, config: LidarOdometryConfig | None = None) -> None:
        """Start with no map; the first accepted sweep is the odometry frame's origin."""
        self.config = config or LidarOdometryConfig()
        self.rejected: dict[str, int] = {}
        self.failed: dict[str, int] = {}
        """Accepted sweeps whose registration showed a failure sign, by sign."""
        self.voxel_m: float | None = None
        self._maps: tuple[Any, Any] | None = None  # coarse, fine
        self._frames: list[_Frame] = []
        self._model_errors: list[float] = []
        self._imu_stamps: list[float] = []
        self._imu_gyro: list[FloatArray] = []
        self._degenerate = False  # whether the last registered sweep left a direction unconstrained
        self.coarse_registrations = 0
        """Sweeps registered to the coarse map first (a failed fine registration, or a degenerate scene)."""

    @property
    def model_errors(self) -> tuple[float, ...]:
        """Each registered sweep's model error (m): how far its prediction moved a point of it at most."""
        return tuple(self._model_errors)

    @property
    def threshold_m(self) -> float:
        """The correspondence distance for the next sweep (m)."""
        # A sweep point lies up to a map voxel from the mean of the voxel it falls in: below that the
        # distance would reject true correspondences.
        reach = self.config.map_voxels * (self.voxel_m or 0.0)
        if not self._model_errors:
            return reach
        recent = np.asarray(self._model_errors[-self.config.model_error_window :])
        # Beyond the coarse map's voxel no correspondence is found anyway.
        adaptive = self.config.threshold_sigmas * float(np.sqrt(np.mean(recent**2)))
        return min(max(adaptive, reach), self.config.map_voxels * reach)

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def add_imu(self, message: Imu) -> bool:
        """Buffer one IMU reading (gyro in the lidar frame); False (counted) when it is rejected."""
        gyro = np.asarray(message.gyro, dtype=float).reshape(-1)
        if gyro.shape != (3,) or not np.isfinite(gyro).all() or not math.isfinite(message.stamp):
            self._reject("imu: non-finite reading")
            return False
        if self._imu_stamps and message.stamp <= self._imu_stamps[-1]:
            self._reject("imu: stamp not after the previous one")
            return False
        self._imu_stamps.append(float(message.stamp))
        self._imu_gyro.append(gyro)
        return True

    def add_cloud(self, cloud: PointCloud) -> LidarOdometryEstimate | None:
        """Register one sweep; its estimate, or None when the sweep is rejected (counted by reason)."""
        checked = self._checked(cloud)
        if checked is None:
            return None
        points, times = checked
        stamp = float(cloud.stamp)
        if self.voxel_m is None:
            self.voxel_m = voxel_for_count(points, self.config.target_points)
        if self._maps is None:
            return self._first(stamp, points)
        return self._register(stamp, points, times)

    def _checked(self, cloud: PointCloud) -> tuple[FloatArray, FloatArray] | None:
        """The sweep's usable points and their firing times, or None (counted) for a bad sweep."""
        if not math.isfinite(cloud.stamp):
            self._reject("cloud: non-finite stamp")
            return None
        if self._frames and cloud.stamp <= self._frames[-1].stamp:
            self._reject("cloud: stamp not after the previous sweep")
            return None
        pts = np.asarray(cloud.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            self._reject("cloud: points not (N, 3)")
            return None
        times = np.asarray(cloud.time_s, dtype=np.float64).reshape(-1)
        if len(times) != len(pts) or not self.config.deskew:
            times = np.zeros(len(pts))
        # Squared ranges: the same test without a square root of every return.
        squared = np.einsum("ij,ij->i", pts, pts)
        keep = np.isfinite(squared) & np.isfinite(times) & (squared >= self.config.min_range_m**2)
        pts, times = pts[keep], times[keep]
        # Fewer points than a registration's neighbourhoods need cannot be registered (nor start a map).
        if len(pts) < 2 * self.config.neighbours:
            self._reject("cloud: too few valid points")
            return None
        return pts, times

    def _first(self, stamp: float, points: FloatArray) -> LidarOdometryEstimate:
        """Start the map with the first sweep (taken as it is: there is no motion to undo yet)."""
        import small_gicp

        assert self.voxel_m is not None
        maps = []
        for level in (2, 1):
            voxel_map = small_gicp.GaussianVoxelMap(self.config.map_voxels**level * self.voxel_m)
            voxel_map.set_lru(horizon=self.config.map_horizon_sweeps, clear_cycle=10)
            maps.append(voxel_map)
        self._maps = (maps[0], maps[1])
        source, _ = self._fine(voxel_means(points, np.zeros(len(points)), self.voxel_m)[0])
        self._insert(source, np.eye(4))
        self._frames.append(_Frame(stamp, np.eye(4)))
        return LidarOdometryEstimate(
            stamp, np.eye(4), np.zeros((6, 6)), True, source.size(), source.size(), self.threshold_m,
            np.zeros((0, 3)), (points, np.zeros(len(points)), np.zeros(6)),
        )  # fmt: skip

    def _predicted(self, stamp: float) -> tuple[FloatArray, FloatArray | None]:
        """The predicted motion since the previous sweep (T_previous_current) and the gyro's mean rate."""
        previous = self._frames[-1]
        dt = stamp - previous.stamp
        delta = np.eye(4)
        if len(self._frames) >= 2:
            before = self._frames[-2]
            last = lie.inverse(before.pose[None])[0] @ previous.pose
            twist = lie.log(last[None])[0] * (dt / (previous.stamp - before.stamp))
            delta[:3, :3] = lie.so3_exp(twist[:3])
            delta[:3, 3] = last[:3, 3] * (dt / (previous.stamp - before.stamp))
        rate = self._gyro_rate(previous.stamp, stamp) if self.config.use_imu else None
        if rate is not None:
            delta[:3, :3] = lie.so3_exp(rate * dt)
        return delta, rate

    def _gyro_rate(self, start: float, end: float) -> FloatArray | None:
        """The mean gyro rate over [start, end] (rad/s), or None when the IMU does not cover it."""
        stamps = self._imu_stamps
        if not stamps or stamps[0] > start or stamps[-1] < end - 0.5 * (end - start):
            return None
        lo = max(0, int(np.searchsorted(stamps, start)) - 1)
        hi = int(np.searchsorted(stamps, end))
        rate = np.mean(np.asarray(self._imu_gyro[lo : max(hi, lo + 1)]), axis=0)
        # Readings before the interval are needed no more.
        if lo > 1000:
            del self._imu_stamps[:lo], self._imu_gyro[:lo]
        return np.asarray(rate, dtype=float)

    def _register(self, stamp: float, points: FloatArray, times: FloatArray) -> LidarOdometryEstimate:
        """Predict, deskew, register, update the map and the adaptive threshold."""
        previous = self._frames[-1]
        dt = stamp - previous.stamp
        delta, _ = self._predicted(stamp)
        # The rotation during the sweep itself, where the gyro covers it (a turn may start within it).
        span = float(times.max())
        rate = self._gyro_rate(stamp, stamp + span) if self.config.use_imu and span > 0.0 else None
        predicted = previous.pose @ delta
        assert self.voxel_m is not None
        # The sweep is voxelised once, as it was measured; the voxel means are deskewed at their
        # mean firing times (exact for the translation, to first order in the turn within a voxel).
        means, mean_times = voxel_means(points, times, self.voxel_m)
        twist = _twist(delta, dt, rate)
        threshold = self.threshold_m
        deskewed = deskew_constant_twist(means, mean_times, twist)
        result, coarse, source = self._align(deskewed, predicted, threshold)
        T = _finite_or(result.T_target_source, predicted)
        error = model_error_m(lie.inverse(predicted[None])[0] @ T, _max_range(points))
        if error > self.voxel_m and np.any(times > 0):
            # The prediction was off by more than a voxel: so was the deskew. Once more with the motion
            # just registered, from where the first registration ended: the fine stage alone (the
            # coarse one caught the prediction's error already).
            registered = lie.inverse(previous.pose[None])[0] @ T
            twist = _twist(registered, dt, rate)
            deskewed = deskew_constant_twist(means, mean_times, twist)
            result, coarse, source = self._align(deskewed, T, threshold, coarse_stage=False, tree=source[1])
            T = _finite_or(result.T_target_source, predicted)
        estimate = self._estimate(stamp, T, result, source, threshold, (points, times, twist))
        self._degenerate = len(estimate.weak_directions) > 0
        correction = float(np.linalg.norm((lie.inverse(predicted[None])[0] @ T)[:3, 3]))
        if correction > self.config.map_voxels**2 * self.voxel_m:
            # The registration moved the sweep farther than the coarse map's voxel, the farthest a
            # correspondence reaches: it jumped (to a look-alike stretch of a corridor, typically).
            self.failed["jumped"] = self.failed.get("jumped", 0) + 1
            estimate = replace(
                estimate, jumped=True, covariance=_lost_covariance(threshold, _max_range(points))
            )
        if estimate.healthy(self.config.min_inlier_share):
            # A failed registration's error says nothing of the prediction's.
            self._model_errors.append(error)
            self._insert(source[0], T, coarse)
        else:
            # A failed registration may have gone anywhere; the prediction has not (and the next one
            # is made from this pose).
            T = predicted
            estimate = replace(estimate, T_odom_lidar=T)
        self._frames = [*self._frames[-1:], _Frame(stamp, T)]
        return estimate

    def _fine(self, means: FloatArray, tree: Any = None) -> tuple[Any, Any]:
        """The sweep's deskewed voxel means for the fine map, with each one's shape covariance, and
        their KdTree (kept for the covariance's planes). ``tree``: the KdTree of the same means deskewed
        otherwise, whose neighbours are theirs to within the deskew's change (the same points, in order)."""
        import small_gicp

        fine = small_gicp.PointCloud(means)
        tree = small_gicp.KdTree(fine) if tree is None else tree
        small_gicp.estimate_covariances(fine, tree, num_neighbors=self.config.neighbours)
        return fine, tree

    def _coarse(self, fine: Any) -> Any:
        """The sweep voxelised for the coarse map, with each point's shape covariance."""
        import small_gicp

        assert self.voxel_m is not None
        # From the fine points: the same voxel means to within a fine voxel, at a tenth of the cost.
        coarse = small_gicp.voxelgrid_sampling(fine.points(), self.config.map_voxels * self.voxel_m)
        small_gicp.estimate_covariances(coarse, num_neighbors=self.config.neighbours)
        return coarse

    def _insert(self, fine: Any, T: FloatArray, coarse: Any = None) -> None:
        """Add the registered sweep to both maps (``coarse``: its coarse cloud, if the registration
        made one)."""
        assert self._maps is not None
        # The coarse map keeps coarse clouds, whose shapes span a coarse voxel: filled with the fine
        # sweep's shapes instead, it held a smooth corridor worse (the Mid-360's tunnel drift 21 to 61 %).
        self._maps[0].insert(coarse if coarse is not None else self._coarse(fine), T)
        self._maps[1].insert(fine, T)

    def _align(
        self,
        deskewed: FloatArray,
        initial: FloatArray,
        threshold: float,
        coarse_stage: bool = True,
        tree: Any = None,
    ) -> tuple[Any, Any, tuple[Any, Any]]:
        """Register to the fine map, coarse to fine where needed; the fine result, the coarse sweep (None
        when the coarse stage did not run) and the fine sweep with its KdTree.

        The fine map's registration starts from the prediction, which holds within the fine map's
        reach (three sweep voxels) unless the robot jolts. The coarse map, which catches a prediction
        off by up to its voxel (with the adaptive distance), gives the fine stage its start only when
        that registration failed (too few correspondences, or no convergence), and first in a degenerate
        stretch (the last sweep left a direction unconstrained): there the fine map alone let a sweep
        slide along a smooth corridor farther (``benchmarks/odometry.py``, the Mid-360 in the tunnels).
        Everywhere else the coarse stage first pulled good predictions towards coarse voxel means.
        """
        import small_gicp

        assert self.voxel_m is not None and self._maps is not None
        fine, tree = self._fine(deskewed, tree)
        fine_reach = self.config.map_voxels * self.voxel_m
        result = None if coarse_stage and self._degenerate else self._fine_align(fine, initial)
        coarse = None
        if coarse_stage and (result is None or not self._settled(result, fine)):
            start = initial
            self.coarse_registrations += 1
            coarse = self._coarse(fine)
            # A coarse sweep of a few points (a sparse or near-empty sweep) is no registration: small_gicp
            # says so on stderr; the fine stage alone starts from the prediction then.
            if coarse.size() >= 2 * self.config.neighbours:
                first = small_gicp.align(
                    self._maps[0],
                    coarse,
                    init_T_target_source=initial,
                    max_correspondence_distance=min(threshold, self.config.map_voxels * fine_reach),
                    max_iterations=self.config.max_iterations,
                )
                start = np.asarray(first.T_target_source, dtype=float)
                if not np.isfinite(start).all():
                    start = initial
            if result is None or start is not initial:
                result = self._fine_align(fine, start)
        assert result is not None
        return result, coarse, (fine, tree)

    def _fine_align(self, fine: Any, start: FloatArray) -> Any:
        """The fine map's registration of the fine sweep from ``start``."""
        import small_gicp

        assert self.voxel_m is not None and self._maps is not None
        return small_gicp.align(
            self._maps[1],
            fine,
            init_T_target_source=start,
            max_correspondence_distance=self.config.map_voxels * self.voxel_m,
            max_iterations=self.config.max_iterations,
        )

    def _settled(self, result: Any, fine: Any) -> bool:
        """Whether a fine registration from the prediction converged on enough of the sweep."""
        share = int(result.num_inliers) / max(int(fine.size()), 1)
        return bool(result.converged) and share >= self.config.min_inlier_share

    def _estimate(
        self,
        stamp: float,
        T: FloatArray,
        result: Any,
        source: tuple[Any, Any],
        threshold: float,
        sweep: tuple[FloatArray, FloatArray, FloatArray],
    ) -> LidarOdometryEstimate:
        """The sweep's estimate from its registration, with the failure signs counted."""
        assert self.voxel_m is not None
        inliers = int(result.num_inliers)
        fine, tree = source
        points = int(fine.size())
        converged = bool(result.converged) and bool(np.isfinite(T).all())
        share = inliers / points if points else 0.0
        healthy = share >= self.config.min_inlier_share
        points_s, normals = sampled_planes(
            np.asarray(fine.points(), dtype=float)[:, :3], self.config.plane_points, tree
        )
        # Each sampled plane stands for the share of the sweep's points that it was drawn from.
        hessian = plane_hessian(points_s, normals) * (points / max(len(points_s), 1))
        cov = registration_covariance(hessian, float(result.error), inliers, self.config.map_voxels**2)
        weak = weak_translation_directions(normals, self.config.min_facing_share)
        signs = {
            "did not converge": not converged,
            "few correspondences": share < self.config.min_inlier_share,
            "degenerate": len(weak) > 0,
        }
        for sign, shown in signs.items():
            if shown:
                self.failed[sign] = self.failed.get(sign, 0) + 1
        if not healthy or not np.isfinite(cov).all():
            cov = _lost_covariance(threshold, _max_range(sweep[0]))
        return LidarOdometryEstimate(stamp, T, cov, converged, inliers, points, threshold, weak, sweep)


def _finite_or(T: FloatArray, fallback: FloatArray) -> FloatArray:
    """The registered pose, or the fallback (the prediction) when the registration diverged."""
    pose = np.asarray(T, dtype=float)
    return pose if np.isfinite(pose).all() else np.asarray(fallback, dtype=float)


def _lost_covariance(threshold_m: float, max_range_m: float) -> FloatArray:
    """A failed registration's covariance: its pose is known to no better than the correspondence
    distance (and the rotation that moves the farthest point by it)."""
    rotation = threshold_m / max(max_range_m, threshold_m)
    return np.diag(np.r_[np.full(3, rotation**2), np.full(3, threshold_m**2)])


def _max_range(points: FloatArray) -> float:
    """The sweep's largest range (m)."""
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", points, points)))) if len(points) else 0.0


def _twist(delta: FloatArray, dt: float, rate: FloatArray | None) -> FloatArray:
    """The constant twist [omega, v] (rad/s, m/s, in the frame at the sweep's start) of a motion
    ``delta`` over ``dt``; the gyro's rate, when given, for the rotation."""
    if dt <= 0.0:
        return np.zeros(6)
    # The logarithm is the body-frame twist that makes exactly this motion at a constant rate.
    twist = lie.log(np.asarray(delta, dtype=float)[None])[0] / dt
    if rate is not None:
        twist[:3] = rate
    return np.asarray(twist, dtype=float)


def deskew_constant_twist(points: FloatArray, times: FloatArray, twist: FloatArray) -> FloatArray:
    """The points moved into the sensor frame at time 0, each measured at its ``times`` (s) while the
    sensor moved with a constant ``twist`` [omega, v] (rad/s, m/s, in the frame at time 0)."""
    pts = np.asarray(points, dtype=np.float64)
    offsets = np.asarray(times, dtype=np.float64)
    if len(pts) != len(offsets):
        raise DataError(f"{len(pts)} points but {len(offsets)} firing times")
    if not np.any(offsets) or not np.any(twist):
        return pts.copy()
    omega = np.asarray(twist[:3], dtype=np.float64)
    rate = float(np.linalg.norm(omega))
    moved = pts.copy()
    if rate > 0.0:
        # A constant rate turns about one fixed axis: Rodrigues' formula per point, with the two
        # products that do not depend on the angle computed once.
        axis = omega / rate
        angle = offsets * rate
        cos, sin = np.cos(angle)[:, None], np.sin(angle)[:, None]
        along = (pts @ axis)[:, None] * axis[None]
        moved = pts * cos + np.cross(axis[None], pts) * sin + along * (1.0 - cos)
    moved += offsets[:, None] * np.asarray(twist[3:])[None]
    return np.asarray(moved, dtype=np.float64)


class LidarOdometrySource:
    """One robot's lidar odometry as an odometry source: sensor messages in, ``Odometry`` messages out.

    The sweeps' poses are turned into the base frame (``T_base_lidar``), the gyro into the lidar's
    (``R_base_imu``). A sweep is registered once the IMU has reached its end (or the next sweep or
    ``flush`` comes), so its rotation is predicted from the gyro over the whole interval.
    """

    def __init__(
        self,
        robot: str,
        config: LidarOdometryConfig | None = None,
        T_base_lidar: FloatArray | None = None,
        R_base_imu: FloatArray | None = None,
    ) -> None:
        """Odometry for ``robot``, whose lidar sits at ``T_base_lidar`` and IMU at ``R_base_imu``."""
        self.robot = robot
        self.odometry = LidarOdometry(config)
        self.T_base_lidar = np.eye(4) if T_base_lidar is None else np.asarray(T_base_lidar, dtype=float)
        self._T_lidar_base = lie.inverse(self.T_base_lidar[None])[0]
        R_base_imu = np.eye(3) if R_base_imu is None else np.asarray(R_base_imu, dtype=float)
        self._R_lidar_imu = self.T_base_lidar[:3, :3].T @ R_base_imu
        self._pending: PointCloud | None = None
        self._pending_end = math.inf  # the stamp of the waiting sweep's last firing (once per sweep)
        self._imu_end = -math.inf
        self.estimates: list[LidarOdometryEstimate] = []

    def handle(self, message: SensorMessage) -> list[Odometry]:
        """Take one message of the robot; the odometry messages it completes (in stamp order)."""
        out: list[Odometry] = []
        if isinstance(message, Imu):
            gyro = self._R_lidar_imu @ np.asarray(message.gyro, dtype=float).reshape(3)
            if self.odometry.add_imu(Imu(message.robot, message.stamp, gyro, message.accel)):
                self._imu_end = float(message.stamp)
            if self._pending is not None and self._imu_end >= self._pending_end:
                out.extend(self._process())
        elif isinstance(message, PointCloud):
            if self._pending is not None:
                out.extend(self._process())
            self._pending, self._pending_end = message, _sweep_end(message)
        return out

    def flush(self) -> list[Odometry]:
        """Register the sweep still waiting for its IMU readings (at the end of a stream)."""
        return self._process() if self._pending is not None else []

    def _process(self) -> list[Odometry]:
        cloud, self._pending = self._pending, None
        assert cloud is not None
        estimate = self.odometry.add_cloud(cloud)
        if estimate is None:
            return []
        self.estimates.append(estimate)
        return [self.message(estimate)]

    def message(self, estimate: LidarOdometryEstimate) -> Odometry:
        """The estimate as the robot's base pose (a ``lidar`` source; the first one has no increment,
        so its covariance is zero and the fusion gives it its floor)."""
        T = self.T_base_lidar @ estimate.T_odom_lidar @ self._T_lidar_base
        # The covariance is in the lidar frame (a right perturbation); the base's is its adjoint image.
        adjoint = lie.adjoint(self.T_base_lidar[None])[0]
        cov = adjoint @ estimate.covariance @ adjoint.T
        return Odometry(self.robot, estimate.stamp, "lidar", T, cov)


def _sweep_end(cloud: PointCloud) -> float:
    """The stamp of the sweep's last firing."""
    times = np.asarray(cloud.time_s, dtype=float)
    finite = times[np.isfinite(times)] if len(times) else times
    return float(cloud.stamp) + (float(finite.max()) if len(finite) else 0.0)


def lidar_odometry_messages(
    messages: Iterable[SensorMessage],
    config: LidarOdometryConfig | None = None,
    T_base_lidar: FloatArray | None = None,
    R_base_imu: FloatArray | None = None,
) -> Iterator[Odometry]:
    """Every robot's lidar odometry from a time-ordered stream of its sweeps and IMU readings."""
    sources: dict[str, LidarOdometrySource] = {}
    for message in messages:
        if not isinstance(message, Imu | PointCloud):
            continue
        source = sources.get(message.robot)
        if source is None:
            source = sources[message.robot] = LidarOdometrySource(
                message.robot, config, T_base_lidar, R_base_imu
            )
        yield from source.handle(message)
    for source in sources.values():
        yield from source.flush()
