"""Closures between robots in unrelated frames tie the frames only when several from distinct places agree.

Two robots drive one route, the second starting where the first's 5th node is; each estimates its poses
from noisy odometry in a frame of its own. True closures between them imply one transform between the
two frames; a look-alike place implies another (30 m off, turned a quarter), and closures from it agree
with each other as well as true ones do.
"""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.geometry import pose_from_matrix, pose_to_matrix
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import format_key, make_key
from openlamp.core.messages import GraphUpdate
from openlamp.core.noise import information_from_covariance
from openlamp.loop_closure.frame_ties import FrameTieConfig, FrameTies, HeldClosure
from openlamp.loop_closure.frames import FrameGroups
from openlamp.loop_closure.verification_job import VerificationJob
from openlamp.loop_closure.verify import Verification
from openlamp.nodes.base_station import BaseStationLamp
from openlamp.nodes.config import BaseConfig

NODES = 60
ODOMETRY_SIGMAS = (0.003, 0.003, 0.003, 0.02, 0.02, 0.02)  # rad, rad, rad, m, m, m per step (1 m)
CLOSURE_COV = np.diag([1e-4, 1e-4, 1e-4, 2.5e-3, 2.5e-3, 2.5e-3])  # 1 cm rad, 5 cm


def _route(count: int) -> np.ndarray:
    """True poses a metre apart along a winding route (not from identity)."""
    yaw = 0.4 + 0.6 * np.sin(np.arange(count) / 9.0)
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = lie.so3_exp(np.stack([np.zeros(count), np.zeros(count), yaw], axis=1))
    steps = np.stack([np.cos(yaw), np.sin(yaw), 0.02 * np.ones(count)], axis=1)
    poses[:, :3, 3] = np.cumsum(steps, axis=0) + np.array([3.0, -2.0, 0.5])
    return poses


def _exp(xi: np.ndarray) -> np.ndarray:
    import gtsam

    return np.asarray(gtsam.Pose3.Expmap(xi).matrix(), dtype=float)


class World:
    """Two robots' graphs in one PoseGraph, with their true poses; estimates in each robot's own frame."""

    def __init__(self, sigma_scale: float = 1.0, seed: int = 0, robots: str = "ab") -> None:
        rng = np.random.default_rng(seed)
        route = _route(NODES + 10)
        self.truth = {
            "a": route[:NODES],
            "b": route[5 : NODES + 5] @ _exp(np.array([0, 0, 0.05, 0, 0.3, 0])),
            "c": route[10 : NODES + 10] @ _exp(np.array([0, 0, -0.05, 0, -0.3, 0])),
        }
        self.truth = {p: self.truth[p] for p in robots}
        self.graph = PoseGraph()
        covariance = np.diag(np.square(ODOMETRY_SIGMAS)) * sigma_scale**2
        for prefix, truth in self.truth.items():
            estimate = np.eye(4)  # each robot starts at the origin of its own frame
            for i in range(NODES):
                key = make_key(prefix, i)
                if i > 0:
                    true_step = lie.inverse(truth[i - 1][None])[0] @ truth[i]
                    noise = rng.normal(0.0, np.sqrt(np.diag(covariance)) / sigma_scale)  # honest or not
                    step = true_step @ _exp(noise)
                    estimate = estimate @ step
                    self.graph.add_node(key, pose_from_matrix(estimate), float(i))
                    self.graph.add_edge(
                        Edge(
                            EdgeKind.ODOMETRY,
                            (make_key(prefix, i - 1), key),
                            pose_from_matrix(step),
                            information_from_covariance(covariance),
                        )
                    )
                else:
                    self.graph.add_node(key, pose_from_matrix(estimate), 0.0)
        self.travel = {make_key(p, i): float(i) for p in robots for i in range(NODES)}

    def closure(
        self, i: int, j: int, false_by: np.ndarray | None = None, robots: str = "ab"
    ) -> HeldClosure[str]:
        """A registration of b's node j onto a's node i: true, or one a look-alike place gave."""
        first, second = robots
        a, b = self.truth[first][i], self.truth[second][j]
        if false_by is not None:  # the look-alike: b's place taken for one moved by ``false_by``
            b = false_by @ b
        T = lie.inverse(a[None])[0] @ b
        name = f"{first}{i}-{second}{j}"
        return HeldClosure(make_key(second, j), make_key(first, i), T, CLOSURE_COV.copy(), name)

    def T_a_b(self) -> np.ndarray:
        """Where b's frame truly lies in a's: a's frame origin is a's first pose, b's is b's."""
        return np.asarray(lie.inverse(self.truth["a"][0][None])[0] @ self.truth["b"][0], dtype=float)

    def pose(self, prefix: str, i: int) -> np.ndarray:
        return np.asarray(pose_to_matrix(self.graph.estimate(make_key(prefix, i))), dtype=float)  # type: ignore[arg-type]


