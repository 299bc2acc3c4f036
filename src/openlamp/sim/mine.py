"""The real mine map as a world robots drive in, optionally followed by a procedural tunnel network.

A point-cloud map has no floor plan, so one is derived from it. The floor is a low percentile of the
point heights per grid cell (cells that saw only wall or roof are filled from the floor around
them); the floor plan is the cells that hold floor points, small holes closed; its distance
transform is the clearance to the walls; a one-pixel skeleton (Zhang-Suen thinning) gives a graph
of junctions and ends, short spurs pruned, each edge simplified into straight corridors whose ends
are shared exactly, which is what the route planner needs.

The world's mesh is the map's occupied voxels (without the clutter a handheld scan leaves in the
open: its operator and the trail of their legs) inside a closed 2.5-D shell that backs the map's
holes, so that no ray leaves the mine through an unscanned patch or an open end. The gate is one end
of the skeleton's diameter (the higher one: a mine is entered from above). A procedural network can
be attached at the other end, turned so that its entrance corridor carries on from the mine's far
drift, with what would close the passage between the two cut out.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, shortest_path

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError
from openlamp.sim.skeleton import (
    prune_spurs,
    simplified_corridor,
    thin,
    trace_skeleton,
)
from openlamp.sim.world import Segment, TunnelConfig, World, procedural_tunnels, world_from_points

BoolArray = NDArray[np.bool_]

_CLUSTER_VOXEL_M = 1.0
"""Points are kept when their 1 m voxel is 26-connected to the map's largest cluster of voxels."""
_FLOOR_PERCENTILE = 5.0
_FLOOR_WINDOW_M = 3.0
_FLOOR_ABOVE_M = 1.0
"""A cell's lowest points this far above the floor around it are wall or roof (ramps stay below)."""
_FLOOR_BELOW_M = 0.5
_FLOOR_BAND_M = 0.25
"""A cell is floor when it holds a point this close to the floor height."""
_CLUTTER_M = (0.3, 2.0)
"""Heights above the floor of points that are clutter when they stand in the open, off the walls."""
_CLUTTER_CLEARANCE_M = 1.0
_CLUTTER_SIDE_M = 0.5
_WIDTH_PERCENTILE = 10.0
_MIN_ROOM_M = 1.5
"""A cell's highest points this close to the floor are not its roof (which was not scanned)."""
_SHELL_GAP_M = 0.1
_SHELL_PIECE_M = 0.5
"""Shortest corridor piece: network_graph merges corridor ends closer than 1 m into one junction."""
_ROCK_M = 3.0
"""Rock left between the mine and the procedural network when choosing where the network goes."""
_TURN_STEP_DEG = 15.0
_CUT_BELOW_M = 0.6
"""How far below the procedural floor the mine is cut out of the entrance (hidden by that floor)."""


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
        return _bilinear(self.heights, self.origin, self.cell_m, _xy_rows(xy))


def corridor_skeleton(
    points: FloatArray, cell_m: float = 0.5, min_branch_m: float = 3.0
) -> tuple[tuple[Segment, ...], FloorGrid]:
    """Derive the corridors (segment 0 starts at the gate) and the floor of a point-cloud tunnel map."""
    plan = _plan(_inliers(_finite_points(points)), cell_m, min_branch_m)
    return plan.segments, plan.floor


def mine_world(
    points: FloatArray,
    tunnels: TunnelConfig | None = None,
    seed: int = 0,
    voxel_m: float = 0.3,
    join: bool = True,
) -> World:
    """Make a mine map a drivable world; with ``join`` a procedural network follows its far end."""
    import trimesh

    pts = _inliers(_finite_points(points))
    plan = _plan(pts, 0.5, 3.0)
    voxels = world_from_points(_decluttered(pts, plan), voxel_m).mesh
    mesh = trimesh.util.concatenate([voxels, _shell(plan)])
    if not join:
        return World(mesh, plan.gate, plan.segments, plan.floor)
    return _joined(plan, mesh, tunnels or TunnelConfig(), seed)


# --- input ---------------------------------------------------------------------------------------


def _finite_points(points: FloatArray) -> FloatArray:
    try:
        pts = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as err:
        raise DataError(f"a mine map needs (N, 3) numeric points: {err}") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataError(f"a mine map needs (N, 3) points, got shape {pts.shape}")
    finite: FloatArray = pts[np.all(np.isfinite(pts), axis=1)]
    if len(finite) < 10:
        raise DataError(f"a mine map needs at least 10 finite points, got {len(finite)} of {len(pts)}")
    return finite


