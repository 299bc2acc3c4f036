"""Place recognition on keyed scans: a descriptor, an index over many robots' descriptors, a pose guess.

The proximity search (``search.py``) proposes closures from the current estimate, so it misses a
revisit when two robots' frames disagree by more than its radius. This module proposes candidates
from the scans alone. Scan Context (Kim & Kim, IROS 2018) bins a scan in rings and sectors around
the sensor, so a metre of offset across a 4 m tunnel moves the walls from bin to bin: on simulated
tunnels, revisits driven the other way round and up to 1.3 m off were ranked first for 57 % of them
(26 % with offsets up to 2.5 m). The descriptor here is translation invariant by construction, after
RING (Lu et al., IROS 2022), and ranked 97-100 % of them first:

- the scan is levelled on its floor (a plane fitted to the lowest point of each cell around the
  robot), and its wall points (a band of heights above the floor) mark cells of a bird's-eye grid;
- the grid is projected along ``angles`` directions over 180 degrees (a Radon transform): turning the
  robot shifts the projections circularly, moving it shifts each projection along itself;
- the magnitude of each projection's Fourier transform forgets that shift: the ``spectra`` matrix
  (angles x frequencies) changes under a turn only by a circular shift of its rows, and its largest
  value per column (the ``key``) not at all, so a k-d tree over keys finds the candidates;
- a candidate's distance is one minus the best cosine similarity over all row shifts (one FFT
  correlation along the angle axis), which gives the relative yaw modulo 180 degrees; a coarse
  full-circle ``profile`` (wall cells per ring and azimuth sector) tells forwards from backwards.

``initial_guess`` then turns a match into ``T_target_source`` for GICP: roll, pitch and height from
the two floors, and the yaw and translation that best overlap the two scans' wall points.

Assumptions: ground robots on a floor that is visible around them and nearly flat within
``floor_fit_range_m`` (ramps are fine, level changes are not); scans in the base frame, z up.
Without a visible floor the base frame is used as it is. A featureless corridor looks the same
everywhere along it: its places match each other, and only GICP's verdict can sort them out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from openlamp.core.geometry import FloatArray
from openlamp.core.ranges import OffsetM
from openlamp.errors import DataError

# A floor plane steeper than this is not a floor: the scan is then used in its base frame.
_MAX_FLOOR_TILT_RAD = np.radians(30.0)
# The k-d tree over keys is rebuilt once the descriptors added since it was built exceed this share
# of it (they are searched by brute force meanwhile), so rebuilds cost O(log n) per added descriptor.
_REBUILD_SHARE = 0.125
_REBUILD_MIN = 256
# Yaw offsets, in angle steps, tried by initial_guess around a match's yaw: the descriptor resolves
# one step, its parabolic refinement about a third of one.
_GUESS_YAW_OFFSETS = (-0.5, -0.25, 0.0, 0.25, 0.5)
_MIN_WALL_POINTS = 20
# Rings of the front/back profile: with 2, 3 or 10 of them a few revisits came out turned by 180 deg.
_PROFILE_RINGS = 4


class DescriptorInputError(DataError, ValueError):
    """A point cloud or descriptor given to place recognition is malformed (shape, NaN, empty)."""


class DescriptorConfig(BaseModel):
    """Descriptor settings (metres), the index's acceptance rule, and the initial-guess search."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    angles: int = Field(60, ge=8, le=3600)
    """Projection directions over 180 degrees (60 are 3 degrees, the yaw's resolution before its refinement).

    45 recalled less at the same false-match rate on simulated tunnels, 30 much less."""
    frequencies: int = Field(20, ge=2, le=1000)
    """Lowest Fourier magnitudes kept per projection (without the mean): wavelengths from twice
    ``max_range_m`` down to a tenth of it. More did not recall more."""
    max_range_m: float = Field(30.0, gt=0.0, le=10_000.0)
    """Range described. Tunnels are 3-10 m wide: 30 m sees the next junction or bend; 25 m recalled
    less, 35 m no more, and far returns are sparse in a keyed scan."""
    min_range_m: float = Field(0.5, ge=0.0, le=10_000.0)
    """Returns closer than this (the robot's own body) are ignored."""
    cell_m: float = Field(0.5, gt=0.0, le=100.0)
    """Bird's-eye cells marked by wall points (0.75 m and 1 m recalled less on keyed scans)."""
    wall_band_m: tuple[OffsetM, OffsetM] = (0.3, 2.5)
    """Heights above the floor of the points described: walls, neither floor nor ceiling (which
    look the same everywhere and depend on the sensor's height)."""
    floor_cell_m: float = Field(1.0, gt=0.0, le=100.0)
    """Cells in whose lowest points the floor plane is fitted."""
    floor_fit_range_m: float = Field(15.0, gt=0.0, le=10_000.0)
    """The floor is a plane fitted to the lowest point of each floor cell within this range."""
    candidates: int = Field(30, ge=1, le=100_000)
    """Key nearest neighbours compared in full per query."""
    max_distance: float = Field(0.02, gt=0.0, le=1.0)
    """Distance (0 same, 1 unrelated) below which a candidate is a match. Spectra are non-negative,
    so distances are small: on simulated tunnels revisits scored about 0.015 and the closest of 77
    stored places to an unrelated one about 0.027; see the tests for recall and false matches."""
    guess_cell_m: float = Field(0.2, gt=0.0, le=100.0)
    """Cells of the wall images overlapped to find the initial guess of a matched pair."""
    guess_radius_m: float = Field(20.0, gt=0.0, le=10_000.0)
    """Source wall points within this range are overlapped with the target's."""
    guess_search_m: float = Field(5.0, gt=0.0, le=10_000.0)
    """Largest translation between two matched scans that initial_guess looks for."""

    @model_validator(mode="after")
    def _consistent(self) -> DescriptorConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m {self.min_range_m} must be below max_range_m {self.max_range_m}")
        if not 0.0 <= self.wall_band_m[0] < self.wall_band_m[1]:
            raise ValueError(f"wall_band_m {self.wall_band_m} must be (low, high) with 0 <= low < high")
        if self.frequencies > self.max_range_m / self.cell_m:
            raise ValueError(
                f"{self.frequencies} frequencies exceed what {self.max_range_m / self.cell_m:.0f} cells "
                "of a projection's half hold"
            )
        return self


