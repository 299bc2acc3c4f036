"""Loop seeds naming another robot's place: handed on by the robots, verified at the base station."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.geometry import pose_to_matrix
from openlamp.core.keys import key_prefix
from openlamp.core.messages import FiducialObservation, LoopSeed
from openlamp.io.wire import Envelope
from openlamp.loop_closure.seeds import SEED
from openlamp.nodes.base_station import BaseStationLamp
from openlamp.nodes.config import BaseConfig
from openlamp.runs.run_outputs import seed_summary
from openlamp.runtime.intake import Intake, hand_to_base
from openlamp.runtime.replay import MissionReplay, replay_mission
from openlamp.sim.mission import Mission


@pytest.fixture(scope="module")
def ungated(two_robots_240s_between: Mission) -> MissionReplay:
    """The mission replayed with no gate (each robot in a frame of its own) and no place recognition at the
    base: only the seeds can pair the two robots until their frames are tied."""
    messages = [
        m for m in two_robots_240s_between.messages(workers=0) if not isinstance(m, FiducialObservation)
    ]
    return replay_mission(messages, base_config=BaseConfig(descriptors=None))


def _true_offset_m(mission: Mission, run: MissionReplay, key: int, other: int, T: np.ndarray | None) -> float:
    """How far ``T`` (T_other_key; None: the identity) is from the truth between the two nodes (m)."""
    base = run.base
    poses = []
    for k in (key, other):
        truth = mission.robots[base.robot_names[key_prefix(k)]].trajectory
        poses.append(lie.interpolate(truth.stamps, truth.poses, np.array([base.graph.node(k).stamp]))[0])
    true_T = np.linalg.inv(poses[1]) @ poses[0]
    T = np.eye(4) if T is None else T
    return float(np.linalg.norm((np.linalg.inv(true_T) @ T)[:3, 3]))


@pytest.mark.slow  # a 240 s two-robot replay: about a minute and a half
def test_true_seeds_between_robots_in_unrelated_frames_become_closures_and_false_ones_are_refused(
    two_robots_240s_between: Mission, ungated: MissionReplay
) -> None:
    mission, base = two_robots_240s_between, ungated.base
    between = [s for s in mission.seeds if s.seed.robot != s.seed.other_robot]
    assert sum(s.true for s in between) >= 20 and sum(not s.true for s in between) >= 10
    records = [r for r in base.closures if r.proposed_by == SEED]
    accepted = [r for r in records if r.accepted]
    # Three agreeing closures from distinct places tie the frames (frame_ties): the seeds' did.
    assert len(accepted) >= 3 and all(r.kind == "inter" for r in accepted)
    for record in accepted:
        assert record.edge_id is not None
        measurement = base.graph.edge(record.edge_id).measurement
        assert isinstance(measurement, gtsam.Pose3)
        T = pose_to_matrix(measurement)
        assert _true_offset_m(mission, ungated, record.key, record.other_key, T) < 0.5  # none false
    # The false seeds name places far apart: every one registered was refused.
    far = [r for r in records if _true_offset_m(mission, ungated, r.key, r.other_key, None) > 10.0]
    assert len(far) >= 10 and not any(r.accepted for r in far)
    summary = seed_summary(ungated)
    # Every seed the robots handed on reached the base (a robot drops one before its first node).
    assert sum(summary["forwarded"].values()) == summary["received"] >= 0.95 * len(between)
    assert summary["registered"] == len(records) and summary["accepted"] == len(accepted)
    assert summary["queued"] + sum(summary["refused"].values()) >= summary["received"] - summary["waiting"]
    for robot in ungated.robots.values():
        assert not any("another robot" in reason for reason in robot.counters.rejected)


def test_a_seed_naming_an_unknown_robot_or_a_place_never_sent_is_a_counted_refusal() -> None:
    base = BaseStationLamp(BaseConfig())
    base.handle(LoopSeed("alpha", 100.0, "omega", 50.0))
    base.handle(LoopSeed("alpha", 100.0, "bravo", float("inf")))
    base.step(101.0)
    base.finish(102.0)
    assert base.seeds.counts == {
        "received": 2,
        "refused: unknown robot 'alpha'": 1,
        "refused: a non-finite stamp": 1,
    }


def test_the_live_intake_hands_an_admitted_seed_to_the_base_station() -> None:
    base = BaseStationLamp(BaseConfig())
    intake = Intake({"alpha": "a", "bravo": "b"})
    envelope = Envelope("loop_seed", "bravo", 1, LoopSeed("bravo", 131.0, "alpha", 100.0))
    assert intake.admit(envelope, base) is None
    assert hand_to_base(envelope, base)
    assert base.seeds.counts["received"] == 1 and len(base.seeds) == 1
