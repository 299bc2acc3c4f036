"""Loop-closure verification: GICP (small_gicp) between two keyed scans, with an honest verdict.

A candidate is accepted when the registration converged, the two scans overlap (each one's points
within the inlier distance of the other's, both ways), the inliers sit close (their RMS as a share
of the inlier distance), and the result did not move implausibly far from the initial guess. The
inlier distance is a number of the scans' own point spacings, and what the overlap and residual
must reach is learnt by each robot from its own consecutive keyed scans
(``openlamp.loop_closure.match_reference``): no threshold is in metres of one lidar.

Its covariance comes from the registration's Hessian (GICP's information about the six degrees
of freedom), floored so that a geometrically rich pair does not claim millimetres.

The Hessian does not see degeneracy: in a smooth corridor whose ends are beyond the lidar's range,
GICP locks onto the range-limited ends, which move with the sensor, and reports centimetres along
the corridor while it has slipped a metre. So the translation directions that the surfaces
themselves do not constrain (the weak eigenvectors of the sum of normal outer products) get a large
extra variance: such a closure still fixes the other directions but stays stretchy along the
corridor. Where GICP has slid along such a direction until the two sensors meet (the scene laid
onto itself), the closure keeps the guess's translation there: the scans say nothing about it, and
the guess is the estimate's. A rotation axis the surfaces hold weakly (a forward-looking lidar's view
axis in a round drift) is treated alike: the guess's rotation kept about it by its weakness, and the
rotation floor grown there (``observability``).

Nor does one registration see a scene that fits itself twice: in a stretch of mine that repeats
every few metres, GICP started from a drifted estimate settles a period off and passes every test
as well as the true fit would. The second opinion (``GicpConfig.second_opinion_shift_m``) registers a
passing pair again from its own result shifted both ways, and refuses it when a second fit passes
too, away from the first by more than the first's covariance admits.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, checked_transform
from openlamp.core.noise import largest_sigma
from openlamp.errors import DataError
from openlamp.loop_closure.match_reference import (
    MatchQuality,
    MatchThresholds,
)
from openlamp.loop_closure.match_reference import thresholds as reference_thresholds
from openlamp.loop_closure.observability import (
    guess_kept,
    keep_guess_about,
    keep_guess_along,
    placed_in_source,
    rotation_floor,
    rotation_observability,
    stretch,
    translation_observability,
    weakness,
)

AMBIGUOUS = "ambiguous"
"""How the reason of a pair refused by the second opinion begins (and its kind in a run's summary)."""

COVERED_SIGMAS = 3.0
"""A second fit this many sigmas of the first's covariance away or less is one the first admits."""


CONSECUTIVE_AGREEMENT = (0.5, 5.0)
"""A consecutive pair's registration further than this (m, deg) from its odometry is not taken as true."""

PEEK_ITERATIONS = 8
"""A second opinion's run is looked at after this many iterations, and stopped when it is already
back within ``ambiguity_m`` of the first fit. On the seed-7 mine stretch the runs that went back
were 0 to 1.6 m from it by then, the ones that found the other fit 2.3 to 3.1 m; a full run takes
10 to 30 iterations."""


class GicpConfig(BaseModel):
    """Registration and acceptance settings of the loop-closure verifier (metres, degrees)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    downsampling_m: float = Field(0.15, gt=0.0, le=100.0)
    """Voxel size for GICP: coarser is faster but biased (0.3 m costs 0.5 deg on the real scan pair)."""
    neighbours: int = Field(10, ge=5, le=1000)
    """Points used to estimate each point's covariance."""
    max_correspondence_m: float = Field(1.0, gt=0.0, le=1000.0)
    """Farthest a target point may lie from a source point for GICP to pair them."""
    max_iterations: int = Field(40, ge=1, le=100_000)
    """GICP iterations at most per registration."""
    coarse_correspondence_m: float | None = Field(5.0, gt=0.0, le=1000.0)
    """Where the fine fit fails, a coarse registration pairing points this far apart (m; None: none).

    The guess of a closure is as far off as the estimate has drifted, up to the search radius;
    the fine registration pairs points ``max_correspondence_m`` apart and, from guesses up to
    7.5 m and 15 deg off, landed on the truth for 6 to 21 of 60 true pairs on five simulated
    lidars; with a coarse pass on scans downsampled to ``coarse_spacings`` of their spacing,
    then the fine one from its result, for 23 to 43, as many as from 2 m off, and no wrong pair
    passed either way."""
    coarse_spacings: float = Field(3.0, gt=1.0, le=1000.0)
    """The coarse registration's voxel, in point spacings of each scan."""
    min_points: int = Field(200, ge=10, le=10_000_000)
    """Scans with fewer points after downsampling are not registered."""
    inlier_spacings: float = Field(1.5, gt=0.0, le=1000.0)
    """A point is an inlier when a point of the other scan lies within this many point spacings.

    The spacing is each prepared scan's median distance to its nearest neighbour (the larger of the
    two scans'), so the inlier distance follows the scans' density, whatever the lidar: about 0.25 m
    on simulated keyed scans in a mine, 1.1 m on real HDL-64E keyframes outdoors. At 2 spacings a
    self-similar stretch of simulated tunnel 70 m away passed as a closure on an OS0-128; at 1.5
    none of 300 such wrong pairs passed on five simulated lidars, and as many true ones as at 2."""
    inlier_m: float | None = Field(None, gt=0.0, le=1000.0)
    """A fixed inlier distance (m) instead of ``inlier_spacings`` (None: from the spacings)."""
    min_overlap_share: float = Field(0.5, gt=0.0, le=1.0)
    """A closure must overlap, both ways, this share of the robot's consecutive keyed scans' median.

    See ``openlamp.loop_closure.match_reference``: two true scans a node apart overlap by 0.85 to
    0.94 on every sensor measured; a revisit seen from a few metres away overlaps less, a wrong fit
    far less (0.1 to 0.45 on simulated mines, 0.4 to 0.6 on real street scans)."""
    residual_margin: float = Field(1.0 / 3.0, ge=0.0, le=1.0)
    """How far a closure's residual may lie beyond the robot's consecutive pairs' 90th percentile.

    As a share of the way from there to a fit that does not fit (``RANDOM_RESIDUAL``)."""
    local_map_m: float | None = Field(10.0, ge=0.0, le=1000.0)
    """Travel either way of a closure's target whose keyed scans form its local map (None: no map).

    Where the fit against the target's keyed scan fails, the source is registered again against
    that scan and its robot's keyed scans within this travel of it, placed by the current estimate
    (``verify_against_map``). One keyed scan of a narrow or sparse lidar covers little of a place,
    and two passes see different parts of it; the map holds what the robot saw all around there,
    and its drift over that span is the odometry's over a few nodes. The robots' match references
    stay scan to scan (``register_consecutive``). At most half of ``search.skip_recent_m``."""
    min_inlier_ratio: float | None = Field(None, ge=0.0, le=1.0)
    """An absolute floor on the share of the source points that are inliers (None: none).

    The absolute tests of earlier releases (0.5 at 0.3 m, with ``max_rms_m`` 0.15) were fitted to
    the simulator's VLP-16: real HDL-64E keyframes 3 m apart had 0.23 at 0.3 m."""
    max_rms_m: float | None = Field(None, gt=0.0, le=1000.0)
    """An absolute ceiling (m) on the inliers' RMS distance after registration (None: none)."""
    max_correction_m: float = Field(10.0, gt=0.0, le=10_000.0)
    """Largest move (m) away from the initial guess (the estimate's drift can be this large, no more)."""
    max_correction_deg: float = Field(30.0, gt=0.0, le=360.0)
    """Largest turn away from the initial guess (the estimate's drift can be this large, no more)."""
    closure_degeneracy_share: float = Field(0.125, gt=0.0, lt=0.5)
    """A direction with less than this share of the two scans' normals that could hold it is degenerate.

    Which normals could (``translation_observability``): the walls' for a level direction, the floor's
    and ceiling's for the vertical. Its covariance is stretched along it, fully so where the share
    is 0 (``degenerate_sigma_m``).
    The robots' odometry has its own threshold (``RobotConfig.odometry_degeneracy_share``). As a share
    of all normals, 0.05 let the false closures of the smooth entrance corridor through (their share
    0.047-0.052: GICP's best fit, inliers 0.91-0.95 and RMS 4-5 cm, was the range-limited scene moving
    with the sensor, 1.7-2.0 m from the truth), and 0.10 held; 0.125 is that 0.10 on a VLP-16, whose
    keyed scans give a fifth of their normals to the floor and ceiling. Of all normals, it held an
    OS0-128 (a third on floor and ceiling) to a stricter test than a VLP-16 for the same walls."""
    degenerate_sigma_m: float = Field(5.0, gt=0.0, le=10_000.0)
    """Extra standard deviation along a fully degenerate direction."""
    min_sigma_m: float = Field(0.08, gt=0.0, le=1000.0)
    """Floor (m) of the closure covariance's translation sigmas (``min_sigma_deg`` says why)."""
    min_sigma_deg: float = Field(0.5, gt=0.0, le=360.0)
    """Floor of the closure covariance's rotation sigmas.

    The Hessian says about 2 cm, but true errors of accepted
    closures were 0.1-0.37 m in simulated tunnels; with 2 cm and 0.2 deg the robust back-end rejected
    true closures as inconsistent (115 accepted of 456 on a 240 s 3-robot mission, against 143 with
    these floors, none false either way)."""
    rotation_floor_by_axis: bool = True
    """The rotation floor grows about axes the two scans' surfaces hold weakly (``observability``).

    Where an axis holds less than ``closure_degeneracy_share`` of the rotation's lever arms, its
    floor grows as the inverse square root of the share: a forward-looking lidar's roll about its
    view axis. False: the same floor about every axis, as before."""
    rotation_keeps_guess: bool = True
    """About an axis the two scans' surfaces hold weakly, the guess's rotation is kept, by its weakness.

    Weakness as the translation's: from 0 at ``closure_degeneracy_share`` of the lever arms to 1 at
    none. GICP started from the guess wanders about such an axis on the scans' noise: a Mid-70's
    pair in a simulated mine registered from its true pose ended 5.3 deg off about the view axis
    (a share of 0.009), 0.4 deg with the guess kept there. The guess's roll and pitch come from
    odometry that gravity holds. False: GICP's rotation as it is."""
    slide_m: float | None = Field(0.1, gt=0.0, le=1000.0)
    """Along a free direction, a fit putting the two sensors this close is a slide, and the guess is kept.

    That is, along a direction the surfaces leave free, GICP's result is taken as a slide when it
    puts the two sensors within this of each other along it, and the guess is kept there. The robots'
    eight accepted closures on the demo mission with 3.8 m or more of sigma along a corridor all
    came out within 2 cm of zero offset, where the nodes truly were 0.17 to 1.5 m apart. None keeps
    GICP's result as it is."""
    second_opinion_shift_m: float | None = Field(None, gt=0.0, le=1000.0)
    """A second opinion: register a passing pair again, shifted this far (m) both ways (None: none).

    The registration is run again from its own result shifted along its least certain translation
    direction, and the pair is refused when either run also passes but ends more than ``ambiguity_m``
    away and outside three sigma of the first fit's covariance (two minima, and nothing to say which
    is right; a closure stretched along a corridor already admits the second). None: no second
    opinion, and no extra registrations."""
    ambiguity_m: float = Field(1.0, gt=0.0, le=1000.0)
    """How far apart two passing fits must be for the pair to count as ambiguous."""
    threads: int = Field(1, ge=1, le=1024)
    """Threads of one GICP registration."""


@dataclass(frozen=True)
class PreparedScan:
    """A keyed scan downsampled, with per-point covariances and a k-d tree (built once, reused)."""

    cloud: Any  # small_gicp.PointCloud
    tree: Any  # small_gicp.KdTree
    points: FloatArray  # (N, 3) after downsampling
    normals: FloatArray  # (N, 3)
    index: Any  # scipy cKDTree over ``points``, for the inlier count (built once with the scan)
    spacing_m: float = 0.0
    """The median distance from a point to its nearest neighbour: the scan's own resolution."""
    original: FloatArray | None = None
    """The points before downsampling, for the coarse registration's own downsampling."""
    coarse: dict[float, tuple[Any, Any]] = field(default_factory=dict)
    """The coarse registration's (cloud, tree) by voxel size, made when first needed."""
    local_map: bool = False
    """Made of several keyed scans around a node (``ScanStore.local_map``): a target larger than
    any one source, so a fit's overlap is the source's share only (``match_quality``)."""

    def __len__(self) -> int:
        """Number of points after downsampling."""
        return len(self.points)


@dataclass(frozen=True)
class Verification:
    """The verdict on one candidate: the relative pose, its covariance, and why it was (not) accepted."""

    accepted: bool
    reason: str
    T_target_source: FloatArray
    covariance: FloatArray  # 6x6, GTSAM order (rotation, translation)
    inlier_ratio: float
    rms_m: float
    iterations: int
    degenerate: bool = False
    """Refused because the pair's surfaces leave a translation direction free (a smooth corridor)."""
    quality: MatchQuality | None = None
    """The overlap and residual share the verdict was judged by (None: not registered)."""
    thresholds: MatchThresholds | None = None
    """What they had to reach (the robots' match references)."""
    local_map: bool = False
    """Accepted against the target's local map, the fit with its keyed scan having failed."""


def prepare_scan(
    points: FloatArray, config: GicpConfig | None = None, local_map: bool = False
) -> PreparedScan:
    """Downsample a scan (or a ``local_map`` of several) and estimate its point covariances for GICP."""
    import small_gicp

    config = config or GicpConfig()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f"a scan must be an (N, 3) array, got shape {pts.shape}")
    pts = pts[:, :3][np.all(np.isfinite(pts[:, :3]), axis=1)]
    if len(pts) < config.neighbours:
        raise DataError(f"a scan needs at least {config.neighbours} finite points, got {len(pts)}")
    cloud, tree = small_gicp.preprocess_points(
        pts,
        downsampling_resolution=config.downsampling_m,
        num_neighbors=config.neighbours,
        num_threads=config.threads,
    )
    from scipy.spatial import cKDTree

    normals = np.asarray(cloud.normals())[:, :3].copy()
    kept = np.asarray(cloud.points())[:, :3].copy()
    index = cKDTree(kept)
    spacing = _spacing(kept, tree) if len(kept) > 1 else 0.0
    return PreparedScan(cloud, tree, kept, normals, index, spacing, pts, local_map=local_map)