def _inliers(pts: FloatArray) -> FloatArray:
    """Keep the points of the largest 26-connected cluster of voxels: strays far away are dropped."""
    keys = np.floor((pts - pts.min(axis=0)) / _CLUSTER_VOXEL_M).astype(np.int64)
    cells, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    span = cells.max(axis=0) + 3  # room for the +-1 offsets: no neighbour code aliases another cell
    if float(np.prod(span.astype(float))) > 2.0**62:
        raise DataError("the map spans too far to be one mine (check its units and outliers)")
    shifted = cells + 1
    code = (shifted[:, 0] * span[1] + shifted[:, 1]) * span[2] + shifted[:, 2]  # sorted, as cells are
    rows, cols = [], []
    for dx, dy, dz in np.ndindex(3, 3, 3):
        offset = ((dx - 1) * span[1] + (dy - 1)) * span[2] + (dz - 1)
        if offset <= 0:
            continue  # each pair once
        idx = np.searchsorted(code, code + offset)
        found = idx < len(code)
        found[found] = code[idx[found]] == code[found] + offset
        rows.append(np.flatnonzero(found))
        cols.append(idx[found])
    i, j = np.concatenate(rows), np.concatenate(cols)
    adjacency = coo_matrix((np.ones(len(i)), (i, j)), shape=(len(code), len(code)))
    _, labels = connected_components(adjacency, directed=False)
    sizes = np.bincount(labels, weights=np.bincount(inverse, minlength=len(code)))
    keep = np.asarray(labels)[inverse] == int(np.argmax(sizes))
    return np.asarray(pts[keep], dtype=float)


def _decluttered(pts: FloatArray, plan: _Plan) -> FloatArray:
    """Drop points that stand in the open at robot height, away from the walls.

    Over a floor that was scanned, they are not an obstacle but what the mapping left behind: the
    operator of a handheld scanner, and the trail of their legs along the path. A real obstacle hides
    the floor under it: its cells hold no floor points, and its points stay.
    """
    height = pts[:, 2] - plan.floor(pts[:, :2])
    seen = plan.raster.mark(pts[np.abs(height) < _FLOOR_BAND_M, :2])
    low, high = _CLUTTER_M
    clutter = (height > low) & (height < high) & (plan.clearance_m(pts[:, :2]) > _CLUTTER_CLEARANCE_M)
    # Floor seen on all four sides: something thin stands there, not a pillar hiding the floor.
    for offset in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)):
        around = pts[:, :2] + _CLUTTER_SIDE_M * np.asarray(offset)
        clutter &= seen[plan.raster.index(around)]
    return np.asarray(pts[~clutter], dtype=float)


def _xy_rows(xy: FloatArray) -> FloatArray:
    p = np.atleast_2d(np.asarray(xy, dtype=float))
    if p.ndim != 2 or p.shape[1] < 2:
        raise DataError(f"floor heights are looked up at (N, 2) points, got shape {p.shape}")
    return p[:, :2]


def _bilinear(values: FloatArray, origin: tuple[float, float], cell_m: float, xy: FloatArray) -> FloatArray:
    coords = ((xy - np.asarray(origin)) / cell_m).T
    return np.asarray(ndimage.map_coordinates(values, coords, order=1, mode="nearest"), dtype=float)