LOOK_ALIKE = _exp(np.array([0.0, 0.0, np.pi / 2, 30.0, 8.0, 0.0]))


def _untied(a: str, b: str) -> bool:
    return a == b


def test_a_single_closure_never_ties_the_frames() -> None:
    world = World()
    ties: FrameTies[str] = FrameTies(FrameTieConfig(min_agreeing=2))
    ties.hold(world.closure(10, 5))
    assert ties.tie(world.graph, world.travel, _untied) is None
    assert len(ties) == 1


def test_three_true_closures_from_distinct_places_tie_the_frames_at_their_transform() -> None:
    world = World()
    ties: FrameTies[str] = FrameTies()  # three by default
    for i, j in [(12, 7), (30, 25)]:
        ties.hold(world.closure(i, j))
    assert ties.tie(world.graph, world.travel, _untied) is None  # two of three
    ties.hold(world.closure(45, 40))
    tie = ties.tie(world.graph, world.travel, _untied)
    assert tie is not None and (tie.first, tie.second) == ("a", "b")
    assert sorted(h.payload for h in tie.members) == ["a12-b7", "a30-b25", "a45-b40"]
    # The mean of three frame transforms, each off by its robot's drift from the start to its place.
    error = lie.inverse(world.T_a_b()[None])[0] @ tie.T_first_second
    assert np.linalg.norm(error[:3, 3]) < 0.5
    assert len(ties) == 0


def test_look_alike_closures_from_one_place_are_one_piece_of_evidence() -> None:
    world = World()
    ties: FrameTies[str] = FrameTies(FrameTieConfig(min_agreeing=2))
    for i, j in [(20, 40), (21, 41), (22, 41)]:  # neighbouring nodes: one look-alike place
        ties.hold(world.closure(i, j, LOOK_ALIKE))
    assert ties.tie(world.graph, world.travel, _untied) is None
    (_, why), *_ = ties.unconfirmed(world.graph, world.travel)
    assert why == "frame tie: unconfirmed, 1 of 2 distinct places agree"
    # They do agree with one another: only their being one place keeps them from tying the frames.
    loose: FrameTies[str] = FrameTies(FrameTieConfig(min_agreeing=2, min_place_separation_m=0.0))
    for i, j in [(20, 40), (21, 41)]:
        loose.hold(world.closure(i, j, LOOK_ALIKE))
    assert loose.tie(world.graph, world.travel, _untied) is not None


def test_only_closures_fitted_both_ways_tie_the_frames_and_local_map_fits_join_after() -> None:
    # Three look-alike places that agree, each accepted against a local map only (the source's way):
    # held, however many, until closures whose two scans fit each other both ways make the tie.
    world = World()
    ties: FrameTies[str] = FrameTies()
    for i, j in [(20, 40), (30, 50), (40, 55)]:
        one_way = world.closure(i, j, LOOK_ALIKE)
        one_way.two_way = False
        ties.hold(one_way)
    assert ties.tie(world.graph, world.travel, _untied) is None
    whys = [why for _, why in ties.unconfirmed(world.graph, world.travel)]
    assert whys == ["frame tie: unconfirmed, 0 of 3 distinct places agree"] * 3
    # True local-map fits do not tie either; two-way ones do, and the local-map ones that agree join.
    for i, j in [(14, 9), (33, 28)]:
        one_way = world.closure(i, j)
        one_way.two_way = False
        ties.hold(one_way)
    assert ties.tie(world.graph, world.travel, _untied) is None
    for i, j in [(12, 7), (30, 25), (45, 40)]:
        ties.hold(world.closure(i, j))
    tie = ties.tie(world.graph, world.travel, _untied)
    assert tie is not None
    assert sorted(h.payload for h in tie.members) == ["a12-b7", "a30-b25", "a45-b40"]
    assert sorted(h.payload for h in tie.agreeing) == ["a14-b9", "a33-b28"]
    assert sorted(h.payload for h in ties.held()) == ["a20-b40", "a30-b50", "a40-b55"]


