"""Incremental voxel map of all robots' keyed scans: after an optimisation, re-render only what moved.

The base station publishes one point cloud of the whole mission: every keyed scan (points in its pose
node's base frame) placed at the node's optimised pose and voxelised, one point per occupied voxel at
the centroid of the points in it. LAMP rebuilt that cloud from scratch after every update (that is
``render_full`` here, the reference and the baseline). After a loop closure a part of the graph moves
a lot and most nodes move by millimetres, so ``VoxelMap`` re-renders a node only when its pose moved
at least ``moved_translation_m`` or ``moved_rotation_deg`` since it was last rendered, and a
re-render costs the node's own points, not the map's.

Data structure
--------------
* Voxel keys. A world point ``p`` lies in voxel ``floor(p / voxel_m)``; the three integers, offset by
  2^20, are packed into one non-negative int64 (21 bits each): +-2^20 voxels per axis, +-209 km at
  0.2 m.
* Voxel table. An open-addressing hash (linear probing, probed a whole array of keys at a time in
  numpy) maps a voxel key to a slot. A slot holds the float64 sum of its points' offsets from the
  voxel's corner (small numbers, so sums lose almost nothing to rounding), its point count and one
  point count per robot.
* Nodes. Each node keeps its points (float32, as a PointCloud2 carries them), the pose it was last
  rendered at and its contribution: the slots it adds to (int32), its point count in each (uint8,
  wider when needed) and its sum of offsets in each (float32). A re-render subtracts the stored
  contribution and adds the new one: the node's points are sorted into voxels, nothing else in the
  map is read. The nodes of one update are applied in batches: their changes are summed per voxel
  (bincount) and each touched voxel is written once.
* Drift. What is subtracted is exactly the float32 contribution that was added, so counts stay exact
  and a sum only carries float64 rounding (about 1e-16 of the sum per update, on offsets below one
  voxel); a voxel whose count falls to zero is reset to exactly zero.
* Emptied voxels leave the hash at once (a tombstone marks their entry) and their slot is reused,
  so the voxel arrays hold the occupied voxels only. The hash is rebuilt when keys and tombstones
  fill 60 % of it, to at most 30 % full: a rebuild costs a sort of the occupied voxels and follows
  at least as many new entries, so it is amortised, but the update that triggers it pays it whole.
* Probing tries each key's home entry with one 1-D gather, then reads windows of 8 consecutive
  entries per key and round: one or two rounds settle nearly every key, so numpy's per-call overhead
  stays small.

Owner of a voxel seen by several robots: the robot with most points in it; a tie goes to the robot
whose name sorts first, so the answer does not depend on which robot's scans arrived first.

Limits: a node left alone because it moved less than the thresholds is off in the map by up to
``moved_translation_m`` plus its range times ``moved_rotation_deg`` (26 cm at 30 m for 0.5 deg).
Points beyond +-2^20 voxels of the origin are refused. Points are stored as float32 (a few um at
30 m from the base frame's origin); ``render_full`` rounds them the same way. ``update`` also
compares every pose it is given with the rendered one (vectorised: about 10 ms for 20 000 nodes).
Memory (``benchmarks/map.py``, keyed scans of 2000 points, 0.2 m voxels): about 94 KiB per node, 4x
its raw points: 12 bytes per point, 17 bytes per (node, voxel) pair (about 0.9 per point) and about
90 bytes per occupied voxel (key, sums, counts, hash and growth slack); 50 000 nodes of 2000 points
need about 4.5 GiB. The map is not thread-safe.
"""

from __future__ import annotations

import math
import operator
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core.geometry import FloatArray
from openlamp.mapping.voxel_keys import (
    AXIS_OFFSET,
    EMPTY,
    MAX_LOAD,
    MIN_TABLE_BITS,
    REBUILD_LOAD,
    IntArray,
    KeyArray,
    VoxelKeyTable,
    pack_indices,
    sorted_unique,
    unpack_voxel_keys,
)
from openlamp.mapping.voxel_keys import MapInputError as MapInputError