@dataclass(frozen=True)
class ScanDescriptor:
    """A scan's place descriptor: projection spectra, their rotation-invariant key, an azimuth profile.

    Row ``a`` of ``spectra`` describes the projection on direction ``a * pi / angles``; column ``j``
    of ``profile`` spans azimuths ``[j, j + 1) * pi / angles`` and its rows are rings of the range.
    """

    spectra: FloatArray  # (angles, frequencies), unit Frobenius norm
    key: FloatArray  # (frequencies,) largest of each column: no change when the scan turns or moves
    profile: FloatArray  # (rings, 2 * angles) wall cells, smoothed over sectors, unit norm

    @classmethod
    def from_arrays(cls, spectra: ArrayLike, profile: ArrayLike) -> ScanDescriptor:
        """Build a descriptor from non-negative spectra and azimuth profile (both are normalised)."""
        s = np.array(spectra, dtype=np.float64)
        p = np.array(profile, dtype=np.float64)
        if s.ndim != 2 or min(s.shape) < 1 or p.ndim != 2 or p.shape[1] != 2 * s.shape[0]:
            raise DescriptorInputError(
                f"spectra must be (angles, frequencies) and profile (rings, 2 * angles), got shapes "
                f"{s.shape} and {p.shape}"
            )
        for name, array in (("spectra", s), ("profile", p)):
            if not np.all(np.isfinite(array)) or np.any(array < 0):
                raise DescriptorInputError(f"{name} must hold finite, non-negative values")
        s /= max(float(np.linalg.norm(s)), 1e-300)
        p /= max(float(np.linalg.norm(p)), 1e-300)
        # The largest magnitude over the directions: of the row-invariant summaries tried (mean,
        # spread, quantiles, angular harmonics) it ranked the true place highest among 77.
        key = s.max(axis=0)
        for array in (s, key, p):
            array.flags.writeable = False
        return cls(s, key, p)