def _spacing(points: FloatArray, tree: Any) -> float:
    """The median distance from a point to its nearest other point, by small_gicp's k-d tree of them.

    small_gicp's tree is there already (a k=2 query of the scipy index cost as much as building
    it); each neighbour's distance is then taken as scipy's k-d tree takes it (the squares summed x,
    y then z), so the spacing is the one that index gives (``tests/loop_closure``)."""
    found, _ = tree.batch_knn_search(points, 2)
    # The first hit is the point itself, or a twin of it: either way the second is the nearest other.
    d = points[np.asarray(found[:, 1], dtype=np.intp)] - points
    return float(np.median(np.sqrt((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2])))


def verify(
    target: PreparedScan,
    source: PreparedScan,
    T_target_source_guess: FloatArray,
    config: GicpConfig | None = None,
    max_closure_sigma_m: float | None = None,
    limits: MatchThresholds | None = None,
) -> Verification:
    """Register ``source`` onto ``target`` from the guess and decide whether it is a loop closure.

    ``limits`` are what the overlap and residual share must reach, from the two robots' match
    references (``match_reference.thresholds``); None: the prior reference's.

    With ``max_closure_sigma_m`` a registration that leaves a translation direction more uncertain than
    that (a smooth corridor, where GICP keeps the guess along it and can be a metre or more off) is
    refused. A pair whose surfaces, placed by the guess, already leave a direction that free is
    refused without registering: the share of normals depends on the rotation only, which
    registration corrects by a few degrees, and the registered covariance could only be larger.
    """
    config = config or GicpConfig()
    limits = limits or reference_thresholds([], config.min_overlap_share, config.residual_margin)
    guess = checked_transform(T_target_source_guess, "T_target_source_guess")
    unknown = np.diag(np.r_[np.full(3, 1e6), np.full(3, 1e6)])
    if len(target) < config.min_points or len(source) < config.min_points:
        return Verification(False, "too few points", guess, unknown, 0.0, np.inf, 0)
    if max_closure_sigma_m is not None:
        sigma = largest_sigma(_degenerate_translation(target, source, guess, config))
        if sigma >= max_closure_sigma_m:
            why = f"degenerate scene (sigma {sigma:.1f} m along it), not registered"
            return Verification(False, why, guess, unknown, 0.0, np.inf, 0, degenerate=True)
    verdict = _register(target, source, guess, config, max_closure_sigma_m, limits)
    if verdict.accepted and config.second_opinion_shift_m is not None:
        other = _second_minimum(target, source, verdict, config, max_closure_sigma_m, limits)
        if other is not None:
            reason = f"{AMBIGUOUS}: a second fit {other:.1f} m away passes too"
            return replace(verdict, accepted=False, reason=reason)
    return verdict


