"""BaseStationLamp: every robot's graph fused into one, with loop closures between robots.

A pure state machine like the robot node: ``handle(message)`` buffers, ``step(now)`` processes
and returns what changed. It never sleeps, spawns, prints or touches files; the runtime decides
when it steps.

What a step does, in order:

1. Merge the robots' incremental graphs in version order (``handlers.robot_graph``) and attach
   keyed scans to their nodes. A new pose node is placed by the base's own estimate of the node
   before it composed with the odometry edge between them, so robots' on-board re-solves never
   make the base's map jump.
2. Search candidates for every new node that has a scan: the radius search in the current
   estimate, between robots whose frames agree (a gate's, or a tie's: ``loop_closure.frames``)
   and limited per ordered robot pair by the reclosing matrix P (metres of travel), and the
   place-recognition search on scan descriptors when one is configured (it does not depend on
   the estimate, so robots whose frames disagree still meet). A closure between robots whose
   frames are not tied is held, not solved, until closures from enough distinct places agree on
   where one frame lies in the other (``loop_closure.frame_ties``): then the joined robots move
   onto the other frame and the agreeing closures go to the back-end.
3. Verify a budget of candidates from a priority queue (``loop_closure.candidate_queue``): pairs
   of robots that have not closed a loop yet come first, then the nearest. When the queue grows
   past its limit the worst candidates are dropped and counted, so several robots driving one
   corridor never flood the verifier.
4. Solve the graph with the robust back-end when a closure was accepted or new absolute
   information arrived (at most every ``min_solve_gap_s``), or every ``solve_period_s``, through
   the solve component both nodes share (``nodes.solve.GraphSolver``: held verdicts, kept PCM,
   artifact aliases). The base decides what the back-end sees (no ignored robot, no closure the
   operator rejected), associates the artifacts before each solve, and its loop-closure records
   follow the latest verdict. The map follows the solves when it is read (``map``).
"""

from __future__ import annotations

import logging

import numpy as np

from openlamp.backend.robust import RobustResult
from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_from_matrix, pose_to_matrix
from openlamp.core.graph import Edge, EdgeKind, IncrementalGraph, PoseGraph
from openlamp.core.keys import format_key, is_landmark, key_index, key_prefix
from openlamp.core.messages import GraphUpdate, LoopSeed, ManualLoopClosure, OperatorCommand
from openlamp.errors import DataError, OpenLampError
from openlamp.handlers.robot_graph import RobotGraphHandler, claim_prefixes, first_sighting
from openlamp.loop_closure.candidate_queue import CandidateQueue, QueuedCandidate, robot_pair
from openlamp.loop_closure.descriptors import (
    DescriptorConfig,
    DescriptorIndex,
    PlaceMatch,
    initial_guess,
    scan_descriptor,
)
from openlamp.loop_closure.frame_ties import HELD, FrameTies, HeldClosure
from openlamp.loop_closure.frames import FrameGroups
from openlamp.loop_closure.match_reference import MatchQuality
from openlamp.loop_closure.search import CandidateSearch, View
from openlamp.loop_closure.seeds import RECLOSED, SEED, SeedBook, SeedView
from openlamp.loop_closure.store import ScanStore
from openlamp.loop_closure.verification_job import VerificationJob, run_verification
from openlamp.loop_closure.verify import Verification
from openlamp.mapping.artifact_table import Artifact
from openlamp.mapping.voxel_map import MapUpdate, VoxelMap
from openlamp.nodes.config import BaseConfig
from openlamp.nodes.operator_overrides import OperatorOverrides, manual_guess
from openlamp.nodes.outputs import (
    BaseCounters,
    BaseOutput,
    ClosureKind,
    ClosureRecord,
    closure_counts,
    closure_information,
    closure_kind,
    describe_base,
)
from openlamp.nodes.solve import GraphSolver, doubtful_gate_priors

log = logging.getLogger(__name__)