@dataclass(frozen=True)
class PlaceMatch:
    """A stored scan that looks like the query: rotate the query by ``yaw_rad`` to match it."""

    key: int
    distance: float  # in [0, 1]
    yaw_rad: float  # in (-pi, pi], about the floor normal


def scan_descriptor(points: ArrayLike, config: DescriptorConfig | None = None) -> ScanDescriptor:
    """Describe a scan given in the robot's base frame (z up); non-finite points are dropped."""
    config = config or DescriptorConfig()
    finite = _checked_points(points, "points")
    cells = _wall_cells(_apply(_levelling(finite, config), finite), config)
    if len(cells) == 0:
        raise DescriptorInputError(
            f"no point lies {config.wall_band_m} m above the floor between {config.min_range_m} and "
            f"{config.max_range_m} m of the sensor: nothing to describe"
        )
    a = config.angles
    theta = np.arange(a) * np.pi / a
    bins = round(2 * config.max_range_m / config.cell_m)
    projection = cells @ np.stack([np.cos(theta), np.sin(theta)])  # (cells, angles)
    index = np.clip(np.floor((projection + config.max_range_m) / config.cell_m).astype(np.int64), 0, bins - 1)
    flat = (np.arange(a) * bins + index).ravel()
    sinogram = np.bincount(flat, minlength=a * bins).reshape(a, bins).astype(np.float64)
    # The square root keeps the long walls' low frequencies from drowning the rest: it recalled 5 to
    # 10 points more revisits at the same false-match rate on simulated tunnels.
    spectra = np.sqrt(np.abs(np.fft.rfft(sinogram, axis=1))[:, 1 : config.frequencies + 1])
    return ScanDescriptor.from_arrays(spectra, _profile(cells, config))


def descriptor_distances(
    query: ScanDescriptor, candidates: Sequence[ScanDescriptor], config: DescriptorConfig | None = None
) -> tuple[FloatArray, FloatArray]:
    """Return each candidate's distance to the query and the yaw (radians) that turns one onto the other."""
    config = config or DescriptorConfig()
    _check_descriptor(query, config)
    for candidate in candidates:
        _check_descriptor(candidate, config)
    if not candidates:
        return np.zeros(0), np.zeros(0)
    spectra = np.stack([c.spectra for c in candidates])
    return _align(query, spectra, np.stack([c.profile for c in candidates]))


class _Group:
    """One robot's descriptors in growing arrays, with a k-d tree over the first ``built`` keys."""

    def __init__(self, config: DescriptorConfig) -> None:
        a, f, capacity = config.angles, config.frequencies, 64
        self.size = 0
        self.ids = np.zeros(capacity, dtype=np.int64)
        self.keys = np.zeros((capacity, f))
        # float16 halves the memory (3.5 kB a descriptor at 60 x 20, 175 MB for 50 000): three
        # digits are plenty for a cosine similarity.
        self.spectra = np.zeros((capacity, a, f), dtype=np.float16)
        self.profiles = np.zeros((capacity, _PROFILE_RINGS, 2 * a), dtype=np.float16)
        self.tree: Any = None
        self.built = 0

    def add(self, key: int, descriptor: ScanDescriptor) -> int:
        if self.size == len(self.ids):
            self.ids = np.concatenate([self.ids, np.zeros_like(self.ids)])
            self.keys = np.concatenate([self.keys, np.zeros_like(self.keys)])
            self.spectra = np.concatenate([self.spectra, np.zeros_like(self.spectra)])
            self.profiles = np.concatenate([self.profiles, np.zeros_like(self.profiles)])
        row = self.size
        self.ids[row], self.keys[row] = key, descriptor.key
        self.spectra[row], self.profiles[row] = descriptor.spectra, descriptor.profile
        self.size += 1
        return row

    def nearest(self, key: FloatArray, count: int) -> tuple[FloatArray, NDArray[np.int64]]:
        """The ``count`` rows with the nearest keys: the k-d tree, and brute force on recent rows."""
        from scipy.spatial import cKDTree

        if self.size - self.built > max(_REBUILD_MIN, _REBUILD_SHARE * self.built):
            self.tree, self.built = cKDTree(self.keys[: self.size].copy()), self.size
        distances, rows = np.zeros(0), np.zeros(0, dtype=np.int64)
        if self.built:
            d, i = self.tree.query(key, k=min(count, self.built))
            distances, rows = np.atleast_1d(d), np.atleast_1d(i).astype(np.int64)
        if self.size > self.built:
            recent = np.linalg.norm(self.keys[self.built : self.size] - key, axis=1)
            distances = np.concatenate([distances, recent])
            rows = np.concatenate([rows, np.arange(self.built, self.size)])
        best = np.argsort(distances, kind="stable")[:count]
        return distances[best], rows[best]


