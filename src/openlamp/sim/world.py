"""Worlds the simulated lidar is ray-cast in: procedural tunnel networks or a user's mesh.

A procedural world is a floor plan of corridors (thick line segments between junctions: a spanning
tree for reach, extra edges for loops, stubs for dead ends, a long straight entrance corridor that
is featureless on purpose) extruded to the tunnel height, subdivided, bent by a smooth height field
(slopes, level changes) and roughened along the wall normals everywhere except in the featureless
corridor. Its faces point inwards, so rays cast from inside hit the walls.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core.geometry import FloatArray
from openlamp.core.ranges import GridCount, OffsetM
from openlamp.errors import DataError


class TunnelConfig(BaseModel):
    """Settings of a procedural tunnel network (sizes in metres)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    grid: tuple[GridCount, GridCount] = (4, 3)
    """Junctions on a jittered grid, columns by rows."""
    spacing_m: float = Field(35.0, gt=5.0, le=10_000.0)
    jitter_m: float = Field(6.0, ge=0.0, le=10_000.0)
    width_m: tuple[OffsetM, OffsetM] = (3.0, 5.0)
    height_m: float = Field(3.5, gt=1.0, le=1000.0)
    loop_probability: float = Field(0.35, ge=0.0, le=1.0)
    dead_ends: int = Field(3, ge=0, le=10_000)
    alcoves: int = Field(6, ge=0, le=10_000)
    """Short side bays (3 to 6 m) off the middle of corridors: part of the floor plan, not of routes."""
    rocks: int = Field(60, ge=0, le=1_000_000)
    """Rubble: rocks of 0.2 to 0.6 m lying along the walls (never in the featureless corridor)."""
    entrance_length_m: float = Field(80.0, ge=10.0, le=100_000.0)
    """The straight, smooth corridor from the gate to the network: where lidar odometry slips."""
    slope: float = Field(0.03, ge=0.0, le=0.2)
    """Largest grade of the smooth height field (rise over run)."""
    roughness_m: float = Field(0.15, ge=0.0, le=100.0)
    resolution_m: float = Field(1.0, gt=0.1, le=100.0)
    """Largest triangle edge after subdivision (finer walls, finer roughness)."""


@dataclass(frozen=True)
class Segment:
    """A corridor between two points of the floor plan."""

    start: tuple[float, float]
    end: tuple[float, float]
    width_m: float
    featureless: bool = False


@dataclass
class World:
    """A triangle mesh whose faces point inwards, with what is known of its layout."""

    mesh: Any  # trimesh.Trimesh: imported lazily
    gate_xy: tuple[float, float] = (0.0, 0.0)
    segments: tuple[Segment, ...] = ()
    floor_z: Any = None
    """For procedural worlds: the height of the (smooth) floor at given (x, y) points."""
    _intersector: Any = field(default=None, repr=False)

    def raycast(self, origins: FloatArray, directions: FloatArray, max_range_m: float) -> FloatArray:
        """Return the distance along each unit ray to the first surface, ``inf`` beyond ``max_range_m``."""
        return self.raycast_faces(origins, directions, max_range_m)[0]

    def raycast_faces(
        self, origins: FloatArray, directions: FloatArray, max_range_m: float
    ) -> tuple[FloatArray, np.ndarray]:
        """Return each ray's distance (``inf`` for no hit) and the index of the face it hit (-1)."""
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if origins.shape[0] == 1 and directions.shape[0] > 1:
            origins = np.broadcast_to(origins, directions.shape).copy()
        if origins.shape != directions.shape:
            raise DataError(f"{origins.shape[0]} ray origins for {directions.shape[0]} directions")
        if self._intersector is None:
            self._intersector = _EmbreeScene(self.mesh)
        ranges, faces = self._intersector.first_hits(origins, directions)
        far = ranges > max_range_m
        ranges[far] = np.inf
        faces[far] = -1
        return ranges, faces

    def line_of_sight(self, origin: FloatArray, target: FloatArray, tolerance_m: float = 0.05) -> bool:
        """Return True when no surface lies between ``origin`` and ``target`` (one on a surface counts)."""
        start = np.asarray(origin, dtype=float)
        offset = np.asarray(target, dtype=float) - start
        distance = float(np.linalg.norm(offset))
        if distance < 1e-9:
            return True
        wall = float(self.raycast(start[None], (offset / distance)[None], distance + 1.0)[0])
        return wall >= distance - tolerance_m