def verify_against_map(
    target: PreparedScan,
    source: PreparedScan,
    T_target_source_guess: FloatArray,
    config: GicpConfig,
    max_closure_sigma_m: float | None,
    limits: MatchThresholds | None,
    map_points: Callable[[], FloatArray] | None,
) -> Verification:
    """``verify`` against the target's keyed scan; where that fit fails, again against its local map.

    ``map_points`` gives the points of the map of the target's neighbours (``ScanStore.local_map``),
    called only when the map is needed (None: there is none). The scan comes first: where one
    scan of the place holds what the source sees (a 360 deg lidar's), the map adds only the
    estimate's small misplacements of the neighbours; where it does not (a narrow or sparse
    lidar's scan, two passes seeing different parts of a place), the map holds what the robot saw
    all around there.
    """
    verdict = verify(target, source, T_target_source_guess, config, max_closure_sigma_m, limits)
    if verdict.accepted or map_points is None or not _fit_refused(verdict.reason):
        return verdict
    local_map = prepare_scan(np.asarray(map_points(), dtype=np.float64), config, local_map=True)
    second = verify(local_map, source, T_target_source_guess, config, max_closure_sigma_m, limits)
    return replace(second, local_map=True) if second.accepted else verdict


def _second_minimum(
    target: PreparedScan,
    source: PreparedScan,
    verdict: Verification,
    config: GicpConfig,
    max_closure_sigma_m: float | None,
    limits: MatchThresholds,
) -> float | None:
    """How far a passing fit from a shifted start lies from ``verdict``'s, when the verdict is ambiguous.

    The shift goes along the verdict's least certain translation direction: where a stretch of
    tunnel repeats itself, that is the way a wrong minimum lies. A second fit counts when it is
    beyond ``ambiguity_m`` and beyond ``COVERED_SIGMAS`` of the verdict's own covariance.
    """
    assert config.second_opinion_shift_m is not None
    T = verdict.T_target_source
    _, vectors = np.linalg.eigh(verdict.covariance[3:, 3:])
    along = T[:3, :3] @ vectors[:, -1]  # the source-frame direction, in the target frame
    for sign in (1.0, -1.0):
        start = np.array(T, dtype=float)
        start[:3, 3] += sign * config.second_opinion_shift_m * along
        peek = np.asarray(_align(target, source, start, config, PEEK_ITERATIONS).T_target_source)
        if np.linalg.norm(peek[:3, 3] - T[:3, 3]) < config.ambiguity_m:
            continue  # already on its way back to the first fit
        other = _register(target, source, start, config, max_closure_sigma_m, limits)
        offset = T[:3, :3].T @ (other.T_target_source[:3, 3] - T[:3, 3])  # in the source frame
        apart = float(np.linalg.norm(offset))
        sigmas = float(np.sqrt(offset @ np.linalg.solve(verdict.covariance[3:, 3:], offset)))
        if other.accepted and apart > config.ambiguity_m and sigmas > COVERED_SIGMAS:
            return apart
    return None


