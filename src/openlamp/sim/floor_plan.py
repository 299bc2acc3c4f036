"""A floor plan derived from a point-cloud map: floor and roof heights, clearance, corridors, the gate.

A point-cloud map has no floor plan, so one is derived from it. The floor is a low percentile of the
point heights per grid cell (cells that saw only wall or roof are filled from the floor around
them); the floor plan is the cells that hold floor points, small holes closed; its distance
transform is the clearance to the walls; its skeleton (``openlamp.sim.skeleton``) gives straight
corridors whose ends are shared exactly. The gate is one end of the network's diameter, the higher
one (a mine is entered from above).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.sparse.csgraph import shortest_path

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError
from openlamp.sim.skeleton import (
    SkeletonGraph,
    prune_spurs,
    simplified_corridor,
    thin,
    trace_skeleton,
)
from openlamp.sim.world import Segment

BoolArray = NDArray[np.bool_]


_FLOOR_PERCENTILE = 5.0
_FLOOR_WINDOW_M = 3.0
_FLOOR_ABOVE_M = 1.0
"""A cell's lowest points this far above the floor around it are wall or roof (ramps stay below)."""
_FLOOR_BELOW_M = 0.5
FLOOR_BAND_M = 0.25
"""A cell is floor when it holds a point this close to the floor height."""
_WIDTH_PERCENTILE = 10.0
_MIN_ROOM_M = 1.5
"""A cell's highest points this close to the floor are not its roof (which was not scanned)."""
SHELL_GAP_M = 0.1
"""How far the closed shell stands behind the map's floor and roof."""


@dataclass(frozen=True, eq=False)
class FloorGrid:
    """Floor heights on a regular xy grid: bilinear between cell centres, the nearest cell beyond it."""

    origin: tuple[float, float]
    """The (x, y) of the centre of cell (0, 0)."""
    cell_m: float
    heights: FloatArray
    """(nx, ny) heights, cell (i, j) centred on origin + (i, j) * cell_m."""

    def __call__(self, xy: FloatArray) -> FloatArray:
        """Return the floor height under each (x, y) row of an (N, 2) array."""
        return bilinear(self.heights, self.origin, self.cell_m, xy_rows(xy))


def xy_rows(xy: FloatArray) -> FloatArray:
    """The (N, 2) xy rows of points given as (N, >=2) or one point; DataError on another shape."""
    p = np.atleast_2d(np.asarray(xy, dtype=float))
    if p.ndim != 2 or p.shape[1] < 2:
        raise DataError(f"floor heights are looked up at (N, 2) points, got shape {p.shape}")
    return p[:, :2]


def bilinear(values: FloatArray, origin: tuple[float, float], cell_m: float, xy: FloatArray) -> FloatArray:
    """Grid ``values`` interpolated bilinearly at ``xy`` (the nearest cell beyond the grid)."""
    coords = ((xy - np.asarray(origin)) / cell_m).T
    return np.asarray(ndimage.map_coordinates(values, coords, order=1, mode="nearest"), dtype=float)


