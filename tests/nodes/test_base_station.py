"""BaseStationLamp over the robots' outputs of a small simulated two-robot mission."""

from __future__ import annotations

import copy
import random
from dataclasses import dataclass, replace

import gtsam
import numpy as np
import pytest

from openlamp.core.geometry import pose_from_matrix, pose_to_matrix
from openlamp.core.graph import Edge, EdgeKind
from openlamp.core.keys import format_key, key_prefix
from openlamp.core.messages import GraphUpdate, ManualLoopClosure, OperatorCommand
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.eval.truth_scores import closure_error, truth_at
from openlamp.loop_closure.evidence import SharedEvidence
from openlamp.mapping.voxel_map import render_full
from openlamp.nodes.base_station import BaseOutput, BaseStationLamp
from openlamp.nodes.config import BaseConfig, BaseExperiments
from openlamp.nodes.robot import RobotLamp, StepOutput
from openlamp.runtime.replay import replay_robots
from openlamp.sim.mission import Mission


@dataclass
class Recorded:
    """The robots and every output they sent, in the order they sent it."""

    robots: dict[str, RobotLamp]
    outputs: list[tuple[float, str, StepOutput]]


@pytest.fixture(scope="module")
def mission(two_robots_150s: Mission) -> Mission:
    """Two robots for 150 s in the procedural tunnels (seed 3)."""
    return two_robots_150s


@pytest.fixture(scope="module")
def recorded(mission: Mission) -> Recorded:
    outputs: list[tuple[float, str, StepOutput]] = []

    def listen(name: str, out: StepOutput) -> None:
        stamp = out.pose.stamp if out.pose is not None else 0.0
        if len(out.graph) or out.scans:
            outputs.append((stamp, name, out))

    robots, _ = replay_robots(mission.messages(workers=0), listener=listen)
    return Recorded(robots, outputs)


def _feed(base: BaseStationLamp, outputs: list[tuple[float, str, StepOutput]], step_s: float = 1.0) -> None:
    next_step = outputs[0][0] + step_s
    for stamp, name, out in outputs:
        while stamp >= next_step:
            base.step(next_step)
            next_step += step_s
        if len(out.graph):
            base.handle(GraphUpdate(name, stamp, out.graph))
        for scan in out.scans:
            base.handle_scan(scan.robot, scan.key, scan.stamp, scan.points)
    base.finish(next_step)


@pytest.fixture(scope="module")
def fed(recorded: Recorded) -> BaseStationLamp:
    """A base station (default settings) fed every output; never read or changed: tests use copies."""
    station = BaseStationLamp()
    _feed(station, recorded.outputs)
    return station


@pytest.fixture(scope="module")
def base(fed: BaseStationLamp) -> BaseStationLamp:
    """A copy of ``fed`` that the read-only tests share."""
    return copy.deepcopy(fed)


def _truth_pose(mission: Mission, base: BaseStationLamp, key: int) -> np.ndarray:
    robot = base.robot_names[key_prefix(key)]
    t = mission.robots[robot].trajectory
    return truth_at(Trajectory(t.stamps, t.poses), np.array([base.graph.node(key).stamp]))[0]


def _false_closures(station: BaseStationLamp, mission: Mission) -> list[tuple[str, str, object]]:
    """The accepted closure edges of ``station`` that the truth calls false, with their errors."""
    false = []
    for record in station.closures:
        if not record.accepted or record.edge_id is None:
            continue
        edge = station.graph.edge(record.edge_id)
        a, b = edge.keys
        error = closure_error(
            edge.measurement.matrix(),  # type: ignore[union-attr]
            _truth_pose(mission, station, a),
            _truth_pose(mission, station, b),
        )
        if error.is_false():
            false.append((format_key(a), format_key(b), error))
    return false