class DescriptorIndex:
    """Stored descriptors of many robots (groups): k-d tree search by key, then a full comparison."""

    def __init__(self, config: DescriptorConfig | None = None) -> None:
        self.config = config or DescriptorConfig()
        self._groups: dict[str, _Group] = {}
        self._where: dict[int, tuple[str, int]] = {}

    def __len__(self) -> int:
        """Number of stored descriptors."""
        return len(self._where)

    def add(self, key: int, descriptor: ScanDescriptor, group: str) -> None:
        """Store the descriptor of node ``key`` of robot ``group``; a key is stored once."""
        _check_descriptor(descriptor, self.config)
        if key in self._where:
            raise DescriptorInputError(f"key {key} is already in the index (group {self._where[key][0]!r})")
        store = self._groups.get(group)
        if store is None:
            store = self._groups[group] = _Group(self.config)
        self._where[int(key)] = (group, store.add(int(key), descriptor))

    def query(
        self,
        descriptor: ScanDescriptor,
        groups: set[str] | None = None,
        exclude: set[int] | None = None,
        k: int | None = None,
    ) -> list[PlaceMatch]:
        """Return the matches among the ``k`` nearest keys (``candidates``), best first.

        ``groups`` limits the search to those robots (all when None); ``exclude`` lists keys never
        returned (the query's own node, its odometry neighbours).
        """
        _check_descriptor(descriptor, self.config)
        count = self.config.candidates if k is None else k
        if count < 1:
            raise DescriptorInputError(f"k must be at least 1, got {count}")
        skipped: dict[str, set[int]] = {}
        for key in exclude or ():
            if key in self._where:
                name, row = self._where[key]
                skipped.setdefault(name, set()).add(row)
        found: list[tuple[float, str, int]] = []
        for name in self._groups if groups is None else groups & self._groups.keys():
            store, skip = self._groups[name], skipped.get(name, set())
            distances, rows = store.nearest(descriptor.key, min(count + len(skip), store.size))
            found += [(float(d), name, int(r)) for d, r in zip(distances, rows, strict=True) if r not in skip]
        found = sorted(found)[:count]
        if not found:
            return []
        spectra = np.stack([self._groups[name].spectra[row] for _, name, row in found])
        profiles = np.stack([self._groups[name].profiles[row] for _, name, row in found])
        distances, yaws = _align(descriptor, spectra.astype(np.float64), profiles.astype(np.float64))
        matches = [
            PlaceMatch(int(self._groups[name].ids[row]), float(d), float(yaw))
            for (_, name, row), d, yaw in zip(found, distances, yaws, strict=True)
            if d < self.config.max_distance
        ]
        return sorted(matches, key=lambda m: m.distance)


def initial_guess(
    match: PlaceMatch,
    source_points: ArrayLike,
    target_points: ArrayLike,
    config: DescriptorConfig | None = None,
) -> FloatArray:
    """Return a 4x4 ``T_target_source`` for GICP from a match whose query was the source scan.

    Both scans are levelled on their floors (which gives roll, pitch and height), the source is
    turned by the match's yaw (fractions of an angle step around it, and the opposite heading), and
    the translation is the peak of the cross-correlation of the two scans' wall points on a
    bird's-eye grid, within ``guess_search_m``; the best overlap picks the yaw. It assumes ground
    robots on one floor (roll and pitch come from the floors, no height is searched) and aims for
    GICP's basin (a metre, a few degrees). With too few wall points it returns the yaw alone.
    """
    config = config or DescriptorConfig()
    source = _checked_points(source_points, "source_points")
    target = _checked_points(target_points, "target_points")
    if not np.isfinite(match.yaw_rad):
        raise DescriptorInputError(f"the match's yaw {match.yaw_rad} is not finite")
    L_source, L_target = _levelling(source, config), _levelling(target, config)
    source_walls = _band(_apply(L_source, source), config.guess_radius_m, config)
    target_walls = _band(_apply(L_target, target), config.guess_radius_m + config.guess_search_m, config)
    yaw, shift = match.yaw_rad, np.zeros(2)
    if len(source_walls) >= _MIN_WALL_POINTS and len(target_walls) >= _MIN_WALL_POINTS:
        yaw, shift = _best_overlap(source_walls, target_walls, match.yaw_rad, config)
    move = np.eye(4)
    move[:3, :3] = _yaw_matrix(yaw)
    move[:2, 3] = shift
    return np.asarray(np.linalg.inv(L_target) @ move @ L_source, dtype=float)


