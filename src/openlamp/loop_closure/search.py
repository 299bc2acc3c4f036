"""Loop-closure candidate search over the nodes of many robots (LAMP's proximity search, improved).

LAMP (Chang et al.) proposes a node as a loop-closure candidate when it lies within a search radius
of the new node in the current estimate, and stops proposing closures for a while after one was
found (its "reclosing" matrix P of key indices). This search keeps that design, with three changes:

- distances along a path are metres of travel, not key indices, so that the rules do not depend on
  how often a robot drops a key (a robot waiting in place drops none, a fast one drops them spaced);
- the nodes sit in a uniform grid hash whose cell is the search radius, so a query visits the 27
  cells around it, not every node: the base station holds tens of thousands of nodes of many robots;
- the candidates of one query are spread along the other robot's path, so that the few registrations
  spent on a place are not five neighbours of the same spot (if one fails, they would all fail);
- two nodes are candidates only when their keyed scans looked the same way (``View``): a lidar with a
  70 deg window facing the other way sees other walls, and the registration is refused for overlap.
  A 360 deg lidar sees every way, so the rule never removes one of its candidates.

Positions are in one common frame, the caller's current estimate; after an optimisation the caller
hands the moved nodes to ``update_positions``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from itertools import chain

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import Edge
from openlamp.core.keys import format_key, key_prefix
from openlamp.errors import DataError
from openlamp.loop_closure.evidence import SharedEvidence

Cell = tuple[int, int, int]
_NEIGHBOUR_OFFSETS: tuple[Cell, ...] = tuple(
    (dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
)


class SearchConfig(BaseModel):
    """Settings of the loop-closure candidate search (metres; travel is distance along a path)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    search_radius_m: float = Field(7.5, gt=0.0, le=10_000.0)
    """A stored node is a candidate when it lies this close to the new node in the current estimate."""
    reclose_distance_m: float = Field(15.0, ge=0.0, le=100_000.0)
    """Travel of the querying robot after a closure with a robot before it looks for another one."""
    shared_evidence_m: float = Field(15.0, ge=0.0, le=100_000.0)
    """Closures of one robot pair within this travel of each other on both robots share their evidence.

    ``weigh`` divides a closure's information by one plus the number already accepted there
    (``loop_closure.evidence``; 0: every closure counts in full). The base station weighs its
    closures; a robot, whose reclosing distance is this long, does not."""
    skip_recent_m: float = Field(20.0, ge=0.0, le=100_000.0)
    """Nodes of the same robot closer than this in travel are odometry neighbours, not candidates."""
    max_candidates: int = Field(5, ge=1, le=10_000)
    """Candidates returned per new node, nearest first."""
    min_separation_m: float = Field(3.0, ge=0.0, le=100_000.0)
    """Candidates of one query lie farther apart than this in travel along the other robot's path."""
    min_view_overlap: float = Field(0.5, ge=0.0, le=1.0)
    """Share of the narrower of two keyed scans' horizontal views (``View``) the other must share."""
    degenerate_settles: bool = False
    """A candidate refused as degenerate (a corridor) counts as a closure for the reclosing matrix.

    The next metres of the same corridor would be refused too, and without it every new node there
    registers its candidates again."""


@dataclass(frozen=True)
class Candidate:
    """A proposed loop closure: the new node ``key`` and a stored node ``other_key``.

    ``travel_gap_m`` is the difference of the two nodes' travel: along the path for one robot, and
    for two robots only the difference of their odometers.
    """

    key: int
    other_key: int
    distance_m: float
    travel_gap_m: float


VIEW_BINS = 36
"""Horizontal directions a ``View`` tells apart (10 deg each)."""