def test_every_robot_node_and_edge_reaches_the_base(base: BaseStationLamp, recorded: Recorded) -> None:
    for name, robot in recorded.robots.items():
        keys = set(robot.graph.keys())
        assert keys <= set(base.graph.keys()), name
        assert base.pose_keys(name) == robot.node_keys()
    robot_edges = sum(len(r.graph.edges) for r in recorded.robots.values())
    base_made = sum(1 for r in base.closures if r.edge_id is not None and r.proposed_by.startswith("base"))
    assert len(base.graph.edges) == robot_edges + base_made
    assert len(base.scans) == sum(len(r.node_keys()) for r in recorded.robots.values())
    assert not base.counters.rejected


def test_inter_robot_closures_are_found_and_every_accepted_one_is_true(
    base: BaseStationLamp, mission: Mission
) -> None:
    counts = base.closure_counts()
    # 150 s of smooth procedural tunnels: most places the two robots share are corridors, where a
    # registration is refused as degenerate (GicpConfig.closure_degeneracy_share) rather than risked.
    assert counts.get("accepted_inter", 0) >= 1, counts
    assert not _false_closures(base, mission)


def test_a_degenerate_refusal_can_hold_the_pair_back_as_a_closure_does(
    base: BaseStationLamp, recorded: Recorded, mission: Mission
) -> None:
    settling = BaseStationLamp(
        BaseConfig(search=BaseConfig().search.model_copy(update={"degenerate_settles": True}))
    )
    _feed(settling, recorded.outputs)
    refused = [r for r in base.closures if not r.accepted and "degenerate" in r.reason]
    assert refused, "the mission has no corridor refusal: the option is not exercised"
    # With the option each refusal advances the reclosing matrix, so fewer candidates reach the verifier ...
    assert settling.counters.verified < base.counters.verified
    reclosing = settling.search.reclosing
    first = next(r for r in settling.closures if not r.accepted and "degenerate" in r.reason)
    a, b = key_prefix(first.key), key_prefix(first.other_key)
    assert not reclosing.allows(a, b, settling.travel[first.key])
    # ... and it still closes the robots' shared junction, with true closures only. (Whether it costs
    # closures depends on the place: the next metres after a refusal may hold the junction where a
    # registration would have held, or the candidates it skips may make room for better ones.)
    assert settling.closure_counts().get("accepted_inter", 0) >= 1
    assert not _false_closures(settling, mission)


def test_closures_of_a_pair_close_together_share_their_evidence_in_the_graph(
    recorded: Recorded, mission: Mission, monkeypatch: pytest.MonkeyPatch
) -> None:
    weighed: list[tuple[Edge, Edge, int]] = []
    weigh = SharedEvidence.weigh

    def spy(self: SharedEvidence, edge: Edge, travelled_a: float, travelled_b: float) -> Edge:
        out = weigh(self, edge, travelled_a, travelled_b)
        weighed.append((edge, out, self.neighbours(*edge.keys, travelled_a, travelled_b)))
        return out

    monkeypatch.setattr(SharedEvidence, "weigh", spy)
    station = BaseStationLamp()
    _feed(station, recorded.outputs)
    made = {r.edge_id for r in station.closures if r.accepted and r.proposed_by.startswith("base")}
    assert len(weighed) == len(made)
    shared = [(before, n) for before, _, n in weighed if n > 0]
    # Of the base's 4 closures on this mission, 2 fall within 15 m of an earlier one of their pair.
    assert weighed and 0 < len(shared) < len(weighed), [n for *_, n in weighed]
    in_graph = {station.graph.edge(eid).identity: station.graph.edge(eid) for eid in made}
    for before, n in shared:
        np.testing.assert_allclose(in_graph[before.identity].information, before.information / (1 + n))
    assert not _false_closures(station, mission)