def _register(
    target: PreparedScan,
    source: PreparedScan,
    guess: FloatArray,
    config: GicpConfig,
    max_closure_sigma_m: float | None,
    limits: MatchThresholds,
) -> Verification:
    """GICP from ``guess`` and its verdict; where the fit fails, again from a coarse registration's result.

    The coarse pass comes second, not first: where the fine registration finds the fit from the
    guess, the coarse one could only lose it (in a smooth corridor it slides with the range-limited
    ends, where the fine one still sees the offset).
    """
    verdict = _register_from(target, source, guess, guess, config, max_closure_sigma_m, limits)
    if verdict.accepted or config.coarse_correspondence_m is None or not _fit_refused(verdict.reason):
        return verdict
    start = _coarse_align(target, source, guess, config)
    if np.array_equal(start, guess):
        return verdict
    second = _register_from(target, source, start, guess, config, max_closure_sigma_m, limits)
    return second if second.accepted else verdict


def _fit_refused(reason: str) -> bool:
    """Whether a verdict refused the fit itself (another start may find a better one)."""
    return reason.startswith(("did not converge", "overlap", "residual"))


def _register_from(
    target: PreparedScan,
    source: PreparedScan,
    start: FloatArray,
    guess: FloatArray,
    config: GicpConfig,
    max_closure_sigma_m: float | None,
    limits: MatchThresholds,
) -> Verification:
    """One fine GICP registration from ``start``, judged against the closure's ``guess``."""
    result = _align(target, source, start, config, config.max_iterations)
    T = np.asarray(result.T_target_source, dtype=float)
    values, vectors = _free_directions(target, source, T)
    free = weakness(values, config.closure_degeneracy_share)
    if config.slide_m is not None and free.any():
        apart = np.abs(vectors.T @ (T[:3, :3].T @ T[:3, 3]))  # the sensors' offset along each direction
        slid = (free > 0) & (apart < config.slide_m)
        if slid.any():
            T = keep_guess_along(T, guess, vectors, slid.astype(float))
    if config.rotation_keeps_guess or config.rotation_floor_by_axis:
        shares, axes = _free_axes(target, source, T)
        loose = weakness(shares, config.closure_degeneracy_share)
    if config.rotation_keeps_guess:
        T = keep_guess_about(T, guess, axes, loose)
    quality, ratio, rms = match_quality(target, source, T, config)
    covariance = _covariance(np.asarray(result.H, dtype=float), config.min_sigma_deg, config.min_sigma_m)
    covariance[3:, 3:] += stretch(vectors, free, config.degenerate_sigma_m)
    if config.rotation_floor_by_axis:
        floor_rad = float(np.radians(config.min_sigma_deg))
        covariance[:3, :3] += rotation_floor(shares, axes, config.closure_degeneracy_share, floor_rad)
    if config.rotation_keeps_guess:
        covariance[:3, :3] += guess_kept(covariance[:3, :3], axes, loose)
    needed = limits.map_overlap if target.local_map else limits.min_overlap
    reason = _refusal(result.converged, quality, ratio, rms, config, limits, needed) or _implausible(
        guess, T, covariance, config, max_closure_sigma_m
    )
    reason = reason or "accepted"
    degenerate = reason.startswith("degenerate")
    return Verification(
        reason == "accepted",
        reason,
        T,
        covariance,
        ratio,
        rms,
        int(result.iterations),
        degenerate,
        quality,
        limits,
    )


