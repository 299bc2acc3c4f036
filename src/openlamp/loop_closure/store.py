"""The keyed-scan store shared by the robot and the base station: scans by key, and GICP on them.

Keyed scans are kept as float32 points. Their GICP form (per-point covariances, two k-d trees) is
about eight times larger, so only the most recently used ones stay prepared; a scan that fell out
of the cache is prepared again when a candidate needs it.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence

import numpy as np

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.keys import format_key, key_index, key_prefix, make_key
from openlamp.errors import DataError
from openlamp.loop_closure.match_reference import MatchQuality, MatchReference, MatchThresholds, thresholds
from openlamp.loop_closure.verify import (
    GicpConfig,
    PreparedScan,
    Verification,
    prepare_scan,
    register_consecutive,
    verify_against_map,
)

_MAP_GAP = 3
"""Keys in a row without a scan (not arrived yet, or dropped) past which a local map stops."""


class ScanStore:
    """Keyed scans addressed by key, with an LRU cache of their prepared (GICP) form."""

    def __init__(self, gicp: GicpConfig | None = None, prepared_cache: int = 200) -> None:
        """Start an empty store; ``prepared_cache`` scans are kept ready for registration."""
        if prepared_cache < 2:
            raise DataError(f"the prepared-scan cache must hold at least 2 scans, got {prepared_cache}")
        self.gicp = gicp or GicpConfig()
        self.prepared_cache = prepared_cache
        self._points: dict[int, np.ndarray] = {}
        self._prepared: OrderedDict[int, PreparedScan] = OrderedDict()
        self.preparations = 0
        self.references: dict[str, MatchReference] = {}
        """Each robot's match reference, by its pose-key prefix (``match_reference``)."""

    def __getstate__(self) -> dict[str, object]:
        """Pickle the scans without their prepared form (a cache, and small_gicp's types do not pickle)."""
        state = dict(self.__dict__)
        state["_prepared"] = OrderedDict()
        return state

    def __contains__(self, key: object) -> bool:
        """Whether a scan is stored for ``key``."""
        return key in self._points

    def __len__(self) -> int:
        """Number of stored scans."""
        return len(self._points)

    def keys(self) -> list[int]:
        """The stored keys, in insertion order."""
        return list(self._points)

    def add(self, key: int, points: FloatArray) -> PreparedScan:
        """Store the scan of ``key`` (a key is stored once) and return its prepared form."""
        pts = self._checked(key, points)
        prepared = prepare_scan(pts, self.gicp)
        self.preparations += 1
        self._points[key] = pts.astype(np.float32)
        self._remember(key, prepared)
        return prepared

    def add_unprepared(self, key: int, points: FloatArray) -> None:
        """Store the scan of ``key`` and prepare it only when a registration first needs it.

        The base station hears every robot's scans but registers only those a candidate names:
        preparing each on arrival was a fifth of its time.
        """
        self._points[key] = self._checked(key, points).astype(np.float32)

    def _checked(self, key: int, points: FloatArray) -> np.ndarray:
        """The points of a new scan as float64, or a DataError (a repeated key, bad points)."""
        if key in self._points:
            raise DataError(f"node {format_key(key)} already has a keyed scan")
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise DataError(f"keyed scan of {format_key(key)} must be finite (N, 3) points, got {pts.shape}")
        return pts

    def points(self, key: int) -> np.ndarray:
        """The stored float32 points of ``key``."""
        return self._points[key]

    def remove(self, key: int) -> None:
        """Forget the scan of ``key`` (nothing happens for an unknown key)."""
        self._points.pop(key, None)
        self._prepared.pop(key, None)

    def prepared(self, key: int) -> PreparedScan:
        """The GICP form of a stored scan, prepared again if it fell out of the cache."""
        prepared = self._prepared.get(key)
        if prepared is None:
            prepared = prepare_scan(self._points[key].astype(np.float64), self.gicp)
            self.preparations += 1
        self._remember(key, prepared)
        return prepared

    def around(
        self, target: int, travelled: Callable[[int], float | None], pose: Callable[[int], FloatArray]
    ) -> list[tuple[int, FloatArray]]:
        """The stored scans of ``target``'s robot within ``gicp.local_map_m`` of travel of it, with
        ``T_target_key`` from the estimate ``pose``; ``travelled`` is a key's travel (None: unknown).

        Empty when there is no local map to make (the setting is None, or no neighbour has a scan).
        """
        span = self.gicp.local_map_m
        at = travelled(target)
        if span is None or span <= 0.0 or at is None:
            return []
        prefix, index = key_prefix(target), key_index(target)
        T_world_target_inv = lie.inverse(pose(target)[None])[0]
        out: list[tuple[int, FloatArray]] = []
        for step in (-1, 1):
            missing = 0
            i = index + step
            while i >= 0 and missing <= _MAP_GAP:
                key = make_key(prefix, i)
                far = travelled(key)
                if far is None or key not in self._points:
                    missing += 1
                elif abs(far - at) > span:
                    break
                else:
                    missing = 0
                    out.append((key, T_world_target_inv @ pose(key)))
                i += step
        return out

    def local_map(self, target: int, around: Sequence[tuple[int, FloatArray]]) -> np.ndarray:
        """``target``'s scan and the scans ``around`` it (``T_target_key`` each) in its frame, float32."""
        parts = [self._points[target]]
        for key, T in around:
            R, t = np.asarray(T[:3, :3], np.float32), np.asarray(T[:3, 3], np.float32)
            parts.append(self._points[key] @ R.T + t)
        return np.vstack(parts)

    def verify(
        self,
        target: int,
        source: int,
        T_target_source_guess: FloatArray,
        max_closure_sigma_m: float | None = None,
        around: Sequence[tuple[int, FloatArray]] = (),
    ) -> Verification:
        """Register scan ``source`` onto scan ``target`` from a guess and give the verdict; where the
        fit fails, again onto its local map with the scans ``around`` it (``verify_against_map``)."""
        return verify_against_map(
            self.prepared(target),
            self.prepared(source),
            T_target_source_guess,
            self.gicp,
            max_closure_sigma_m,
            self.thresholds(target, source),
            (lambda: self.local_map(target, around)) if around else None,
        )

    def thresholds(self, target: int, source: int) -> MatchThresholds:
        """What a closure between these two scans must reach, from their robots' match references."""
        robots = {key_prefix(target), key_prefix(source)}
        return thresholds(
            [self.references.get(r) for r in sorted(robots)],
            self.gicp.min_overlap_share,
            self.gicp.residual_margin,
        )

    def register_consecutive(
        self, previous: int, key: int, T_previous_key: FloatArray
    ) -> tuple[FloatArray, MatchQuality, FloatArray] | None:
        """Register ``key``'s scan onto its robot's previous one, and learn from the pair when it is true."""
        found = register_consecutive(self.prepared(previous), self.prepared(key), T_previous_key, self.gicp)
        if found is not None:
            self.learn(key, found[1])
        return found

    def learn(self, key: int, quality: MatchQuality) -> None:
        """Add a true pair's quality to the reference of ``key``'s robot."""
        self.references.setdefault(key_prefix(key), MatchReference()).add(quality)

    def _remember(self, key: int, prepared: PreparedScan) -> None:
        self._prepared[key] = prepared
        self._prepared.move_to_end(key)
        while len(self._prepared) > self.prepared_cache:
            self._prepared.popitem(last=False)
