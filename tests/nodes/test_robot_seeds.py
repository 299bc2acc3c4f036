"""Loop seeds on a simulated mission: true ones close loops, false ones fail to verify, bad ones counted."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.geometry import pose_to_matrix
from openlamp.core.graph import EdgeKind
from openlamp.core.keys import Robot
from openlamp.core.messages import LoopSeed, SensorMessage
from openlamp.nodes.robot import SEED_FORWARDED, LoopClosureRecord, RobotLamp
from openlamp.sim.mission import Mission


@pytest.fixture(scope="module")
def mission(one_robot_200s_seeded: Mission) -> Mission:
    """One robot for 200 s with the simulator's place recogniser made eager: every revisit it can
    see, and many false proposals (half of them between look-alike junctions)."""
    return one_robot_200s_seeded


def _revisits(mission: Mission, count: int) -> list[LoopSeed]:
    """True seeds of our own from the ground truth: places passed again (either way) after 40 s."""
    truth = mission.robots["alpha"].trajectory
    stamps = np.arange(truth.stamps[0] + 5.0, truth.stamps[-1] - 1.0, 1.0)
    where = lie.interpolate(truth.stamps, truth.poses, stamps)[:, :3, 3]
    out: list[LoopSeed] = []
    for i in range(len(stamps)):
        earlier = np.flatnonzero(
            (stamps < stamps[i] - 40.0) & (np.linalg.norm(where - where[i], axis=1) < 0.7)
        )
        if len(earlier) and (not out or stamps[i] - out[-1].stamp > 10.0):
            out.append(LoopSeed("alpha", float(stamps[i]), "alpha", float(stamps[earlier[0]]), 0.9))
    return out[:count]


@pytest.fixture(scope="module")
def seeded(
    mission: Mission,
) -> tuple[RobotLamp, dict[LoopSeed, LoopClosureRecord], list[LoopSeed], list[LoopSeed]]:
    """The robot over the mission (whose bag holds the simulator's seeds) with our own seeds added."""
    ours = _revisits(mission, 4)
    first = mission.start_s
    bad = [
        LoopSeed("alpha", first + 100.0, "bravo", first + 40.0),  # another robot's place
        LoopSeed("alpha", first + 100.0, "alpha", first + 99.5),  # odometry neighbours
        LoopSeed("alpha", first + 110.0, "alpha", float("nan")),
    ]
    messages: list[SensorMessage] = sorted([*mission.messages(workers=0), *ours, *bad], key=lambda m: m.stamp)
    robot = RobotLamp(Robot("alpha", "a", "A"))
    handed_on: list[LoopSeed] = []
    for message in messages:
        robot.handle(message)
        handed_on += robot.step(message.stamp).seeds
    handed_on += robot.finish().seeds
    assert handed_on == [bad[0]]  # another robot's place: for the base station, which has its scans
    # Every good seed is tried once, in stamp order: the seed records follow them one to one.
    good = sorted([*(s.seed for s in mission.seeds), *ours], key=lambda s: s.stamp)
    records = [r for r in robot.loop_closures if r.proposed_by == "seed"]
    assert len(records) == len(good)
    tried = dict(zip(good, records, strict=True))
    true = [s.seed for s in mission.seeds if s.true] + ours
    false = [s.seed for s in mission.seeds if not s.true]
    return robot, tried, true, false


def test_true_seeds_become_verified_loop_closures(seeded, mission: Mission) -> None:
    robot, tried, true, _ = seeded
    assert len(true) >= 3
    records = [tried[seed] for seed in true]
    # Verified: GICP accepted the pair and the closure went into the graph (what the robust
    # back-end then makes of it is its own business, and the record carries its verdict).
    verified = [r for r in records if r.edge_id is not None]
    assert len(verified) >= len(true) - 1  # a corridor may be too plain for one
    stamps = {n.key: n.stamp for n in robot.graph.nodes()}
    truth = mission.robots["alpha"].trajectory
    for record in verified:
        edge = robot.graph.edge(record.edge_id)
        assert edge.kind == EdgeKind.LOOP_CLOSURE and edge.source == "seed"
        assert edge.keys == (record.other_key, record.key)
        poses = lie.interpolate(truth.stamps, truth.poses, np.array([stamps[k] for k in edge.keys]))
        error = lie.inverse((lie.inverse(poses[:1]) @ poses[1:])[:1])[0] @ pose_to_matrix(edge.measurement)
        assert np.linalg.norm(error[:3, 3]) < 0.5
        assert np.degrees(lie.rotation_angle(error[None])[0]) < 3.0


def test_false_seeds_are_rejected_by_the_verifier(seeded) -> None:
    _, tried, _, false = seeded
    assert len(false) >= 5
    records = [tried[seed] for seed in false]
    assert not any(r.accepted for r in records)
    assert all(r.edge_id is None and r.reason for r in records)  # refused before any edge was made


def test_bad_seeds_are_counted_and_make_no_closure(seeded) -> None:
    robot, tried, _, _ = seeded
    rejected = robot.counters.rejected
    assert robot.counters.messages[SEED_FORWARDED] == 1 and not any("another robot" in r for r in rejected)
    assert rejected["LoopSeed: the two places are odometry neighbours"] == 1
    assert rejected["LoopSeed: non-finite stamp of the other place"] == 1
    assert sum(1 for r in robot.loop_closures if r.proposed_by == "seed") == len(tried)
