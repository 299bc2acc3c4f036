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

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError
from openlamp.sim.floor_plan import (
    FLOOR_BAND_M,
    SHELL_GAP_M,
    FloorGrid,
    FloorPlan,
    floor_plan,
    xy_pair,
    xy_rows,
)
from openlamp.sim.world import Segment, TunnelConfig, World, procedural_tunnels, world_from_points

BoolArray = NDArray[np.bool_]

_CLUSTER_VOXEL_M = 1.0
"""Points are kept when their 1 m voxel is 26-connected to the map's largest cluster of voxels."""
_CLUTTER_M = (0.3, 2.0)
"""Heights above the floor of points that are clutter when they stand in the open, off the walls."""
_CLUTTER_CLEARANCE_M = 1.0
_CLUTTER_SIDE_M = 0.5
_SHELL_PIECE_M = 0.5
_ROCK_M = 3.0
"""Rock left between the mine and the procedural network when choosing where the network goes."""
_TURN_STEP_DEG = 15.0
_CUT_BELOW_M = 0.6
"""How far below the procedural floor the mine is cut out of the entrance (hidden by that floor)."""


def corridor_skeleton(
    points: FloatArray, cell_m: float = 0.5, min_branch_m: float = 3.0
) -> tuple[tuple[Segment, ...], FloorGrid]:
    """Derive the corridors (segment 0 starts at the gate) and the floor of a point-cloud tunnel map."""
    plan = floor_plan(_inliers(_finite_points(points)), cell_m, min_branch_m)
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
    plan = floor_plan(pts, 0.5, 3.0)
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


def _decluttered(pts: FloatArray, plan: FloorPlan) -> FloatArray:
    """Drop points that stand in the open at robot height, away from the walls.

    Over a floor that was scanned, they are not an obstacle but what the mapping left behind: the
    operator of a handheld scanner, and the trail of their legs along the path. A real obstacle hides
    the floor under it: its cells hold no floor points, and its points stay.
    """
    height = pts[:, 2] - plan.floor(pts[:, :2])
    seen = plan.raster.mark(pts[np.abs(height) < FLOOR_BAND_M, :2])
    low, high = _CLUTTER_M
    clutter = (height > low) & (height < high) & (plan.clearance_m(pts[:, :2]) > _CLUTTER_CLEARANCE_M)
    # Floor seen on all four sides: something thin stands there, not a pillar hiding the floor.
    for offset in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)):
        around = pts[:, :2] + _CLUTTER_SIDE_M * np.asarray(offset)
        clutter &= seen[plan.raster.index(around)]
    return np.asarray(pts[~clutter], dtype=float)


# --- the floor plan ------------------------------------------------------------------------------


def _shell(plan: FloorPlan) -> Any:
    """A closed 2.5-D shell just outside the map: floor, roof, walls and the steps between cells.

    A map has holes (unscanned patches of wall, floor or roof, the open ends of drifts); a ray
    through one hits the shell, a little further, instead of leaving the world.
    """
    import trimesh

    grid, inside = plan.raster, plan.extent
    c = grid.cell_m
    bottom = plan.floor.heights - SHELL_GAP_M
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


"""A straight-cornered corridor between two skeleton nodes: (node a, node b, corners from a to b)."""


def _join_angle(plan: FloorPlan, network: World, config: TunnelConfig, inward: FloatArray) -> float:
    """The network's turn that carries the mine's far drift on with the least rock overlap.

    Turns of ``_TURN_STEP_DEG`` either side of straight on are tried, nearest first; the first with
    no part of the network within ``_ROCK_M`` of the mine wins, else the one with the least overlap.
    """
    gate = np.asarray(network.segments[0].start)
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
    return best[1]


def _open_entrance(network: World, inward: FloatArray) -> Any:
    """The network's mesh without the rounded wall behind its gate, which would close the mine's drift."""
    entrance = network.segments[0]
    gate = np.asarray(entrance.start)
    mesh = network.mesh.copy()
    rel = mesh.triangles_center[:, :2] - gate
    behind = (rel @ inward < 0.0) & (np.abs(rel @ np.array([-inward[1], inward[0]])) < entrance.width_m)
    wall = np.abs(mesh.face_normals[:, 2]) < 0.7
    mesh.update_faces(~(behind & wall))
    mesh.remove_unreferenced_vertices()
    return mesh


def _cut_entrance(
    mine_mesh: Any,
    network: World,
    config: TunnelConfig,
    placement: tuple[FloatArray, FloatArray, FloatArray, float],
    inward: FloatArray,
) -> Any:
    """The mine's mesh without what lies inside the attached entrance corridor.

    The wall or shell closing the drift's end and floor bumps are cut; only faces wholly inside go,
    so no gap opens around the corridor. ``placement`` is the network's rotation, gate, the join
    point and the height shift.
    """
    rotation, gate, join, shift = placement
    entrance = network.segments[0]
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
    if not cut.size:
        return mine_mesh
    keep = np.ones(len(mine_mesh.faces), dtype=bool)
    keep[cut] = False
    mine_mesh = mine_mesh.copy()
    mine_mesh.update_faces(keep)
    mine_mesh.remove_unreferenced_vertices()
    return mine_mesh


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
        p = xy_rows(xy)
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


def _joined(plan: FloorPlan, mine_mesh: Any, config: TunnelConfig, seed: int) -> World:
    """The mine with a procedural network attached at its far end, carrying on from its last drift."""
    import trimesh

    network = procedural_tunnels(config, seed)
    entrance = network.segments[0]
    gate = np.asarray(entrance.start)
    inward = np.asarray(entrance.end) - gate
    inward /= np.linalg.norm(inward)
    join = np.asarray(plan.far_end)
    rotation = _rotation(_join_angle(plan, network, config, inward))
    shift = float(plan.floor(join[None])[0] - network.floor_z(gate[None])[0])
    move = np.eye(4)
    move[:2, :2] = rotation
    move[:2, 3] = join - rotation @ gate
    move[2, 3] = shift
    mesh = _open_entrance(network, inward)
    mesh.apply_transform(move)
    mine_mesh = _cut_entrance(mine_mesh, network, config, (rotation, gate, join, shift), inward)

    def moved(p: tuple[float, float]) -> tuple[float, float]:
        return xy_pair(rotation @ (np.asarray(p) - gate) + join)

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
