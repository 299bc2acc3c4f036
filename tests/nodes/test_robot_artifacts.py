"""Artifacts a robot reports on a 300 s mission with revisits, with and without revisable association.

Decided at detection time (``revise_artifacts=False``, one sighting enough), every landmark node is an
artifact: the robot over-splits and confuses them. Revised (the default), landmarks are associated
again after every solve (``mapping.artifact_table``): split landmarks of one object merge, a
misclassified sighting joins the artifact it was taken for, and an artifact is reported once seen
twice; so each artifact the robot saw is reported about once, near the true one.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.graph import PoseGraph
from openlamp.core.messages import ArtifactDetection, SensorMessage
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.nodes.config import RobotConfig, RobotExperiments
from openlamp.nodes.robot import RobotLamp
from openlamp.runtime.replay import replay_robots
from openlamp.sim.mission import Mission

AT_DETECTION = RobotConfig(experiments=RobotExperiments(revise_artifacts=False), artifact_min_observations=1)
"""Association decided at detection time: each landmark node an artifact, however often it was seen."""


@pytest.fixture(scope="module")
def mission(one_robot_300s: Mission) -> Mission:
    """One robot for 300 s in the procedural tunnels (seed 2), passing artifacts more than once."""
    return one_robot_300s


@pytest.fixture(scope="module")
def messages(mission: Mission) -> list[SensorMessage]:
    return list(mission.messages(workers=0))


@pytest.fixture(scope="module")
def sent() -> PoseGraph:
    """What the robot with revisable association sent out, step by step (as the base station merges it)."""
    return PoseGraph()


@pytest.fixture(scope="module")
def runs(messages: list[SensorMessage], sent: PoseGraph) -> dict[str, RobotLamp]:
    at_detection = replay_robots(messages, config=AT_DETECTION)[0]["alpha"]
    revised = replay_robots(messages, listener=lambda _, out: sent.merge(out.graph))[0]["alpha"]
    return {"at_detection": at_detection, "revised": revised}


@pytest.fixture(scope="module")
def seen(mission: Mission, messages: list[SensorMessage]) -> set[int]:
    """The true artifacts the robot saw: a detection of their class within 2 m of them (true pose)."""
    truth = mission.robots["alpha"].trajectory
    positions = np.array([a.position for a in mission.artifacts])
    out = set()
    for m in messages:
        if isinstance(m, ArtifactDetection):
            T = lie.interpolate(truth.stamps, truth.poses, np.array([m.stamp]))[0]
            d = np.linalg.norm(positions - (T[:3, :3] @ m.position_base + T[:3, 3]), axis=1)
            j = int(np.argmin(d))
            if d[j] < 2.0 and mission.artifacts[j].cls == m.label:
                out.add(j)
    return out


def _scores(robot: RobotLamp, mission: Mission) -> tuple[int, float, set[int]]:
    """Artifacts reported, the share within 5 m of a true one of their class, and which true ones."""
    found: set[int] = set()
    close = []
    for _, label, position, _ in robot.artifacts():
        d = [
            (float(np.linalg.norm(a.position - position)), j)
            for j, a in enumerate(mission.artifacts)
            if a.cls == label
        ]
        best = min(d, default=(np.inf, -1))
        close.append(best[0] < 5.0)
        if best[0] < 5.0:
            found.add(best[1])
    return len(close), float(np.mean(close)) if close else 0.0, found


def test_revisable_association_reports_each_seen_artifact_once(
    runs, mission: Mission, seen: set[int]
) -> None:
    before, share_before, found_before = _scores(runs["at_detection"], mission)
    after, share_after, found_after = _scores(runs["revised"], mission)
    print(
        f"seen {len(seen)}: decided at detection {before} ({share_before:.0%} within 5 m), "
        f"revised {after} ({share_after:.0%})"
    )
    assert len(seen) >= 5
    assert before >= 2 * len(seen) and share_before < 0.6  # over-split and confused
    assert len(seen) - 1 <= after <= len(seen) + 1
    assert share_after >= 0.9
    assert len(found_after & seen) >= len(found_before & seen) - 1  # no seen artifact lost


def test_the_artifacts_are_where_the_true_ones_are(runs, mission: Mission) -> None:
    table = runs["revised"].artifact_table()
    assert all(a.observations >= 2 and a.robots == frozenset({"alpha"}) for a in table)
    errors = []
    for artifact in table:
        errors.append(
            min(
                np.linalg.norm(a.position - artifact.position)
                for a in mission.artifacts
                if a.cls == artifact.label
            )
        )
        assert 0.0 < artifact.sigma_m < 1.0
    assert max(errors) < 5.0 and np.median(errors) < 2.0


def test_association_does_not_spoil_the_trajectory(runs, mission: Mission) -> None:
    truth = mission.robots["alpha"].trajectory
    errors = {
        name: ate(Trajectory(*robot.node_trajectory()), truth, align="none", max_diff_s=0.06).rmse
        for name, robot in runs.items()
    }
    assert errors["revised"] <= errors["at_detection"] * 1.1 + 0.05


def test_the_robot_sends_its_raw_graph(runs, sent: PoseGraph) -> None:
    robot = runs["revised"]
    assert sent.keys() == robot.graph.keys() and set(robot.aliases) <= set(sent.keys())
    assert [e.identity for e in sent.edges] == [e.identity for e in robot.graph.edges]


def test_the_raw_graph_keeps_every_landmark_and_the_solve_uses_the_aliases(runs) -> None:
    robot = copy.deepcopy(runs["revised"])  # it solves once more: the shared robot stays as it was
    landmarks = [k for k in robot.graph.keys() if k in robot.landmark_estimates()]
    assert len(robot.aliases) > 0 and set(robot.aliases) <= set(landmarks)
    assert len(landmarks) > len(robot.artifacts())
    used = dict(robot.aliases)
    robot.solve()
    for alias, canonical in used.items():  # the solve saw one node, both carry its estimate
        assert canonical not in used
        np.testing.assert_allclose(robot.graph.estimate(alias), robot.graph.estimate(canonical))