# --- internals ------------------------------------------------------------------------------------


def _checked_points(points: ArrayLike, name: str) -> FloatArray:
    """The finite rows of an (N, 3) array, or an error that says what is wrong with it."""
    try:
        array = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise DescriptorInputError(f"{name} is not a numeric array: {error}") from error
    if array.ndim != 2 or array.shape[1] != 3:
        raise DescriptorInputError(f"{name} must be an (N, 3) array of x, y, z, got shape {array.shape}")
    finite = array[np.all(np.isfinite(array), axis=1)]
    if len(finite) == 0:
        raise DescriptorInputError(f"{name} holds no finite point ({len(array)} rows given)")
    return finite


def _check_descriptor(descriptor: ScanDescriptor, config: DescriptorConfig) -> None:
    """Refuse anything but a descriptor of the configured size."""
    if not isinstance(descriptor, ScanDescriptor):
        raise DescriptorInputError(f"expected a ScanDescriptor, got {type(descriptor).__name__}")
    want = ((config.angles, config.frequencies), (_PROFILE_RINGS, 2 * config.angles))
    if (descriptor.spectra.shape, descriptor.profile.shape) != want:
        raise DescriptorInputError(
            f"descriptor spectra and profile are {descriptor.spectra.shape} and {descriptor.profile.shape}, "
            f"the configuration wants {want[0]} and {want[1]}"
        )


def _apply(T: FloatArray, points: FloatArray) -> FloatArray:
    return np.asarray(points @ np.ascontiguousarray(T[:3, :3].T) + T[:3, 3], dtype=float)


def _yaw_matrix(yaw: float) -> FloatArray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _levelling(points: FloatArray, config: DescriptorConfig) -> FloatArray:
    """The 4x4 transform that puts the scan's floor on z = 0, its normal along z, the sensor above.

    The floor is a plane fitted to the lowest point of each ``floor_cell_m`` column within
    ``floor_fit_range_m``: a column's lowest point is on the floor unless the floor is hidden there.
    The fit starts from the nearer half (where a ramp has risen least) and is trimmed step by step.
    """
    fallback = np.eye(4)
    fallback[2, 3] = -float(np.percentile(points[:, 2], 5))
    horizontal = np.hypot(points[:, 0], points[:, 1])
    near = points[(horizontal >= config.min_range_m) & (horizontal < config.floor_fit_range_m)]
    half = int(np.ceil(config.floor_fit_range_m / config.floor_cell_m))
    cells = np.floor(near[:, :2] / config.floor_cell_m).astype(np.int64) + half
    cell = cells[:, 0] * 2 * half + cells[:, 1]
    grid = np.full((2 * half) ** 2, np.inf)
    np.minimum.at(grid, cell, near[:, 2])
    # Each cell's lowest point, once: real scans repeat points (no-return zeros), and a pile of
    # copies would outweigh the floor.
    tied = np.nonzero(near[:, 2] == grid[cell])[0]
    lowest = near[tied[np.unique(cell[tied], return_index=True)[1]]]
    if len(lowest) < 3:
        return fallback
    design = np.c_[lowest[:, :2], np.ones(len(lowest))]
    inliers = np.hypot(lowest[:, 0], lowest[:, 1]) < 0.5 * config.floor_fit_range_m
    if inliers.sum() < 3:
        inliers[:] = True
    inliers &= np.abs(lowest[:, 2] - np.median(lowest[inliers, 2])) < 0.5
    plane = np.zeros(3)
    # Graduated trimming: on a tilted floor the first band holds only a strip of it, and two rounds
    # left a scan pitched by 6 degrees levelled 3 degrees apart from the same scan level.
    for tolerance in (0.5, 0.3, 0.2, 0.15, 0.1, 0.1):
        if inliers.sum() < 3:
            return fallback
        plane = np.linalg.lstsq(design[inliers], lowest[inliers, 2], rcond=None)[0]
        inliers = np.abs(design @ plane - lowest[:, 2]) < tolerance
    normal = np.array([-plane[0], -plane[1], 1.0]) / np.sqrt(1.0 + plane[0] ** 2 + plane[1] ** 2)
    if np.arccos(normal[2]) > _MAX_FLOOR_TILT_RAD:
        return fallback
    # The smallest rotation taking the normal to z keeps the heading: yaws stay the base frame's.
    axis = np.cross(normal, [0.0, 0.0, 1.0])
    sin, cos = float(np.linalg.norm(axis)), float(normal[2])
    rotation = np.eye(3)
    if sin > 1e-12:
        u = axis / sin
        skew = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
        rotation += sin * skew + (1 - cos) * skew @ skew
    T = np.eye(4)
    T[:3, :3] = rotation
    # The floor passes through (0, 0, plane[2]); along its unit normal that is plane[2] * cos.
    T[2, 3] = -plane[2] * cos
    return T