__all__ = [
    "BASE_EDGE_INDEX",
    "BaseCounters",
    "BaseOutput",
    "BaseStationLamp",
    "ClosureKind",
    "ClosureRecord",
    "VerificationJob",
    "closure_kind",
    "run_verification",
]

BASE_EDGE_INDEX = 1000
"""Parallel-edge indices of the closures the base station adds (robots number theirs from 0)."""


class BaseStationLamp:
    """The base station: fuses every robot's graph, closes loops within and between robots, solves."""

    def __init__(self, config: BaseConfig | None = None) -> None:
        """Start with no robots; they appear with their first graph update."""
        self.config = config or BaseConfig()
        self.graph = PoseGraph()
        self.handler = RobotGraphHandler()
        self.scans = ScanStore(self.config.gicp, self.config.prepared_cache)
        self.search = CandidateSearch(self.config.search)
        self._anchored: set[str] = set()  # robots a gate prior put in the world frame
        self._frames: FrameGroups | None = None  # rebuilt when a closure or a verdict changes
        # Closures between robots in unrelated frames, held until enough agree (loop_closure.frame_ties).
        self.ties: FrameTies[tuple[ClosureRecord, Edge]] = FrameTies(self.config.frame_ties)
        self._map = VoxelMap(self.config.map)
        self._map_moves: dict[int, FloatArray] = {}
        """Poses the solves moved that the map has not been brought to yet (see ``map``)."""
        descriptors = self.config.descriptors
        self.places = None if descriptors is None else DescriptorIndex(descriptors)
        self.last_map_update: MapUpdate | None = None
        self.counters = BaseCounters()
        self.closures: list[ClosureRecord] = []
        self.robot_names: dict[str, str] = {}  # pose-key prefix -> robot name
        self.travel: dict[int, float] = {}
        self.operator = OperatorOverrides()  # closures the operator rejected, robots it ignores
        self.solver = GraphSolver(
            "base station",
            self.config.robust,
            self.config.association,
            keep_pcm=self.config.experiments.incremental_pcm,
            failures=self.counters.rejected,
            robot_of=self._robot_of,
        )  # the solve: verdicts, kept PCM and artifact aliases carried between solves
        self._inbox: list[GraphUpdate | ManualLoopClosure | OperatorCommand] = []
        self._scan_inbox: list[tuple[str, int, float, np.ndarray, MatchQuality | None]] = []
        self._last_key: dict[str, int] = {}
        self._searchable: list[int] = []
        self.queue = CandidateQueue(self.config.queue_limit)  # candidates waiting, best first
        self.seeds = SeedBook(self.config.seeds)  # robots' seeds naming another robot's place
        self._record_of_edge: dict[int, ClosureRecord] = {}
        self._needs_solve = self._new_data = False
        self._last_solve = self._last_full = -np.inf
        self._now = -np.inf

    # ----------------------------------------------------------------- input
    def handle(self, message: GraphUpdate | ManualLoopClosure | OperatorCommand | LoopSeed) -> None:
        """Buffer a graph update, an operator message or a robot's loop seed naming another robot's place."""
        if isinstance(message, LoopSeed):
            self.seeds.add(message, self._now)
        else:
            self._inbox.append(message)

    def handle_scan(
        self, robot: str, key: int, stamp: float, points: FloatArray, match: MatchQuality | None = None
    ) -> None:
        """Buffer one keyed scan (points in its node's base frame) and how it fitted the previous one."""
        self._scan_inbox.append((robot, int(key), float(stamp), np.asarray(points), match))

    # ------------------------------------------------------------------ step
    def step(self, now: float) -> BaseOutput:
        """Merge what arrived, verify a budget of candidates, and solve when it is due."""
        self._now = now
        nodes_before, edges_before = len(self.graph), len(self.graph.edges)
        inbox, self._inbox = self._inbox, []
        operator = []
        for message in inbox:
            if isinstance(message, GraphUpdate):
                for increment in self.handler.take(message):
                    self._merge(message.robot, increment)
            else:
                operator.append(message)
        self._take_scans()
        self._take_seeds()
        for message in operator:
            if isinstance(message, ManualLoopClosure):
                self._manual(message)
            else:
                self._command(message)
        self._search_new()
        verified, accepted = self._verify_budget()
        solved, moved = False, {}
        gap_ok = now - self._last_solve >= self.config.min_solve_gap_s
        periodic = self._new_data and now - self._last_solve >= self.config.solve_period_s
        if (self._needs_solve and gap_ok) or periodic:
            solves, moved = self.counters.solves, self.solve()
            solved = self.counters.solves > solves  # a graph too small, or a failed solve: none
        return BaseOutput(
            len(self.graph) - nodes_before,
            len(self.graph.edges) - edges_before,
            verified,
            accepted,
            solved,
            self.handler.gaps(),
            moved,
        )

    def finish(self, now: float = np.inf) -> BaseOutput:
        """Verify every waiting candidate and solve once more (the end of a mission)."""
        out = self.step(now if np.isfinite(now) else self._now)
        self._take_seeds(final=True)
        while (self.queue or self._searchable) and self.config.inline_verification:
            self._search_new()
            v, a = self._verify_budget()
            out.verified += v
            out.accepted += a
        self._tie_frames([])  # what a tie made otherwise (a manual closure) left held is judged
        self._tie_frames(self.ties.unconfirmed(self.graph, self.travel))  # the rest never saw a tie
        out.moved = self.solve(full=True, warm=not self.config.experiments.cold_final_solve)
        out.solved = True
        return out

    # ----------------------------------------------------------------- merge
    def _merge(self, robot: str, increment: IncrementalGraph) -> None:
        pose_nodes = [n for n in increment.nodes if not is_landmark(n.key) and key_prefix(n.key) != "u"]
        problem = claim_prefixes(robot, pose_nodes, self.robot_names)
        if problem is not None:  # a key of another robot's prefix: the increment is refused
            self.counters.rejected[problem] += 1
            return
        report = self.graph.merge(increment)
        for reason in report.rejected:
            self.counters.rejected[f"{robot}: {reason}"] += 1
        if report.nodes_added == 0 and report.edges_added == 0:
            return
        self._new_data = True
        odometry = {e.keys[1]: e for e in increment.edges if e.kind == EdgeKind.ODOMETRY and len(e.keys) == 2}
        for node in sorted(pose_nodes, key=lambda n: key_index(n.key)):
            if node.key in self.travel:
                continue
            self._place(robot, node.key, odometry.get(node.key))
        for key in [n.key for n in increment.nodes if is_landmark(n.key) or key_prefix(n.key) == "u"]:
            position = first_sighting(key, increment, self.travel, self._pose)  # None: not placed yet
            if position is not None:
                self.graph.update_estimates({key: position})
        for edge in increment.edges:
            self._take_robot_edge(edge)

    def _take_robot_edge(self, edge: Edge) -> None:
        """Record a robot's own loop closure as accepted; ask for a solve on it or on absolute information."""
        eid = self.graph.find_edge(edge.kind, edge.keys, edge.index)
        if eid is None:
            return
        if edge.kind == EdgeKind.LOOP_CLOSURE and eid not in self._record_of_edge:
            a, b = edge.keys
            record = ClosureRecord(
                b, a, closure_kind(a, b), f"robot:{edge.source}", True, "accepted", eid, edge.stamp or 0.0
            )
            self._add_record(record)
            if a in self.search and b in self.search:
                self.search.record_closure(b, a)
            self._needs_solve = True
        elif edge.kind in (EdgeKind.PRIOR, EdgeKind.POSITION_FIX):
            self._needs_solve = True
            if edge.kind == EdgeKind.PRIOR:
                self._anchored.add(key_prefix(edge.keys[0]))
                self._frames = None

    def _place(self, robot: str, key: int, odometry: Edge | None) -> None:
        """Give a new pose node the base's estimate and its travel."""
        prev = self._last_key.get(robot)
        if odometry is not None and odometry.keys[0] in self.travel:
            before = odometry.keys[0]
            rel = pose_to_matrix(odometry.measurement)  # type: ignore[arg-type]
            T = self._pose(before) @ rel
            self.graph.update_estimates({key: pose_from_matrix(T)})
            self.travel[key] = self.travel[before] + float(np.linalg.norm(rel[:3, 3]))
        else:
            # A robot's first node (or one after a break in its chain) keeps the robot's estimate.
            self.travel[key] = self.travel[prev] if prev is not None else 0.0
        self.seeds.add_node(robot, key, self.graph.node(key).stamp)
        if prev is None or key_index(key) > key_index(prev):
            self._last_key[robot] = key
        if key in self.scans:
            self._ready(key)

    def _ready(self, key: int) -> None:
        """A pose node with its scan: searchable, and drawn in the map."""
        self._searchable.append(key)
        robot = self.robot_names[key_prefix(key)]
        if robot not in self.ignored_robots:
            self._draw(key, robot)

    def _draw(self, key: int, robot: str) -> None:
        """Put a node's keyed scan in the map at its current pose (so no move of it is pending)."""
        self._map_moves.pop(key, None)
        self._map.insert(key, robot, self.scans.points(key), self._pose(key))

    def _take_scans(self) -> None:
        inbox, self._scan_inbox = self._scan_inbox, []
        for robot, key, stamp, points, match in inbox:
            if key in self.scans:
                self.counters.rejected["keyed scan repeated"] += 1
                continue
            if isinstance(match, MatchQuality):
                self.scans.learn(key, match)
            elif match is not None:
                self.counters.rejected["keyed scan: its match is not a MatchQuality"] += 1
            if key not in self.graph:
                self.handler.hold_scan(robot, key, stamp, points)
                continue
            self._store_scan(key, points)
        arrived = {k for k in self.travel if k not in self.scans}
        if self.handler.held_scans and arrived:
            for key, _, _, points in self.handler.release_scans(arrived):
                self._store_scan(key, points)

    def _store_scan(self, key: int, points: np.ndarray) -> None:
        try:
            self.scans.add_unprepared(key, points)
        except (DataError, OpenLampError) as err:
            self.counters.rejected[f"keyed scan: {err}"] += 1
            return
        if key in self.travel:
            self._ready(key)

    # ---------------------------------------------------------------- search
    def _search_new(self) -> None:
        keys, self._searchable = self._searchable, []
        for key in keys:
            if key in self.search:
                continue
            robot = self.robot_names[key_prefix(key)]
            if robot in self.ignored_robots:
                continue
            T = self._pose(key)
            position, travel = T[:3, 3], self.travel[key]
            view = View.of(self.scans.points(key), T) if key in self.scans else None
            frames = self.frame_groups()
            others = [p for p in self.robot_names if p != key_prefix(key) and frames.same(p, key_prefix(key))]
            if self.config.intra_robot:
                others.append(key_prefix(key))
            radius = self.search_radius_m()
            for candidate in self.search.query(key, position, travel, others, radius, view):
                self._enqueue(key, candidate.other_key, "base:radius", candidate.distance_m)
            self.search.add_node(key, position, travel, view)
            if self.places is not None:
                self._place_search(key, robot)

    def frame_groups(self) -> FrameGroups:
        """The robots whose estimates share a frame now: a gate's, or an accepted closure's."""
        if self._frames is None:
            links = (
                robot_pair(r.key, r.other_key) for r in self.closures if r.accepted and r.kind == "inter"
            )
            self._frames = FrameGroups(self._anchored, links, self.config.shared_start_frame)
        return self._frames

    def search_radius_m(self) -> float:
        """The radius in force: it shrinks as the verification queue fills (to 40 %), so that the nearest
        (most likely true) candidates of several robots in one corridor go first and the backlog drains."""
        return self.config.search.search_radius_m * max(0.4, 1.0 - 0.6 * self.queue.load)

    def _place_search(self, key: int, robot: str) -> None:
        """Queue the best descriptor matches of a new node among the other robots' scans."""
        assert self.places is not None
        try:
            descriptor = scan_descriptor(self.scans.points(key), self.places.config)
        except OpenLampError as err:
            self.counters.rejected[f"descriptor: {err}"] += 1
            return
        others = {r for r in self.robot_names.values() if r != robot and r not in self.ignored_robots}
        if others and len(self.places):
            matches = self.places.query(descriptor, groups=others)
            for match in matches[: self.config.descriptor_candidates]:
                # They do not depend on the estimate, so they queue behind the radius candidates of
                # a pair that already met, and ahead of everything for a pair that has not.
                self._enqueue(key, match.key, "base:descriptor", self.config.search.search_radius_m, match)
        self.places.add(key, descriptor, robot)

    def _take_seeds(self, final: bool = False) -> None:
        """Queue the loop seeds whose two places have arrived, with their guesses (``loop_closure.seeds``)."""
        view = SeedView(
            self.scans.__contains__,
            self._pose,
            self.scans.points,
            lambda a, b: self.frame_groups().same(*robot_pair(a, b)),
            self.queue.attempted,
            self.config.search.search_radius_m,
            self.places_config or DescriptorConfig(),
        )
        for found in self.seeds.ready(self._now, view, final):
            self._enqueue(found.key, found.other_key, SEED, found.distance_m, found.match)

    def _enqueue(
        self, key: int, other: int, how: str, distance_m: float, match: PlaceMatch | None = None
    ) -> None:
        self.queue.push(key, other, how, distance_m, match)
        self.counters.dropped_candidates = self.queue.dropped

    def _verify_budget(self) -> tuple[int, int]:
        """Verify up to the step's budget inline (replay mode), deterministically."""
        if not self.config.inline_verification:
            return 0, 0
        verified = accepted = 0
        for job in self.verification_jobs(self.config.budget_per_step):
            verified += 1
            try:
                result = self.scans.verify(
                    job.other_key, job.key, job.guess, job.max_closure_sigma_m, job.around
                )
            except DataError as err:  # a scan too thin to prepare: the candidate is refused
                self.counters.rejected[f"{job.how}: {err}"] += 1
                continue
            if self.take_verification(job, result):
                accepted += 1
        return verified, accepted

    def verification_jobs(self, limit: int, with_points: bool = False) -> list[VerificationJob]:
        """Take up to ``limit`` candidates off the queue as registration jobs, best first (``with_points``:
        each carries its scans, for a worker process); hand every result back to ``take_verification``."""
        jobs: list[VerificationJob] = []
        for item in self.queue.take(limit, self._admit):
            key, other = item.key, item.other_key
            if item.match is not None:
                guess = initial_guess(
                    item.match, self.scans.points(key), self.scans.points(other), self.places_config
                )
            else:
                guess = lie.inverse(self._pose(other)[None])[0] @ self._pose(key)
            around = tuple(self.scans.around(other, self._travelled_at, self._pose))
            points = (self.scans.points(other), self.scans.points(key)) if with_points else None
            local_map = self.scans.local_map(other, around) if with_points and around else None
            refuse, limits = self.config.max_closure_sigma_m, self.scans.thresholds(other, key)
            job = VerificationJob(
                key, other, item.how, guess, points, item.match, refuse, limits, around, local_map
            )
            jobs.append(job)
        self.counters.verified += len(jobs)
        return jobs

    def _admit(self, item: QueuedCandidate) -> bool:
        """Whether a candidate off the queue is still worth registering (counts why not)."""
        key, other = item.key, item.other_key
        if key not in self.scans or other not in self.scans:
            self.counters.rejected[f"{item.how}: a node has no keyed scan"] += 1
            return False
        # A closure found since it was queued can make this one redundant.
        allowed = self.search.reclosing.allows(key_prefix(key), key_prefix(other), self.travel[key])
        if not allowed and item.how == SEED:
            self.seeds.counts[f"refused: {RECLOSED}"] += 1
        return allowed

    def take_verification(self, job: VerificationJob, result: Verification) -> bool:
        """Record a registration's verdict; add the closure edge when it was accepted."""
        key, other, how = job.key, job.other_key, job.how
        if key not in self.graph or other not in self.graph:
            self.counters.rejected[f"{how}: a verified node is no longer in the graph"] += 1
            return False
        accepted, reason = result.accepted, result.reason
        record = ClosureRecord(key, other, closure_kind(key, other), how, accepted, reason)
        record.stamp = self._now if np.isfinite(self._now) else 0.0
        if not accepted:
            if result.iterations > 0:
                record.refused_pose = np.array(result.T_target_source, dtype=float)
            self.closures.append(record)
            if self.search.settles(False, result.degenerate) and key in self.search and other in self.search:
                self.search.hold_back(key, other)
            return False
        edge = Edge(
            EdgeKind.LOOP_CLOSURE,
            (other, key),
            pose_from_matrix(result.T_target_source),
            closure_information(result.covariance),
            # Indices from BASE_EDGE_INDEX on: a robot may later send its own closure of the same
            # pair with index 0, which must not clash with the base's.
            self.graph.next_parallel_index(EdgeKind.LOOP_CLOSURE, (other, key), BASE_EDGE_INDEX),
            record.stamp,
            how,
        )
        joined = how == "manual" or self.frame_groups().same(*robot_pair(key, other))
        if record.kind == "inter" and not joined:  # held until enough agree (loop_closure.frame_ties)
            T, cov = (np.array(m, dtype=float) for m in (result.T_target_source, result.covariance))
            record.accepted, record.refused_pose, record.reason = False, T, HELD
            self.closures.append(record)
            held = HeldClosure(key, other, T, cov, (record, edge), two_way=not result.local_map)
            self._tie_frames(self.ties.hold(held))
            return False
        self._accept(record, edge)
        return True

    def _accept(self, record: ClosureRecord, edge: Edge) -> None:
        """Add an accepted closure's edge (held ones too, once their frames are tied)."""
        if record.refused_pose is None:  # a held closure's record is in the list already
            self.closures.append(record)
        record.accepted, record.reason, record.refused_pose = True, "accepted", None
        record.edge_id = self.graph.add_edge(self.search.weigh(edge))
        if record.edge_id is not None:
            self._record_of_edge[record.edge_id] = record
        self.search.record_closure(record.key, record.other_key)
        self.queue.record_closure(record.key, record.other_key)
        self._needs_solve, self._frames = True, None

    def _tie_frames(self, refused: list[tuple[tuple[ClosureRecord, Edge], str]]) -> None:
        """Tie the frames the held closures agree on (``FrameTies.settle``); the search and the map follow."""
        refused += self.ties.settle(
            self.graph, self.travel, self.robot_names, self.frame_groups, lambda held: self._accept(*held)
        )
        for (record, _), why in refused:
            record.reason = why
        moved, self.ties.moved = self.ties.moved, {}
        self.search.update_poses({k: T for k, T in moved.items() if k in self.search})
        self._map_moves.update(moved)

    def _add_record(self, record: ClosureRecord) -> None:
        self.closures.append(record)
        if record.edge_id is not None:
            self._record_of_edge[record.edge_id] = record

    # -------------------------------------------------------------- operator
    def _manual(self, message: ManualLoopClosure) -> None:
        known = [k for k in (message.key, message.other_key) if k in self.graph and k in self.travel]
        guess = manual_guess(message, known, self._pose, self.config.gicp.max_correction_m, self.scans)
        if isinstance(guess, str):
            self.counters.rejected[f"manual loop closure: {guess}"] += 1
            return
        job = VerificationJob(message.key, message.other_key, "manual", guess)
        self.queue.mark_attempted(job.key, job.other_key)
        try:
            result = self.scans.verify(job.other_key, job.key, guess)
        except DataError as err:
            self.counters.rejected[f"manual loop closure: {err}"] += 1
            return
        if not self.take_verification(job, result):
            self.counters.rejected["manual loop closure: registration failed"] += 1

    def _command(self, command: OperatorCommand) -> None:
        if command.action in ("ignore_robot", "restore_robot"):
            if command.robot is None or command.robot not in self.robot_names.values():
                self.counters.rejected[f"operator: unknown robot {command.robot!r}"] += 1
                return
            if command.action == "ignore_robot":
                self.ignored_robots.add(command.robot)
                self.map.remove_robot(command.robot)
            elif command.robot in self.ignored_robots:
                self.ignored_robots.discard(command.robot)
                for key in self.pose_keys(command.robot):
                    if key in self.scans and key not in self.map:
                        self._draw(key, command.robot)
            self._needs_solve = True
            return
        problem = self.operator.judge_closures(self.graph, command)
        if problem is not None:
            self.counters.rejected[f"operator: {problem}"] += 1
            return
        self._needs_solve = True

    # --------------------------------------------------------------- solving
    def solvable_graph(self) -> tuple[PoseGraph, list[int]]:
        """The graph the back-end sees (no ignored robot, no operator-rejected edge), and its edge ids."""
        return self.operator.solvable_graph(self.graph, self.robot_names)

    def solve(self, full: bool | None = None, warm: bool = True) -> dict[int, FloatArray]:
        """Run the robust back-end on the whole graph now; return the pose nodes that moved.

        ``full`` judges every PCM survivor afresh (the default when ``gnc_period_s`` has passed
        since the last full solve); otherwise closures the last solves rejected by their residual
        stay rejected. ``warm`` starts from the current estimates and skips GNC when it would
        change nothing (``robust_optimize``); otherwise GNC runs from a chordal start.
        """
        if full is None:
            full = self._now - self._last_full >= self.config.gnc_period_s
        warm = warm and self.config.experiments.warm_solves
        self._needs_solve = False
        self._new_data = False
        self._last_solve = self._now
        graph, ids = self.solvable_graph()
        if len(graph) < 2 or not graph.edges:
            return {}
        before = {k: self._pose(k) for k in self.travel if k in graph}
        # Artifacts are associated again before every solve, from each landmark's own sightings:
        # across robots as well as within one (the robots send their graphs un-associated).
        aliases = self.solver.associate(graph, ids)
        if full:
            self._last_full = self._now
        # Closures the last solves rejected by their residual stay out without a new GNC; a full
        # solve takes back those that fit now, and tests every closure's leverage again.
        doubtful = doubtful_gate_priors(graph) if self.config.doubt_gate_priors else ()
        result = self.solver.solve(
            self.graph, aliases, part=graph, ids=ids, warm=warm, full=full, recheck=full, doubtful=doubtful
        )
        if result is None:
            return {}  # logged and counted by the solver; the estimate stays
        self.counters.solves += 1
        self.counters.solve_time_s += result.time_s
        rejected, self._frames = self.solver.rejected_edges, None  # verdicts change the frames' ties
        for eid, record in self._record_of_edge.items():
            record.accepted, record.reason = self.operator.verdict(
                eid, record.key, rejected, self.robot_names
            )
        moved = {}
        if before:
            keys = list(before)
            old_poses = np.stack([before[k] for k in keys])
            new_poses = np.stack([self._pose(k) for k in keys])
            # One comparison for every node (np.allclose per node cost 3 s on the demo mission).
            changed = np.abs(new_poses - old_poses).reshape(len(keys), -1).max(axis=1) > 1e-6
            moved = {keys[i]: new_poses[i] for i in np.flatnonzero(changed)}
        self.search.update_poses({k: T for k, T in moved.items() if k in self.search})
        self._map_moves.update(moved)
        return moved

    @property
    def rejected_edges(self) -> dict[int, str]:
        """Edges the last solve rejected, with the reason (ids of ``graph``)."""
        return self.solver.rejected_edges

    @property
    def aliases(self) -> dict[int, int]:
        """Landmark key -> the landmark that stands for it (one physical artifact), as last solved."""
        return self.solver.aliases

    @property
    def last_result(self) -> RobustResult | None:
        """The robust back-end's result of the last solve that succeeded (edge ids of its graph)."""
        return self.solver.last_result

    def rejected_gate_priors(self) -> dict[str, str]:
        """Robots whose gate prior the last solve rejected, with the reason."""
        out = {}
        for edge_id, why in self.rejected_edges.items():
            edge = self.graph.edge(edge_id)
            if edge.kind == EdgeKind.PRIOR:
                out[self._robot_of(edge.keys[0])] = why
        return out

    def _robot_of(self, key: int) -> str:
        return self.robot_names.get(key_prefix(key), key_prefix(key))

    def artifacts(self) -> list[Artifact]:
        """The artifacts in the map frame: every robot's landmarks clustered and fused (last solve)."""
        graph, ids = self.solvable_graph()
        return self.solver.artifacts(graph, ids, min_observations=self.config.report_min_observations)

    @property
    def ignored_robots(self) -> set[str]:
        """Robots the operator ignores (their nodes and scans stay, the solve and map leave them out)."""
        return self.operator.ignored_robots

    @property
    def operator_rejected(self) -> set[int]:
        """Loop closures the operator rejected (edge ids of ``graph``)."""
        return self.operator.rejected

    # ---------------------------------------------------------------- output
    def _travelled_at(self, key: int) -> float | None:
        """The travel of a node in the graph (None: not there)."""
        return self.travel.get(key) if key in self.graph else None

    def _pose(self, key: int) -> FloatArray:
        estimate = self.graph.estimate(key)
        if isinstance(estimate, np.ndarray):
            raise TypeError(f"node {format_key(key)} is a point, not a pose")
        return pose_to_matrix(estimate)

    @property
    def map(self) -> VoxelMap:
        """The voxel map of every keyed scan, brought up to the last solve's poses when read.

        A solve only notes which nodes moved; the map re-renders them when somebody reads it (the
        publisher, the live view, the end of a run). Read after every solve, that is LAMP's published
        map; read once at the end, each node is re-rendered at most once instead of after every solve
        (on the demo mission 60 solves had re-rendered 13 700 nodes: 23 s of the base's 94 s of CPU).
        """
        if self._map_moves:
            moves, self._map_moves = self._map_moves, {}
            self.last_map_update = self._map.update(moves)
        return self._map

    @property
    def places_config(self) -> DescriptorConfig | None:
        """The descriptor settings of the place-recognition search (None when it is off)."""
        return None if self.places is None else self.places.config

    def pose_or_none(self, key: int) -> FloatArray | None:
        """The current estimate of a pose node, or None for an unknown key or a point."""
        if key not in self.graph or isinstance(self.graph.estimate(key), np.ndarray):
            return None
        return self._pose(key)

    def robots(self) -> list[str]:
        """The robots heard from, in the order of their key prefixes."""
        return [self.robot_names[p] for p in sorted(self.robot_names)]

    def trajectory(self, robot: str) -> tuple[FloatArray, FloatArray]:
        """One robot's pose nodes: stamps and current estimates T_map_base, in key order."""
        prefixes = [p for p, r in self.robot_names.items() if r == robot]
        if not prefixes:
            raise DataError(f"no robot {robot!r} at the base station")
        keys = sorted((k for k in self.travel if key_prefix(k) in prefixes), key=key_index)
        stamps = np.array([self.graph.node(k).stamp or 0.0 for k in keys], dtype=float)
        poses = np.array([self._pose(k) for k in keys]).reshape(-1, 4, 4)
        return stamps, poses

    def pose_keys(self, robot: str | None = None) -> list[int]:
        """Pose keys of one robot (or all), in key order."""
        keys = [k for k in self.travel if robot is None or self.robot_names[key_prefix(k)] == robot]
        return sorted(keys, key=lambda k: (key_prefix(k), key_index(k)))

    def closure_counts(self) -> dict[str, int]:
        """Loop closures by verdict and kind: accepted/rejected, intra/inter (every key, zeros too)."""
        return closure_counts(self.closures)

    def describe(self) -> str:
        """A one-line summary for logs."""
        return describe_base(len(self.robot_names), len(self.travel), self.closures, self.counters.solves)