_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_SLOT_GROWTH = 1.5
# Nodes of one update are applied in batches of about this many (node, voxel) pairs: the temporaries
# stay small enough for the allocator to reuse memory instead of faulting in fresh pages each time.
_BATCH_PAIRS = 1 << 19


class VoxelMapConfig(BaseModel):
    """Voxel size of the published map and how far a node must move before it is re-rendered."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    voxel_m: float = Field(0.2, ge=0.01, le=100.0)
    """Edge of a voxel; the map has one point per occupied voxel."""
    moved_translation_m: float = Field(0.05, ge=0.0, le=1000.0)
    """A node whose base moved less than this and turned less than ``moved_rotation_deg`` since it was
    last rendered is left where it was drawn."""
    moved_rotation_deg: float = Field(0.5, ge=0.0, le=180.0)
    """A node that turned less than this (and moved less than ``moved_translation_m``) is not re-rendered."""


@dataclass(frozen=True)
class MapUpdate:
    """What one ``VoxelMap.update`` did."""

    rendered: int
    """Nodes re-rendered at their new pose."""
    skipped: int
    """Nodes in the map that moved less than both thresholds: left where they were drawn."""
    unknown: int
    """Keys of the update that are not in the map: ignored."""
    points_changed: int
    """Points of the re-rendered nodes: each left its old voxel and entered its new one."""
    voxels_touched: KeyArray
    """Sorted packed keys of every voxel whose content changed (some may be empty now); see
    ``unpack_voxel_keys`` and ``VoxelMap.voxels``."""


@dataclass(frozen=True)
class MapCounters:
    """Running totals of a ``VoxelMap`` since it was made."""

    inserted: int
    removed: int
    rendered: int
    """Re-renders by ``update`` (an insert's first render is not counted)."""
    skipped: int
    unknown_keys: int
    dropped_points: int
    """Non-finite points dropped at insert."""
    hash_rebuilds: int


@dataclass(slots=True, eq=False)
class _Node:
    """One keyed scan and what it last added to the voxels."""

    robot: int
    row: int  # its row in VoxelMap._poses
    extent: float  # largest |coordinate| of its points: bounds where a pose can put them
    points: NDArray[np.float32]
    slots: NDArray[np.int32]
    counts: NDArray[np.unsignedinteger[Any]]
    sums: NDArray[np.float32]


@dataclass(slots=True)
class _Render:
    """A node's points sorted into voxels at one pose, before it is applied to the map."""

    keys: KeyArray
    counts: NDArray[np.unsignedinteger[Any]]
    sums: NDArray[np.float32]


def _to_world(points: NDArray[np.float32], T: FloatArray) -> FloatArray:
    """Points in the world frame, by elementwise products only: no BLAS kernel whose rounding could
    depend on the batch, so the incremental map and ``render_full`` put a point in the same voxel."""
    p = points.astype(np.float64)
    out = np.empty_like(p)
    for r in range(3):
        out[:, r] = p[:, 0] * T[r, 0] + p[:, 1] * T[r, 1] + p[:, 2] * T[r, 2] + T[r, 3]
    return out


def _voxel_corners(world: FloatArray, voxel_m: float, what: str) -> FloatArray:
    """Voxel indices (as floats) of world points; refuse points beyond the packable range."""
    cells = np.floor(world / voxel_m)
    if cells.size and (cells.min() < -AXIS_OFFSET or cells.max() >= AXIS_OFFSET):
        raise MapInputError(
            f"{what}: points lie beyond {AXIS_OFFSET * voxel_m:.0f} m of the origin, "
            "outside the voxel key range"
        )
    return cells


def _clean_points(points: ArrayLike, what: str) -> tuple[NDArray[np.float32], int]:
    """Check an (N, 3) array and return its finite rows as a new float32 array, and how many were dropped."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise MapInputError(f"{what} must be an (N, 3) array of numbers: {err}") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        hint = (
            " (pass x, y, z only: drop the intensity column)" if arr.ndim == 2 and arr.shape[1] == 4 else ""
        )
        raise MapInputError(f"{what} must have shape (N, 3), got {arr.shape}{hint}")
    finite = np.isfinite(arr).all(axis=1)
    if finite.all():
        return arr.astype(np.float32), 0  # a copy: the caller may reuse its buffer
    kept = arr[finite].astype(np.float32)
    return kept, int(arr.shape[0] - kept.shape[0])


def _check_pose(T: ArrayLike, what: str) -> FloatArray:
    """Return a finite homogeneous 4x4 float64 pose, or raise naming ``what``."""
    try:
        mat = np.array(T, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise MapInputError(f"{what} must be a 4x4 matrix: {err}") from None
    if mat.shape != (4, 4):
        raise MapInputError(f"{what} must be a 4x4 matrix, got shape {mat.shape}")
    if not np.all(np.isfinite(mat)):
        raise MapInputError(f"{what} has non-finite entries")
    if np.abs(mat[3] - _LAST_ROW).max() > 1e-9:
        raise MapInputError(f"{what} is not homogeneous: its last row is {mat[3].tolist()}")
    return mat


def _render(points: NDArray[np.float32], T: FloatArray, voxel_m: float, what: str) -> _Render:
    """Sort a node's points into voxels at pose ``T``: voxel keys, counts and sums of offsets."""
    if points.shape[0] == 0:
        return _Render(np.empty(0, np.int64), np.empty(0, np.uint16), np.empty((0, 3), np.float32))
    world = _to_world(points, T)
    cells = _voxel_corners(world, voxel_m, what)
    keys = pack_indices(cells.astype(np.int64))
    order = np.argsort(keys)
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.concatenate(([True], sorted_keys[1:] != sorted_keys[:-1])))
    counts = np.diff(np.append(starts, sorted_keys.size))
    # Offsets from the voxel's corner are below one voxel: float32 sums of them keep ~1e-8 m.
    offsets = (world - cells * voxel_m)[order]
    sums = np.add.reduceat(offsets, starts, axis=0).astype(np.float32)
    most = int(counts.max())
    count_type = np.uint8 if most <= 255 else np.uint16 if most <= 65535 else np.uint32
    return _Render(sorted_keys[starts], counts.astype(count_type), sums)