def test_a_tie_moves_the_joined_robot_and_refuses_the_closures_that_disagree() -> None:
    world = World()
    ties: FrameTies[str] = FrameTies()
    closures = [world.closure(20, 40, LOOK_ALIKE), world.closure(12, 7), world.closure(21, 41, LOOK_ALIKE)]
    closures += [world.closure(30, 25), world.closure(31, 26), world.closure(45, 40)]
    for closure in closures:
        ties.hold(closure)
    links: list[tuple[str, str]] = []
    accepted: list[str] = []

    def accept(payload: str) -> None:
        accepted.append(payload)
        links.append(("a", "b"))

    a_before = [world.pose("a", i) for i in range(NODES)]
    refused = ties.settle(world.graph, world.travel, ["a", "b"], lambda: FrameGroups([], links), accept)
    # The three distinct true places tied the frames, the fourth true closure agreed with them.
    assert sorted(accepted) == ["a12-b7", "a30-b25", "a31-b26", "a45-b40"]
    assert sorted(p for p, _ in refused) == ["a20-b40", "a21-b41"]
    assert all(why.startswith("frame tie: disagrees with the tie of a and b") for _, why in refused)
    # b's estimates now lie in a's frame (a's own stay), off by no more than the odometry drift.
    assert set(ties.moved) == {make_key("b", j) for j in range(NODES)}
    np.testing.assert_array_equal([world.pose("a", i) for i in range(NODES)], a_before)
    for j in (7, 25, 40):
        true = lie.inverse(world.truth["a"][0][None])[0] @ world.truth["b"][j]
        assert np.linalg.norm(world.pose("b", j)[:3, 3] - true[:3, 3]) < 0.6


def test_a_third_robot_joins_the_frame_two_robots_share_and_moves_alone() -> None:
    world = World(robots="abc")
    # a and b were tied before: b's estimates are in a's frame.
    T = world.T_a_b()
    world.graph.update_estimates(
        {make_key("b", j): pose_from_matrix(T @ world.pose("b", j)) for j in range(NODES)}
    )
    ties: FrameTies[str] = FrameTies()
    for i, j in [(10, 3), (25, 18), (40, 33)]:
        ties.hold(world.closure(i, j, robots="bc"))
    ties.hold(world.closure(30, 18, robots="ac"))  # true, but between a and c: judged after the tie
    ties.hold(world.closure(20, 5, LOOK_ALIKE, robots="ac"))
    accepted: list[str] = []
    links = [("a", "b")]

    def accept(payload: str) -> None:
        accepted.append(payload)
        links.append(("b", "c"))

    before = {p: [world.pose(p, i) for i in range(NODES)] for p in "ab"}
    refused = ties.settle(world.graph, world.travel, ["a", "b", "c"], lambda: FrameGroups([], links), accept)
    assert set(ties.moved) == {make_key("c", j) for j in range(NODES)}  # a and b stay where they were
    assert all(np.array_equal(world.pose(p, i), before[p][i]) for p in "ab" for i in range(NODES))
    assert sorted(accepted) == ["a30-c18", "b10-c3", "b25-c18", "b40-c33"]
    assert [p for p, _ in refused] == ["a20-c5"]
    assert refused[0][1].startswith("frame tie: disagrees with the tie of a and c")


def test_the_tolerance_comes_from_the_covariances_and_the_drift_between_the_places() -> None:
    # A closure 1.5 m off next to a true one: the odometry between them drifted far less than that.
    off = _exp(np.array([0.0, 0.0, 0.0, 1.5, 0.0, 0.0]))
    for scale, agree in [(1.0, False), (40.0, True)]:
        # With odometry forty times less sure of itself, 1.5 m over 3 m of travel is within its drift.
        world = World(sigma_scale=scale)
        ties: FrameTies[str] = FrameTies(FrameTieConfig(min_agreeing=2))
        ties.hold(world.closure(12, 7))
        ties.hold(world.closure(15, 10, off))
        assert (ties.tie(world.graph, world.travel, _untied) is not None) is agree


def test_a_pair_holds_only_so_many_and_refuses_the_oldest() -> None:
    world = World()
    ties: FrameTies[str] = FrameTies(FrameTieConfig(max_held=2))
    assert ties.hold(world.closure(12, 7)) == []
    assert ties.hold(world.closure(13, 8)) == []
    assert ties.hold(world.closure(14, 9)) == [
        ("a12-b7", "frame tie: dropped, its robot pair held too many unconfirmed")
    ]


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError):
        FrameTieConfig(min_agreeing=1)