def _band(levelled: FloatArray, radius_m: float, config: DescriptorConfig) -> FloatArray:
    """The (x, y) of the levelled points in the wall band within ``radius_m`` of the sensor."""
    low, high = config.wall_band_m
    horizontal = np.hypot(levelled[:, 0], levelled[:, 1])
    keep = (levelled[:, 2] > low) & (levelled[:, 2] < high)
    keep &= (horizontal >= config.min_range_m) & (horizontal < radius_m)
    return levelled[keep, :2]


def _wall_cells(levelled: FloatArray, config: DescriptorConfig) -> FloatArray:
    """Centres of the bird's-eye cells holding wall points: occupancy, so dense near walls count once."""
    half = int(np.ceil(config.max_range_m / config.cell_m))
    cells = np.floor(_band(levelled, config.max_range_m, config) / config.cell_m).astype(np.int64) + half
    grid = np.zeros((2 * half, 2 * half), dtype=bool)
    grid[cells[:, 0], cells[:, 1]] = True
    return np.asarray((np.argwhere(grid) - half + 0.5) * config.cell_m, dtype=float)


def _profile(cells: FloatArray, config: DescriptorConfig) -> FloatArray:
    """Wall cells per (ring, azimuth sector), smoothed over sectors: a small offset moves few cells."""
    from scipy.ndimage import gaussian_filter1d

    sectors = 2 * config.angles
    azimuth = np.mod(np.arctan2(cells[:, 1], cells[:, 0]), 2 * np.pi)
    sector = np.floor(azimuth / (np.pi / config.angles)).astype(np.int64) % sectors
    rings = _PROFILE_RINGS
    ring = np.minimum(
        (np.hypot(cells[:, 0], cells[:, 1]) / config.max_range_m * rings).astype(np.int64), rings - 1
    )
    counts = np.bincount(ring * sectors + sector, minlength=rings * sectors).reshape(rings, sectors)
    return np.asarray(gaussian_filter1d(counts.astype(np.float64), 1.0, axis=1, mode="wrap"), dtype=float)