def test_the_fused_trajectories_are_no_worse_than_odometry(
    base: BaseStationLamp, recorded: Recorded, mission: Mission
) -> None:
    for name, robot in recorded.robots.items():
        t = mission.robots[name].trajectory
        truth = Trajectory(t.stamps, t.poses)
        fused = ate(Trajectory(*base.trajectory(name)), truth, align="none", max_diff_s=0.06).rmse
        odometry = ate(Trajectory(*robot.odometry_trajectory()), truth, align="none", max_diff_s=0.06).rmse
        assert fused <= odometry + 0.05, (name, fused, odometry)
        assert fused < 1.5, (name, fused)


def test_the_map_follows_the_solves_when_read_and_costs_less_read_once(
    recorded: Recorded, fed: BaseStationLamp
) -> None:
    eager = BaseStationLamp()
    rendered = 0

    def publish() -> None:
        """Read the map, as a publisher would, and count what that re-rendered."""
        nonlocal rendered
        before = eager.last_map_update
        eager.map  # noqa: B018 -- reading brings the map up to the last solve
        if eager.last_map_update is not None and eager.last_map_update is not before:
            rendered += eager.last_map_update.rendered

    step = eager.step

    def step_and_publish(now: float) -> BaseOutput:
        out = step(now)
        publish()
        return out

    eager.step = step_and_publish  # type: ignore[method-assign]
    _feed(eager, recorded.outputs)
    publish()  # after the last solve, in ``finish``
    lazy = copy.deepcopy(fed)  # fed alike, and its map never read
    assert lazy.last_map_update is None  # nobody read the map: no solve re-rendered anything
    xyz, _, _ = lazy.map.points()
    assert lazy.last_map_update is not None
    # Each node re-rendered at most once, however many solves moved it.
    assert 0 < lazy.last_map_update.rendered <= len(lazy.pose_keys()) < rendered
    assert len(lazy.graph.edges) == len(eager.graph.edges)
    for key in lazy.pose_keys():  # every node drawn within the re-render threshold of its estimate
        shift = lazy.map.rendered_pose(key)[:3, 3] - lazy.pose_or_none(key)[:3, 3]  # type: ignore[index]
        assert np.linalg.norm(shift) <= lazy.map.config.moved_translation_m + 1e-9
    reference, _, _ = eager.map.points()
    assert abs(len(xyz) - len(reference)) < 0.02 * len(reference)


def test_the_incremental_map_matches_a_full_render(base: BaseStationLamp) -> None:
    keys = [k for k in base.pose_keys() if k in base.map]
    assert len(keys) == len(base.scans)
    scans = {k: (base.robot_names[key_prefix(k)], base.scans.points(k)) for k in keys}
    # Nodes that moved less than the threshold stay where they were drawn, as the map documents.
    drawn = {k: base.map.rendered_pose(k) for k in keys}
    xyz, owner, names = base.map.points()
    ref_xyz, ref_owner, ref_names = render_full(scans, drawn, base.map.config)
    assert len(xyz) == len(ref_xyz) and len(xyz) > 10_000
    np.testing.assert_allclose(xyz, ref_xyz, atol=1e-5)
    assert [names[i] for i in owner] == [ref_names[i] for i in ref_owner]
    for key in keys:  # and every drawn pose is within the threshold of the estimate
        moved = np.linalg.norm(drawn[key][:3, 3] - base.pose_or_none(key)[:3, 3])  # type: ignore[index]
        assert moved <= base.map.config.moved_translation_m + 1e-9


def test_repeated_shuffled_and_late_updates_give_the_same_graph(
    base: BaseStationLamp, recorded: Recorded
) -> None:
    outputs = list(recorded.outputs)
    rng = random.Random(5)
    messy: list[tuple[float, str, StepOutput]] = []
    for item in outputs:
        messy.append(item)
        if rng.random() < 0.2:
            messy.append(item)  # a repeat over the link
    # Swap neighbours now and then: an update overtakes the one before it.
    for i in range(1, len(messy) - 1, 7):
        messy[i], messy[i + 1] = messy[i + 1], messy[i]
    other = BaseStationLamp()
    _feed(other, messy)
    assert set(other.graph.keys()) == set(base.graph.keys())
    robot_edges = {e.identity for e in base.graph.edges if not e.source.startswith("base")}
    assert robot_edges <= {e.identity for e in other.graph.edges}
    assert other.handler.counters["repeated update"] > 0
    assert other.handler.gaps() == []