class _EmbreeScene:
    """Embree's scene over the mesh, queried directly: distances come back from embree itself.

    Vertices are shifted to start at the origin, so float32 keeps millimetres across a large map.
    """

    def __init__(self, mesh: Any) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.origin = vertices.min(axis=0)
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self.scene,
            vertices=(vertices - self.origin).astype(np.float32),
            indices=np.asarray(mesh.faces, dtype=np.int32),
        )

    def first_hits(self, origins: FloatArray, directions: FloatArray) -> tuple[FloatArray, np.ndarray]:
        """Return each unit ray's distance to its first hit (inf for none) and the face index (-1)."""
        result = self.scene.run(
            (origins - self.origin).astype(np.float32), directions.astype(np.float32), output=1
        )
        faces = np.asarray(result["primID"], dtype=np.int64)
        hit = faces >= 0
        ranges = np.where(hit, np.asarray(result["tfar"], dtype=np.float64), np.inf)
        return ranges, np.where(hit, faces, -1)


def _noise_field(rng: np.random.Generator, waves: int, wavelength_m: tuple[float, float]) -> Any:
    """A smooth random field in [-1, 1] from a sum of seeded plane waves (cheap value noise)."""
    k = rng.uniform(2 * np.pi / wavelength_m[1], 2 * np.pi / wavelength_m[0], waves)
    angle = rng.uniform(0, 2 * np.pi, waves)
    phase = rng.uniform(0, 2 * np.pi, waves)
    dirs = np.stack([np.cos(angle), np.sin(angle), rng.normal(0, 0.3, waves)], axis=1) * k[:, None]

    def field(points: FloatArray) -> FloatArray:
        return np.asarray(np.sin(points @ dirs.T + phase).sum(axis=1) / np.sqrt(waves / 2.0), dtype=float)

    return field