def _refusal(
    converged: bool,
    quality: MatchQuality,
    ratio: float,
    rms: float,
    config: GicpConfig,
    limits: MatchThresholds,
    min_overlap: float,
) -> str | None:
    """Why a registration's fit is not good enough for a closure (None: it is)."""
    if not converged:
        return "did not converge"
    if quality.overlap < min_overlap:
        return f"overlap {quality.overlap:.2f} < {min_overlap:.2f}"
    if quality.residual > limits.max_residual:
        return f"residual {quality.residual:.2f} > {limits.max_residual:.2f} of the inlier distance"
    if config.min_inlier_ratio is not None and ratio < config.min_inlier_ratio:
        return f"inlier ratio {ratio:.2f} < {config.min_inlier_ratio:.2f}"
    if config.max_rms_m is not None and rms > config.max_rms_m:
        return f"inlier RMS {rms:.3f} m > {config.max_rms_m:.3f} m"
    return None


def _implausible(
    guess: FloatArray,
    T: FloatArray,
    covariance: FloatArray,
    config: GicpConfig,
    max_closure_sigma_m: float | None,
) -> str | None:
    """Why a good fit is still no closure: too far from the guess, or too loose along a corridor."""
    correction = np.linalg.inv(guess) @ T
    moved = float(np.linalg.norm(correction[:3, 3]))
    turned = float(np.degrees(lie.rotation_angle(correction[None])[0]))
    if moved > config.max_correction_m or turned > config.max_correction_deg:
        return f"moved {moved:.1f} m / {turned:.1f} deg from the guess"
    if max_closure_sigma_m is not None and (sigma := largest_sigma(covariance[3:, 3:])) > max_closure_sigma_m:
        return f"degenerate registration (sigma {sigma:.1f} m along the scene)"
    return None