# --- the floor plan ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Raster:
    """A regular xy grid over the map: cell (i, j) is centred on origin + (i, j) * cell_m."""

    origin: tuple[float, float]
    cell_m: float
    shape: tuple[int, int]

    def index(self, xy: FloatArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        ij = np.round((xy - np.asarray(self.origin)) / self.cell_m).astype(np.int64)
        return ij[:, 0], ij[:, 1]

    def mark(self, xy: FloatArray) -> BoolArray:
        cells = np.zeros(self.shape, dtype=bool)
        cells[self.index(xy)] = True
        return cells


@dataclass(frozen=True, eq=False)
class _Plan:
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
    raster: _Raster
    extent: BoolArray
    """Every cell the map covers, walls and roof included, and one more all round."""
    roof: FloatArray
    """Height of the roof over each cell, a little above the map's highest points there."""


def _disk(radius: int) -> BoolArray:
    r = np.arange(-radius, radius + 1)
    return np.asarray(r[:, None] ** 2 + r[None, :] ** 2 <= radius**2 + radius, dtype=bool)


def _raster(xy: FloatArray, cell_m: float, pad: int) -> _Raster:
    low = xy.min(axis=0) - pad * cell_m
    shape = np.floor((xy.max(axis=0) - low) / cell_m).astype(np.int64) + 1 + pad
    if float(shape[0]) * float(shape[1]) > 5e7:
        raise DataError(f"the map's footprint is {shape[0]} x {shape[1]} cells: use a coarser cell size")
    return _Raster((float(low[0]), float(low[1])), cell_m, (int(shape[0]), int(shape[1])))


def _cleaned(cells: BoolArray, cell_m: float) -> BoolArray:
    """Close small holes and gaps, open hairs, keep the largest piece."""
    cells = ndimage.binary_closing(cells, structure=_disk(_closing_cells(cell_m)))
    # Unscanned patches of floor are holes; a pillar a robot drives around is far bigger.
    holes, count = ndimage.label(~cells)
    sizes = np.bincount(holes.ravel(), minlength=count + 1)
    border = np.unique(np.r_[holes[0], holes[-1], holes[:, 0], holes[:, -1]])
    small = sizes * cell_m**2 < 4.0
    small[border] = False
    small[0] = False
    cells |= small[holes]
    cells = ndimage.binary_opening(cells, structure=_disk(1))
    pieces, count = ndimage.label(cells, structure=np.ones((3, 3)))
    if count == 0:
        raise DataError("the map's floor vanishes at this cell size: too few points or too thin")
    sizes = np.bincount(pieces.ravel())
    sizes[0] = 0
    return np.asarray(pieces == int(np.argmax(sizes)), dtype=bool)


def _closing_cells(cell_m: float) -> int:
    return max(1, round(0.75 / cell_m))


def _floor_heights(pts: FloatArray, grid: _Raster) -> FloatArray:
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
    window = _disk(max(1, round(_FLOOR_WINDOW_M / grid.cell_m)))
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
    cells = ndimage.binary_closing(cells, structure=_disk(_closing_cells(cell_m))) | cells
    cells = np.asarray(ndimage.binary_fill_holes(cells), dtype=bool)
    return np.asarray(ndimage.binary_dilation(cells, structure=_disk(1)), dtype=bool)


def _roof_heights(pts: FloatArray, grid: _Raster, floor: FloatArray) -> FloatArray:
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
        return np.asarray(floor + _MIN_ROOM_M + _SHELL_GAP_M, dtype=float)
    nearest = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    filled = np.maximum(high[nearest[0], nearest[1]], floor + _MIN_ROOM_M)
    # The shell stays behind the roof it backs: never below the map's highest points near a cell.
    return np.asarray(ndimage.maximum_filter(filled, size=3) + _SHELL_GAP_M, dtype=float)


def _shell(plan: _Plan) -> Any:
    """A closed 2.5-D shell just outside the map: floor, roof, walls and the steps between cells.

    A map has holes (unscanned patches of wall, floor or roof, the open ends of drifts); a ray
    through one hits the shell, a little further, instead of leaving the world.
    """
    import trimesh

    grid, inside = plan.raster, plan.extent
    c = grid.cell_m
    bottom = plan.floor.heights - _SHELL_GAP_M
    top = plan.roof
    ii, jj = np.nonzero(inside)
    x0 = np.asarray(grid.origin[0] + (ii - 0.5) * c, dtype=float)
    y0 = np.asarray(grid.origin[1] + (jj - 0.5) * c, dtype=float)
    pieces = [
        _flat_quads(x0, y0, c, bottom[ii, jj], up=True),
        _flat_quads(x0, y0, c, top[ii, jj], up=False),
    ]
    padded = np.pad(inside, 1)
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        outside = ~padded[1 + ii + di, 1 + jj + dj]
        # The cell edge shared with that neighbour.
        ex = grid.origin[0] + (ii + 0.5 * di) * c
        ey = grid.origin[1] + (jj + 0.5 * dj) * c
        half = 0.5 * c * np.array([abs(dj), abs(di)])
        a = np.stack([ex, ey], axis=1) - half
        b = np.stack([ex, ey], axis=1) + half
        k = outside
        pieces.append(_wall_quads(a[k], b[k], bottom[ii[k], jj[k]], top[ii[k], jj[k]]))
        if di + dj > 0:  # steps between two inside cells, once per pair
            k = ~outside
            ni, nj = ii[k] + di, jj[k] + dj
            for field in (bottom, top):
                lo = np.minimum(field[ii[k], jj[k]], field[ni, nj])
                hi = np.maximum(field[ii[k], jj[k]], field[ni, nj])
                step = hi - lo > 1e-6
                pieces.append(_wall_quads(a[k][step], b[k][step], lo[step], hi[step]))
    vertices = np.vstack([v for v, _ in pieces])
    offsets = np.cumsum([0] + [len(v) for v, _ in pieces[:-1]])
    faces = np.vstack([f + o for (_, f), o in zip(pieces, offsets, strict=True)])
    return trimesh.Trimesh(vertices, faces, process=False)


Quads = tuple[FloatArray, NDArray[np.int64]]


def _quads(corners: FloatArray) -> Quads:
    """Two triangles for each (4, 3) quad of an (M, 4, 3) array."""
    m = len(corners)
    base = 4 * np.arange(m)[:, None]
    faces = np.vstack([base + np.array([0, 1, 2]), base + np.array([0, 2, 3])]).astype(np.int64)
    return corners.reshape(-1, 3), faces


def _flat_quads(x0: FloatArray, y0: FloatArray, c: float, z: FloatArray, up: bool) -> Quads:
    xs = np.stack([x0, x0 + c, x0 + c, x0], axis=1)
    ys = np.stack([y0, y0, y0 + c, y0 + c], axis=1)
    corners = np.stack([xs, ys, np.repeat(z[:, None], 4, axis=1)], axis=2)
    return _quads(corners if up else corners[:, ::-1])


def _wall_quads(a: FloatArray, b: FloatArray, z0: FloatArray, z1: FloatArray) -> Quads:
    """Vertical quads from a to b between heights z0 and z1, cut into pieces at most 0.5 m tall.

    Short pieces let the join cut out exactly the part of a wall that lies in the passage.
    """
    n = np.maximum(1, np.ceil((z1 - z0) / _SHELL_PIECE_M)).astype(np.int64)
    which = np.repeat(np.arange(len(n)), n)
    k = np.arange(len(which)) - np.repeat(np.cumsum(n) - n, n)
    lo = z0[which] + (z1 - z0)[which] * k / n[which]
    hi = z0[which] + (z1 - z0)[which] * (k + 1) / n[which]
    pa, pb = a[which], b[which]
    corners = np.stack(
        [np.c_[pa, lo], np.c_[pb, lo], np.c_[pb, hi], np.c_[pa, hi]],
        axis=1,
    )
    return _quads(corners)


def _plan(pts: FloatArray, cell_m: float, min_branch_m: float) -> _Plan:
    if not cell_m > 0 or not min_branch_m >= 0:
        raise DataError(
            f"need a positive cell size and a non-negative branch length, got {cell_m}, {min_branch_m}"
        )
    grid = _raster(pts[:, :2], cell_m, pad=4 + _closing_cells(cell_m))
    origin = grid.origin
    floor = FloorGrid(origin, cell_m, _floor_heights(pts, grid))
    # The floor plan is where the map has floor: not the roof or walls of unscanned stretches.
    on_floor = np.abs(pts[:, 2] - floor(pts[:, :2])) < _FLOOR_BAND_M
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

    # Straight corridors, and one node index per shared corridor end.
    pieces: list[tuple[int, int, list[FloatArray]]] = []
    for e in graph.edges.values():
        tolerance = float(np.clip(0.25 * np.median(clear(e.path)), cell_m, 2.0))
        if e.a == e.b:  # a loop: split it at its far point so that each half simplifies to a path
            far = int(np.argmax(np.linalg.norm(e.path - e.path[0], axis=1)))
            mid = graph.add_node(e.path[far], float(clear(e.path[far : far + 1])[0]))
            pieces += [(e.a, mid, simplified_corridor(e.path[: far + 1], tolerance))]
            pieces += [(mid, e.b, simplified_corridor(e.path[far:], tolerance))]
        else:
            pieces.append((e.a, e.b, simplified_corridor(e.path, tolerance)))
    ids = {n: i for i, n in enumerate(sorted(graph.nodes))}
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
    xy = {ids[m]: graph.nodes[m] for m in graph.nodes}
    # The higher end is the gate: ramps go down into a mine.
    hu, hv = floor(np.array([xy[int(u)], xy[int(v)]]))
    gate, far = (int(u), int(v)) if hu >= hv else (int(v), int(u))
    route = [far]
    while route[-1] != gate:
        route.append(int(previous[gate, route[-1]]))
    route.reverse()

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
    segments = []
    for corners in ordered:
        for p, q in itertools.pairwise(corners):
            steps = max(2, int(np.ceil(np.linalg.norm(q - p) / (0.5 * cell_m))) + 1)
            along = p + np.linspace(0.0, 1.0, steps)[:, None] * (q - p)
            # A low percentile of the clearance: a route on the axis stays clear of the narrows.
            width = 2.0 * float(np.percentile(clear(along), _WIDTH_PERCENTILE))
            segments.append(Segment(_pair(p), _pair(q), max(width, 2.0 * cell_m)))
    path = np.vstack([ordered[0][0], *[np.array(c[1:]) for c in ordered[: len(route) - 1]]])
    return _Plan(
        tuple(segments),
        floor,
        segments[0].start,
        _pair(xy[far]),
        _leaving(path),
        FloorGrid(origin, cell_m, outside),
        clear,
        grid,
        extent,
        roof,
    )


def _pair(p: FloatArray) -> tuple[float, float]:
    return (float(p[0]), float(p[1]))


def _leaving(path: FloatArray, back_m: float = 10.0) -> FloatArray:
    """The direction a path leaves through its end, from a point ``back_m`` before it."""
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(step)]
    at = max(0.0, s[-1] - back_m)
    back = np.array([np.interp(at, s, path[:, 0]), np.interp(at, s, path[:, 1])])
    direction = path[-1] - back
    return np.asarray(direction / np.linalg.norm(direction), dtype=float)


