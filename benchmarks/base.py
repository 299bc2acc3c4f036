"""Base-station benchmark: update latency as the graph grows, incremental path against LAMP's re-solve.

LAMP's base station re-solved the whole graph (GNC over everything, plus full marginals) and rebuilt
the whole point-cloud map after every robot update. ``BaseStationLamp`` merges the robots'
incremental graphs, solves warm when a loop closure arrives (PCM, then LM from its estimate with
GNC's tests standing in for GNC; a full solve that judges held closures again every
``gnc_period_s``) and re-renders only the map nodes that moved. This script measures both on
the same graphs, in the same process.

Synthetic data, made here (ray casting is far too slow at 50k nodes): N robots drive random walks
through one grid of corridors (a junction every 20 m, 12 x 12 junctions, 4 m wide, 3 m high), all
starting side by side at the same gate, so they revisit places and meet each other. A node every
metre; robots drive at 2 m/s, so one second of mission brings 2 nodes per robot. Each robot builds
its own ``PoseGraph`` as a robot would and sends ``graph.diff(version)``:

* odometry edges: the true relative pose perturbed by noise drawn from its covariance, a 6x6 in
  GTSAM order (rotation first) from ``pose_covariance``, yaw and lateral translation correlated,
  scaled per 20 m stretch (0.7x to 3x: featureless stretches drift more). The robot's node
  estimates are its dead reckoning: a few metres off after 6 km.
* a fiducial-gate PRIOR on each robot's first node (the true pose, 3 cm and 0.3 deg of noise).
* loop closures: every 12 m of travel a robot looks for an earlier node (its own, at least 40 m
  back, or any other robot's) within 2.5 m; half of them are found and become a closure with a
  GICP-like covariance (3 cm, 0.2 deg). 2 % of the attempts give a false closure instead: a place
  15 to 40 m away that looks the same (identity up to a multiple of 90 deg of yaw, with the same
  confident covariance). Closures within a robot travel in its own increments; closures between
  robots come as a GraphUpdate with no nodes from a loop-closure sender (LAMP's loop-closure node),
  since the base station's own search is off (below).
* artifacts: 24 objects along the corridors; a robot passing within 3 m makes a new landmark and
  two LANDMARK sightings (3-vector in the pose frame, 10 cm, source ``artifact:<class>``).
* a keyed scan per node: 1500 float32 points on the corridor's walls, floor and ceiling within 15 m
  along it (denser near the node), in the node's frame: one of 32 templates made in the corridor's
  frame with 1.5 cm of noise, moved into the node's frame (the node sways and turns in the
  corridor). Side openings at junctions are not modelled.

The base station runs with its loop-closure search off (``search_radius_m`` 1 mm, ``descriptors``
None): this measures merging, solving and mapping, not GICP. Its ``gnc_period_s`` is set out of
reach so that every closure solve is an incremental warm one; the full solve it runs every 60 s of
mission is timed on its own (``solve(full=True)``). The history up to each size arrives in one
update per robot and is not measured: its keyed scans are stored without GICP preparation (the base
keeps only the last 400 prepared anyway) and enter the map once, after the history is solved (and
solved once more, to let LM finish converging from dead reckoning). Every measured update does all
of the base's work.

At each size, 24 updates of one second each are measured, ending at that size: 22 without a loop
closure (merge, keyed scans, map insert) and 2 with one (every 12 s, past ``min_solve_gap_s``), which
trigger a solve; the solve is split into the robust back-end (warm PCM + LM), the base's bookkeeping
around it, and the map update. Then the LAMP-style update on the same graph: ``robust_optimize``
mode ``gnc`` (LAMP 2.0) from scratch (chordal start over odometry and priors) and warm (from the
base's estimate, a lower bound), and ``render_full`` of every keyed scan. Marginals are left out, so
the baseline is a lower bound. Where a LAMP-style update is predicted (from the last two sizes) to
take more than 2 minutes it is not measured, and the output says so.

Times are CPU seconds of this process, so that other jobs on the machine skew them less; GTSAM and
numpy run single-threaded here. Nothing is asserted.

Run: .venv/bin/python benchmarks/base.py [--quick] [--robots 4,8] [--sizes 1000,5000,20000,50000]
(--quick: 1k and 5k nodes, 4 robots). The tables are printed after each robot count.
"""

from __future__ import annotations

import gc
import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TypeVar, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

import openlamp.nodes.solve as solve_module
from common import console, table
from openlamp.backend.robust import RobustConfig, RobustResult, robust_optimize
from openlamp.backend.solvers import SolverConfig
from openlamp.core.geometry import FloatArray, pose_from_matrix
from openlamp.core.graph import Edge, EdgeKind, IncrementalGraph, PoseGraph
from openlamp.core.keys import Robot, key_prefix
from openlamp.core.messages import GraphUpdate
from openlamp.core.noise import information_from_covariance, isotropic_covariance, pose_covariance
from openlamp.loop_closure.search import CandidateSearch, SearchConfig
from openlamp.loop_closure.store import ScanStore
from openlamp.loop_closure.verify import GicpConfig, PreparedScan, prepare_scan
from openlamp.mapping.voxel_map import MapUpdate, VoxelMap, VoxelMapConfig, render_full
from openlamp.nodes.base_station import BaseStationLamp
from openlamp.nodes.config import BaseConfig

CLOCK = time.process_time
Out = TypeVar("Out")
ROBOT_NAMES = ("alpha", "bravo", "charlie", "delta", "echo", "foxtrot", "golf", "hotel")
# The world: a square grid of corridors.
SPACING_M = 20
JUNCTIONS = 12
WIDTH_M = 4.0
HEIGHT_M = 3.0
SENSOR_HEIGHT_M = 0.6
DIRECTIONS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
# Robots and their data.
NODES_PER_SECOND = 2
POINTS_PER_SCAN = 1500
TEMPLATES = 32
REACH_M = 15.0
SCAN_NOISE_M = 0.015
ODOMETRY_SCALES = np.array([0.7, 1.0, 1.5, 3.0])
ODOMETRY_SCALE_SHARE = np.array([0.3, 0.5, 0.15, 0.05])
ATTEMPT_EVERY = 12
CLOSURE_RADIUS_M = 2.5
DETECTED = 0.5
FALSE_SHARE = 0.02
SKIP_RECENT = 40
ARTIFACTS = 24
ARTIFACT_RANGE_M = 3.0
ARTIFACT_CLASSES = ("backpack", "survivor", "drill", "fire_extinguisher", "phone", "helmet", "rope")
# The measurement.
WINDOW_S = 24
CLOSURE_EVERY_S = 12
BASELINE_LIMIT_S = 120.0
# render_full holds every point in the world frame several times over (float64 copies, keys, sort).
REBUILD_BYTES_PER_POINT = 120
LOOP_SENDER = "loop_closure"


