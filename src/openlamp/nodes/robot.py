"""RobotLamp: one robot's pose graph, fed by its data handlers (a pure state machine).

``handle(message)`` buffers a message; ``step(now)`` processes what can be processed and returns
the outputs. Odometry and IMU go into the fusion at once; everything stamped (scans, detections,
UWB, fixes, seeds) waits until the fused odometry has reached its stamp, so it can be placed
exactly on the fused trajectory. The node never sleeps, spawns, prints or touches files.

A pose node is made at a lidar scan once the fused odometry has travelled about
``node_spacing_m`` (75 % of it counts, because keyed-scan bags carry one sweep per spacing of true
travel) or turned ``node_rotation_deg``. Its keyed scan is the deskewed, filtered sweep.

Detections, UWB, fiducial and total-station messages (and the IMU at rest) go to their handlers
in ``openlamp.handlers``: each reads the node through a small read-only context and hands back
FactorData, which the node applies to its graph or counts as a rejection. The node keeps what
needs its state: the fusion, node creation, keyed scans, loop closures (radius and seeds) and when
to solve. The solve itself, with the verdicts, the kept PCM and the artifact aliases it carries
over, is the component both nodes share (``openlamp.nodes.solve.GraphSolver``). After every solve
the robot associates its landmarks again and solves the next time on the aliased graph; the graph
it sends (``StepOutput.graph``) stays the raw one, so the base station can associate across robots
with the same functions.
"""

from __future__ import annotations

import bisect
import logging
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np

from openlamp.backend.odometry_honesty import ChainCheck, OdometryHonesty
from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_from_matrix, pose_to_matrix
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import UWB_PREFIX, Robot, key_prefix
from openlamp.core.messages import (
    ArtifactDetection,
    FiducialObservation,
    Imu,
    KeyedScan,
    LoopSeed,
    Odometry,
    PointCloud,
    RobotPose,
    SensorMessage,
    TotalStationFix,
    UwbDrop,
    UwbRange,
)
from openlamp.core.noise import compose_covariance, covariance_from_information, scale_sigmas
from openlamp.errors import DataError, GraphError
from openlamp.frontend.fusion import (
    FusedIncrement,
    OdometryFusion,
    check_ready,
)
from openlamp.frontend.recent_sweeps import RecentSweeps
from openlamp.frontend.scan_filter import deskew_by_odometry, filter_scan
from openlamp.handlers.artifact_detections import ArtifactHandler
from openlamp.handlers.fiducial import FiducialHandler, check_fiducial, gate_prior
from openlamp.handlers.handler import FactorData, Handler, information
from openlamp.handlers.imu_attitude import GravityHandler, StandingStill
from openlamp.handlers.total_station import TotalStationHandler
from openlamp.handlers.uwb_beacons import UwbDropHandler, UwbRangeHandler, beacon_key
from openlamp.loop_closure.match_reference import MatchQuality
from openlamp.loop_closure.observability import translation_observability
from openlamp.loop_closure.search import CandidateSearch, View
from openlamp.loop_closure.store import ScanStore
from openlamp.mapping.artifact_table import Artifact, LandmarkEstimate, artifact_label
from openlamp.nodes.config import RobotConfig
from openlamp.nodes.odometry_calibration import OdometryCalibration
from openlamp.nodes.outputs import LoopClosureRecord, StepOutput
from openlamp.nodes.robot_context import RobotContext
from openlamp.nodes.robot_solve import OneRobot, SolveJob, SolveResult, apply_result, make_job
from openlamp.nodes.solve import GraphSolver

log = logging.getLogger(__name__)

SEED_FORWARDED = "LoopSeed: another robot's place, handed on to the base station"
"""The count (``counters.messages``) of seeds the robot hands on in ``StepOutput.seeds``."""

__all__ = [
    "SEED_FORWARDED",
    "UWB_PREFIX",
    "KeyedScan",
    "LoopClosureRecord",
    "RobotConfig",
    "RobotLamp",
    "RobotPose",
    "StepOutput",
    "beacon_key",
]