# --- joining a procedural network ----------------------------------------------------------------


def _rotation(angle: float) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _samples(segments: tuple[Segment, ...], skip_m: float) -> FloatArray:
    """Points over the floor of corridors, leaving out the first ``skip_m`` of the first (the entrance)."""
    out = []
    for k, s in enumerate(segments):
        a, b = np.asarray(s.start), np.asarray(s.end)
        length = float(np.linalg.norm(b - a))
        t = np.arange(0.0, length + 1e-9, 1.0)
        if k == 0:
            t = t[t >= skip_m]
        unit = (b - a) / max(length, 1e-9)
        normal = np.array([-unit[1], unit[0]])
        for side in (-0.5, 0.0, 0.5):
            out.append(a + t[:, None] * unit + side * s.width_m * normal)
    return np.vstack(out)


@dataclass(frozen=True, eq=False)
class _JoinedFloor:
    """The mine's floor over the mine, the procedural floor (moved and shifted) over the network."""

    mine: FloorGrid
    outside_mine: FloorGrid
    procedural: Any
    rotation: FloatArray
    gate: FloatArray
    join: FloatArray
    shift: float
    starts: FloatArray
    ends: FloatArray
    half_widths: FloatArray

    def __call__(self, xy: FloatArray) -> FloatArray:
        p = _xy_rows(xy)
        to_mine = _distance_to(self.outside_mine, p)
        to_network = _to_corridors(p, self.starts, self.ends, self.half_widths)
        z = self.mine(p)
        there = to_network < to_mine
        if there.any():
            local = (p[there] - self.join) @ self.rotation + self.gate  # the inverse move
            z[there] = np.asarray(self.procedural(local), dtype=float) + self.shift
        return z


