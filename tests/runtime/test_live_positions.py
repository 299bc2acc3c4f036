"""Where each robot is now in the base's frame, from its pose messages and its latest merged node."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.geometry import pose_to_matrix
from openlamp.core.keys import RobotRegistry, is_landmark
from openlamp.core.messages import GraphUpdate, RobotPose
from openlamp.nodes.outputs import StepOutput
from openlamp.runtime.live_positions import LivePositions
from openlamp.runtime.replay import read_messages, replay_robots

Stream = list[tuple[str, GraphUpdate | RobotPose]]


@pytest.fixture(scope="module")
def stream(three_robots_50s_bag: Path) -> Stream:
    """Every robot's graph updates and poses, in the order its node made them."""
    out: Stream = []

    def listen(name: str, step: StepOutput) -> None:  # the update before the pose, as a robot sends
        if len(step.graph):
            out.append((name, GraphUpdate(name, step.pose.stamp if step.pose else 0.0, step.graph)))
        if step.pose is not None:
            out.append((name, step.pose))

    registry = RobotRegistry()
    for name in ("alpha", "bravo", "charlie"):
        registry.add_default(name)
    replay_robots(read_messages(three_robots_50s_bag), listener=listen, registry=registry)
    return out


def _turn(yaw_deg: float, shift: tuple[float, float, float]) -> np.ndarray:
    """A base frame that differs from the robots' own: a yaw and a shift."""
    G = np.eye(4)
    G[:3, :3] = lie.so3_exp(np.array([0.0, 0.0, np.radians(yaw_deg)]))
    G[:3, 3] = shift
    return G


def test_a_pose_is_carried_from_the_latest_node_into_the_base_frame(stream: Stream) -> None:
    G = _turn(37.0, (120.0, -40.0, 3.0))
    positions = LivePositions()
    sent: dict[int, np.ndarray] = {}  # each node's pose in its robot's map frame, as sent
    stamp_of: dict[int, float] = {}
    settled: dict[int, np.ndarray] = {}  # the correction of the first pose after each node's update
    checked = 0
    for robot, item in stream:
        if isinstance(item, GraphUpdate):
            positions.note_update(item)
            for node in item.increment.nodes:
                if not is_landmark(node.key):
                    sent[node.key], stamp_of[node.key] = pose_to_matrix(node.estimate), node.stamp
            continue
        positions.note_pose(item)
        key = positions.anchor_key(robot)
        if key is None:
            assert positions.placed(robot, lambda _key: np.eye(4)) is None  # no node yet: nowhere to go
            continue
        if key not in settled and item.stamp >= stamp_of[key]:
            settled[key] = item.T_map_odom
        placed = positions.placed(robot, lambda k: G @ sent[k])
        if key in settled and np.allclose(item.T_map_odom, settled[key]):
            # No correction on board since the node: the pose is exactly where the base frame puts it.
            assert placed is not None
            np.testing.assert_allclose(placed, G @ item.T_map_base, atol=1e-9)
            checked += 1
    assert checked > 100 and len({r for r, _ in stream}) == 3


def test_unknown_robots_and_missing_estimates_place_nothing(stream: Stream) -> None:
    positions = LivePositions()
    for _robot, item in stream:
        if isinstance(item, GraphUpdate):
            positions.note_update(item)
        else:
            positions.note_pose(item)
    assert positions.placed("delta", lambda _key: np.eye(4)) is None
    assert positions.placed("alpha", lambda _key: None) is None  # the base has merged none of them
    assert positions.placed("alpha", lambda _key: np.eye(4)) is not None


def test_an_older_pose_or_update_does_not_replace_a_newer_one(stream: Stream) -> None:
    positions = LivePositions()
    poses = [item for robot, item in stream if robot == "alpha" and isinstance(item, RobotPose)]
    updates = [
        item
        for robot, item in stream
        if robot == "alpha"
        and isinstance(item, GraphUpdate)
        and any(not is_landmark(n.key) for n in item.increment.nodes)
    ]
    positions.note_pose(poses[-1])
    positions.note_pose(poses[0])
    assert positions.latest("alpha") is poses[-1]
    positions.note_update(updates[-1])
    newest = positions.anchor_key("alpha")
    assert newest is not None
    positions.note_update(updates[0])  # a resend of an early update after an outage
    assert positions.anchor_key("alpha") == newest


def test_a_pose_is_placed_on_the_newest_node_the_base_has_merged(stream: Stream) -> None:
    # A node just delivered waits for the base's next step: the pose is carried from the one before.
    positions = LivePositions()
    sent: dict[int, np.ndarray] = {}
    for robot, item in stream:
        if robot != "alpha":
            continue
        if isinstance(item, GraphUpdate):
            positions.note_update(item)
            nodes = [n for n in item.increment.nodes if not is_landmark(n.key)]
            sent.update({n.key: pose_to_matrix(n.estimate) for n in nodes})
        else:
            positions.note_pose(item)
    newest = positions.anchor_key("alpha")
    assert newest is not None
    merged = {k: v for k, v in sent.items() if k != newest}
    placed = positions.placed("alpha", merged.get)
    exact = positions.placed("alpha", sent.get)
    assert placed is not None and exact is not None
    # Both carry the same pose from nodes whose estimates are the robot's own: the same place.
    np.testing.assert_allclose(placed[:3, 3], exact[:3, 3], atol=1e-6)