def _align(query: ScanDescriptor, spectra: FloatArray, profiles: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Distances and yaws of K candidates, (K, angles, frequencies), over every row shift at once."""
    a = query.spectra.shape[0]
    # similarity[k, s] = sum over rows r of query[r] . candidate_k[r + s], for every shift s by one
    # FFT along the rows: cheaper than a pre-aligned window of shifts taken one by one, so nothing
    # limits the shifts and no pre-alignment can pick the wrong window.
    similarity = np.fft.irfft(
        np.sum(np.conj(np.fft.rfft(query.spectra, axis=0))[None] * np.fft.rfft(spectra, axis=1), axis=2),
        n=a,
        axis=1,
    )
    k = np.arange(len(spectra))
    best = np.argmax(similarity, axis=1)
    left, middle, right = similarity[k, (best - 1) % a], similarity[k, best], similarity[k, (best + 1) % a]
    curvature = left - 2 * middle + right
    step = np.where(curvature < -1e-12, 0.5 * (left - right) / np.minimum(curvature, -1e-12), 0.0)
    # Rows span 180 degrees: the azimuth profiles tell whether the turn is s steps or s + 180 degrees.
    columns = np.arange(2 * a)
    score = [
        np.sum(
            np.take_along_axis(profiles, ((columns + turn[:, None]) % (2 * a))[:, None, :], 2)
            * query.profile,
            (1, 2),
        )
        for turn in (best, best + a)
    ]
    yaw = (best + np.clip(step, -0.5, 0.5) + np.where(score[1] > score[0], a, 0)) * (np.pi / a)
    yaw = np.pi - np.mod(np.pi - yaw, 2 * np.pi)  # wrapped to (-pi, pi]
    return np.clip(1.0 - middle, 0.0, 1.0), np.asarray(yaw, dtype=float)


def _raster(xy: FloatArray, half_m: float, cell_m: float, size: int) -> FloatArray:
    """A blurred occupancy image (``size`` cells a side) of the points within ``half_m`` of the origin."""
    from scipy.ndimage import gaussian_filter

    cells = np.floor((xy + half_m) / cell_m).astype(np.int64)
    cells = cells[np.all((cells >= 0) & (cells < size), axis=1)]
    image = np.zeros((size, size))
    image[cells[:, 0], cells[:, 1]] = 1.0
    return np.asarray(gaussian_filter(image, 1.0), dtype=float)


def _best_overlap(
    source: FloatArray, target: FloatArray, yaw: float, config: DescriptorConfig
) -> tuple[float, FloatArray]:
    """The yaw near ``yaw`` and the translation that best overlap the two wall images.

    The source image is smaller than the target's by the search range on every side, so anywhere
    within the search it lies on target data: the range limit does not pull the peak towards zero.
    """
    from scipy import fft

    cell, radius, search = config.guess_cell_m, config.guess_radius_m, config.guess_search_m
    size = int(np.ceil(2 * (radius + search) / cell))
    target_spectrum = fft.rfft2(_raster(target, radius + search, cell, size))
    steps = int(np.floor(2 * search / cell)) + 1
    step = np.pi / config.angles
    best: tuple[float, float, FloatArray] = (-np.inf, yaw, np.zeros(2))
    # The opposite heading too: the spectra only know the yaw modulo 180 degrees, and the profile
    # that decides between the two is the descriptor's weakest part (one revisit in 39 came out
    # turned); the overlap told them apart in all 39.
    for turned in (yaw + flip + offset * step for flip in (0.0, np.pi) for offset in _GUESS_YAW_OFFSETS):
        image = np.zeros((size, size))
        small = _raster(source @ _yaw_matrix(turned)[:2, :2].T, radius, cell, int(np.ceil(2 * radius / cell)))
        image[: small.shape[0], : small.shape[1]] = small
        # The circular correlation is the linear one here: the shifts kept stay inside the image.
        correlation = fft.irfft2(target_spectrum * np.conj(fft.rfft2(image)), s=(size, size))[:steps, :steps]
        u, v = (int(i) for i in np.unravel_index(int(np.argmax(correlation)), correlation.shape))
        if correlation[u, v] > best[0]:
            peak = np.array([_peak_offset(correlation[:, v], u), _peak_offset(correlation[u, :], v)])
            best = (float(correlation[u, v]), turned, peak * cell - search)
    return best[1], best[2]


def _peak_offset(profile: FloatArray, i: int) -> float:
    """Sub-cell position of the maximum at ``i`` of a 1-D profile (a parabola through three cells)."""
    if i == 0 or i == len(profile) - 1:
        return float(i)
    left, middle, right = profile[i - 1], profile[i], profile[i + 1]
    curvature = left - 2 * middle + right
    return float(i) if curvature >= 0 else float(i + 0.5 * (left - right) / curvature)