def test_operator_rejects_restores_and_ignores(fed: BaseStationLamp) -> None:
    station = copy.deepcopy(fed)
    inter = [r for r in station.closures if r.accepted and r.kind == "inter" and r.edge_id is not None]
    assert inter
    target = inter[0]
    station.handle(OperatorCommand(0.0, "reject", target.key, target.other_key))
    station.step(station._now + 100)
    assert not target.accepted and target.reason == "rejected by the operator"
    station.handle(OperatorCommand(0.0, "restore", target.key, target.other_key))
    station.step(station._now + 100)
    assert target.accepted
    robot = station.robots()[1]
    station.handle(OperatorCommand(0.0, "ignore_robot", robot=robot))
    station.handle(OperatorCommand(0.0, "ignore_robot", robot="nobody"))
    station.handle(OperatorCommand(0.0, "reject", 1, 2))
    station.step(station._now + 100)
    xyz, owner, names = station.map.points()
    assert robot not in [names[i] for i in np.unique(owner)]
    assert any("unknown robot" in r for r in station.counters.rejected)
    assert any("no loop closure" in r for r in station.counters.rejected)
    graph, _ = station.solvable_graph()
    assert all(station.robot_names[key_prefix(k)] != robot for k in graph.keys() if k in station.travel)
    station.handle(OperatorCommand(0.0, "restore_robot", robot=robot))
    station.step(station._now + 100)
    assert len(station.map.points()[0]) == len(xyz) or robot in station.map.robots