def register_consecutive(
    target: PreparedScan, source: PreparedScan, guess: FloatArray, config: GicpConfig | None = None
) -> tuple[FloatArray, MatchQuality, FloatArray] | None:
    """Register a robot's new keyed scan onto its previous one, a true pair, for its match reference.

    Returns the registered ``T_target_source``, its quality and the Hessian's own covariance (not
    floored as a closure's: it measures the odometry's steps), or None when the registration did
    not converge or disagrees with the odometry's ``guess`` by more than ``CONSECUTIVE_AGREEMENT``
    (then the pair is not surely true: a slip the fusion missed, or a scene that fits anywhere).
    """
    config = config or GicpConfig()
    if len(target) < config.min_points or len(source) < config.min_points:
        return None
    guess = checked_transform(guess, "guess")
    result = _align(target, source, guess, config, config.max_iterations)
    if not result.converged:
        return None
    T = np.asarray(result.T_target_source, dtype=float)
    correction = np.linalg.inv(guess) @ T
    turned = float(np.degrees(lie.rotation_angle(correction[None])[0]))
    metres, degrees = CONSECUTIVE_AGREEMENT
    if float(np.linalg.norm(correction[:3, 3])) > metres or turned > degrees:
        return None
    covariance = _covariance(np.asarray(result.H, dtype=float), *_STEP_FLOOR)
    return T, match_quality(target, source, T, config)[0], covariance