# ---------------------------------------------------------------------------------------- timing
@dataclass
class Meter:
    """CPU seconds spent in each instrumented part of the base station since the last reset."""

    seconds: dict[str, float] = field(default_factory=dict)

    def add(self, part: str, seconds: float) -> None:
        """Add ``seconds`` to ``part``."""
        self.seconds[part] = self.seconds.get(part, 0.0) + seconds

    def reset(self) -> None:
        """Forget what was measured."""
        self.seconds.clear()


class TimedMap(VoxelMap):
    """The base's voxel map, timing ``insert`` and ``update``."""

    def __init__(self, meter: Meter, config: VoxelMapConfig) -> None:
        """Start an empty map that reports to ``meter``."""
        super().__init__(config)
        self.meter = meter
        self.last_rendered = 0
        self.defer = False
        self.pending: dict[int, tuple[str, ArrayLike]] = {}

    def insert(self, key: int, robot: str, points_base: ArrayLike, T_world_base: ArrayLike) -> int:
        """Insert a node and time it (or, with ``defer``, keep it for ``insert_pending``)."""
        if self.defer:
            self.pending[key] = (robot, points_base)
            return len(np.asarray(points_base))
        start = CLOCK()
        out = super().insert(key, robot, points_base, T_world_base)
        self.meter.add("map insert", CLOCK() - start)
        return out

    def insert_pending(self, pose_of: Callable[[int], FloatArray | None]) -> None:
        """Insert the kept nodes at their current poses."""
        pending, self.pending, self.defer = self.pending, {}, False
        for key, (robot, points) in pending.items():
            pose = pose_of(key)
            assert pose is not None
            super().insert(key, robot, points, pose)

    def update(self, poses: Mapping[int, ArrayLike], *, force: bool = False) -> MapUpdate:
        """Move nodes and time it."""
        start = CLOCK()
        out = super().update(poses, force=force)
        self.meter.add("map update", CLOCK() - start)
        self.last_rendered = out.rendered
        return out


class TimedStore(ScanStore):
    """The base's keyed-scan store, timing ``add``; ``defer`` stores a scan without preparing it."""

    def __init__(self, meter: Meter, gicp: GicpConfig, prepared_cache: int) -> None:
        """Start an empty store that reports to ``meter``."""
        super().__init__(gicp, prepared_cache)
        self.meter = meter
        self.defer = False
        self._placeholder: PreparedScan | None = None

    def add(self, key: int, points: FloatArray) -> PreparedScan:
        """Store a scan (prepared for GICP unless deferred) and time it."""
        start = CLOCK()
        if self.defer:
            # The bulk history only: the base keeps the last ``prepared_cache`` prepared scans and
            # prepares others again on demand (``prepared``), so storing the points is its end state.
            if key in self:
                return super().add(key, points)  # raises as the store does
            self._points[key] = np.asarray(points, dtype=np.float32)
            if self._placeholder is None:
                self._placeholder = prepare_scan(np.asarray(points, dtype=np.float64), self.gicp)
            out = self._placeholder
        else:
            out = super().add(key, points)
        self.meter.add("scan store", CLOCK() - start)
        return out

    def points_bytes(self) -> int:
        """Bytes of the stored float32 points."""
        return sum(int(self.points(key).nbytes) for key in self.keys())


class TimedSearch(CandidateSearch):
    """The base's candidate search, timing ``update_positions`` (called by every solve)."""

    def __init__(self, meter: Meter, config: SearchConfig) -> None:
        """Start an empty index that reports to ``meter``."""
        super().__init__(config)
        self.meter = meter

    def update_positions(self, positions: Mapping[int, ArrayLike]) -> None:
        """Move nodes and time it."""
        start = CLOCK()
        super().update_positions(positions)
        self.meter.add("search update", CLOCK() - start)


class TimedBase(BaseStationLamp):
    """``BaseStationLamp`` with its map, scan store and search timed, and its solves timed."""

    def __init__(self, config: BaseConfig, meter: Meter) -> None:
        """Build the base and swap in the timed parts (before anything arrives)."""
        super().__init__(config)
        self.meter = meter
        self.scans = self.timed_scans = TimedStore(meter, self.config.gicp, self.config.prepared_cache)
        self._map = self.timed_map = TimedMap(meter, self.config.map)
        self.search = TimedSearch(meter, self.config.search)

    def solve(self, full: bool | None = None) -> dict[int, FloatArray]:
        """Solve and publish the map, as LAMP does after every solve; time both (and the map update alone)."""
        start = CLOCK()
        out = super().solve(full)
        self.map  # noqa: B018 -- reading the map brings it up to the solve's poses
        self.meter.add("solve", CLOCK() - start)
        return out


@contextmanager
def timed_robust(meter: Meter) -> Iterator[None]:
    """Time the robust back-end's share of the base's solves (``robust_optimize`` as the base calls it)."""
    # The base solves through nodes.solve, which calls the name it imported: that is the one to wrap.
    names = vars(solve_module)
    original = names["robust_optimize"]

    def wrapped(
        graph: PoseGraph, config: RobustConfig | None = None, progress: Any = None, **options: Any
    ) -> RobustResult:
        """``robust_optimize``, timed."""
        start = CLOCK()
        out: RobustResult = original(graph, config, progress, **options)
        meter.add("robust", CLOCK() - start)
        return out

    names["robust_optimize"] = wrapped
    try:
        yield
    finally:
        names["robust_optimize"] = original


