"""Robot routes through a tunnel network: from the gate into a branch of its own and back.

Each robot leaves the gate through the shared entrance, visits the junctions of its own sector of
the network (so robots explore different branches but meet in shared corridors and junctions), and
returns to the gate. The route is smoothed (corner cutting), then timed with a speed that drops in
turns, and sampled as ground-truth poses: heading along the path, pitch along the slope.

With ``RouteConfig.shared`` every robot drives the first robot's route instead (the thesis' "same
course driven twice", stitched into one map): one route is planned as for a lone robot, through the
whole network, within the smallest of the robots' budgets so that every robot can drive all of it.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core.geometry import FloatArray
from openlamp.core.ranges import SpeedMS
from openlamp.core.records import Trajectory
from openlamp.errors import ConfigError, DataError
from openlamp.sim.world import World


class RouteConfig(BaseModel):
    """How robots move (metres, seconds)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    speed_m_s: tuple[SpeedMS, SpeedMS] = (0.5, 2.0)
    """Slowest speed (in the tightest turns) and fastest (on straights)."""
    turn_slowdown_m: float = Field(3.0, gt=0.0, le=10_000.0)
    """Radius of curvature below which a robot slows towards its slowest speed."""
    max_accel_m_s2: float = Field(0.5, gt=0.0, le=100.0)
    """Speed changes no faster than this (leaving the gate, before turns, before stopping)."""
    max_yaw_rate_rad_s: float = Field(1.0, gt=0.0, le=100.0)
    """Turns, including turning on the spot at a dead end, no faster than this."""
    sensor_height_m: float = Field(0.8, gt=0.0, le=100.0)
    rate_hz: float = Field(100.0, gt=0.0, le=10_000.0)
    targets_per_robot: int = Field(3, ge=1, le=10_000)
    shared: bool = False
    """Every robot drives the same route (the first robot's), each leaving the gate in its turn."""


Adjacency = dict[int, list[tuple[int, float]]]


def network_graph(world: World, merge_m: float = 1.0) -> tuple[FloatArray, Adjacency]:
    """Return the junction positions and the adjacency (neighbour, length) of a world's corridors."""
    if not world.segments:
        raise DataError("this world has no corridor layout (a user mesh): routes need a procedural world")
    points: list[FloatArray] = []

    def node(xy: tuple[float, float]) -> int:
        p = np.asarray(xy, dtype=float)
        for i, q in enumerate(points):
            if np.linalg.norm(p - q) < merge_m:
                return i
        points.append(p)
        return len(points) - 1

    adjacency: Adjacency = {}
    for segment in world.segments:
        a, b = node(segment.start), node(segment.end)
        length = float(np.linalg.norm(points[a] - points[b]))
        adjacency.setdefault(a, []).append((b, length))
        adjacency.setdefault(b, []).append((a, length))
    return np.array(points), adjacency


def _shortest_path(adjacency: Adjacency, start: int, goal: int) -> list[int]:
    best = {start: 0.0}
    previous: dict[int, int] = {}
    heap = [(0.0, start)]
    while heap:
        cost, n = heapq.heappop(heap)
        if n == goal:
            break
        if cost > best[n]:
            continue
        for m, length in adjacency.get(n, ()):
            if cost + length < best.get(m, np.inf):
                best[m] = cost + length
                previous[m] = n
                heapq.heappush(heap, (cost + length, m))
    if goal not in best:
        raise DataError(f"junction {goal} cannot be reached from {start}")
    path = [goal]
    while path[-1] != start:
        path.append(previous[path[-1]])
    return path[::-1]