def _align(
    target: PreparedScan, source: PreparedScan, guess: FloatArray, config: GicpConfig, iterations: int
) -> Any:
    """small_gicp's GICP from ``guess`` for at most ``iterations``; its result as it returns it."""
    import small_gicp

    return small_gicp.align(
        target.cloud,
        source.cloud,
        target.tree,
        init_T_target_source=guess,
        registration_type="GICP",
        max_correspondence_distance=config.max_correspondence_m,
        num_threads=config.threads,
        max_iterations=iterations,
        # small_gicp's default stop (0.1 deg) leaves a third of a degree on real scans.
        rotation_epsilon=1e-4,
        translation_epsilon=1e-4,
    )


def _coarse_cloud(scan: PreparedScan, config: GicpConfig) -> tuple[Any, Any]:
    """The scan downsampled to ``coarse_spacings`` of its spacing, with its k-d tree (made once)."""
    import small_gicp

    voxel = round(config.coarse_spacings * max(scan.spacing_m, config.downsampling_m), 3)
    found = scan.coarse.get(voxel)
    if found is None:
        points = scan.points if scan.original is None else scan.original
        found = small_gicp.preprocess_points(
            points, downsampling_resolution=voxel, num_neighbors=config.neighbours, num_threads=config.threads
        )
        scan.coarse[voxel] = found
    return found


def _coarse_align(
    target: PreparedScan, source: PreparedScan, guess: FloatArray, config: GicpConfig
) -> FloatArray:
    """Where a coarse GICP from ``guess`` puts the source (the guess again when it finds nothing)."""
    import small_gicp

    assert config.coarse_correspondence_m is not None
    target_cloud, target_tree = _coarse_cloud(target, config)
    source_cloud, _ = _coarse_cloud(source, config)
    if target_cloud.size() < config.neighbours or source_cloud.size() < config.neighbours:
        return guess
    result = small_gicp.align(
        target_cloud,
        source_cloud,
        target_tree,
        init_T_target_source=guess,
        registration_type="GICP",
        max_correspondence_distance=config.coarse_correspondence_m,
        num_threads=config.threads,
        max_iterations=config.max_iterations,
    )
    T = np.asarray(result.T_target_source, dtype=float)
    return T if np.all(np.isfinite(T)) else guess