@dataclass
class _Node:
    key: int
    stamp: float
    T_odom: FloatArray  # fused odometry pose of the node
    travelled_m: float


@dataclass
class _Counters:
    rejected: Counter[str] = field(default_factory=Counter)
    messages: Counter[str] = field(default_factory=Counter)


class RobotLamp:
    """One robot's LAMP: data handlers into one pose graph, loop closures, optional on-board solve."""

    def __init__(self, robot: Robot, config: RobotConfig | None = None) -> None:
        """Start an empty graph for ``robot`` (its prefixes name its pose and landmark keys)."""
        self.robot = robot
        self.config = config or RobotConfig()
        self.graph = PoseGraph()
        self.fusion = OdometryFusion(self.config.fusion)
        self.search = CandidateSearch(self.config.search)
        self.counters = _Counters()
        self.loop_closures: list[LoopClosureRecord] = []
        self.calibration = OdometryCalibration()
        self._closure_check_of: dict[int, ChainCheck | None] = {}
        self.odometry_factors = (self.config.rotation_sigma_scale, self.config.odometry_sigma_scale)
        """The factors on the fused odometry's rotation and translation sigmas of new odometry edges."""
        self.fused: list[FusedIncrement] = []
        self._odom_stamps: list[float] = []
        self._odom_poses: list[FloatArray] = []
        self._odom_cov: list[FloatArray] = []  # covariance of the fused path since the last node
        self._pending: list[tuple[float, int, SensorMessage]] = []
        self._order = 0
        self._nodes: list[_Node] = []
        self._node_stamps: list[float] = []
        self.scans = ScanStore(self.config.gicp, self.config.prepared_cache)
        mount = self.config.T_base_lidar()
        self._T_base_lidar = None if np.array_equal(mount, np.eye(4)) else mount
        imu = self.config.R_base_imu()
        self._R_base_imu = None if np.array_equal(imu, np.eye(3)) else imu
        self._since_node_cov = np.zeros((6, 6))
        self.sweeps = RecentSweeps(self.config.keyed_scan_max_sweeps - 1)
        """The sweeps since the last node, for the next keyed scan; what the keyed scans gathered."""
        self._since_node_T = np.eye(4)
        self._travelled = 0.0
        self._fiducial: FiducialObservation | None = None
        self._T_map_odom = np.eye(4)
        self._T_map_odom_initial = np.eye(4)
        self.solver = GraphSolver(
            robot.name,
            self.config.robust,
            self.config.association,
            keep_pcm=self.config.experiments.incremental_pcm,
            failures=self.counters.rejected,
            robot_of=OneRobot(robot.name),
        )
        """The on-board solve: verdicts, kept PCM and artifact aliases carried between solves."""
        self._landmarks: dict[str, list[int]] = {}  # class -> landmark keys, in the order they came
        self._labels: dict[int, str] = {}
        self._landmark_count = 0
        self._still_ticks = 0
        self._context = RobotContext(self)
        self._gravity = GravityHandler()
        self._handlers: dict[type, Handler[Any]] = {
            ArtifactDetection: ArtifactHandler(self.config.artifact_gate_m),
            UwbDrop: UwbDropHandler(),
            UwbRange: UwbRangeHandler(),
            FiducialObservation: FiducialHandler(),
            TotalStationFix: TotalStationHandler(
                self.config.prism_offset_m, self.config.total_station_sigma_m
            ),
        }
        self._version = 0
        self._new_scans: list[KeyedScan] = []
        self._new_seeds: list[LoopSeed] = []  # seeds naming another robot's place, for the base station
        self._needs_solve = self._solve_due = False
        self._last_solve = -np.inf
        self._solve_wanted = False  # a solve is due, to be offered as a job (``inline_solve`` False)
        self._jobs = 0
        self._job_out: int | None = None  # the seq of the job whose result the robot waits for

    # ----------------------------------------------------------------- input
    def handle(self, message: SensorMessage) -> None:
        """Buffer one message of this robot (others' messages are counted and dropped)."""
        kind = type(message).__name__
        self.counters.messages[kind] += 1
        if message.robot != self.robot.name:
            self.counters.rejected[f"{kind}: robot {message.robot!r} is not {self.robot.name!r}"] += 1
            return
        if not np.isfinite(message.stamp):
            self.counters.rejected[f"{kind}: non-finite stamp"] += 1
            return
        if isinstance(message, Odometry):
            if not self.fusion.add_odometry(message):
                self.counters.rejected[f"{kind}: rejected by the fusion"] += 1
            return
        if isinstance(message, Imu):
            if self._R_base_imu is not None:  # into the base frame
                R = self._R_base_imu
                gyro, accel = R @ np.asarray(message.gyro), R @ np.asarray(message.accel)
                message = replace(message, gyro=gyro, accel=accel)
            if not self.fusion.add_imu(message):
                self.counters.rejected[f"{kind}: rejected by the fusion"] += 1
            return
        if self._odom_stamps and message.stamp < self._odom_stamps[0]:
            self.counters.rejected[f"{kind}: before the first odometry"] += 1
            return
        self._order += 1
        # A sweep waits until the fused odometry covers its last firing, not its first: its deskew
        # interpolates the odometry over the whole sweep, and clamps past the end of what is known.
        ready = float(message.stamp)
        if isinstance(message, PointCloud) and len(message.time_s):
            last = float(np.max(message.time_s))
            ready += last if np.isfinite(last) and last > 0.0 else 0.0
        bisect.insort(self._pending, (ready, self._order, message), key=lambda p: (p[0], p[1]))

    # ------------------------------------------------------------------ step
    def step(self, now: float) -> StepOutput:
        """Process everything the fused odometry has caught up with; return the outputs."""
        for increment in self.fusion.advance(now):
            self._extend(increment)
            self._still_ticks = self._still_ticks + 1 if increment.stationary else 0
            if self._nodes and increment.stationary:
                self._standing_still(increment.end)
        fused_until = self._odom_stamps[-1] if self._odom_stamps else -np.inf
        while self._pending and self._pending[0][0] <= fused_until:
            _, _, message = self._pending.pop(0)
            self._dispatch(message)
        if now == np.inf:  # the last sweeps: no odometry will come past them, deskewed as far as it goes
            last = sorted((p for p in self._pending if p[2].stamp <= fused_until), key=lambda p: p[1])
            self._pending = [p for p in self._pending if p[2].stamp > fused_until]
            for _, _, message in last:
                self._dispatch(message)
        waiting = self._solve_wanted or self._job_out is not None
        if self.config.optimize_on_board and fused_until > -np.inf and not waiting:
            due = self._solve_due and fused_until - self._last_solve >= self.config.solve_period_s
            if self._needs_solve or due:
                if self.config.inline_solve:
                    self._solve()
                else:
                    self._solve_wanted = True
                self._last_solve = fused_until
        diff = self.graph.diff(self._version)
        self._version = self.graph.version
        scans, self._new_scans = self._new_scans, []
        seeds, self._new_seeds = self._new_seeds, []
        return StepOutput(diff, scans, self.current_pose(), seeds)

    def finish(self) -> StepOutput:
        """Flush everything at the end of a mission (the streams will not go on)."""
        return self.step(np.inf)

    @property
    def travelled_m(self) -> float:
        """Metres of fused odometry so far."""
        return self._travelled

    @property
    def rejected_edges(self) -> dict[int, str]:
        """Edges the last on-board solve rejected, with the reason."""
        return self.solver.rejected_edges

    @property
    def aliases(self) -> dict[int, int]:
        """Landmark key -> canonical key of its artifact, as decided after the last solve."""
        return self.solver.aliases

    @property
    def solves(self) -> int:
        """On-board solves that succeeded."""
        return self.solver.solves

    def _extend(self, increment: FusedIncrement) -> None:
        check_ready(increment)
        if not self._odom_stamps:
            self._odom_stamps.append(increment.start)
            self._odom_poses.append(np.eye(4))
        self._odom_stamps.append(increment.end)
        self._odom_poses.append(self._odom_poses[-1] @ increment.T)
        self.fused.append(increment)
        self._since_node_cov = compose_covariance(self._since_node_cov, increment.T, increment.covariance)
        self._since_node_T = self._since_node_T @ increment.T
        self._travelled += float(np.linalg.norm(increment.T[:3, 3]))

    def odom_at(self, stamp: float) -> FloatArray:
        """The fused odometry pose T_odom_base at ``stamp`` (interpolated, clamped to the known span)."""
        if not self._odom_stamps:
            return np.eye(4)
        i = bisect.bisect_left(self._odom_stamps, stamp)
        lo, hi = max(0, i - 1), min(len(self._odom_stamps), i + 1)
        window = np.asarray(self._odom_stamps[lo:hi])
        return np.asarray(lie.interpolate(window, np.asarray(self._odom_poses[lo:hi]), np.array([stamp]))[0])

    def _dispatch(self, message: SensorMessage) -> None:
        kind = type(message).__name__
        if isinstance(message, PointCloud):
            self._on_scan(message)
        elif not self._nodes and isinstance(message, FiducialObservation):
            # The gate calibration: it puts the first node in the world frame when that node comes.
            problem = check_fiducial(message)
            if problem is None:
                self._fiducial = message
            else:
                self.counters.rejected[f"{kind}: {problem}"] += 1
        elif isinstance(message, LoopSeed):
            if self._nodes:
                self._on_seed(message)
            else:
                self.counters.rejected[f"{kind}: before the first node"] += 1
        else:
            handler = self._handlers.get(type(message))
            if handler is None:
                self.counters.rejected[f"{kind}: no handler"] += 1
                return
            self._apply(kind, handler.handle(message, self._context))

    # ----------------------------------------------------------------- nodes
    def _on_scan(self, cloud: PointCloud) -> None:
        cfg = self.config
        self.sweeps.heard(cloud)
        T_odom = self.odom_at(cloud.stamp)
        if self._nodes:
            last = self._nodes[-1]
            rel = lie.inverse(last.T_odom[None])[0] @ T_odom
            moved = float(np.linalg.norm(rel[:3, 3]))
            turned = float(np.degrees(lie.rotation_angle(rel[None])[0]))
            if moved < cfg.scan_tolerance * cfg.node_spacing_m and turned < cfg.node_rotation_deg:
                self.sweeps.keep(cloud)
                return
        try:
            parts = self._gathered(cloud, T_odom)
            points = filter_scan(np.vstack(parts) if len(parts) > 1 else parts[0], cfg.scan_filter)
        except Exception as err:  # a malformed cloud: count it, keep the robot running
            self.counters.rejected[f"PointCloud: {err}"] += 1
            return
        if len(points) < 50:
            self.counters.rejected["PointCloud: fewer than 50 points after filtering"] += 1
            return
        self.sweeps.made(len(parts), sum(len(p) for p in parts))
        self._add_node(cloud.stamp, T_odom, points)

    def _gathered(self, cloud: PointCloud, T_odom: FloatArray) -> list[FloatArray]:
        """The node's deskewed sweep, then earlier sweeps in its frame until they hold enough returns."""
        parts = [self._deskewed(cloud, T_odom)]
        returns, inverse_node = len(parts[0]), lie.inverse(T_odom[None])[0]
        if returns >= self.config.keyed_scan_returns:  # a dense lidar's sweep: nothing to gather
            self.sweeps.clear()
            return parts
        for older in self.sweeps.before(cloud.stamp):
            if returns >= self.config.keyed_scan_returns or len(parts) >= self.config.keyed_scan_max_sweeps:
                break
            try:
                T_older = self.odom_at(older.stamp)
                moved_in = inverse_node @ T_older  # the older sweep's frame in the node's
                part = self._deskewed(older, T_older) @ moved_in[:3, :3].T + moved_in[:3, 3]
            except Exception as err:  # a malformed earlier sweep: count it, gather the others
                self.counters.rejected[f"PointCloud: {err}"] += 1
                continue
            parts.append(part)
            returns += len(part)
        return parts

    def _deskewed(self, cloud: PointCloud, T_odom: FloatArray) -> FloatArray:
        """The sweep's points in the base frame at its start (``T_odom``), its motion undone by odometry."""
        return deskew_by_odometry(cloud, T_odom, self._odom_stamps, self._odom_poses, self._T_base_lidar)

    def _add_node(self, stamp: float, T_odom: FloatArray, points: FloatArray) -> None:
        key = self.robot.pose_key(len(self._nodes))
        T_map = self._T_map_odom @ T_odom
        first = not self._nodes
        if first and self._fiducial is not None:
            # The gate calibration puts the first node in the world frame: map = world.
            T_map = (
                np.asarray(self._fiducial.T_world_base)
                @ lie.inverse(self.odom_at(self._fiducial.stamp)[None])[0]
                @ T_odom
            )
            self._T_map_odom = T_map @ lie.inverse(T_odom[None])[0]
            self._T_map_odom_initial = self._T_map_odom.copy()
        self.graph.add_node(key, pose_from_matrix(T_map), stamp)
        self.calibration.add_node(key)
        previous: int | None = None  # the node before, with the odometry from it
        rel = np.eye(4)
        if self._nodes:
            last = self._nodes[-1]
            previous = last.key
            rel = lie.inverse(last.T_odom[None])[0] @ T_odom
            # the fused covariance since ``last``
            since = self._since_node_cov + np.eye(6) * 1e-6
            self.calibration.add_edge(last.key, key, rel, since)
            cov = scale_sigmas(since, *self.odometry_factors)
            self.graph.add_edge(
                Edge(
                    EdgeKind.ODOMETRY,
                    (last.key, key),
                    pose_from_matrix(rel),
                    information(cov),
                    stamp=stamp,
                    source="fusion",
                )
            )
        elif self._fiducial is not None:
            self._apply("FiducialObservation", gate_prior(key, T_map, self._fiducial))
        self._nodes.append(_Node(key, stamp, T_odom, self._travelled))
        self._node_stamps.append(stamp)
        self._since_node_cov = np.zeros((6, 6))
        self._since_node_T = np.eye(4)
        prepared = self.scans.add(key, points)
        match = None if previous is None else self._register_consecutive(previous, key, rel)
        self._new_scans.append(KeyedScan(self.robot.name, key, stamp, points, match))
        weak = _weak_directions(prepared.normals, self.config.odometry_degeneracy_share)
        self.fusion.set_degeneracy(stamp, weak)
        self._radius_search(key, T_map)
        if self.calibration.due(self._travelled):
            self._calibrate()

    def _register_consecutive(
        self, previous: int, key: int, T_previous_key: FloatArray
    ) -> MatchQuality | None:
        """Register the new keyed scan onto the previous one: a true pair, for the match reference."""
        found = self.scans.register_consecutive(previous, key, T_previous_key)
        if found is None:
            self.counters.messages["consecutive scans not registered"] += 1
            return None
        self.calibration.add_step(key, found[0], found[2])
        return found[1]

    def odometry_estimate(self) -> OdometryHonesty:
        """How honest the odometry's sigmas are by the robot's own data, estimated now (not applied,
        and the robot's state untouched: outputs ask for it)."""
        return self.calibration.estimate_now(self._closure_checks())

    def _calibrate(self) -> None:
        """Estimate the odometry's factors again; apply them to new edges when the robot is set to."""
        estimate = self.calibration.update(self._closure_checks(), self._travelled)
        if self.config.odometry_self_calibration:
            self.odometry_factors = self.calibration.factors(estimate, self.odometry_factors)

    def _closure_checks(self) -> list[ChainCheck]:
        """The checks of the loop closures still accepted (each made once: neither side changes)."""
        checks = []
        for record in self.loop_closures:
            if not record.accepted or record.edge_id is None:
                continue
            if record.edge_id not in self._closure_check_of:
                self._closure_check_of[record.edge_id] = self._closure_check(record.edge_id)
            check = self._closure_check_of[record.edge_id]
            if check is not None:
                checks.append(check)
        return checks

    def _closure_check(self, edge_id: int) -> ChainCheck | None:
        """A loop-closure edge of the graph against the odometry between its ends (None: no check)."""
        try:
            edge = self.graph.edge(edge_id)
            covariance = covariance_from_information(edge.information)
        except (GraphError, DataError):  # gone from the graph, or no covariance to speak of
            return None
        if not isinstance(edge.measurement, gtsam.Pose3):
            return None
        a, b = edge.keys
        return self.calibration.closure_check(a, b, pose_to_matrix(edge.measurement), covariance)

    # ------------------------------------------------------------- handlers
    def _apply(self, kind: str, data: FactorData) -> None:
        """Add a handler's nodes and edges to the graph, or count why it refused its message."""
        if data.rejected is not None:
            self.counters.rejected[f"{kind}: {data.rejected}"] += 1
            return
        try:
            for node in data.nodes:
                self.graph.add_node(node.key, node.estimate, node.stamp)
                if key_prefix(node.key) == self.robot.landmark_prefix:
                    self._landmark_count += 1
            for edge in data.edges:
                self.graph.add_edge(edge)
                label = artifact_label(edge.source) if edge.kind == EdgeKind.LANDMARK else None
                if label is not None and edge.keys[1] not in self._labels:
                    self._labels[edge.keys[1]] = label
                    self._landmarks.setdefault(label, []).append(edge.keys[1])
        except (GraphError, DataError) as err:  # a handler's slip must not stop the robot
            log.warning("%s: %s data refused by the graph: %s", self.robot.name, kind, err)
            self.counters.rejected[f"{kind}: refused by the pose graph"] += 1
            return
        if data.absolute:
            self._solve_due = True

    def _standing_still(self, stamp: float) -> None:
        """Hand the IMU's last second to the gravity handler while the robot stands at its last node."""
        message = StandingStill(
            self.robot.name,
            stamp,
            self._nodes[-1].key,
            float(np.linalg.norm(self._since_node_T[:3, 3])),
            self._still_ticks,
            np.asarray(self.fusion.accelerations(stamp - 1.0, stamp), dtype=float),
        )
        self._apply("Imu", self._gravity.handle(message, self._context))

    def _node_before(self, stamp: float) -> _Node:
        i = max(0, bisect.bisect_right(self._node_stamps, stamp) - 1)
        return self._nodes[i]

    def _nearest_node(self, stamp: float) -> _Node:
        i = bisect.bisect_left(self._node_stamps, stamp)
        options = [self._nodes[j] for j in (i - 1, i) if 0 <= j < len(self._nodes)]
        return min(options, key=lambda n: abs(n.stamp - stamp))

    def _offset(self, node: _Node, stamp: float) -> FloatArray:
        """T_node_t: where the base is at ``stamp`` seen from ``node`` (fused odometry)."""
        return np.asarray(lie.inverse(node.T_odom[None])[0] @ self.odom_at(stamp))

    def node_poses(self) -> list[tuple[int, float, FloatArray]]:
        """Each pose node's key, stamp and fused odometry pose T_odom_base, in the order they were made."""
        return [(n.key, n.stamp, n.T_odom.copy()) for n in self._nodes]

    def landmark_estimates(self) -> dict[int, LandmarkEstimate]:
        """Every landmark's own estimate from its sightings the back-end kept, at the current poses."""
        return self.solver.landmark_estimates(self.graph)

    def artifact_table(self) -> list[Artifact]:
        """The artifacts this robot reports: its landmarks merged by the current association."""
        return self.solver.artifacts(
            self.graph,
            revise=self.config.experiments.revise_artifacts,
            min_observations=self.config.artifact_min_observations,
        )

    def artifacts(self) -> list[tuple[int, str, FloatArray, int]]:
        """Artifacts as (canonical landmark key, class, map position, sightings)."""
        return [(a.key, a.label, a.position, a.observations) for a in self.artifact_table()]

    # --------------------------------------------------------- loop closures
    def _radius_search(self, key: int, T_map: FloatArray) -> None:
        node = self._nodes[-1]
        view = View.of(self.scans.points(key), T_map)
        own = [self.robot.pose_prefix]
        candidates = self.search.query(key, T_map[:3, 3], node.travelled_m, robots=own, view=view)
        self.search.add_node(key, T_map[:3, 3], node.travelled_m, view)
        for candidate in candidates:
            accepted, degenerate = self._try_closure(key, candidate.other_key, "radius")
            if self.search.settles(accepted, degenerate):
                self.search.record_closure(key, candidate.other_key)
                break

    def _on_seed(self, seed: LoopSeed) -> None:
        if seed.other_robot != self.robot.name:  # the base station has the other robot's scans
            self.counters.messages[SEED_FORWARDED] += 1
            self._new_seeds.append(seed)
            return
        if not np.isfinite(seed.other_stamp):
            self.counters.rejected["LoopSeed: non-finite stamp of the other place"] += 1
            return
        a, b = self._nearest_node(seed.stamp), self._nearest_node(seed.other_stamp)
        if a.key == b.key or abs(a.travelled_m - b.travelled_m) < self.config.search.skip_recent_m:
            self.counters.rejected["LoopSeed: the two places are odometry neighbours"] += 1
            return
        self._try_closure(a.key, b.key, "seed")

    def _try_closure(self, key: int, other: int, how: str) -> tuple[bool, bool]:
        """Verify a candidate and add it when accepted; return (accepted, refused as degenerate)."""
        T_map_a = self._pose(key)
        T_map_b = self._pose(other)
        guess = lie.inverse(T_map_b[None])[0] @ T_map_a  # T_other_key
        around = self.scans.around(other, self.search.travel_of, self._pose)
        result = self.scans.verify(other, key, guess, self.config.max_closure_sigma_m, around)
        record = LoopClosureRecord(key, other, how, result.accepted, result.reason)
        self.loop_closures.append(record)
        if not result.accepted:
            return False, result.degenerate
        index = self.graph.next_parallel_index(EdgeKind.LOOP_CLOSURE, (other, key))
        record.edge_id = self.graph.add_edge(
            Edge(
                EdgeKind.LOOP_CLOSURE,
                (other, key),
                pose_from_matrix(result.T_target_source),
                information(result.covariance),
                index,
                self._nodes[-1].stamp,
                how,
            )
        )
        self._needs_solve = True
        return True, False

    # --------------------------------------------------------------- solving
    def solve(self, warm: bool = False) -> None:
        """Optimise the graph now, whatever happened since: GNC from a cold start, or ``warm``."""
        self._solve(warm=warm)

    def solve_job(self) -> SolveJob | None:
        """The due solve as a self-contained job (None: none due, or one is out); see ``robot_solve``."""
        if not self._solve_wanted or self._job_out is not None:
            return None
        self._solve_wanted = self._needs_solve = self._solve_due = False
        if len(self.graph) < 3:
            return None
        self._jobs += 1
        self._job_out = self._jobs
        last = self._nodes[-1]
        return make_job(self._jobs, self.graph, self.solver, last.key, last.T_odom)

    def take_solve(self, job: SolveJob, result: SolveResult) -> bool:
        """Take a job's result back between steps; False when it changed nothing (failed, or stale)."""
        if job.seq != self._job_out or result.seq != job.seq:
            self.counters.rejected["solve result: not the job the robot waits for"] += 1
            return False
        self._job_out = None
        self.counters.rejected.update(result.failures)
        if result.estimates is None:
            return False  # the solve failed (counted): the estimate stays, as inline
        self._T_map_odom = apply_result(job, result, self.graph, self.solver, self._T_map_odom)
        self._solved()
        return True

    def drop_solve(self, job: SolveJob, why: str) -> None:
        """Give up a job that will bring no result (its worker failed): counted, the estimate stays."""
        if job.seq == self._job_out:
            self._job_out = None
        self.counters.rejected[f"solve job failed: {why}"] += 1

    def _solve(self, warm: bool = True) -> None:
        self._needs_solve = self._solve_due = self._solve_wanted = False
        self._job_out = None  # a result still out would be older than this solve
        if len(self.graph) < 3:
            return
        # The aliases decided after the last solve; a robot's graph is small, so every solve takes
        # back the held closures that fit now (recheck).
        solver = self.solver
        if solver.solve(self.graph, solver.aliases, warm=warm, recheck=True) is None:
            return  # logged and counted by the solver; the estimate stays
        last = self._nodes[-1]
        self._T_map_odom = self._pose(last.key) @ lie.inverse(last.T_odom[None])[0]
        self._solved()

    def _solved(self) -> None:
        """After a solve (inline or taken back): the closures' verdicts, the search poses, the aliases."""
        solver = self.solver
        rejected = solver.rejected_edges
        for record in self.loop_closures:
            if record.edge_id is not None and record.edge_id in rejected:
                record.accepted = False
                record.reason = f"robust back-end: {rejected[record.edge_id]}"
        self.search.update_poses({n.key: self._pose(n.key) for n in self._nodes})
        if self.config.experiments.revise_artifacts:
            aliases = solver.associate(self.graph)
            if aliases != solver.aliases:
                # The estimate was solved under the old aliases: fold the new ones in soon.
                self._solve_due = True
            solver.aliases = aliases

    def _pose(self, key: int) -> FloatArray:
        """The current estimate of a pose node as a 4x4 matrix."""
        estimate = self.graph.estimate(key)
        if isinstance(estimate, np.ndarray):
            raise TypeError(f"node {key} is a point, not a pose")
        return pose_to_matrix(estimate)

    def current_pose(self) -> RobotPose | None:
        """The latest fused pose in the map frame, with the map-to-odom correction."""
        if not self._odom_stamps:
            return None
        T_odom = self._odom_poses[-1]
        return RobotPose(
            self.robot.name, self._odom_stamps[-1], self._T_map_odom @ T_odom, self._T_map_odom.copy()
        )

    def node_keys(self) -> list[int]:
        """This robot's pose keys in order."""
        return [n.key for n in self._nodes]

    def odometry_trajectory(self) -> tuple[FloatArray, FloatArray]:
        """The fused odometry (stamps, T_map_base) in the first map frame, untouched by loop closures."""
        if not self._odom_stamps:
            return np.zeros(0), np.zeros((0, 4, 4))
        return np.asarray(self._odom_stamps), self._T_map_odom_initial[None] @ np.asarray(self._odom_poses)

    def node_trajectory(self) -> tuple[FloatArray, FloatArray]:
        """The pose nodes' stamps and current estimates T_map_base."""
        stamps = np.array([n.stamp for n in self._nodes])
        poses = np.array([self._pose(n.key) for n in self._nodes]).reshape(-1, 4, 4)
        return stamps, poses

    def describe(self) -> str:
        """A one-line summary for logs."""
        closures = sum(1 for r in self.loop_closures if r.accepted)
        beacons = sum(1 for k in self.graph.keys() if key_prefix(k) == UWB_PREFIX)
        return (
            f"{self.robot.name}: {len(self._nodes)} nodes, {closures} loop closures, "
            f"{self._landmark_count} landmarks, {beacons} beacons, {self._travelled:.0f} m"
        )


def _weak_directions(normals: FloatArray, threshold: float) -> FloatArray:
    """Unit directions the scan's surfaces do not constrain (empty when it is well conditioned)."""
    values, vectors = translation_observability(normals)
    return np.asarray(vectors[:, values < threshold].T, dtype=float)
