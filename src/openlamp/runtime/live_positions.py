"""Where each robot is now, in the base station's frame: its 10 Hz pose placed on its latest node.

A robot's pose (``RobotPose``) is in the robot's own map frame, which is the base's only for robots
started at the fiducial gate; the base's estimates of the robot's nodes are in the base's frame.
So the pose is carried over by the robot's odometry since its latest merged node: the node's
pose in the robot's odometry frame (its map pose in the graph update, less the map-to-odom
correction the robot had then, from its latest pose message), the robot's odometry pose now (from
this pose message), and the base's estimate of the node. A correction the robot made between the
node and its next pose message (a solve on board) is missed until its next node: a live view's
error, never the graph's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_to_matrix
from openlamp.core.keys import is_landmark, key_index
from openlamp.core.messages import GraphUpdate, RobotPose


@dataclass(frozen=True)
class _Anchor:
    key: int
    T_odom_node: FloatArray


class LivePositions:
    """Each robot's latest node (from its graph updates) and latest pose (from its pose messages)."""

    def __init__(self) -> None:
        """Know nothing yet."""
        self._anchors: dict[str, _Anchor] = {}
        self._map_odom: dict[str, FloatArray] = {}
        self._poses: dict[str, RobotPose] = {}

    def note_update(self, update: GraphUpdate) -> None:
        """Take a merged graph update: its newest pose node becomes the robot's anchor."""
        poses = [n for n in update.increment.nodes if not is_landmark(n.key)]
        if not poses:
            return
        newest = max(poses, key=lambda n: key_index(n.key))
        anchor = self._anchors.get(update.robot)
        if anchor is not None and key_index(anchor.key) >= key_index(newest.key):
            return  # a resend, or an update of older nodes
        T_map_node = pose_to_matrix(newest.estimate)  # type: ignore[arg-type]
        T_map_odom = self._map_odom.get(update.robot, np.eye(4))
        T_odom_node = lie.inverse(T_map_odom[None])[0] @ T_map_node
        self._anchors[update.robot] = _Anchor(newest.key, T_odom_node)

    def note_pose(self, pose: RobotPose) -> None:
        """Take a robot's pose message (the newest by stamp is kept)."""
        held = self._poses.get(pose.robot)
        if held is not None and held.stamp > pose.stamp:
            return
        self._poses[pose.robot] = pose
        self._map_odom[pose.robot] = np.asarray(pose.T_map_odom, dtype=float)

    def latest(self, robot: str) -> RobotPose | None:
        """The robot's newest pose message, as it came (its own map frame)."""
        return self._poses.get(robot)

    def placed(self, robot: str, T_base_node: FloatArray | None) -> FloatArray | None:
        """The robot's newest pose in the base's frame, given the base's estimate of its anchor node
        (``anchor_key``); None without a pose, an anchor or that estimate."""
        pose, anchor = self._poses.get(robot), self._anchors.get(robot)
        if pose is None or anchor is None or T_base_node is None:
            return None
        T_odom_now = lie.inverse(np.asarray(pose.T_map_odom, dtype=float)[None])[0] @ pose.T_map_base
        T_node_now = lie.inverse(anchor.T_odom_node[None])[0] @ T_odom_now
        placed: FloatArray = np.asarray(T_base_node, dtype=float) @ T_node_now
        return placed

    def anchor_key(self, robot: str) -> int | None:
        """The key of the robot's newest merged pose node (None before its first)."""
        anchor = self._anchors.get(robot)
        return None if anchor is None else anchor.key
