"""Where each robot is now, in the base station's frame: its 10 Hz pose placed on its latest node.

A robot's pose (``RobotPose``) is in the robot's own map frame, which is the base's only for robots
started at the fiducial gate; the base's estimates of the robot's nodes are in the base's frame.
So the pose is carried over by the robot's odometry since its latest merged node: the node's
pose in the robot's odometry frame (its map pose in the graph update, less the map-to-odom
correction the robot had then: that of its first pose message to arrive after the update and be
stamped at or after the node, since a robot sends a step's update before that step's pose, and the
node that starts a robot at the gate moves the correction), the robot's odometry pose now (from
this pose message), and the base's estimate of the node (the newest node the base has merged: one
just delivered waits for the base's next step). A correction the robot made between the
node and its next pose message (a solve on board) is missed until its next node: a live view's
error, never the graph's.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_to_matrix
from openlamp.core.keys import is_landmark, key_index
from openlamp.core.messages import GraphUpdate, RobotPose

_ANCHORS = 64
"""A robot's newest nodes kept as anchors: far more than the base ever lags behind its deliveries."""


@dataclass
class _Anchor:
    key: int
    stamp: float
    T_map_node: FloatArray
    T_odom_node: FloatArray | None = None
    """None until a pose stamped at or after the node gives the correction the node was made with."""

    def settle(self, pose: RobotPose) -> None:
        """Take the correction of ``pose`` if it is the first one at or after the node."""
        if self.T_odom_node is None and pose.stamp >= self.stamp:
            T_map_odom = np.asarray(pose.T_map_odom, dtype=float)
            self.T_odom_node = lie.inverse(T_map_odom[None])[0] @ self.T_map_node


class LivePositions:
    """Each robot's latest node (from its graph updates) and latest pose (from its pose messages)."""

    def __init__(self) -> None:
        """Know nothing yet."""
        self._anchors: dict[str, deque[_Anchor]] = {}
        self._poses: dict[str, RobotPose] = {}

    def note_update(self, update: GraphUpdate) -> None:
        """Take a merged graph update: its newest pose node becomes the robot's anchor."""
        poses = [n for n in update.increment.nodes if not is_landmark(n.key)]
        if not poses:
            return
        newest = max(poses, key=lambda n: key_index(n.key))
        anchors = self._anchors.setdefault(update.robot, deque(maxlen=_ANCHORS))
        if anchors and key_index(anchors[-1].key) >= key_index(newest.key):
            return  # a resend, or an update of older nodes
        stamp = -math.inf if newest.stamp is None else float(newest.stamp)
        anchors.append(_Anchor(newest.key, stamp, pose_to_matrix(newest.estimate)))  # type: ignore[arg-type]

    def note_pose(self, pose: RobotPose) -> None:
        """Take a robot's pose message (the newest by stamp is kept)."""
        held = self._poses.get(pose.robot)
        if held is not None and held.stamp > pose.stamp:
            return
        self._poses[pose.robot] = pose
        for anchor in self._anchors.get(pose.robot, ()):
            anchor.settle(pose)

    def latest(self, robot: str) -> RobotPose | None:
        """The robot's newest pose message, as it came (its own map frame)."""
        return self._poses.get(robot)

    def placed(self, robot: str, estimate: Callable[[int], FloatArray | None]) -> FloatArray | None:
        """The robot's newest pose in the base's frame, carried from the newest of its nodes that
        ``estimate`` (the base's ``pose_or_none``) knows; None without a pose or such a node."""
        pose = self._poses.get(robot)
        if pose is None:
            return None
        for anchor in reversed(self._anchors.get(robot, ())):
            T_base_node = None if anchor.T_odom_node is None else estimate(anchor.key)
            if T_base_node is not None and anchor.T_odom_node is not None:
                break
        else:
            return None
        T_odom_now = lie.inverse(np.asarray(pose.T_map_odom, dtype=float)[None])[0] @ pose.T_map_base
        T_node_now = lie.inverse(anchor.T_odom_node[None])[0] @ T_odom_now
        placed: FloatArray = np.asarray(T_base_node, dtype=float) @ T_node_now
        return placed

    def anchor_key(self, robot: str) -> int | None:
        """The key of the robot's newest pose node seen in its updates (None before its first)."""
        anchors = self._anchors.get(robot)
        return anchors[-1].key if anchors else None