# ------------------------------------------------------------------------------------ the world
def _yaw(angle: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotations about z, shape (n, 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((angle.size, 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1], out[:, 2, 2] = c, -s, s, c, 1.0
    return out


def _ar1(n: int, keep: float, sigma: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """A smooth random sequence: x_k = keep * x_(k-1) + N(0, sigma)."""
    out = np.empty(n)
    noise = rng.normal(0.0, sigma, n)
    value = 0.0
    for k in range(n):
        value = keep * value + noise[k]
        out[k] = value
    return out


def grid_walk(n: int, rng: np.random.Generator) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Corridor centre points one metre apart from the gate, and the direction index at each."""
    junction = np.array([0, JUNCTIONS // 2])
    direction = 0
    centres: list[NDArray[np.int64]] = []
    directions: list[int] = []
    while len(centres) < n:
        for step in range(SPACING_M):
            centres.append(junction * SPACING_M + step * DIRECTIONS[direction])
            directions.append(direction)
        junction = junction + DIRECTIONS[direction]
        options = [
            d
            for d in range(4)
            if d != (direction + 2) % 4
            and np.all((junction + DIRECTIONS[d] >= 0) & (junction + DIRECTIONS[d] < JUNCTIONS))
        ]
        # Robots like going straight on; a turn back happens only in a corner.
        weights = np.array([2.0 if d == direction else 1.0 for d in options])
        direction = int(rng.choice(options, p=weights / weights.sum()))
    return np.array(centres[:n], dtype=np.float64), np.array(directions[:n], dtype=np.int64)


def corridor_templates(rng: np.random.Generator) -> list[NDArray[np.float64]]:
    """Keyed-scan templates in a corridor's frame (x along it, y to the left, z up from the floor)."""
    out = []
    for _ in range(TEMPLATES):
        # Lidar returns are denser near the sensor.
        along = np.clip(rng.normal(0.0, REACH_M / 2.5, POINTS_PER_SCAN), -REACH_M, REACH_M)
        surface = rng.choice(4, POINTS_PER_SCAN, p=[0.3, 0.3, 0.25, 0.15])  # left, right, floor, ceiling
        lateral = rng.uniform(-WIDTH_M / 2, WIDTH_M / 2, POINTS_PER_SCAN)
        up = rng.uniform(0.0, HEIGHT_M, POINTS_PER_SCAN)
        y = np.select([surface == 0, surface == 1], [WIDTH_M / 2, -WIDTH_M / 2], lateral)
        z = np.select([surface == 2, surface == 3], [0.0, HEIGHT_M], up)
        # The sensor's noise is baked into each template: a node only moves one into its frame.
        out.append(np.stack([along, y, z], axis=1) + rng.normal(0.0, SCAN_NOISE_M, (POINTS_PER_SCAN, 3)))
    return out


@dataclass
class Closure:
    """A loop closure from node ``other`` to node ``key`` (measurement T_other_key)."""

    key: int
    other: int
    measurement: FloatArray
    false: bool


@dataclass
class Sighting:
    """An artifact seen from a pose node: the robot's landmark index, the point in the pose frame."""

    landmark: int
    local: FloatArray
    label: str


@dataclass
class Noise:
    """Covariances (GTSAM order) and information matrices shared by every robot."""

    odometry_chol: list[FloatArray]
    odometry_info: list[FloatArray]
    closure_chol: FloatArray
    closure_info: FloatArray
    prior_chol: FloatArray
    prior_info: FloatArray
    sighting_sigma: float
    sighting_info: FloatArray


def make_noise() -> Noise:
    """The covariances of odometry per metre, of a registration, of the gate and of a sighting."""
    # Lidar-inertial odometry per metre: heading drifts most, and a heading error shows up as a
    # lateral one, so yaw and lateral translation are correlated.
    base = pose_covariance(3, [0.0003, 0.0003, 0.0004], [0.01, 0.005, 0.005])
    yaw, lateral = 2, 4
    base[yaw, lateral] = base[lateral, yaw] = 0.5 * math.sqrt(base[yaw, yaw] * base[lateral, lateral])
    odometry = [base * scale for scale in ODOMETRY_SCALES]
    closure = pose_covariance(3, math.radians(0.2), 0.03)
    prior = pose_covariance(3, math.radians(0.3), 0.03)
    sigma = 0.1
    return Noise(
        [np.asarray(np.linalg.cholesky(c), dtype=np.float64) for c in odometry],
        [information_from_covariance(c) for c in odometry],
        np.asarray(np.linalg.cholesky(closure), dtype=np.float64),
        information_from_covariance(closure),
        np.asarray(np.linalg.cholesky(prior), dtype=np.float64),
        information_from_covariance(prior),
        sigma,
        information_from_covariance(isotropic_covariance(3, sigma)),
    )


def _skew(w: FloatArray) -> FloatArray:
    """Skew-symmetric matrices of vectors (n, 3)."""
    out = np.zeros((w.shape[0], 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return out


def se3_exp(xi: FloatArray) -> FloatArray:
    """Exp of tangent vectors (n, 6) in GTSAM order [rotation, translation]: transforms (n, 4, 4)."""
    omega, v = xi[:, :3], xi[:, 3:]
    theta = np.linalg.norm(omega, axis=1)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    # Rodrigues' coefficients, with their series where the closed forms cancel.
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    c = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    w = _skew(omega)
    w2 = w @ w
    eye = np.eye(3)[None]
    out = np.tile(np.eye(4), (xi.shape[0], 1, 1))
    out[:, :3, :3] = eye + a[:, None, None] * w + b[:, None, None] * w2
    V = eye + b[:, None, None] * w + c[:, None, None] * w2
    out[:, :3, 3] = np.einsum("nab,nb->na", V, v)
    return out


def inverse(T: FloatArray) -> FloatArray:
    """Inverses of transforms (n, 4, 4)."""
    out = np.tile(np.eye(4), (T.shape[0], 1, 1))
    rt = np.transpose(T[:, :3, :3], (0, 2, 1))
    out[:, :3, :3] = rt
    out[:, :3, 3] = -np.einsum("nab,nb->na", rt, T[:, :3, 3])
    return out


def perturb(T: FloatArray, chol: FloatArray, rng: np.random.Generator) -> FloatArray:
    """Poses (n, 4, 4) times Exp of noise drawn from the covariance of Cholesky factor ``chol``."""
    xi = rng.standard_normal((T.shape[0], 6)) @ chol.T
    out: FloatArray = T @ se3_exp(xi)
    return out


class SyntheticRobot:
    """One robot's true trajectory, its measurements, and the PoseGraph it builds and sends."""

    def __init__(
        self, robot: Robot, n: int, start_lateral: float, noise: Noise, rng: np.random.Generator
    ) -> None:
        """Drive ``n`` nodes from the gate and make every measurement of them."""
        self.robot, self.n, self.noise, self.rng = robot, n, noise, rng
        centres, directions = grid_walk(n, rng)
        heading = np.arctan2(DIRECTIONS[directions, 1], DIRECTIONS[directions, 0]).astype(float)
        left = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
        lateral = np.clip(start_lateral + _ar1(n, 0.97, 0.06, rng), -1.2, 1.2)
        sway = _ar1(n, 0.9, 0.02, rng)
        tilt = np.stack([rng.normal(0.0, 0.01, n), rng.normal(0.0, 0.01, n), np.zeros(n)], axis=1)
        self.true = np.tile(np.eye(4), (n, 1, 1))
        self.true[:, :3, :3] = (
            _yaw(heading + sway) @ se3_exp(np.concatenate([tilt, np.zeros((n, 3))], axis=1))[:, :3, :3]
        )
        self.true[:, :2, 3] = centres + lateral[:, None] * left
        self.true[:, 2, 3] = SENSOR_HEIGHT_M + _ar1(n, 0.95, 0.005, rng)
        # The corridor's own frame at each node, on the floor: where the scan templates live.
        self.corridor = np.tile(np.eye(4), (n, 1, 1))
        self.corridor[:, :3, :3] = _yaw(heading)
        self.corridor[:, :2, 3] = centres
        self.stamps = np.arange(n) / NODES_PER_SECOND
        # Odometry, one noise level per 20 m stretch.
        self.level = np.repeat(
            rng.choice(len(ODOMETRY_SCALES), n // SPACING_M + 1, p=ODOMETRY_SCALE_SHARE), SPACING_M
        )[:n]
        relative = inverse(self.true[:-1]) @ self.true[1:]
        self.odometry = np.tile(np.eye(4), (n, 1, 1))
        for level, chol in enumerate(noise.odometry_chol):
            rows = np.flatnonzero(self.level[1:] == level) + 1
            self.odometry[rows] = perturb(relative[rows - 1], chol, rng)
        self.prior = perturb(self.true[:1], noise.prior_chol, rng)[0]
        self.estimate = np.empty_like(self.true)
        self.estimate[0] = self.prior
        for k in range(1, n):
            self.estimate[k] = self.estimate[k - 1] @ self.odometry[k]
        self.closures: dict[int, list[Closure]] = {}
        self.sightings: dict[int, list[Sighting]] = {}
        self.graph = PoseGraph()
        self.sent_version = 0
        self.added = 0

    def key(self, k: int) -> int:
        """The key of node ``k``."""
        return self.robot.pose_key(k)

    def see_artifacts(self, artifacts: FloatArray, labels: list[str]) -> None:
        """Sightings of the artifacts within range: a new landmark per pass, seen from two nodes."""
        last = np.full(len(artifacts), -(10**9))
        landmarks = 0
        distance = np.linalg.norm(self.true[:, None, :3, 3] - artifacts[None], axis=2)
        for k, a in zip(*np.nonzero(distance < ARTIFACT_RANGE_M), strict=True):
            if k - last[a] < 30:
                continue
            last[a] = k
            for j in (k, k + 1):
                if j >= self.n:
                    continue
                local = self.true[j, :3, :3].T @ (artifacts[a] - self.true[j, :3, 3])
                local = local + self.rng.normal(0.0, self.noise.sighting_sigma, 3)
                self.sightings.setdefault(int(j), []).append(Sighting(landmarks, local, labels[a]))
            landmarks += 1

    def advance(
        self, upto: int, scans: list[NDArray[np.float64]]
    ) -> tuple[GraphUpdate, list[tuple[int, float, NDArray[np.float32]]]]:
        """Add nodes up to ``upto`` to the robot's graph; return the update to send and the keyed scans."""
        graph, noise = self.graph, self.noise
        out_scans = []
        for k in range(self.added, min(upto, self.n)):
            key, stamp = self.key(k), float(self.stamps[k])
            graph.add_node(key, pose_from_matrix(self.estimate[k]), stamp)
            if k == 0:
                graph.add_edge(
                    Edge(
                        EdgeKind.PRIOR,
                        (key,),
                        pose_from_matrix(self.prior),
                        noise.prior_info,
                        0,
                        stamp,
                        "fiducial",
                    )
                )
            else:
                graph.add_edge(
                    Edge(
                        EdgeKind.ODOMETRY,
                        (self.key(k - 1), key),
                        pose_from_matrix(self.odometry[k]),
                        noise.odometry_info[self.level[k]],
                        0,
                        stamp,
                        "fusion",
                    )
                )
            for sighting in self.sightings.get(k, []):
                landmark = self.robot.landmark_key(sighting.landmark)
                if landmark not in graph:
                    T = self.estimate[k]
                    graph.add_node(landmark, T[:3, :3] @ sighting.local + T[:3, 3], stamp)
                graph.add_edge(
                    Edge(
                        EdgeKind.LANDMARK,
                        (key, landmark),
                        sighting.local,
                        noise.sighting_info,
                        0,
                        stamp,
                        f"artifact:{sighting.label}",
                    )
                )
            for closure in self.closures.get(k, []):
                self.add_closure(closure, stamp)
            out_scans.append((key, stamp, self.scan(k, scans)))
        self.added = max(self.added, min(upto, self.n))
        return self.send(), out_scans

    def add_closure(self, closure: Closure, stamp: float) -> None:
        """Add a loop closure within this robot to its graph."""
        keys = (closure.other, closure.key)
        self.graph.add_edge(
            Edge(
                EdgeKind.LOOP_CLOSURE,
                keys,
                pose_from_matrix(closure.measurement),
                self.noise.closure_info,
                self.graph.next_parallel_index(EdgeKind.LOOP_CLOSURE, keys),
                stamp,
                "radius",
            )
        )

    def send(self) -> GraphUpdate:
        """What the graph gained since the last update sent (``PoseGraph.diff``, as the robot node sends)."""
        increment = self.graph.diff(self.sent_version)
        self.sent_version = increment.version
        stamp = float(self.stamps[self.added - 1]) if self.added else 0.0
        return GraphUpdate(self.robot.name, stamp, increment)

    def scan(self, k: int, templates: list[NDArray[np.float64]]) -> NDArray[np.float32]:
        """The keyed scan of node ``k``: a template in the corridor's frame, moved into the node's frame."""
        M = inverse(self.true[k][None])[0] @ self.corridor[k]
        template = templates[int(self.rng.integers(len(templates)))]
        points = template @ M[:3, :3].T + M[:3, 3]
        return np.asarray(points, dtype=np.float32)


class Mission:
    """All robots of one run, the loop closures between them, and the loop-closure sender."""

    def __init__(self, robots: int, nodes_per_robot: int, seed: int) -> None:
        """Make every robot's data and the loop closures of the whole mission."""
        self.rng = np.random.default_rng(seed)
        self.noise = make_noise()
        self.templates = corridor_templates(self.rng)
        self.robots = [
            SyntheticRobot(
                Robot(name, name[0], name[0].upper()),
                nodes_per_robot,
                (i - (robots - 1) / 2) * 0.5,  # side by side at the gate
                self.noise,
                self.rng,
            )
            for i, name in enumerate(ROBOT_NAMES[:robots])
        ]
        self.n = nodes_per_robot
        positions = np.concatenate([r.true[:, :2, 3] for r in self.robots])
        self.tree = cKDTree(positions)
        self.inter: dict[tuple[int, int], list[Closure]] = {}
        self.false: set[tuple[int, int]] = set()
        """Keys (older, newer) of the false loop closures."""
        artifacts, labels = self._artifacts()
        for robot in self.robots:
            robot.see_artifacts(artifacts, labels)
        self._closures()
        self.sender_version = 0
        self.sender_pending: list[Closure] = []
        self.forced: Counter[str] = Counter()

    def _artifacts(self) -> tuple[FloatArray, list[str]]:
        """Artifacts at random places along the corridors, against a wall."""
        spots = []
        for _ in range(ARTIFACTS):
            along = int(self.rng.integers(0, 2))
            fixed = self.rng.integers(0, JUNCTIONS) * SPACING_M
            where = self.rng.uniform(0, (JUNCTIONS - 1) * SPACING_M)
            side = self.rng.choice([-1.6, 1.6])
            xy = [where, fixed + side] if along == 0 else [fixed + side, where]
            spots.append([*xy, 0.3])
        labels = [ARTIFACT_CLASSES[i % len(ARTIFACT_CLASSES)] for i in range(ARTIFACTS)]
        return np.array(spots), labels

    def _closures(self) -> None:
        """Loop closures of the whole mission, true and false, within and between robots."""
        n, rng = self.n, self.rng
        for r in range(len(self.robots)):
            for k in range((7 * r) % ATTEMPT_EVERY + 1, n, ATTEMPT_EVERY):
                me = r * n + k
                if rng.random() < FALSE_SHARE:
                    self._false_closure(r, k, me)
                    continue
                if rng.random() >= DETECTED:
                    continue
                near = [
                    g
                    for g in self.tree.query_ball_point(self.tree.data[me], CLOSURE_RADIUS_M)
                    if self._earlier(r, k, g)
                ]
                if not near:
                    continue
                other = min(near, key=lambda g: float(np.linalg.norm(self.tree.data[g] - self.tree.data[me])))
                self._add(r, k, other, self._true_measurement(r, k, other), False)

    def _earlier(self, r: int, k: int, g: int) -> bool:
        """Whether global node ``g`` was made before node ``k`` of robot ``r`` (and is not its neighbour)."""
        o, j = divmod(g, self.n)
        return j < k - SKIP_RECENT if o == r else j < k

    def _true_measurement(self, r: int, k: int, g: int) -> FloatArray:
        """The relative pose of two nodes as a registration measures it."""
        o, j = divmod(g, self.n)
        relative = inverse(self.robots[o].true[j][None]) @ self.robots[r].true[k][None]
        out: FloatArray = perturb(relative, self.noise.closure_chol, self.rng)[0]
        return out

    def _false_closure(self, r: int, k: int, me: int) -> None:
        """A place 15-40 m away that looks like this one: the closure claims they are the same place."""
        far = [
            g
            for g in self.tree.query_ball_point(self.tree.data[me], 40.0)
            if self._earlier(r, k, g) and np.linalg.norm(self.tree.data[g] - self.tree.data[me]) > 15.0
        ]
        if not far:
            return
        other = int(far[int(self.rng.integers(len(far)))])
        looks = np.eye(4)
        looks[:3, :3] = _yaw(np.array([np.pi / 2 * int(self.rng.integers(4))]))[0]
        self._add(r, k, other, perturb(looks[None], self.noise.closure_chol, self.rng)[0], True)

    def _add(self, r: int, k: int, g: int, measurement: FloatArray, false: bool) -> None:
        """File a closure of node ``k`` of robot ``r`` to global node ``g`` (within a robot or between)."""
        o, j = divmod(g, self.n)
        closure = Closure(self.robots[r].key(k), self.robots[o].key(j), measurement, false)
        if false:
            self.false.add((closure.other, closure.key))
        if o == r:
            self.robots[r].closures.setdefault(k, []).append(closure)
        else:
            self.inter.setdefault((r, k), []).append(closure)

    # --------------------------------------------------------------------------------- sending
    def feed(self, base: BaseStationLamp, upto: int) -> float:
        """Send every robot's nodes up to ``upto`` with their closures and scans; return the last stamp."""
        updates = []
        for r, robot in enumerate(self.robots):
            start = robot.added
            update, scans = robot.advance(upto, self.templates)
            updates.append(update)
            for key, stamp, points in scans:
                # float32, as a PointCloud2 carries them (``handle_scan`` takes any float array).
                base.handle_scan(robot.robot.name, key, stamp, cast(FloatArray, points))
            for k in range(start, robot.added):
                self.sender_pending.extend(self.inter.get((r, k), []))
        for update in updates:
            if len(update.increment):
                base.handle(update)
        stamp = max(float(r.stamps[r.added - 1]) for r in self.robots)
        self.flush(base, stamp)
        return stamp

    def flush(self, base: BaseStationLamp, stamp: float) -> None:
        """Send the waiting closures between robots as one update of the loop-closure sender."""
        if not self.sender_pending:
            return
        edges = []
        seen: Counter[tuple[int, int]] = Counter()
        for closure in self.sender_pending:
            keys = (closure.other, closure.key)
            edges.append(
                Edge(
                    EdgeKind.LOOP_CLOSURE,
                    keys,
                    pose_from_matrix(closure.measurement),
                    self.noise.closure_info,
                    base.graph.next_parallel_index(EdgeKind.LOOP_CLOSURE, keys) + seen[keys],
                    stamp,
                    "radius",
                )
            )
            seen[keys] += 1
        self.sender_pending = []
        increment = IncrementalGraph(self.sender_version, self.sender_version + 1, (), tuple(edges))
        self.sender_version += 1
        base.handle(GraphUpdate(LOOP_SENDER, stamp, increment))

    def force_closure(self) -> None:
        """Queue one true closure for the newest node of some robot: within it, between robots, or short."""
        order = self.rng.permutation(len(self.robots))
        for inter in (False, True):
            for r in order:
                robot = self.robots[r]
                k = robot.added  # the node the next update brings
                me = r * self.n + k
                near = [
                    g
                    for g in self.tree.query_ball_point(self.tree.data[me], CLOSURE_RADIUS_M)
                    if self._earlier(r, k, g)
                    and (divmod(g, self.n)[0] != r) == inter
                    and divmod(g, self.n)[1] < self.robots[divmod(g, self.n)[0]].added
                ]
                if near:
                    self._forced(r, k, int(near[0]), "between robots" if inter else "within a robot")
                    return
        # Nobody is on known ground: a short loop, 40 nodes back on the first robot.
        r = int(order[0])
        k = self.robots[r].added
        self._forced(r, k, r * self.n + k - SKIP_RECENT - 1, "short loop")

    def _forced(self, r: int, k: int, g: int, kind: str) -> None:
        """Make node ``k`` of robot ``r`` carry one true closure to global node ``g`` (and nothing else)."""
        o, j = divmod(g, self.n)
        closure = Closure(
            self.robots[r].key(k), self.robots[o].key(j), self._true_measurement(r, k, g), False
        )
        if o == r:
            self.robots[r].closures[k] = [closure]
        else:
            self.inter[(r, k)] = [closure]
        self.forced[kind] += 1

    def clear_closures_of_next(self) -> None:
        """Drop the natural closures of the nodes the next update brings (it is an update without one)."""
        for r, robot in enumerate(self.robots):
            for k in range(robot.added, robot.added + NODES_PER_SECOND):
                robot.closures.pop(k, None)
                self.inter.pop((r, k), None)


# ------------------------------------------------------------------------------- measurement
@dataclass
class Sample:
    """One measured base update."""

    total: float
    parts: dict[str, float]
    solved: bool
    rendered: int


@dataclass
class SizeResult:
    """Everything measured at one graph size."""

    nodes: int
    robots: int
    edges: int
    closures: int
    false: int
    quiet: list[Sample]
    closing: list[Sample]
    full_solve: float
    full_map: float
    cold: float | None
    warm: float | None
    rebuild: float | None
    notes: list[str]
    verdicts: dict[str, tuple[int, int]]
    """Per solver (ours, GNC): false closures accepted, true closures rejected."""
    map_bytes: int
    store_bytes: int
    voxels: int


def measure_update(mission: Mission, base: TimedBase, now: float, closure: bool) -> Sample:
    """Send one second of every robot's data and time the base step that takes it."""
    mission.clear_closures_of_next()
    if closure:
        mission.force_closure()
    upto = mission.robots[0].added + NODES_PER_SECOND
    mission.feed(base, upto)
    base.meter.reset()
    base.timed_map.last_rendered = 0
    start = CLOCK()
    out = base.step(now)
    total = CLOCK() - start
    return Sample(
        total, dict(base.meter.seconds), out.solved, base.timed_map.last_rendered if out.solved else 0
    )


def verdicts(graph: PoseGraph, rejected: Mapping[int, str], false: set[tuple[int, int]]) -> tuple[int, int]:
    """False loop closures a solve accepted and true ones it rejected."""
    false_accepted = true_rejected = 0
    for i in graph.edge_ids(EdgeKind.LOOP_CLOSURE):
        is_false = graph.edge(i).keys in false
        false_accepted += int(is_false and i not in rejected)
        true_rejected += int(not is_false and i in rejected)
    return false_accepted, true_rejected


class Budget:
    """Skips a LAMP-style update where the last measurements predict more than ``BASELINE_LIMIT_S``."""

    def __init__(self) -> None:
        """Nothing measured yet."""
        self.seen: dict[str, list[tuple[int, float]]] = {}

    def predict(self, part: str, nodes: int) -> float:
        """Seconds ``part`` should take at ``nodes`` (0 when never measured)."""
        seen = self.seen.get(part, [])
        if not seen:
            return 0.0
        # The growth measured between the last two sizes (GNC from scratch grows faster than
        # linearly: more nodes, more iterations), at least linear.
        exponent = 1.3
        if len(seen) >= 2 and seen[-1][0] > seen[-2][0]:
            (n0, s0), (n1, s1) = seen[-2], seen[-1]
            exponent = min(max(math.log(s1 / s0) / math.log(n1 / n0), 1.0), 2.5)
        return float(seen[-1][1] * (nodes / seen[-1][0]) ** exponent)

    def allows(self, solve: str, nodes: int, notes: list[str]) -> bool:
        """Whether ``solve`` may run at ``nodes``: it and the map rebuild make one LAMP-style update."""
        predicted = self.predict(solve, nodes) + self.predict("render_full", nodes)
        if predicted > BASELINE_LIMIT_S:
            notes.append(f"{solve} not measured: the LAMP-style update would take ~{predicted:.0f} s")
            return False
        return True

    def record(self, part: str, nodes: int, seconds: float) -> None:
        """Remember a measurement for the next prediction."""
        self.seen.setdefault(part, []).append((nodes, max(seconds, 1e-6)))


def lamp_style(
    base: BaseStationLamp, budget: Budget, false: set[tuple[int, int]], result: dict[str, Any]
) -> None:
    """LAMP's update on the base's graph: GNC over everything (from scratch and warm), the map rebuilt."""
    graph, nodes, notes = base.graph, len(base.graph), result["notes"]
    if budget.allows("GNC from scratch", nodes, notes):
        # The default solver starts GNC from a chordal relaxation of odometry and priors.
        gnc, seconds = cpu_timed(robust_optimize, graph, RobustConfig(mode="gnc"))
        budget.record("GNC from scratch", nodes, seconds)
        result["cold"] = seconds
        result["verdicts"]["GNC"] = verdicts(graph, gnc.rejected, false)
    if budget.allows("GNC warm", nodes, notes):
        warm = RobustConfig(mode="gnc", solver=SolverConfig(init="given"))
        gnc, seconds = cpu_timed(robust_optimize, graph, warm)
        budget.record("GNC warm", nodes, seconds)
        result["warm"] = seconds
        result["verdicts"].setdefault("GNC", verdicts(graph, gnc.rejected, false))
    need = nodes * POINTS_PER_SCAN * REBUILD_BYTES_PER_POINT
    if available_memory() < need:
        notes.append(f"render_full not measured: it needs ~{need / 2**30:.0f} GiB, more than is free")
    elif budget.allows("render_full", nodes, notes):
        keys = [k for k in base.pose_keys() if k in base.scans]
        poses: dict[int, FloatArray] = {}
        for k in keys:
            pose = base.pose_or_none(k)
            assert pose is not None
            poses[k] = pose
        scans = {k: (base.robot_names[key_prefix(k)], base.scans.points(k)) for k in keys}
        _, seconds = cpu_timed(render_full, scans, poses, base.config.map)
        budget.record("render_full", nodes, seconds)
        result["rebuild"] = seconds


def available_memory() -> float:
    """Bytes of memory the system can still give (infinite where /proc/meminfo is not there)."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return math.inf


def cpu_timed(fn: Callable[..., Out], *args: Any) -> tuple[Out, float]:
    """Return ``fn(*args)`` and the CPU seconds this process spent on it."""
    start = CLOCK()
    out = fn(*args)
    return out, CLOCK() - start


def run_robots(robots: int, sizes: list[int], seed: int) -> list[SizeResult]:
    """Grow one base station through ``sizes`` with ``robots`` robots; measure at each size."""
    window_nodes = (WINDOW_S + 1) * NODES_PER_SECOND
    per_robot = math.ceil(max(sizes) / robots) + window_nodes + SKIP_RECENT
    start = CLOCK()
    mission = Mission(robots, per_robot, seed)
    console.print(f"  {robots} robots: data for {per_robot * robots:,} nodes made in {CLOCK() - start:.1f} s")
    meter = Meter()
    config = BaseConfig(
        search=SearchConfig(search_radius_m=1e-3, max_candidates=1),
        descriptors=None,
        gnc_period_s=1e9,
    )
    base = TimedBase(config, meter)
    results: list[SizeResult] = []
    budget = Budget()
    now = 0.0
    with timed_robust(meter):
        for size in sizes:
            start = CLOCK()
            # The history is not measured: its scans are stored without GICP preparation and enter
            # the map once, at their solved poses (instead of at dead reckoning, then re-rendered).
            base.timed_scans.defer = base.timed_map.defer = True
            # The measured updates bring the graph from ``size`` minus the window's nodes to ``size``.
            history = max(math.ceil(size / robots) - WINDOW_S * NODES_PER_SECOND, SKIP_RECENT + 2)
            now = mission.feed(base, max(history, mission.robots[0].added)) + 1.0
            base.step(now)
            # The history arrived at once, placed by dead reckoning: one more solve lets LM finish
            # converging, as a base that had solved all along would have.
            base.solve(full=False)
            base.timed_scans.defer = False
            base.timed_map.insert_pending(base.pose_or_none)
            console.print(
                f"  {robots} robots, {len(base.graph):,} nodes: history fed in {CLOCK() - start:.1f} s"
            )
            quiet: list[Sample] = []
            closing: list[Sample] = []
            for second in range(1, WINDOW_S + 1):
                sample = measure_update(mission, base, now + second, second % CLOSURE_EVERY_S == 0)
                (closing if sample.solved else quiet).append(sample)
            nodes = len(base.graph)
            meter.reset()
            _, full_total = cpu_timed(base.solve, True)
            full_map = meter.seconds.get("map update", 0.0)  # nothing to re-render: no update
            found: dict[str, Any] = {"notes": [], "verdicts": {}, "cold": None, "warm": None, "rebuild": None}
            found["verdicts"]["ours"] = verdicts(base.graph, base.rejected_edges, mission.false)
            lamp_style(base, budget, mission.false, found)
            results.append(
                SizeResult(
                    nodes,
                    robots,
                    len(base.graph.edges),
                    len(base.graph.edge_ids(EdgeKind.LOOP_CLOSURE)),
                    sum(
                        1
                        for i in base.graph.edge_ids(EdgeKind.LOOP_CLOSURE)
                        if base.graph.edge(i).keys in mission.false
                    ),
                    quiet,
                    closing,
                    full_total - full_map,
                    full_map,
                    found["cold"],
                    found["warm"],
                    found["rebuild"],
                    found["notes"],
                    found["verdicts"],
                    base.map.memory_bytes(),
                    base.timed_scans.points_bytes(),
                    len(base.map),
                )
            )
            console.print(f"  {robots} robots, {nodes:,} nodes measured ({base.describe()})")
            now += WINDOW_S + 1
    if base.counters.verified:
        console.print(f"[yellow]  the base verified {base.counters.verified} candidates of its own (GICP)[/]")
    forced = ", ".join(f"{v} {k}" for k, v in sorted(mission.forced.items()))
    console.print(f"  closures of the measured updates: {forced}")
    del base, mission
    gc.collect()
    return results


def _ms(seconds: float | None) -> str:
    """Seconds as whole milliseconds, '-' when not measured."""
    return "-" if seconds is None else f"{seconds * 1000:,.0f}"


def _median(samples: list[Sample], part: str | None = None) -> float:
    """Median CPU seconds of the samples, of one instrumented part or of the whole update."""
    values = [s.total if part is None else s.parts.get(part, 0.0) for s in samples]
    return float(np.median(values)) if values else float("nan")


def print_tables(results: list[SizeResult]) -> None:
    """Print the three tables."""
    ours, versus, memory = [], [], []
    notes: list[str] = []
    for r in results:
        quiet = _median(r.quiet)
        scans = _median(r.quiet, "scan store") + _median(r.quiet, "map insert")
        closing = _median(r.closing)
        map_update = _median(r.closing, "map update")
        solve = _median(r.closing, "solve") - map_update
        robust = _median(r.closing, "robust")
        rendered = int(np.median([s.rendered for s in r.closing])) if r.closing else 0
        ours.append(
            [
                f"{r.nodes:,}",
                str(r.robots),
                f"{r.edges:,}",
                f"{r.closures:,} ({r.false})",
                _ms(quiet),
                _ms(scans),
                _ms(closing),
                _ms(solve),
                _ms(robust),
                _ms(solve - robust),
                f"{_ms(map_update)} ({rendered:,})",
                _ms(r.full_solve),
            ]
        )
        # LAMP re-solved and rebuilt on every update: the same cost whether or not it brought a closure.
        cold = None if r.cold is None or r.rebuild is None else r.cold + r.rebuild
        warm = None if r.warm is None or r.rebuild is None else r.warm + r.rebuild
        ours_false, ours_lost = r.verdicts["ours"]
        gnc_false, gnc_lost = r.verdicts.get("GNC", (-1, -1))
        versus.append(
            [
                f"{r.nodes:,}",
                str(r.robots),
                _ms(quiet),
                _ms(closing),
                _ms(r.cold),
                _ms(r.warm),
                _ms(r.rebuild),
                _ratio(cold, closing),
                _ratio(warm, closing),
                _ratio(warm, quiet),
                _ratio(r.rebuild, map_update),
                f"{ours_false} / {gnc_false}" if gnc_false >= 0 else f"{ours_false} / -",
                f"{ours_lost} / {gnc_lost}" if gnc_lost >= 0 else f"{ours_lost} / -",
            ]
        )
        notes.extend(f"{r.nodes:,} nodes, {r.robots} robots: {note}" for note in r.notes)
        memory.append(
            [
                f"{r.nodes:,}",
                str(r.robots),
                f"{r.voxels / 1e6:.2f} M",
                f"{r.map_bytes / r.nodes / 1024:.1f} KiB",
                f"{r.store_bytes / r.nodes / 1024:.1f} KiB",
                f"{(r.map_bytes + r.store_bytes) / r.nodes * 50_000 / 2**30:.1f} GiB",
            ]
        )
    table(
        f"BaseStationLamp, one update of 1 s ({NODES_PER_SECOND} nodes per robot, {POINTS_PER_SCAN} points "
        f"per keyed scan): median of {WINDOW_S - WINDOW_S // CLOSURE_EVERY_S} updates without and "
        f"{WINDOW_S // CLOSURE_EVERY_S} with a loop closure; CPU ms",
        [
            "nodes",
            "robots",
            "edges",
            "loop closures (false)",
            "update, no closure",
            "of which keyed scans (GICP prep + map insert)",
            "update with closure",
            "solve",
            "of which robust back-end (warm)",
            "of which bookkeeping",
            "map update (nodes re-rendered)",
            "full solve (every 60 s)",
        ],
        ours,
    )
    table(
        "LAMP-style update on the same graph: GNC over everything (robust_optimize mode 'gnc'), from scratch "
        "or warm, + render_full of every keyed scan; CPU ms",
        [
            "nodes",
            "robots",
            "ours, no closure",
            "ours, with closure",
            "GNC from scratch",
            "GNC warm",
            "full map rebuild",
            "LAMP (scratch) / ours with closure",
            "LAMP (warm) / ours with closure",
            "LAMP (warm) / ours no closure",
            "rebuild / our map update",
            "false closures accepted (ours / GNC)",
            "true closures rejected (ours / GNC)",
        ],
        versus,
    )
    for note in notes:
        console.print(f"  {note}")
    table(
        "memory of the base station's map and keyed-scan store (raw float32 points; the GICP cache of "
        "400 prepared scans is bounded, not counted)",
        ["nodes", "robots", "map voxels", "map per node", "scan store per node", "both at 50 000 nodes"],
        memory,
    )


def _ratio(numerator: float | None, denominator: float) -> str:
    """A ratio to one decimal below 10, whole above; '-' when the numerator was not measured."""
    if numerator is None or not denominator > 0:
        return "-"
    value = numerator / denominator
    return f"{value:.1f}" if value < 10 else f"{value:,.0f}"


def _option(argv: list[str], name: str) -> list[int] | None:
    """The comma-separated integers after ``name`` in ``argv`` (None when it is absent)."""
    if name not in argv:
        return None
    try:
        return [int(v) for v in argv[argv.index(name) + 1].split(",")]
    except (IndexError, ValueError):
        raise SystemExit(f"{name} needs comma-separated integers, such as {name} 4,8") from None


def main(argv: list[str]) -> None:
    """Run every robot count and print the tables (after each robot count, so a long run reports)."""
    sizes = _option(argv, "--sizes") or [1_000, 5_000, 20_000, 50_000]
    robots = _option(argv, "--robots") or [4, 8]
    plan = [(4, [1_000, 5_000])] if "--quick" in argv else [(n, sizes) for n in robots]
    results: list[SizeResult] = []
    cpu, wall = CLOCK(), time.perf_counter()
    for count, chosen in plan:
        results.extend(run_robots(count, chosen, seed=count))
        print_tables(results)
    console.print(f"  run: {CLOCK() - cpu:.0f} s CPU, {time.perf_counter() - wall:.0f} s wall")


if __name__ == "__main__":
    main(sys.argv[1:])