def tunnel_layout(config: TunnelConfig, seed: int) -> tuple[Segment, ...]:
    """Return the corridors of a procedural network: entrance, spanning tree, loops and dead ends."""
    rng = np.random.default_rng(seed)
    cols, rows = config.grid
    origin = np.array([config.entrance_length_m, -(rows - 1) * config.spacing_m / 2.0])
    nodes = {
        (c, r): origin + np.array([c, r]) * config.spacing_m + rng.uniform(-1, 1, 2) * config.jitter_m
        for c in range(cols)
        for r in range(rows)
    }
    chosen = _tree_with_loops(nodes, rng, config.loop_probability)

    def width() -> float:
        return float(rng.uniform(*config.width_m))

    segments = [Segment(_xy(nodes[a]), _xy(nodes[b]), width()) for a, b in chosen]
    entry = nodes[(0, rows // 2)]
    segments.insert(0, Segment((0.0, float(entry[1])), _xy(entry), config.width_m[0], featureless=True))
    keys = list(nodes)
    for _ in range(config.dead_ends):
        start = nodes[keys[rng.integers(len(keys))]]
        angle = rng.uniform(0, 2 * np.pi)
        end = start + rng.uniform(8.0, 0.6 * config.spacing_m) * np.array([np.cos(angle), np.sin(angle)])
        segments.append(Segment(_xy(start), _xy(end), width()))
    return tuple(segments)


Cell = tuple[int, int]


def _tree_with_loops(
    nodes: dict[Cell, FloatArray], rng: np.random.Generator, loop_probability: float
) -> list[tuple[Cell, Cell]]:
    """Grid neighbours joined in a random spanning tree, each pair left over kept by the loop chance."""
    candidates = []
    for c, r in nodes:
        for dc, dr in ((1, 0), (0, 1)):
            if (c + dc, r + dr) in nodes:
                candidates.append(((c, r), (c + dc, r + dr)))
    order = rng.permutation(len(candidates))
    parent = {n: n for n in nodes}

    def find(n: Cell) -> Cell:
        while parent[n] != n:
            n = parent[n]
        return n

    chosen = []
    for i in order:
        a, b = candidates[i]
        if find(a) != find(b):
            parent[find(a)] = find(b)
            chosen.append((a, b))
        elif rng.random() < loop_probability:
            chosen.append((a, b))
    return chosen


def _xy(point: FloatArray) -> tuple[float, float]:
    return (float(point[0]), float(point[1]))


def procedural_tunnels(config: TunnelConfig | None = None, seed: int = 0) -> World:
    """Build a procedural tunnel world; the same config and seed give the same mesh."""
    import trimesh
    from shapely.geometry import LineString
    from shapely.ops import unary_union

    config = config or TunnelConfig()
    segments = tunnel_layout(config, seed)
    side = np.random.default_rng(seed + 2)
    bays = [_alcove(s, side) for s in _pick_corridors(segments, config.alcoves, side)]
    plan = unary_union(
        [
            LineString([s.start, s.end]).buffer(s.width_m / 2.0, cap_style="round", join_style="round")
            for s in (*segments, *bays)
        ]
    )
    if plan.geom_type != "Polygon":
        raise DataError(
            "the tunnel floor plan fell apart into several pieces; use more junctions or less jitter"
        )
    mesh = trimesh.creation.extrude_polygon(plan.simplify(0.05), height=config.height_m)
    vertices, faces = trimesh.remesh.subdivide_to_size(  # type: ignore[no-untyped-call]
        mesh.vertices, mesh.faces, max_edge=config.resolution_m
    )
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    rng = np.random.default_rng(seed + 1)
    height = _noise_field(rng, 6, (60.0, 250.0))
    rough = _noise_field(rng, 24, (0.8, 6.0))
    v = mesh.vertices.copy()
    normals = mesh.vertex_normals.copy()
    smooth = near_featureless(v[:, :2], segments)
    # Floors stay nearly flat (robots drive and artifacts stand on them); walls and roof are rough.
    floor = normals[:, 2] < -0.7  # outward normals, before the mesh is turned inside out
    displacement = config.roughness_m * rough(v) * ~smooth * np.where(floor, 0.15, 1.0)
    v += normals * displacement[:, None]
    floor = _scaled_height(height, v[:, :2], config.slope)
    v[:, 2] += floor(v[:, :2])
    mesh = trimesh.Trimesh(v, mesh.faces, process=False)
    mesh.invert()  # faces point inwards: the robots are inside
    stones = _rocks(segments, config.rocks, floor, side)
    if stones:
        mesh = trimesh.util.concatenate([mesh, *stones])  # type: ignore[assignment]
    gate = segments[0].start
    return World(mesh, (float(gate[0]), float(gate[1])), segments, floor)


def length_weights(corridors: list[Segment]) -> FloatArray:
    """Each corridor's share of the total length: things spread per metre, not per corridor."""
    lengths = np.array([np.hypot(s.end[0] - s.start[0], s.end[1] - s.start[1]) for s in corridors])
    return np.asarray(lengths / lengths.sum(), dtype=float)


def _pick_corridors(segments: tuple[Segment, ...], count: int, rng: np.random.Generator) -> list[Segment]:
    """Corridors (not the featureless one) chosen in proportion to their length."""
    corridors = [s for s in segments if not s.featureless]
    if not corridors or count == 0:
        return []
    picks = rng.choice(len(corridors), size=count, p=length_weights(corridors))
    return [corridors[int(i)] for i in picks]


def _alcove(corridor: Segment, rng: np.random.Generator) -> Segment:
    """A side bay leaving ``corridor`` at right angles from somewhere in its middle."""
    a, b = np.asarray(corridor.start), np.asarray(corridor.end)
    along = a + rng.uniform(0.3, 0.7) * (b - a)
    normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
    end = along + normal * rng.choice([-1.0, 1.0]) * (corridor.width_m / 2 + rng.uniform(3.0, 6.0))
    return Segment(_xy(along), _xy(end), float(rng.uniform(2.0, 3.0)))


def _rocks(segments: tuple[Segment, ...], count: int, floor_z: Any, rng: np.random.Generator) -> list[Any]:
    """Rocks along the walls, half sunk into the floor, so lidar sees clutter and robots pass by."""
    import trimesh

    stones = []
    for corridor in _pick_corridors(segments, count, rng):
        a, b = np.asarray(corridor.start), np.asarray(corridor.end)
        along = a + rng.uniform(0.1, 0.9) * (b - a)
        normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
        radius = float(rng.uniform(0.2, 0.6))
        # Against a wall: the middle of the corridor, where robots drive, stays clear.
        offset = rng.choice([-1.0, 1.0]) * (corridor.width_m / 2 - 0.6 * radius)
        xy = along + normal * offset
        stone = trimesh.creation.icosphere(subdivisions=1, radius=radius)
        stone.apply_scale(rng.uniform(0.6, 1.2, 3))
        stone.apply_translation([xy[0], xy[1], float(floor_z(xy[None])[0])])
        stones.append(stone)
    return stones


def _scaled_height(field: Any, xy: FloatArray, slope: float) -> Any:
    """Scale a smooth field so that its steepest grade over ``xy`` is ``slope``."""
    step = 0.5

    def raw(p: FloatArray) -> FloatArray:
        p = np.atleast_2d(np.asarray(p, dtype=float))
        return np.asarray(field(np.c_[p[:, :2], np.zeros(len(p))]), dtype=float)

    dx, dy = np.array([step, 0.0]), np.array([0.0, step])
    gx = (raw(xy + dx) - raw(xy - dx)) / (2 * step)
    gy = (raw(xy + dy) - raw(xy - dy)) / (2 * step)
    steepest = float(np.max(np.hypot(gx, gy), initial=0.0))
    scale = slope / steepest if steepest > 0 else 0.0

    def floor_z(p: FloatArray) -> FloatArray:
        return scale * raw(p)

    return floor_z


def near_featureless(xy: FloatArray, segments: tuple[Segment, ...]) -> NDArray[np.bool_]:
    """Return which (x, y) points lie in a featureless corridor (not the junction it leads into)."""
    mask = np.zeros(len(xy), dtype=bool)
    for s in segments:
        if not s.featureless:
            continue
        a, b = np.asarray(s.start), np.asarray(s.end)
        ab = b - a
        t = np.clip(((xy - a) @ ab) / float(ab @ ab), 0.0, 1.0)
        # The corridor, not the junction it leads into, stays smooth.
        mask |= (np.linalg.norm(xy - (a + t[:, None] * ab), axis=1) <= s.width_m) & (t < 0.95)
    return mask


def world_from_mesh(path: str | Path) -> World:
    """Load a user's PLY/OBJ/STL mesh as a world (normals are turned inwards if they point out)."""
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh")
    except (OSError, ValueError) as err:
        raise DataError(f"cannot load mesh {path}: {err}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise DataError(f"{path} holds no triangle mesh")
    if mesh.is_volume and mesh.volume > 0:
        mesh.invert()
    return World(mesh)


def world_from_points(points: FloatArray, voxel_m: float = 0.3) -> World:
    """Make a point-cloud map (such as the real mine's) a world: every occupied voxel becomes a box.

    Rays then stop at the first occupied voxel, which is what a lidar inside the mapped space would
    see, to within the voxel size.
    """
    import trimesh
    from trimesh.voxel import VoxelGrid
    from trimesh.voxel.encoding import SparseBinaryEncoding

    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise DataError(f"a point-cloud world needs (N, 3) points, got shape {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0 or voxel_m <= 0:
        raise DataError("a point-cloud world needs finite points and a positive voxel size")
    origin = pts.min(axis=0)
    occupied = np.unique(np.floor((pts - origin) / voxel_m).astype(np.int64), axis=0)
    # Boxes are centred on their index: shift by half a voxel so each box covers its own points.
    transform = trimesh.transformations.scale_and_translate(  # type: ignore[no-untyped-call]
        voxel_m, origin + 0.5 * voxel_m
    )
    grid = VoxelGrid(SparseBinaryEncoding(occupied), transform=transform)  # type: ignore[no-untyped-call]
    mesh = grid.as_boxes()  # type: ignore[no-untyped-call]
    return World(mesh)