def inlier_distance(target: PreparedScan, source: PreparedScan, config: GicpConfig) -> float:
    """The inlier distance of a pair (m): ``inlier_m``, or ``inlier_spacings`` of the sparser scan's."""
    if config.inlier_m is not None:
        return config.inlier_m
    spacing = max(target.spacing_m, source.spacing_m)
    return config.inlier_spacings * (spacing if spacing > 0.0 else config.downsampling_m)


def match_quality(
    target: PreparedScan, source: PreparedScan, T: FloatArray, config: GicpConfig
) -> tuple[MatchQuality, float, float]:
    """The pair's overlap and residual share after ``T``, with the source side's inlier ratio and RMS (m).

    The overlap is the smaller of the two ways (the source's points near the target's, and back),
    so that a small scene fitting a part of a large one does not pass. Against a ``local_map``
    target it is the source's way only: the map reaches metres beyond what the source could see.
    """
    limit = inlier_distance(target, source, config)
    moved = source.points @ T[:3, :3].T + T[:3, 3]
    forward, _ = target.index.query(moved, distance_upper_bound=limit)
    close = np.isfinite(forward)
    ratio = float(close.mean()) if len(close) else 0.0
    overlap = ratio
    if not target.local_map:
        back_in_source = (target.points - T[:3, 3]) @ T[:3, :3]  # the target's points in the source frame
        backward, _ = source.index.query(back_in_source, distance_upper_bound=limit)
        overlap = min(ratio, float(np.isfinite(backward).mean()) if len(backward) else 0.0)
    if not close.any():
        return MatchQuality(overlap, 1.0, limit), ratio, float("inf")
    rms = float(np.sqrt(np.mean(forward[close] ** 2)))
    return MatchQuality(overlap, min(rms / limit, 1.0), limit), ratio, rms


def _free_directions(
    target: PreparedScan, source: PreparedScan, T: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Translation observability of the two scans' surfaces placed by ``T``, in the source frame.

    Against a local map, the source's surfaces alone: the fit's information comes from the source's
    points, and the map's many metres of side wall would outweigh what the source sees across.
    """
    if target.local_map:
        return translation_observability(source.normals)
    _, normals = placed_in_source(target.points, target.normals, T)
    return translation_observability(np.vstack([normals, source.normals]))


def _free_axes(target: PreparedScan, source: PreparedScan, T: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rotation observability of the two scans' surfaces placed by ``T``, about the source's sensor."""
    if target.local_map:
        return rotation_observability(source.points, source.normals)
    points, normals = placed_in_source(target.points, target.normals, T)
    return rotation_observability(np.vstack([points, source.points]), np.vstack([normals, source.normals]))


def _degenerate_translation(
    target: PreparedScan, source: PreparedScan, T: FloatArray, config: GicpConfig
) -> FloatArray:
    """Extra translation covariance along directions the two scans' surfaces leave free."""
    values, vectors = _free_directions(target, source, T)
    return stretch(vectors, weakness(values, config.closure_degeneracy_share), config.degenerate_sigma_m)


_STEP_FLOOR = (1e-3, 1e-4)
"""The (deg, m) floor of a consecutive registration's covariance: only against a singular Hessian."""


def _covariance(H: FloatArray, floor_deg: float, floor_m: float) -> FloatArray:
    """Invert the GICP Hessian (small_gicp orders it rotation then translation, as GTSAM does), plus
    a floor of ``floor_deg`` and ``floor_m`` sigma on each axis."""
    floor = np.r_[np.full(3, np.radians(floor_deg) ** 2), np.full(3, floor_m**2)]
    H = 0.5 * (H + H.T)
    values, vectors = np.linalg.eigh(H)
    # A direction the scans cannot fix has (near) zero information: give it a huge variance.
    inverse = np.where(
        values > 1e-9 * max(values.max(initial=0.0), 1e-12), 1.0 / np.maximum(values, 1e-300), 1e6
    )
    covariance = (vectors * np.minimum(inverse, 1e6)) @ vectors.T
    return np.asarray(covariance + np.diag(floor), dtype=float)