@dataclass(frozen=True)
class View:
    """The horizontal directions a keyed scan saw, in its own frame, and its heading in the common frame.

    It is measured from the scan's points, so it needs no sensor model: a spinning lidar sees every
    direction, a forward-looking solid-state one a window, a robot's own body may hide a sector.
    """

    seen: NDArray[np.bool_]
    """For each of ``VIEW_BINS`` azimuth sectors of the scan's frame, whether it holds points."""
    yaw: float
    """The scan frame's heading in the common frame (radians)."""

    @classmethod
    def of(cls, points: ArrayLike, T_common_node: ArrayLike) -> View:
        """The view of a keyed scan (node-frame points) at its node's pose in the common frame."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        T = np.asarray(T_common_node, dtype=np.float64)
        azimuth = np.arctan2(pts[:, 1], pts[:, 0])
        sector = np.floor((azimuth + np.pi) / (2 * np.pi) * VIEW_BINS).astype(np.int64) % VIEW_BINS
        counts = np.bincount(sector, minlength=VIEW_BINS)
        # A sector counts as seen with a tenth of what it would hold if the points were spread evenly:
        # a few stray returns do not make a window lidar see behind it.
        seen = counts >= max(1.0, 0.1 * len(pts) / VIEW_BINS)
        return cls(seen, _yaw(T))

    def in_common_frame(self, yaw: float | None = None) -> NDArray[np.bool_]:
        """The seen sectors turned into the common frame (at ``yaw`` instead of the stored heading)."""
        heading = self.yaw if yaw is None else yaw
        shift = round(heading / (2 * np.pi) * VIEW_BINS)
        return np.roll(self.seen, shift)


class ReclosingMatrix:
    """LAMP's reclosing matrix P, in metres: robot i's travel at its latest closure with robot j.

    The thesis' rule is ``p_ij = max(p_ij, n)`` on key indices; here ``n`` is travel. The diagonal is
    the single-robot case. Entries are per ordered pair, so a closure between robots a and b does not
    hold back the search between a and c.
    """

    def __init__(self, reclose_distance_m: float) -> None:
        if not math.isfinite(reclose_distance_m) or reclose_distance_m < 0:
            raise DataError(
                f"reclose distance must be a finite number of metres >= 0, got {reclose_distance_m}"
            )
        self.reclose_distance_m = float(reclose_distance_m)
        self._last: dict[tuple[str, str], float] = {}

    def allows(self, i: str, j: str, travelled_i: float) -> bool:
        """Whether robot i, having travelled ``travelled_i`` metres, may look for closures with robot j."""
        last = self._last.get((i, j))
        return last is None or _travel(travelled_i, "travelled_i") - last > self.reclose_distance_m

    def record(self, i: str, j: str, travelled_i: float, travelled_j: float) -> None:
        """Record a closure between robot i's node at ``travelled_i`` and robot j's at ``travelled_j``."""
        ti, tj = _travel(travelled_i, "travelled_i"), _travel(travelled_j, "travelled_j")
        # max(): a closure found late for an old node must not move the entry backwards.
        self._last[(i, j)] = max(self._last.get((i, j), -math.inf), ti)
        self._last[(j, i)] = max(self._last.get((j, i), -math.inf), tj)

    def get(self, i: str, j: str) -> float | None:
        """Return P[i][j], or None when robot i never closed a loop with robot j."""
        return self._last.get((i, j))

    def as_dict(self) -> dict[str, dict[str, float]]:
        """Return P as nested plain dicts ``{i: {j: metres}}`` (sorted), for reports."""
        out: dict[str, dict[str, float]] = {}
        for (i, j), value in sorted(self._last.items()):
            out.setdefault(i, {})[j] = value
        return out


class CandidateSearch:
    """Spatial index over the nodes of all robots that proposes loop-closure candidates for a node."""

    def __init__(self, config: SearchConfig | None = None) -> None:
        self.config = config or SearchConfig()
        self.reclosing = ReclosingMatrix(self.config.reclose_distance_m)
        self.evidence = SharedEvidence(self.config.shared_evidence_m)
        self.distance_evaluations = 0
        """Stored nodes whose distance to a query was computed, summed over all queries (cost)."""
        self._cell_m = self.config.search_radius_m
        self._slot: dict[int, int] = {}
        self._keys: list[int] = []
        self._cells: list[Cell] = []
        # Dense columns indexed by slot, so that a query gathers its neighbours' data in one step.
        self._positions: FloatArray = np.empty((64, 3))
        self._travel: FloatArray = np.empty(64)
        self._robot: NDArray[np.int64] = np.empty(64, dtype=np.int64)
        self._robot_codes: dict[str, int] = {}
        self._grid: dict[Cell, set[int]] = {}
        self._views: list[View | None] = []
        self._seen: NDArray[np.bool_] = np.ones((64, VIEW_BINS), dtype=bool)

    def __len__(self) -> int:
        """Number of stored nodes."""
        return len(self._keys)

    def __contains__(self, key: object) -> bool:
        """Whether ``key`` is a stored node."""
        return key in self._slot

    @property
    def robots(self) -> list[str]:
        """The robot prefixes of the stored nodes, sorted."""
        return sorted(self._robot_codes)

    def position(self, key: int) -> FloatArray:
        """Return the stored position of ``key``."""
        return np.array(self._positions[self._slot_of(key)], dtype=np.float64)

    def travelled(self, key: int) -> float:
        """Return the stored travel (metres along its robot's path) of ``key``."""
        return float(self._travel[self._slot_of(key)])

    def travel_of(self, key: int) -> float | None:
        """The stored travel of ``key``, or None when it is not stored."""
        return self.travelled(key) if key in self._slot else None

    def add_node(self, key: int, position: ArrayLike, travelled_m: float, view: View | None = None) -> None:
        """Store node ``key`` at ``position`` (common frame), ``travelled_m`` along its robot's path.

        A node without a ``view`` counts as seeing every direction.
        """
        robot = key_prefix(key)
        if key in self._slot:
            raise DataError(f"node {format_key(key)} is already in the loop-closure search")
        point = _position(position, f"position of node {format_key(key)}")
        travel = _travel(travelled_m, f"travel of node {format_key(key)}")
        slot = len(self._keys)
        if slot == len(self._travel):
            self._grow()
        code = self._robot_codes.setdefault(robot, len(self._robot_codes))
        cell = self._cell(point)
        self._slot[key] = slot
        self._keys.append(key)
        self._cells.append(cell)
        self._positions[slot] = point
        self._travel[slot] = travel
        self._robot[slot] = code
        self._views.append(view)
        self._seen[slot] = True if view is None else view.in_common_frame()
        self._grid.setdefault(cell, set()).add(slot)

    def update_poses(self, poses: Mapping[int, ArrayLike]) -> None:
        """Move stored nodes to new poses (4 x 4, common frame): their positions and their views' headings."""
        matrices = {key: np.asarray(T, dtype=np.float64) for key, T in poses.items()}
        for key, T in matrices.items():
            if T.shape != (4, 4):
                raise DataError(f"new pose of node {_name(key)} must be a 4 x 4 matrix, got shape {T.shape}")
        self.update_positions({key: T[:3, 3] for key, T in matrices.items()})
        for key, T in matrices.items():
            slot = self._slot[key]
            view = self._views[slot]
            if view is not None:
                self._seen[slot] = view.in_common_frame(_yaw(T))

    def update_positions(self, positions: Mapping[int, ArrayLike]) -> None:
        """Move stored nodes to new positions (after an optimisation); all are checked before any moves."""
        checked: list[tuple[int, FloatArray]] = []
        for key, position in positions.items():
            if key not in self._slot:
                raise DataError(f"cannot move node {_name(key)}: it is not in the loop-closure search")
            checked.append((self._slot[key], _position(position, f"new position of node {format_key(key)}")))
        for slot, point in checked:
            self._positions[slot] = point
            cell = self._cell(point)
            old = self._cells[slot]
            # Most nodes move by centimetres: only those that change cells are re-bucketed.
            if cell != old:
                bucket = self._grid[old]
                bucket.discard(slot)
                if not bucket:
                    del self._grid[old]
                self._grid.setdefault(cell, set()).add(slot)
                self._cells[slot] = cell

    def query(
        self,
        key: int,
        position: ArrayLike,
        travelled_m: float,
        robots: Iterable[str] | None = None,
        radius_m: float | None = None,
        view: View | None = None,
    ) -> list[Candidate]:
        """Return loop-closure candidates for node ``key`` among the stored nodes of ``robots`` (all).

        Candidates lie within the search radius (``radius_m`` if given, at most the configured
        one), are not odometry neighbours, are allowed by ``self.reclosing``, lie apart along the
        other robot's path, looked the same way as ``view`` (``min_view_overlap``), and come
        nearest first (ties by key). The query node itself need not be stored.
        """
        config = self.config
        radius = config.search_radius_m if radius_m is None else min(float(radius_m), config.search_radius_m)
        robot = key_prefix(key)
        point = _position(position, f"position of node {format_key(key)}")
        travel = _travel(travelled_m, f"travel of node {format_key(key)}")
        wanted = self._robot_codes.keys() if robots is None else set(robots)
        allowed = {
            self._robot_codes[other]
            for other in wanted
            if other in self._robot_codes and self.reclosing.allows(robot, other, travel)
        }
        if not allowed:
            return []
        cx, cy, cz = self._cell(point)
        buckets = (self._grid.get((cx + dx, cy + dy, cz + dz)) for dx, dy, dz in _NEIGHBOUR_OFFSETS)
        slots = np.fromiter(chain.from_iterable(b for b in buckets if b), dtype=np.int64)
        if slots.size == 0:
            return []
        self.distance_evaluations += int(slots.size)
        distance = np.linalg.norm(self._positions[slots] - point, axis=1)
        gap = np.abs(travel - self._travel[slots])
        codes = self._robot[slots]
        keep = (distance <= radius) & np.isin(codes, list(allowed))
        own = self._robot_codes.get(robot)
        if own is not None:
            keep &= ~((codes == own) & (gap < config.skip_recent_m))
        if view is not None:
            keep &= self._share_view(view.in_common_frame(), slots) >= config.min_view_overlap
        keys = np.array([self._keys[s] for s in slots[keep]], dtype=np.uint64)
        distance, gap, slots = distance[keep], gap[keep], slots[keep]
        # Nearest first; equal distances by key, so that the order never depends on the grid's.
        order = np.lexsort((keys, distance))
        chosen: list[Candidate] = []
        taken: dict[int, list[float]] = {}
        for i in order:
            other = int(keys[i])
            if other == key:
                continue
            slot = int(slots[i])
            along = float(self._travel[slot])
            spread = taken.setdefault(int(self._robot[slot]), [])
            if any(abs(along - t) <= config.min_separation_m for t in spread):
                continue
            spread.append(along)
            chosen.append(Candidate(key, other, float(distance[i]), float(gap[i])))
            if len(chosen) == config.max_candidates:
                break
        return chosen

    def settles(self, accepted: bool, degenerate: bool) -> bool:
        """Whether a verdict on a candidate counts as a closure for the reclosing matrix."""
        return accepted or (degenerate and self.config.degenerate_settles)

    def record_closure(self, key: int, other_key: int) -> None:
        """Record a closure between two stored nodes (their stored travel) in ``self.reclosing`` and
        ``self.evidence``."""
        self.hold_back(key, other_key)
        self.evidence.record(key, other_key, self.travelled(key), self.travelled(other_key))

    def hold_back(self, key: int, other_key: int) -> None:
        """Record in ``self.reclosing`` only a verdict that settles a place without closing it."""
        self.reclosing.record(
            key_prefix(key), key_prefix(other_key), self.travelled(key), self.travelled(other_key)
        )

    def weigh(self, edge: Edge) -> Edge:
        """A closure edge between two stored nodes with its information shared with the closures of its
        robot pair near it (``shared_evidence_m``). An operator's closure (source ``manual``) and an
        edge of an unstored node are kept as they are: the operator's word is not a registration's."""
        a, b = edge.keys
        if edge.source == "manual" or a not in self._slot or b not in self._slot:
            return edge
        return self.evidence.weigh(edge, self.travelled(a), self.travelled(b))

    def _share_view(self, seen: NDArray[np.bool_], slots: NDArray[np.int64]) -> FloatArray:
        """Share of the narrower view that the query's and each slot's views have in common."""
        others = self._seen[slots]
        common = (others & seen).sum(axis=1)
        narrower = np.minimum(others.sum(axis=1), int(seen.sum()))
        # A scan with no sector seen says nothing about its view: it is not held back.
        return np.where(narrower > 0, common / np.maximum(narrower, 1), 1.0)

    def _cell(self, point: FloatArray) -> Cell:
        size = self._cell_m
        return (math.floor(point[0] / size), math.floor(point[1] / size), math.floor(point[2] / size))

    def _slot_of(self, key: int) -> int:
        slot = self._slot.get(key)
        if slot is None:
            raise DataError(f"node {_name(key)} is not in the loop-closure search")
        return slot

    def _grow(self) -> None:
        size = 2 * len(self._travel)
        self._positions = np.concatenate([self._positions, np.empty((size - len(self._positions), 3))])
        self._travel = np.concatenate([self._travel, np.empty(size - len(self._travel))])
        self._robot = np.concatenate([self._robot, np.empty(size - len(self._robot), dtype=np.int64)])
        self._seen = np.concatenate([self._seen, np.ones((size - len(self._seen), VIEW_BINS), dtype=bool)])


def _name(key: int) -> str:
    """The key as text, or its raw value when it is not a valid key at all."""
    try:
        return format_key(key)
    except Exception:
        return repr(key)


def _yaw(T: FloatArray) -> float:
    """The heading of a pose's x axis in the common frame's horizontal plane (radians)."""
    return float(math.atan2(T[1, 0], T[0, 0]))


def _position(position: ArrayLike, what: str) -> FloatArray:
    point = np.asarray(position, dtype=np.float64)
    if point.shape != (3,):
        raise DataError(f"{what} must be 3 numbers (x, y, z), got shape {point.shape}")
    if not np.all(np.isfinite(point)):
        raise DataError(f"{what} is not finite: {point.tolist()}")
    return point


def _travel(value: float, what: str) -> float:
    travel = float(value)
    if not math.isfinite(travel) or travel < 0:
        raise DataError(f"{what} must be a finite number of metres >= 0, got {value}")
    return travel