def test_a_manual_closure_is_registered_and_bad_ones_are_counted(
    recorded: Recorded, mission: Mission
) -> None:
    station = BaseStationLamp(
        BaseConfig(search=BaseConfig().search.model_copy(update={"search_radius_m": 0.1}))
    )
    _feed(station, recorded.outputs)
    a_keys, b_keys = (station.pose_keys(name) for name in station.robots())
    # Two nodes of the two robots at about the same true place, far into the mission.
    late = a_keys[len(a_keys) // 3 :]
    here = np.array([_truth_pose(mission, station, key)[:3, 3] for key in late])
    there = np.array([_truth_pose(mission, station, key)[:3, 3] for key in b_keys])
    gaps = np.linalg.norm(here[:, None, :] - there[None, :, :], axis=2)
    i, j = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
    assert gaps[i, j] < 2.0
    a, b = late[i], b_keys[j]
    station.handle(ManualLoopClosure(0.0, a, b))
    station.handle(ManualLoopClosure(0.0, a, 12345))
    station.handle(ManualLoopClosure(0.0, a, a))
    station.step(station._now + 100)
    manual = [r for r in station.closures if r.proposed_by == "manual"]
    assert len(manual) == 1 and manual[0].edge_id is not None
    edge = station.graph.edge(manual[0].edge_id)
    assert edge.kind == EdgeKind.LOOP_CLOSURE
    error = closure_error(
        edge.measurement.matrix(),  # type: ignore[union-attr]
        _truth_pose(mission, station, edge.keys[0]),
        _truth_pose(mission, station, edge.keys[1]),
    )
    assert not error.is_false(), error
    assert any("unknown pose node" in r for r in station.counters.rejected)
    assert any("with itself" in r for r in station.counters.rejected)


def test_a_job_carries_the_targets_local_map_and_a_worker_gives_the_inline_verdict(
    fed: BaseStationLamp,
) -> None:
    from openlamp.loop_closure.verification_job import run_verification

    station = copy.deepcopy(fed)
    alpha, bravo = station.pose_keys("alpha"), station.pose_keys("bravo")
    # A bravo node the reclosing distance still lets the pair be tried at (a job is made for it).
    open_ = [
        k
        for k in bravo
        if station.search.reclosing.allows("b", "a", station.travel[k]) and k in station.scans
    ]
    key = open_[len(open_) // 2]
    here = station.search.position(key)
    other = min(
        (k for k in alpha[5:-5] if not station.queue.attempted(key, k)),
        key=lambda k: float(np.linalg.norm(station.search.position(k) - here)),
    )
    station.queue.push(key, other, "base:radius", 1.0)
    (job,) = station.verification_jobs(1, with_points=True)
    span = station.config.gicp.local_map_m
    assert job.around and all(key_prefix(k) == key_prefix(other) for k, _ in job.around)
    assert all(abs(station.travel[k] - station.travel[other]) <= span for k, _ in job.around)
    target, source = job.points
    assert np.array_equal(target, station.scans.points(other)) and np.array_equal(
        source, station.scans.points(key)
    )
    assert job.map_points is not None
    around = sum(len(station.scans.points(k)) for k, _ in job.around)
    assert len(job.map_points) == len(target) + around
    inline = station.scans.verify(other, key, job.guess, job.max_closure_sigma_m, job.around)
    worker = run_verification(job, station.config.gicp)
    assert (worker.accepted, worker.reason) == (inline.accepted, inline.reason)
    np.testing.assert_allclose(worker.T_target_source, inline.T_target_source, atol=1e-4)


def test_worker_processes_verify_the_same_kind_of_closures(
    base: BaseStationLamp, recorded: Recorded, mission: Mission
) -> None:
    from openlamp.runtime.workers import WorkerVerifier

    station = BaseStationLamp(BaseConfig(inline_verification=False))
    with pytest.raises(ValueError):
        WorkerVerifier(BaseStationLamp(), 1)
    with WorkerVerifier(station, workers=2) as executor:
        outputs = recorded.outputs
        next_step = outputs[0][0] + 1.0
        for stamp, name, out in outputs:
            while stamp >= next_step:
                executor.step(next_step)
                next_step += 1.0
            if len(out.graph):
                station.handle(GraphUpdate(name, stamp, out.graph))
            for scan in out.scans:
                station.handle_scan(scan.robot, scan.key, scan.stamp, scan.points)
        executor.finish(next_step)
        assert executor.failed == 0 and executor.submitted == station.counters.verified

    # The base's own closures: how many the workers reach depends on the machine's load (a job is
    # taken off the queue only when a worker is free, and a full queue shrinks the search radius;
    # 15 against inline's 40 on a machine at a load of 5), and which candidate the reclosing matrix
    # lets through on when the verdicts arrive. So: some, and every one true.
    def by_base(station: BaseStationLamp) -> int:
        return sum(r.accepted and r.proposed_by.startswith("base:") for r in station.closures)

    inline, workers = by_base(base), by_base(station)
    assert inline >= 2, inline
    assert workers >= 1, (workers, inline)
    for record in station.closures:
        if record.accepted and record.edge_id is not None:
            edge = station.graph.edge(record.edge_id)
            error = closure_error(
                edge.measurement.matrix(),  # type: ignore[union-attr]
                _truth_pose(mission, station, edge.keys[0]),
                _truth_pose(mission, station, edge.keys[1]),
            )
            assert not error.is_false(), error


def _turned_gate(
    outputs: list[tuple[float, str, StepOutput]], robot: str, yaw_deg: float
) -> list[tuple[float, str, StepOutput]]:
    """The same outputs with ``robot``'s gate calibration turned by ``yaw_deg`` about its start
    (its gate prior and every node estimate it sends; relative measurements are unchanged)."""
    start = next(
        pose_to_matrix(e.measurement)  # type: ignore[arg-type]
        for _, name, out in outputs
        for e in out.graph.edges
        if name == robot and e.kind == EdgeKind.PRIOR
    )
    turn = np.eye(4)
    turn[:3, :3] = gtsam.Rot3.Rz(np.radians(yaw_deg)).matrix()
    W = start @ turn @ np.linalg.inv(start)

    def moved(estimate: object) -> object:
        return (
            pose_from_matrix(W @ pose_to_matrix(estimate)) if isinstance(estimate, gtsam.Pose3) else estimate
        )

    changed = []
    for stamp, name, out in outputs:
        if name == robot:
            nodes = tuple(replace(n, estimate=moved(n.estimate)) for n in out.graph.nodes)
            edges = tuple(
                replace(e, measurement=moved(e.measurement)) if e.kind == EdgeKind.PRIOR else e
                for e in out.graph.edges
            )
            out = replace(out, graph=replace(out.graph, nodes=nodes, edges=edges))
        changed.append((stamp, name, out))
    return changed


def test_a_gate_prior_the_other_robot_contradicts_is_rejected_and_reported(
    base: BaseStationLamp, recorded: Recorded, mission: Mission
) -> None:
    assert base.rejected_gate_priors() == {}  # both gates right: both kept
    station = BaseStationLamp()
    _feed(station, _turned_gate(recorded.outputs, "bravo", 20.0))
    rejected = station.rejected_gate_priors()
    assert set(rejected) == {"bravo"} and "gnc threshold" in rejected["bravo"], rejected
    t = mission.robots["bravo"].trajectory
    fused = ate(
        Trajectory(*station.trajectory("bravo")), Trajectory(t.stamps, t.poses), align="none", max_diff_s=0.06
    )
    assert fused.rmse < 0.5  # placed by the closures with alpha and the total station, not the gate


@pytest.fixture(scope="module")
def three(three_robots_90s: Mission) -> tuple[Mission, Recorded]:
    """A 90 s mission of three robots and every output they sent."""
    mission = three_robots_90s
    outputs: list[tuple[float, str, StepOutput]] = []

    def listen(name: str, out: StepOutput) -> None:
        if len(out.graph) or out.scans:
            outputs.append((out.pose.stamp if out.pose is not None else 0.0, name, out))

    robots, _ = replay_robots(mission.messages(workers=0), listener=listen)
    return mission, Recorded(robots, outputs)


@pytest.mark.parametrize("robot", [None, "alpha", "charlie"])
def test_with_three_robots_a_wrong_gate_is_outvoted_even_the_first_robots(
    three: tuple[Mission, Recorded], robot: str | None
) -> None:
    mission, recorded = three
    station = BaseStationLamp()
    _feed(station, recorded.outputs if robot is None else _turned_gate(recorded.outputs, robot, 20.0))
    rejected = station.rejected_gate_priors()
    if robot is None:
        assert rejected == {}  # every gate right (within 2 deg): all three judged, all kept
    else:
        assert set(rejected) == {robot} and "gnc threshold" in rejected[robot], rejected
    for name in station.robots():
        t = mission.robots[name].trajectory
        fused = ate(
            Trajectory(*station.trajectory(name)),
            Trajectory(t.stamps, t.poses),
            align="none",
            max_diff_s=0.06,
        )
        assert fused.rmse < 0.5, (name, fused.rmse)


def test_the_kept_pcm_decides_as_pcm_from_scratch_and_is_not_rebuilt_every_solve(
    base: BaseStationLamp, recorded: Recorded
) -> None:
    fresh = BaseStationLamp(BaseConfig(experiments=BaseExperiments(incremental_pcm=False)))
    _feed(fresh, recorded.outputs)
    assert fresh.solver.pcm.builds == 0  # robust_optimize ran PCM afresh (run_pcm) in every solve
    assert base.counters.solves >= 5 and 1 <= base.solver.pcm.builds < base.counters.solves / 2

    def verdicts(station: BaseStationLamp) -> list[tuple[int, int, bool]]:
        return [(r.key, r.other_key, r.accepted) for r in station.closures]

    assert verdicts(base) == verdicts(fresh)