def _base_with(world: World) -> BaseStationLamp:
    """A base station with each robot's graph and keyed scans (the closures are handed to it verified)."""
    base = BaseStationLamp(BaseConfig(descriptors=None))
    rng = np.random.default_rng(1)
    for prefix, name in (("a", "alpha"), ("b", "bravo")):
        own = PoseGraph()
        for i in range(NODES):
            key = make_key(prefix, i)
            own.add_node(key, world.graph.estimate(key), float(i))
            if i > 0:
                own.add_edge(world.graph.edge(world.graph.find_edge(EdgeKind.ODOMETRY, (key - 1, key))))  # type: ignore[arg-type]
        base.handle(GraphUpdate(name, 0.0, own.diff(0)))
        for i in range(NODES):
            base.handle_scan(name, make_key(prefix, i), float(i), rng.uniform(-10.0, 10.0, (300, 3)))
    base.step(0.0)
    return base


def _verified(base: BaseStationLamp, closure: HeldClosure[str], local_map: bool = False) -> bool:
    job = VerificationJob(closure.key, closure.other_key, "base:descriptor", np.eye(4))
    verdict = Verification(
        True, "accepted", closure.T_other_key, closure.covariance, 0.9, 0.02, 12, local_map=local_map
    )
    return base.take_verification(job, verdict)


def test_the_base_holds_a_look_alike_pair_and_ties_the_frames_on_true_closures() -> None:
    world = World()
    base = _base_with(world)
    b_before = base.trajectory("bravo")[1]
    # A false descriptor pair first (two look-alike places, 30 m off), as on the split KITTI sequence.
    assert not _verified(base, world.closure(20, 40, LOOK_ALIKE))
    assert not _verified(base, world.closure(23, 43, LOOK_ALIKE))
    assert not _verified(base, world.closure(12, 7)) and not _verified(base, world.closure(30, 25))
    assert base.closure_counts()["accepted"] == 0 and len(base.graph.edge_ids(EdgeKind.LOOP_CLOSURE)) == 0
    np.testing.assert_array_equal(base.trajectory("bravo")[1], b_before)  # held: nothing moved
    assert not _verified(base, world.closure(45, 40))  # held too, but it makes the third true place
    records = {(format_key(r.other_key), format_key(r.key)): r for r in base.closures}
    accepted = sorted(k for k, r in records.items() if r.accepted)
    assert accepted == [("a12", "b7"), ("a30", "b25"), ("a45", "b40")]
    assert len(base.graph.edge_ids(EdgeKind.LOOP_CLOSURE)) == 3
    assert records[("a20", "b40")].reason.startswith("frame tie: disagrees with the tie of a and b")
    assert records[("a23", "b43")].reason.startswith("frame tie: disagrees with the tie of a and b")
    # Bravo moved onto alpha's frame before the solve, which keeps the three closures.
    truth = lie.inverse(world.truth["a"][0][None])[0] @ world.truth["b"]
    moved = base.trajectory("bravo")[1]
    assert np.abs(moved[:, :3, 3] - truth[:, :3, 3]).max() < 1.0 < np.abs(b_before - truth).max()
    base.solve(full=True)
    assert base.closure_counts()["accepted_inter"] == 3
    # Solved, bravo is as good as alpha's own estimate of the route (whose drift it cannot undo).
    alpha = lie.inverse(world.truth["a"][0][None])[0] @ world.truth["a"]
    alpha_error = np.linalg.norm(base.trajectory("alpha")[1][:, :3, 3] - alpha[:, :3, 3], axis=1)
    bravo_error = np.linalg.norm(base.trajectory("bravo")[1][:, :3, 3] - truth[:, :3, 3], axis=1)
    assert bravo_error.max() < alpha_error.max() + 0.3


def test_the_base_ties_no_frame_on_closures_accepted_against_local_maps_only() -> None:
    world = World()
    base = _base_with(world)
    b_before = base.trajectory("bravo")[1]
    for i, j in [(20, 40), (30, 50), (40, 55)]:  # a look-alike stretch, each fit against a local map
        assert not _verified(base, world.closure(i, j, LOOK_ALIKE), local_map=True)
    assert len(base.graph.edge_ids(EdgeKind.LOOP_CLOSURE)) == 0
    np.testing.assert_array_equal(base.trajectory("bravo")[1], b_before)
    for i, j in [(12, 7), (30, 25), (45, 40)]:
        _verified(base, world.closure(i, j))
    records = {(format_key(r.other_key), format_key(r.key)): r for r in base.closures}
    assert sorted(k for k, r in records.items() if r.accepted) == [
        ("a12", "b7"),
        ("a30", "b25"),
        ("a45", "b40"),
    ]
    assert all(records[k].reason.startswith("frame tie: disagrees") for k in [("a20", "b40"), ("a30", "b50")])