def plan_routes(
    world: World,
    robots: int,
    config: RouteConfig,
    seed: int,
    budget_m: float | Sequence[float] | None = None,
) -> list[FloatArray]:
    """Return one 2-D polyline per robot: gate, its sector's junctions, back to the gate.

    Without a budget each robot visits ``config.targets_per_robot`` junctions of its own sector. With
    ``budget_m`` (metres of corridor, one for all robots or one each) it keeps going, first through
    its own sector and then into the others' (where robots meet), while it can still get back in budget.
    With ``config.shared`` all robots get one route, planned for a lone robot within the smallest budget.
    """
    if robots < 1:
        raise ConfigError(f"need at least one robot, got {robots}")
    if config.shared:
        if budget_m is not None and not isinstance(budget_m, int | float):
            if len(budget_m) != robots:
                raise ConfigError(f"{len(budget_m)} route budgets for {robots} robots")
            budget_m = min(float(b) for b in budget_m)
        alone = config.model_copy(update={"shared": False})
        route = plan_routes(world, 1, alone, seed, budget_m)[0]
        return [route.copy() for _ in range(robots)]
    rng = np.random.default_rng(seed)
    points, adjacency = network_graph(world)
    gate = 0  # the entrance corridor's outer end is the first node made
    centre = points.mean(axis=0)
    angle = np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0])
    distance = np.linalg.norm(points - points[gate], axis=1)
    candidates = [i for i in range(len(points)) if i != gate and distance[i] > 10.0]
    if not candidates:
        raise DataError("the world has no junction farther than 10 m from the gate to explore")
    budgets = _budget_list(budget_m, robots)
    routes = []
    for k in range(robots):
        # Sector k of the network, seen from its centre; far junctions first so robots go deep.
        lo = -np.pi + 2 * np.pi * k / robots
        hi = -np.pi + 2 * np.pi * (k + 1) / robots
        sector = [i for i in candidates if lo <= angle[i] < hi] or candidates
        weights = distance[sector] / distance[sector].sum()
        count = min(config.targets_per_robot, len(sector))
        targets = [int(t) for t in rng.choice(sector, size=count, replace=False, p=weights)]
        budget = budgets[k]
        if budget is None:
            tour = [gate]
            for target in [*targets, gate]:
                tour += _shortest_path(adjacency, tour[-1], target)[1:]
            routes.append(points[tour])
            continue
        others = [int(i) for i in rng.permutation(candidates) if int(i) not in targets]
        routes.append(
            _budgeted_route(points, adjacency, gate, [*targets, *others, *targets, *others], budget)
        )
    return routes


def _budget_list(budget_m: float | Sequence[float] | None, robots: int) -> list[float | None]:
    """One budget per robot (None: unlimited) from one for all, one each, or none."""
    budgets: list[float | None] = (
        [None] * robots
        if budget_m is None
        else [float(budget_m)] * robots
        if isinstance(budget_m, int | float)
        else [float(b) for b in budget_m]
    )
    if len(budgets) != robots:
        raise ConfigError(f"{len(budgets)} route budgets for {robots} robots")
    return budgets


def _budgeted_route(
    points: FloatArray, adjacency: Adjacency, gate: int, wishes: list[int], budget: float
) -> FloatArray:
    """Visit the wished junctions in order while the way back to the gate still fits the budget."""

    def length(path: list[int]) -> float:
        return float(sum(np.linalg.norm(points[a] - points[b]) for a, b in itertools.pairwise(path)))

    tour = [gate]
    travelled = 0.0
    for target in wishes:
        if target == tour[-1]:
            continue
        leg = _shortest_path(adjacency, tour[-1], target)
        back = _shortest_path(adjacency, target, gate)
        if travelled + length(leg) + length(back) > budget:
            continue
        tour += leg[1:]
        travelled += length(leg)
    if len(tour) == 1:  # no junction in reach: go half the budget towards the first, then back
        return _out_and_back(points[_shortest_path(adjacency, gate, wishes[0])], budget / 2)
    tour += _shortest_path(adjacency, tour[-1], gate)[1:]
    return points[tour]


def _out_and_back(path: FloatArray, reach_m: float) -> FloatArray:
    """Follow ``path`` for ``reach_m`` metres, then come back the same way."""
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    along = np.r_[0.0, np.cumsum(steps)]
    reach = min(max(reach_m, 1.0), float(along[-1]))
    i = int(np.searchsorted(along, reach, side="right"))
    if i >= len(path):
        out = path
    else:
        f = (reach - along[i - 1]) / max(steps[i - 1], 1e-9)
        out = np.vstack([path[:i], path[i - 1] + f * (path[i] - path[i - 1])])
    return np.vstack([out, out[-2::-1]])