def _distance_to(outside: FloorGrid, p: FloatArray) -> FloatArray:
    """Distance to a footprint from its grid of outside distances, also beyond the grid."""
    low = np.asarray(outside.origin)
    high = low + (np.asarray(outside.heights.shape) - 1) * outside.cell_m
    clamped = np.clip(p, low, high)
    return np.asarray(outside(clamped) + np.linalg.norm(p - clamped, axis=1), dtype=float)


def _to_corridors(p: FloatArray, starts: FloatArray, ends: FloatArray, half: FloatArray) -> FloatArray:
    """Distance from each point to the nearest corridor's floor (0 inside one)."""
    best = np.full(len(p), np.inf)
    for a, b, r in zip(starts, ends, half, strict=True):
        ab = b - a
        t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - r)
    return np.asarray(np.maximum(best, 0.0), dtype=float)


def _joined(plan: _Plan, mine_mesh: Any, config: TunnelConfig, seed: int) -> World:
    import trimesh

    network = procedural_tunnels(config, seed)
    entrance = network.segments[0]
    gate = np.asarray(entrance.start)
    inward = np.asarray(entrance.end) - gate
    inward /= np.linalg.norm(inward)
    join = np.asarray(plan.far_end)
    base = float(np.arctan2(plan.far_direction[1], plan.far_direction[0]) - np.arctan2(inward[1], inward[0]))
    skip = 2.0 * float(plan.clearance_m(join[None])[0]) + _ROCK_M + config.width_m[1]
    local = _samples(network.segments, skip)
    best: tuple[int, float] | None = None
    turns = [0, *[s * k for k in range(1, int(90 / _TURN_STEP_DEG) + 1) for s in (1, -1)]]
    for turn in turns:
        angle = base + np.radians(turn * _TURN_STEP_DEG)
        placed = (local - gate) @ _rotation(angle).T + join
        overlap = int(np.sum(_distance_to(plan.outside_m, placed) < _ROCK_M))
        if best is None or overlap < best[0]:
            best = (overlap, angle)
        if overlap == 0:
            break
    assert best is not None
    angle = best[1]
    rotation = _rotation(angle)
    shift = float(plan.floor(join[None])[0] - network.floor_z(gate[None])[0])

    # The procedural entrance ends in a rounded wall behind its gate: that wall would close the drift.
    mesh = network.mesh.copy()
    centres = mesh.triangles_center
    rel = centres[:, :2] - gate
    behind = (rel @ inward < 0.0) & (np.abs(rel @ np.array([-inward[1], inward[0]])) < entrance.width_m)
    wall = np.abs(mesh.face_normals[:, 2]) < 0.7
    mesh.update_faces(~(behind & wall))
    mesh.remove_unreferenced_vertices()
    move = np.eye(4)
    move[:2, :2] = rotation
    move[:2, 3] = join - rotation @ gate
    move[2, 3] = shift
    mesh.apply_transform(move)

    # What of the mine lies inside the entrance corridor (the wall or shell closing the drift's end,
    # floor bumps) is cut out. Only faces wholly inside go, so no gap opens around the corridor.
    direction = rotation @ inward
    normal = np.array([-direction[1], direction[0]])
    length = float(np.linalg.norm(np.asarray(entrance.end) - gate))
    half = entrance.width_m / 2
    rel = mine_mesh.triangles_center[:, :2] - join
    near = np.flatnonzero(
        (rel @ direction > -1.0) & (rel @ direction < length + 1.0) & (np.abs(rel @ normal) < half + 1.0)
    )
    corners = mine_mesh.triangles[near]  # (F, 3, 3)
    flat = corners.reshape(-1, 3)
    along = ((flat[:, :2] - join) @ direction).reshape(-1, 3)
    across = ((flat[:, :2] - join) @ normal).reshape(-1, 3)
    local_xy = (flat[:, :2] - join) @ rotation + gate
    height = (flat[:, 2] - np.asarray(network.floor_z(local_xy), dtype=float) - shift).reshape(-1, 3)
    # Below the corridor's floor a cut is hidden by that floor; above its roof it would open a leak.
    inside = (along > 0.0) & (along < length) & (np.abs(across) < half)
    inside &= (height > -_CUT_BELOW_M) & (height < config.height_m - 0.02)
    cut = near[inside.all(axis=1)]
    if cut.size:
        keep = np.ones(len(mine_mesh.faces), dtype=bool)
        keep[cut] = False
        mine_mesh = mine_mesh.copy()
        mine_mesh.update_faces(keep)
        mine_mesh.remove_unreferenced_vertices()

    def moved(p: tuple[float, float]) -> tuple[float, float]:
        return _pair(rotation @ (np.asarray(p) - gate) + join)

    corridors = [Segment(moved(s.start), moved(s.end), s.width_m, s.featureless) for s in network.segments]
    # Exactly the mine's far end, not a rounding of it: the two graphs must share this node.
    corridors[0] = Segment(plan.far_end, corridors[0].end, entrance.width_m, entrance.featureless)
    starts = np.array([s.start for s in corridors])
    ends = np.array([s.end for s in corridors])
    floor_z = _JoinedFloor(
        plan.floor,
        plan.outside_m,
        network.floor_z,
        rotation,
        gate,
        join,
        shift,
        starts,
        ends,
        np.array([s.width_m / 2 for s in corridors]),
    )
    merged = trimesh.util.concatenate([mine_mesh, mesh])
    return World(merged, plan.gate, (*plan.segments, *corridors), floor_z)