def _owners(counts: NDArray[np.int64] | NDArray[np.int32], robots: list[str]) -> IntArray:
    """Index of the robot with most points per row of ``counts``; ties go to the name sorting first."""
    if counts.shape[0] == 0:
        return np.empty(0, dtype=np.int64)
    by_name = np.argsort(np.array(robots, dtype=object), kind="stable")
    return np.asarray(by_name[np.argmax(counts[:, by_name], axis=1)], dtype=np.int64)


class VoxelMap:
    """All robots' keyed scans at their poses, voxelised; ``update`` re-renders only the nodes that moved.

    A key inserted twice raises ``MapInputError``: a second scan under a key already in the map is a
    key collision or a re-sent message, and silently keeping either would hide it (check
    ``key in map`` first to drop re-sent scans). ``robots`` lists every robot ever inserted, in order
    of arrival, and keeps a removed robot so that robot indices stay valid.
    """

    def __init__(self, config: VoxelMapConfig | None = None) -> None:
        self._config = config or VoxelMapConfig()
        self._cos_rotation = math.cos(math.radians(self._config.moved_rotation_deg))
        self._nodes: dict[int, _Node] = {}
        self._robots: list[str] = []
        self._robot_index: dict[str, int] = {}
        self._table = VoxelKeyTable()
        # Slot arrays, grown by half again when full; _slot_key is -1 for a free slot.
        self._slot_key: KeyArray = np.full(1024, EMPTY, dtype=np.int64)
        self._sums: FloatArray = np.zeros((1024, 3))
        self._total: NDArray[np.int32] = np.zeros(1024, dtype=np.int32)
        self._counts: NDArray[np.int32] = np.zeros((1024, 1), dtype=np.int32)  # a column per robot
        self._scratch: NDArray[np.int32] = np.zeros(1024, dtype=np.int32)  # for _distinct
        self._high_water = 0
        self._free_slots: NDArray[np.int32] = np.empty(0, dtype=np.int32)
        # The pose each node was last rendered at, one row per node (rows of removed nodes are reused).
        self._poses: FloatArray = np.zeros((256, 4, 4))
        self._free_rows: list[int] = []
        self._rows_used = 0
        self._inserted = self._removed = self._rendered = self._skipped = 0
        self._unknown = self._dropped = self._rebuilds = 0

    @property
    def config(self) -> VoxelMapConfig:
        """The map's configuration."""
        return self._config

    @property
    def robots(self) -> list[str]:
        """Every robot ever inserted, in order of arrival (robot indices of ``points`` refer to it)."""
        return list(self._robots)

    @property
    def node_count(self) -> int:
        """Number of nodes (keyed scans) in the map."""
        return len(self._nodes)

    @property
    def counters(self) -> MapCounters:
        """Running totals since the map was made."""
        return MapCounters(
            inserted=self._inserted,
            removed=self._removed,
            rendered=self._rendered,
            skipped=self._skipped,
            unknown_keys=self._unknown,
            dropped_points=self._dropped,
            hash_rebuilds=self._rebuilds,
        )

    def __len__(self) -> int:
        """Number of occupied voxels (points of the published map)."""
        return self._high_water - int(self._free_slots.size)

    def __contains__(self, key: object) -> bool:
        """Return True when a node of this key is in the map."""
        return key in self._nodes

    def rendered_pose(self, key: int) -> FloatArray:
        """The pose node ``key`` was last rendered at (a copy); KeyError for a key not in the map."""
        pose: FloatArray = self._poses[self._nodes[key].row].copy()
        return pose

    def insert(self, key: int, robot: str, points_base: ArrayLike, T_world_base: ArrayLike) -> int:
        """Add a keyed scan (points in its base frame) rendered at ``T_world_base``; return points kept.

        Non-finite points are dropped and counted (``counters.dropped_points``); a key already in the
        map raises ``MapInputError``.
        """
        key = operator.index(key)
        if key in self._nodes:
            raise MapInputError(f"node {key} is already in the map; remove it first to replace its scan")
        if not isinstance(robot, str) or not robot:
            raise MapInputError(f"node {key}: the robot must be a non-empty name, got {robot!r}")
        points, dropped = _clean_points(points_base, f"points_base of node {key}")
        pose = _check_pose(T_world_base, f"T_world_base of node {key}")
        render = _render(points, pose, self._config.voxel_m, f"node {key}")
        robot_index = self._robot_index.get(robot)
        if robot_index is None:
            robot_index = self._add_robot(robot)
        extent = float(np.abs(points).max()) if points.size else 0.0
        node = _Node(
            robot_index, self._take_row(), extent, points, np.empty(0, np.int32), render.counts, render.sums
        )
        self._poses[node.row] = pose
        self._apply([], [(node, render)])
        self._nodes[key] = node
        self._inserted += 1
        self._dropped += dropped
        return int(points.shape[0])

    def update(self, poses: Mapping[int, ArrayLike], *, force: bool = False) -> MapUpdate:
        """Move nodes to new poses, re-rendering those that moved past a threshold (all with ``force``).

        Keys not in the map are ignored and counted. Every pose is checked before the map changes.
        """
        known: list[tuple[int, _Node]] = []
        matrices: list[ArrayLike] = []
        for key, T in poses.items():
            node = self._nodes.get(key)
            if node is not None:
                known.append((key, node))
                matrices.append(T)
        unknown = len(poses) - len(known)
        if not known:
            self._unknown += unknown
            return MapUpdate(0, 0, unknown, 0, np.empty(0, dtype=np.int64))
        new = self._stack_poses(known, matrices)
        old = self._poses[np.fromiter((node.row for _, node in known), dtype=np.intp, count=len(known))]
        if force:
            moved = np.ones(len(known), dtype=bool)
        else:
            shift = np.linalg.norm(new[:, :3, 3] - old[:, :3, 3], axis=1)
            # trace(R_old^T R_new) = 1 + 2 cos(angle of the rotation between them)
            cos_angle = (np.einsum("kij,kij->k", old[:, :3, :3], new[:, :3, :3]) - 1.0) / 2.0
            moved = (shift >= self._config.moved_translation_m) | (cos_angle <= self._cos_rotation)
        chosen = np.flatnonzero(moved)
        self._check_reach([known[i] for i in chosen], new[chosen])
        touched: list[KeyArray] = []
        batch: list[tuple[_Node, _Render]] = []
        pairs = points_changed = 0
        for i in chosen:
            key, node = known[i]
            render = _render(node.points, new[i], self._config.voxel_m, f"node {key}")
            batch.append((node, render))
            pairs += node.slots.size + render.keys.size
            points_changed += int(node.points.shape[0])
            if pairs >= _BATCH_PAIRS:
                touched.append(self._apply([node for node, _ in batch], batch))
                batch, pairs = [], 0
        if batch:
            touched.append(self._apply([node for node, _ in batch], batch))
        for i in chosen:
            self._poses[known[i][1].row] = new[i]
        skipped = len(known) - chosen.size
        self._rendered += int(chosen.size)
        self._skipped += skipped
        self._unknown += unknown
        return MapUpdate(
            rendered=int(chosen.size),
            skipped=skipped,
            unknown=unknown,
            points_changed=points_changed,
            voxels_touched=sorted_unique(np.concatenate(touched)) if touched else np.empty(0, np.int64),
        )

    def remove(self, key: int) -> bool:
        """Take node ``key`` out of the map; return False (and change nothing) when it is not there."""
        node = self._nodes.pop(key, None)
        if node is None:
            return False
        self._drop_nodes([node])
        return True

    def remove_robot(self, robot: str) -> int:
        """Take every node of ``robot`` out of the map (an operator ignores it); return how many."""
        index = self._robot_index.get(robot)
        if index is None:
            return 0
        keys = [key for key, node in self._nodes.items() if node.robot == index]
        self._drop_nodes([self._nodes.pop(key) for key in keys])
        return len(keys)

    def points(self) -> tuple[FloatArray, IntArray, list[str]]:
        """One point per occupied voxel: centroids (M, 3), owner robot indices (M,) and the robot names.

        Rows are sorted by packed voxel key, so two maps compare row by row.
        """
        xyz, owner = self._voxel_points(self._occupied_slots())
        return xyz, owner, self.robots

    def voxel_keys(self) -> KeyArray:
        """Packed keys of the occupied voxels, sorted: the voxels of the rows of ``points``."""
        return self._slot_key[self._occupied_slots()]

    def voxels(self, keys: ArrayLike) -> tuple[FloatArray, IntArray]:
        """Centroid and owner of the given voxels (e.g. ``MapUpdate.voxels_touched``); NaN and -1 if empty."""
        wanted = np.asarray(keys, dtype=np.int64).reshape(-1)
        slots, _ = self._table.lookup(wanted)
        occupied = slots >= 0
        xyz = np.full((wanted.size, 3), np.nan)
        owner = np.full(wanted.size, -1, dtype=np.int64)
        xyz[occupied], owner[occupied] = self._voxel_points(slots[occupied])
        return xyz, owner

    def memory_bytes(self) -> int:
        """Bytes held by the map: nodes (points, contributions, Python objects) and the voxel arrays."""
        # A node's arrays own their data, so getsizeof counts data and header.
        per_node = sum(
            sys.getsizeof(node)
            + sum(sys.getsizeof(a) for a in (node.points, node.slots, node.counts, node.sums))
            for node in self._nodes.values()
        )
        overhead = len(self._nodes) * (3 * 8 + sys.getsizeof(2**40))  # dict entry and its key
        arrays = (
            self._slot_key,
            self._sums,
            self._total,
            self._counts,
            self._scratch,
            self._free_slots,
            self._poses,
        )
        return per_node + overhead + sum(int(a.nbytes) for a in arrays) + self._table.nbytes

    # ---------------------------------------------------------------- internals

    def _occupied_slots(self) -> IntArray:
        slots = np.flatnonzero(self._total[: self._high_water] > 0)
        ordered: IntArray = slots[np.argsort(self._slot_key[slots])].astype(np.int64)
        return ordered

    def _voxel_points(self, slots: IntArray) -> tuple[FloatArray, IntArray]:
        total = self._total[slots]
        corners = unpack_voxel_keys(self._slot_key[slots]) * self._config.voxel_m
        xyz = corners + self._sums[slots] / total[:, None]
        owner = _owners(self._counts[slots, : len(self._robots)], self._robots)
        return xyz, owner

    def _stack_poses(self, known: list[tuple[int, _Node]], matrices: list[ArrayLike]) -> FloatArray:
        try:
            new = np.asarray(matrices, dtype=np.float64)
        except (TypeError, ValueError):
            new = np.empty(0)
        good = new.shape == (len(known), 4, 4)
        good = good and bool(np.all(np.isfinite(new)))
        good = good and float(np.abs(new[:, 3] - _LAST_ROW).max()) <= 1e-9
        if not good:
            for (key, _), T in zip(known, matrices, strict=True):
                _check_pose(T, f"the pose of node {key}")  # raises naming the first bad one
        return new

    def _check_reach(self, nodes: list[tuple[int, _Node]], poses: FloatArray) -> None:
        """Raise before anything changes if a pose would put a node's points out of the key range.

        |world coordinate| <= sum_j |R_cj| * extent + |t_c| bounds every point without transforming it;
        only a node beyond the bound is rendered to find out.
        """
        if not nodes:
            return
        extent = np.array([node.extent for _, node in nodes])
        bound = np.abs(poses[:, :3, :3]).sum(axis=2) * extent[:, None] + np.abs(poses[:, :3, 3])
        for i in np.flatnonzero((bound / self._config.voxel_m >= AXIS_OFFSET - 1).any(axis=1)):
            key, node = nodes[i]
            _render(node.points, poses[i], self._config.voxel_m, f"node {key}")  # raises when out of range

    def _add_robot(self, robot: str) -> int:
        index = len(self._robots)
        self._robots.append(robot)
        self._robot_index[robot] = index
        if index >= self._counts.shape[1]:
            wider = np.zeros((self._counts.shape[0], 2 * self._counts.shape[1]), dtype=np.int32)
            wider[:, : self._counts.shape[1]] = self._counts
            self._counts = wider
        return index

    def _take_row(self) -> int:
        if self._free_rows:
            return self._free_rows.pop()
        if self._rows_used == self._poses.shape[0]:
            self._poses = np.concatenate([self._poses, np.zeros_like(self._poses)])
        self._rows_used += 1
        return self._rows_used - 1

    def _drop_nodes(self, nodes: list[_Node]) -> None:
        batch: list[_Node] = []
        pairs = 0
        for node in nodes:
            batch.append(node)
            pairs += node.slots.size
            if pairs >= _BATCH_PAIRS:
                self._apply(batch, [])
                batch, pairs = [], 0
        if batch:
            self._apply(batch, [])
        for node in nodes:
            self._free_rows.append(node.row)
        self._removed += len(nodes)

    def _apply(self, leaving: list[_Node], arriving: list[tuple[_Node, _Render]]) -> KeyArray:
        """Subtract the stored contributions of ``leaving``, add ``arriving``; return the touched keys.

        The arriving nodes' contributions are replaced by their new renders.
        """
        old_sizes = [node.slots.size for node in leaving]
        parts_slots = [node.slots for node in leaving]
        parts_counts = [node.counts for node in leaving]
        parts_sums = [node.sums for node in leaving]
        if arriving:
            new_slots = self._slots_of(np.concatenate([render.keys for _, render in arriving]))
            start = 0
            for node, render in arriving:
                end = start + render.keys.size
                node.slots, node.counts, node.sums = new_slots[start:end].copy(), render.counts, render.sums
                start = end
                parts_slots.append(node.slots)
                parts_counts.append(render.counts)
                parts_sums.append(render.sums)
        sizes = [*old_sizes, *(render.keys.size for _, render in arriving)]
        robot_of = [*(node.robot for node in leaving), *(node.robot for node, _ in arriving)]
        slots_all = np.concatenate(parts_slots).astype(np.intp) if parts_slots else np.empty(0, np.intp)
        if slots_all.size == 0:
            return np.empty(0, dtype=np.int64)
        leaving_pairs = sum(old_sizes)
        counts_all = np.concatenate(parts_counts).astype(np.float64)
        counts_all[:leaving_pairs] *= -1.0
        sums_all = np.concatenate(parts_sums).astype(np.float64)
        sums_all[:leaving_pairs] *= -1.0
        robots = len(self._robots)
        if len(parts_slots) == 1:
            # One node's slots are distinct: its contribution goes straight in.
            touched = slots_all
            d_total = np.rint(counts_all).astype(np.int32)
            self._total[touched] += d_total
            self._sums[touched] += sums_all
            self._counts[touched, robot_of[0]] += d_total
        else:
            touched, inverse = self._distinct(slots_all)
            n = touched.size
            # One count change and one sum change per voxel (bincount adds in input order).
            robot_all = np.repeat(np.asarray(robot_of, dtype=np.intp), sizes)
            d_robot = np.bincount(inverse * robots + robot_all, counts_all, n * robots)
            self._total[touched] += np.rint(np.bincount(inverse, counts_all, n)).astype(np.int32)
            self._sums[touched] += np.stack(
                [np.bincount(inverse, sums_all[:, a], n) for a in range(3)], axis=1
            )
            self._counts[touched, :robots] += np.rint(d_robot).astype(np.int32).reshape(n, robots)
        keys = self._slot_key[touched]
        emptied = touched[self._total[touched] == 0]
        if emptied.size:
            # The rounding left by adding and subtracting goes with the voxel: its slot restarts at zero.
            self._sums[emptied] = 0.0
            self._table.delete(self._slot_key[emptied])
            self._slot_key[emptied] = EMPTY
            self._free_slots = np.concatenate([self._free_slots, emptied.astype(np.int32)])
        return keys

    def _distinct(self, slots: NDArray[np.intp]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """The distinct slots and each entry's index among them, without sorting.

        Every entry writes its index into a scratch array at its slot; the entries whose index survived
        are one per slot. Linear in the entries: a sort of them was the dearest step of an update.
        """
        ids = np.arange(slots.size, dtype=np.int32)
        self._scratch[slots] = ids
        touched = slots[self._scratch[slots] == ids]
        self._scratch[touched] = np.arange(touched.size, dtype=np.int32)
        inverse = self._scratch[slots].astype(np.intp)
        return touched, inverse

    def _slots_of(self, keys: KeyArray) -> NDArray[np.int32]:
        """Slot of each key (repeats allowed), giving new slots to keys not in the table yet."""
        slots, stop = self._table.lookup(keys)
        missing = np.flatnonzero(slots < 0)
        if missing.size:
            fresh, first, inverse = np.unique(keys[missing], return_index=True, return_inverse=True)
            start = stop[missing[first]]
            if self._table.size + fresh.size > MAX_LOAD * self._table.capacity:
                self._rebuild_table(extra=fresh.size)
                start = self._table.lookup(fresh)[1]
            given = self._allocate(fresh.size)
            self._slot_key[given] = fresh
            self._table.insert(fresh, given, start)
            slots[missing] = given[inverse]
        return slots.astype(np.int32)

    def _allocate(self, count: int) -> NDArray[np.int32]:
        reuse = min(count, self._free_slots.size)
        taken = self._free_slots[self._free_slots.size - reuse :]
        self._free_slots = self._free_slots[: self._free_slots.size - reuse]
        extra = count - reuse
        if self._high_water + extra > self._slot_key.size:
            self._grow_slots(self._high_water + extra)
        fresh = np.arange(self._high_water, self._high_water + extra, dtype=np.int32)
        self._high_water += extra
        return np.concatenate([taken, fresh])

    def _grow_slots(self, needed: int) -> None:
        size = max(needed, int(_SLOT_GROWTH * self._slot_key.size))
        old = self._slot_key.size

        def grown(array: NDArray[Any], fill: float) -> NDArray[Any]:
            out = np.full((size, *array.shape[1:]), fill, dtype=array.dtype)
            out[:old] = array
            return out

        self._slot_key = grown(self._slot_key, EMPTY)
        self._sums = grown(self._sums, 0.0)
        self._total = grown(self._total, 0)
        self._counts = grown(self._counts, 0)
        self._scratch = grown(self._scratch, 0)

    def _rebuild_table(self, extra: int) -> None:
        """Rebuild the hash from the occupied voxels, with room for ``extra`` more (tombstones go)."""
        live = np.flatnonzero(self._slot_key[: self._high_water] != EMPTY).astype(np.int32)
        bits = max(MIN_TABLE_BITS, math.ceil(math.log2((live.size + extra) / REBUILD_LOAD + 1)))
        if bits == self._table.bits:
            self._table.clear()  # fresh memory is slow to touch the first time: reuse it
        else:
            self._table = VoxelKeyTable(bits)
        self._table.build(self._slot_key[live], live)
        self._rebuilds += 1


def render_full(
    scans: Mapping[int, tuple[str, ArrayLike]],
    poses: Mapping[int, ArrayLike],
    config: VoxelMapConfig | None = None,
) -> tuple[FloatArray, IntArray, list[str]]:
    """Rebuild the map from scratch (as LAMP did): the reference of ``VoxelMap`` and its baseline.

    ``scans`` maps a key to ``(robot, points_base)``; every scan needs a pose. Returns what
    ``VoxelMap.points`` returns: centroids sorted by voxel key, owners, robots in order of appearance.
    """
    config = config or VoxelMapConfig()
    robots: list[str] = []
    index: dict[str, int] = {}
    worlds: list[FloatArray] = []
    owners: list[NDArray[np.int64]] = []
    for key, (robot, points_base) in scans.items():
        if key not in poses:
            raise MapInputError(f"scan {key} has no pose")
        points, _ = _clean_points(points_base, f"points_base of scan {key}")
        world = _to_world(points, _check_pose(poses[key], f"the pose of scan {key}"))
        if robot not in index:
            index[robot] = len(robots)
            robots.append(robot)
        worlds.append(world)
        owners.append(np.full(world.shape[0], index[robot], dtype=np.int64))
    if not worlds:
        return np.empty((0, 3)), np.empty(0, dtype=np.int64), robots
    world = np.concatenate(worlds)
    robot_of = np.concatenate(owners)
    keys = pack_indices(_voxel_corners(world, config.voxel_m, "render_full").astype(np.int64))
    voxel_keys, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    m = voxel_keys.size
    xyz = np.stack([np.bincount(inverse, world[:, a], m) for a in range(3)], axis=1) / counts[:, None]
    per_robot = np.bincount(inverse * len(robots) + robot_of, minlength=m * len(robots))
    return xyz, _owners(per_robot.reshape(m, len(robots)), robots), robots