def _densify(polyline: FloatArray, spacing_m: float) -> FloatArray:
    """Insert points so that no two consecutive ones are more than ``spacing_m`` apart."""
    out = [polyline[:1]]
    for a, b in itertools.pairwise(polyline):
        pieces = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing_m)))
        out.append(a + (b - a) * (np.arange(1, pieces + 1) / pieces)[:, None])
    return np.vstack(out)


def _smooth(polyline: FloatArray, rounds: int = 4) -> FloatArray:
    """Chaikin corner cutting on a densified path: corners are rounded within a metre, so the route
    stays inside the corridors it follows."""
    path = _densify(polyline, 1.0)
    for _ in range(rounds):
        q = 0.75 * path[:-1] + 0.25 * path[1:]
        r = 0.25 * path[:-1] + 0.75 * path[1:]
        middle = np.empty((2 * len(q), path.shape[1]))
        middle[0::2], middle[1::2] = q, r
        path = np.vstack([path[:1], middle, path[-1:]])
    return path


def route_trajectory(
    world: World, polyline: FloatArray, config: RouteConfig, start_s: float = 0.0
) -> Trajectory:
    """Time a route and sample ground-truth poses T_world_base at ``config.rate_hz``."""
    if world.floor_z is None:
        raise DataError("this world has no floor height: routes need a procedural world")
    path = _smooth(np.asarray(polyline, dtype=float))
    keep = np.r_[True, np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-6]
    path = path[keep]
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(step)]
    heading = np.unwrap(np.arctan2(np.diff(path[:, 1]), np.diff(path[:, 0])))
    heading = np.r_[heading, heading[-1]]
    turn = np.abs(np.gradient(heading, s, edge_order=1))
    radius = 1.0 / np.maximum(turn, 1e-9)
    slow, fast = config.speed_m_s
    speed = slow + (fast - slow) * np.clip(radius / config.turn_slowdown_m - 1.0, 0.0, 1.0)
    # Sharp turns are taken slowly enough for the yaw-rate limit (a dead end's U-turn almost on
    # the spot), and speed changes respect the acceleration limit, from and to a standstill.
    speed = np.minimum(speed, config.max_yaw_rate_rad_s * radius)
    speed[0] = speed[-1] = 0.0
    two_a_ds = 2.0 * config.max_accel_m_s2 * step
    for i in range(1, len(speed)):
        speed[i] = min(speed[i], np.sqrt(speed[i - 1] ** 2 + two_a_ds[i - 1]))
    for i in range(len(speed) - 2, -1, -1):
        speed[i] = min(speed[i], np.sqrt(speed[i + 1] ** 2 + two_a_ds[i]))
    # Time per path step: long enough to cover it at its mean speed and to turn its heading change.
    mean = np.maximum(0.5 * (speed[:-1] + speed[1:]), 1e-9)
    dt = np.maximum(step / mean, np.abs(np.diff(heading)) / config.max_yaw_rate_rad_s)
    t = np.r_[0.0, np.cumsum(dt)]
    stamps = np.arange(0.0, t[-1], 1.0 / config.rate_hz)
    xy = np.stack([np.interp(stamps, t, path[:, 0]), np.interp(stamps, t, path[:, 1])], axis=1)
    yaw = np.interp(stamps, t, heading)
    z = world.floor_z(xy) + config.sensor_height_m
    ahead = world.floor_z(xy + 0.5 * np.stack([np.cos(yaw), np.sin(yaw)], axis=1))
    pitch = -np.arctan2(ahead - (z - config.sensor_height_m), 0.5)
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    poses[:, 0, :3] = np.stack([cy * cp, -sy, cy * sp], axis=1)
    poses[:, 1, :3] = np.stack([sy * cp, cy, sy * sp], axis=1)
    poses[:, 2, :3] = np.stack([-sp, np.zeros_like(sp), cp], axis=1)
    poses[:, :3, 3] = np.c_[xy, z]
    return Trajectory(stamps + start_s, poses)