@dataclass(frozen=True, eq=False)
class Raster:
    """A regular xy grid over the map: cell (i, j) is centred on origin + (i, j) * cell_m."""

    origin: tuple[float, float]
    cell_m: float
    shape: tuple[int, int]

    def index(self, xy: FloatArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """The (i, j) cell of each xy row."""
        ij = np.round((xy - np.asarray(self.origin)) / self.cell_m).astype(np.int64)
        return ij[:, 0], ij[:, 1]

    def mark(self, xy: FloatArray) -> BoolArray:
        """A mask of the cells that hold at least one of the points."""
        cells = np.zeros(self.shape, dtype=bool)
        cells[self.index(xy)] = True
        return cells


@dataclass(frozen=True, eq=False)
class FloorPlan:
    """What a map's floor plan gives the world: corridors, floor, gate, far end, clearance, roof."""

    segments: tuple[Segment, ...]
    floor: FloorGrid
    gate: tuple[float, float]
    far_end: tuple[float, float]
    far_direction: FloatArray
    """Unit xy direction in which the mine's last corridor leaves through its far end."""
    outside_m: FloorGrid
    """Distance to the map's extent (0 inside), on the footprint's grid."""
    clearance_m: FloorGrid
    """Distance to the footprint's edge (the walls), 0 outside."""
    raster: Raster
    extent: BoolArray
    """Every cell the map covers, walls and roof included, and one more all round."""
    roof: FloatArray
    """Height of the roof over each cell, a little above the map's highest points there."""


def disk(radius: int) -> BoolArray:
    """A disk-shaped structuring element of ``radius`` cells."""
    r = np.arange(-radius, radius + 1)
    return np.asarray(r[:, None] ** 2 + r[None, :] ** 2 <= radius**2 + radius, dtype=bool)


def _raster(xy: FloatArray, cell_m: float, pad: int) -> Raster:
    low = xy.min(axis=0) - pad * cell_m
    shape = np.floor((xy.max(axis=0) - low) / cell_m).astype(np.int64) + 1 + pad
    if float(shape[0]) * float(shape[1]) > 5e7:
        raise DataError(f"the map's footprint is {shape[0]} x {shape[1]} cells: use a coarser cell size")
    return Raster((float(low[0]), float(low[1])), cell_m, (int(shape[0]), int(shape[1])))


def _cleaned(cells: BoolArray, cell_m: float) -> BoolArray:
    """Close small holes and gaps, open hairs, keep the largest piece."""
    cells = ndimage.binary_closing(cells, structure=disk(_closing_cells(cell_m)))
    # Unscanned patches of floor are holes; a pillar a robot drives around is far bigger.
    holes, count = ndimage.label(~cells)
    sizes = np.bincount(holes.ravel(), minlength=count + 1)
    border = np.unique(np.r_[holes[0], holes[-1], holes[:, 0], holes[:, -1]])
    small = sizes * cell_m**2 < 4.0
    small[border] = False
    small[0] = False
    cells |= small[holes]
    cells = ndimage.binary_opening(cells, structure=disk(1))
    pieces, count = ndimage.label(cells, structure=np.ones((3, 3)))
    if count == 0:
        raise DataError("the map's floor vanishes at this cell size: too few points or too thin")
    sizes = np.bincount(pieces.ravel())
    sizes[0] = 0
    return np.asarray(pieces == int(np.argmax(sizes)), dtype=bool)


def _closing_cells(cell_m: float) -> int:
    return max(1, round(0.75 / cell_m))


def _floor_heights(pts: FloatArray, grid: Raster) -> FloatArray:
    """A low percentile of the heights in each cell, wall-only and roof-only cells filled from the floor."""
    i, j = grid.index(pts[:, :2])
    flat = i * grid.shape[1] + j
    order = np.lexsort((pts[:, 2], flat))
    flat, z = flat[order], pts[order, 2]
    cells, start, count = np.unique(flat, return_index=True, return_counts=True)
    pick = start + np.floor(_FLOOR_PERCENTILE / 100.0 * (count - 1)).astype(np.int64)
    low = np.full(grid.shape[0] * grid.shape[1], np.inf)
    low[cells] = z[pick]
    low = low.reshape(grid.shape)
    # Where the floor was not scanned a cell holds only wall or roof, metres above the floor around
    # it. The third lowest cell within a few metres is the floor there (two cells of stray points
    # below the floor do not move it); cells far above or below it are not floor.
    window = disk(max(1, round(_FLOOR_WINDOW_M / grid.cell_m)))
    reference = ndimage.rank_filter(low, 2, footprint=window, mode="constant", cval=np.inf)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(low) & ~(
            np.isfinite(reference) & ((low > reference + _FLOOR_ABOVE_M) | (low < reference - _FLOOR_BELOW_M))
        )
    if not valid.any():
        raise DataError("no cell of the map tells where its floor is")
    nearest = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    filled = low[nearest[0], nearest[1]]
    # Smooth it a little: robots take their pitch from the floor's slope.
    return np.asarray(ndimage.uniform_filter(filled, size=3, mode="nearest"), dtype=float)


def _extent(cells: BoolArray, cell_m: float) -> BoolArray:
    """Every cell with points, gaps closed and one more cell all round: the inside of the shell."""
    cells = ndimage.binary_closing(cells, structure=disk(_closing_cells(cell_m))) | cells
    cells = np.asarray(ndimage.binary_fill_holes(cells), dtype=bool)
    return np.asarray(ndimage.binary_dilation(cells, structure=disk(1)), dtype=bool)


def _roof_heights(pts: FloatArray, grid: Raster, floor: FloatArray) -> FloatArray:
    """A high percentile of the heights in each cell, cells that saw no roof filled from those that did."""
    i, j = grid.index(pts[:, :2])
    flat = i * grid.shape[1] + j
    order = np.lexsort((pts[:, 2], flat))
    flat, z = flat[order], pts[order, 2]
    cells, start, count = np.unique(flat, return_index=True, return_counts=True)
    pick = start + np.floor(0.95 * (count - 1)).astype(np.int64)
    high = np.full(grid.shape[0] * grid.shape[1], -np.inf)
    high[cells] = z[pick]
    high = high.reshape(grid.shape)
    valid = high > floor + _MIN_ROOM_M
    if not valid.any():
        return np.asarray(floor + _MIN_ROOM_M + SHELL_GAP_M, dtype=float)
    nearest = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    filled = np.maximum(high[nearest[0], nearest[1]], floor + _MIN_ROOM_M)
    # The shell stays behind the roof it backs: never below the map's highest points near a cell.
    return np.asarray(ndimage.maximum_filter(filled, size=3) + SHELL_GAP_M, dtype=float)


def floor_plan(pts: FloatArray, cell_m: float, min_branch_m: float) -> FloorPlan:
    """Derive the floor plan of a map's points on a ``cell_m`` grid, spurs under ``min_branch_m`` pruned."""
    if not cell_m > 0 or not min_branch_m >= 0:
        raise DataError(
            f"need a positive cell size and a non-negative branch length, got {cell_m}, {min_branch_m}"
        )
    grid = _raster(pts[:, :2], cell_m, pad=4 + _closing_cells(cell_m))
    origin = grid.origin
    floor = FloorGrid(origin, cell_m, _floor_heights(pts, grid))
    # The floor plan is where the map has floor: not the roof or walls of unscanned stretches.
    on_floor = np.abs(pts[:, 2] - floor(pts[:, :2])) < FLOOR_BAND_M
    footprint = _cleaned(grid.mark(pts[on_floor, :2]), cell_m)
    clearance = np.maximum(ndimage.distance_transform_edt(footprint) - 0.5, 0.0) * cell_m
    extent = _extent(grid.mark(pts[:, :2]) | footprint, cell_m)
    outside = np.asarray(ndimage.distance_transform_edt(~extent), dtype=float) * cell_m
    roof = _roof_heights(pts, grid, floor.heights)
    graph = trace_skeleton(thin(footprint), origin, cell_m, clearance)
    prune_spurs(graph, min_branch_m)
    if not graph.edges:
        raise DataError("the map's footprint is too small or too round to have corridors")
    clear = FloorGrid(origin, cell_m, clearance)

    pieces = _corridor_pieces(graph, clear, cell_m)
    ids = {n: i for i, n in enumerate(sorted(graph.nodes))}
    xy = {ids[m]: graph.nodes[m] for m in graph.nodes}
    best_piece, route = _gate_route(pieces, ids, xy, floor)
    far = route[-1]
    ordered = _ordered_pieces(pieces, ids, best_piece, route)
    segments = _segments(ordered, clear, cell_m)
    path = np.vstack([ordered[0][0], *[np.array(c[1:]) for c in ordered[: len(route) - 1]]])
    return FloorPlan(
        tuple(segments),
        floor,
        segments[0].start,
        xy_pair(xy[far]),
        leaving_direction(path),
        FloorGrid(origin, cell_m, outside),
        clear,
        grid,
        extent,
        roof,
    )


Piece = tuple[int, int, list[FloatArray]]


def _corridor_pieces(graph: SkeletonGraph, clear: FloorGrid, cell_m: float) -> list[Piece]:
    """Each skeleton edge simplified into straight corridors (a loop split at its far point)."""
    pieces: list[Piece] = []
    for e in graph.edges.values():
        tolerance = float(np.clip(0.25 * np.median(clear(e.path)), cell_m, 2.0))
        if e.a == e.b:  # a loop: split it at its far point so that each half simplifies to a path
            far = int(np.argmax(np.linalg.norm(e.path - e.path[0], axis=1)))
            mid = graph.add_node(e.path[far], float(clear(e.path[far : far + 1])[0]))
            pieces += [(e.a, mid, simplified_corridor(e.path[: far + 1], tolerance))]
            pieces += [(mid, e.b, simplified_corridor(e.path[far:], tolerance))]
        else:
            pieces.append((e.a, e.b, simplified_corridor(e.path, tolerance)))
    return pieces


def _gate_route(
    pieces: list[Piece], ids: dict[int, int], xy: dict[int, FloatArray], floor: FloorGrid
) -> tuple[NDArray[np.int64], list[int]]:
    """The shortest piece between each node pair, and the network's diameter from the gate to its far end.

    The gate is the higher end of the diameter: ramps go down into a mine.
    """
    lengths = [float(np.linalg.norm(np.diff(np.array(c), axis=0), axis=1).sum()) for _, _, c in pieces]
    n = len(ids)
    weights = np.full((n, n), np.inf)
    best_piece = np.full((n, n), -1)
    for k, ((a, b, _), length) in enumerate(zip(pieces, lengths, strict=True)):
        i, j = ids[a], ids[b]
        if length < weights[i, j]:
            weights[i, j] = weights[j, i] = length
            best_piece[i, j] = best_piece[j, i] = k
    dense = np.where(np.isfinite(weights), weights, 0.0)
    distance, previous = shortest_path(dense, method="D", directed=False, return_predecessors=True)
    distance[~np.isfinite(distance)] = -1.0
    u, v = np.unravel_index(int(np.argmax(distance)), distance.shape)
    hu, hv = floor(np.array([xy[int(u)], xy[int(v)]]))
    gate, far = (int(u), int(v)) if hu >= hv else (int(v), int(u))
    route = [far]
    while route[-1] != gate:
        route.append(int(previous[gate, route[-1]]))
    route.reverse()
    return best_piece, route


def _ordered_pieces(
    pieces: list[Piece], ids: dict[int, int], best_piece: NDArray[np.int64], route: list[int]
) -> list[list[FloatArray]]:
    """The pieces' corners in driving order: the gate route first, then passes outwards from it."""
    ordered: list[list[FloatArray]] = []
    used: set[int] = set()
    for i, j in itertools.pairwise(route):
        k = int(best_piece[i, j])
        a, _, corners = pieces[k]
        ordered.append(corners if ids[a] == i else corners[::-1])
        used.add(k)
    # The rest, in passes from the gate outwards, each leading away from the part already reached.
    seen = set(route)
    while len(used) < len(pieces):
        progress = False
        for k, (a, b, corners) in enumerate(pieces):
            if k in used or not (ids[a] in seen or ids[b] in seen):
                continue
            ordered.append(corners if ids[a] in seen else corners[::-1])
            used.add(k)
            seen.update((ids[a], ids[b]))
            progress = True
        if not progress:
            raise DataError("the map's corridors fell apart into several pieces")
    return ordered


def _segments(ordered: list[list[FloatArray]], clear: FloorGrid, cell_m: float) -> list[Segment]:
    """World segments of the ordered corridors, each as wide as the narrows along it allow."""
    segments = []
    for corners in ordered:
        for p, q in itertools.pairwise(corners):
            steps = max(2, int(np.ceil(np.linalg.norm(q - p) / (0.5 * cell_m))) + 1)
            along = p + np.linspace(0.0, 1.0, steps)[:, None] * (q - p)
            # A low percentile of the clearance: a route on the axis stays clear of the narrows.
            width = 2.0 * float(np.percentile(clear(along), _WIDTH_PERCENTILE))
            segments.append(Segment(xy_pair(p), xy_pair(q), max(width, 2.0 * cell_m)))
    return segments


def xy_pair(p: FloatArray) -> tuple[float, float]:
    """The first two coordinates as a tuple of floats."""
    return (float(p[0]), float(p[1]))


def leaving_direction(path: FloatArray, back_m: float = 10.0) -> FloatArray:
    """The direction a path leaves through its end, from a point ``back_m`` before it."""
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(step)]
    at = max(0.0, s[-1] - back_m)
    back = np.array([np.interp(at, s, path[:, 0]), np.interp(at, s, path[:, 1])])
    direction = path[-1] - back
    return np.asarray(direction / np.linalg.norm(direction), dtype=float)
