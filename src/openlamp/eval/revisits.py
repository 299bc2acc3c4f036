"""Recall of loop closures against a mission's true revisits: the places a run could have closed.

A node is a *revisit* when its true position lies within the loop-closure search radius of a node
of another robot (at any time: an inter-robot closure joins both), or of a node of its own robot
at least ``skip_recent_m`` of travel earlier (nearer ones are odometry neighbours, which the search
skips too). A revisit is *recalled* when an accepted, true closure has an end among its robot's
nodes within ``window`` nodes of it. Recall is the share of revisits recalled.

A lidar that looks one way (a Livox Mid-70's 70 deg cone) cannot close two passes that faced apart:
with ``headings`` and ``field_of_view_deg``, a pair of nodes makes a revisit only when their headings
differ by less than the field of view (their view cones share a sector).

The search does not look for a new closure between two robots for a stretch of travel after one
(``SearchConfig.reclose_distance_m``), so a long shared corridor is recalled only in patches: the
recall is a measure to compare runs and sensors by on the same mission, not a share to reach 1.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError

NodeRef = tuple[str, int]
"""A node as its robot's name and its index in that robot's nodes (in the order they were added)."""


@dataclass(frozen=True)
class RevisitRecall:
    """How many nodes were true revisits and how many of them a true closure reached, per robot."""

    by_robot: dict[str, tuple[int, int]]
    """Robot name -> (revisit nodes, of them recalled)."""

    @property
    def revisits(self) -> int:
        """Revisit nodes over every robot."""
        return sum(n for n, _ in self.by_robot.values())

    @property
    def recalled(self) -> int:
        """Revisit nodes with a true closure within the window, over every robot."""
        return sum(r for _, r in self.by_robot.values())

    @property
    def recall(self) -> float:
        """The share of revisit nodes recalled (NaN when the mission has no revisit)."""
        return self.recalled / self.revisits if self.revisits else float("nan")


def _checked_positions(positions: Mapping[str, FloatArray]) -> dict[str, FloatArray]:
    """Each robot's node positions as an (N, 3) finite float array; DataError otherwise."""
    out = {}
    for name, xyz in positions.items():
        array = np.asarray(xyz, dtype=float)
        if array.ndim != 2 or array.shape[1] != 3 or not np.all(np.isfinite(array)):
            raise DataError(f"robot {name}: node positions must be finite (N, 3) rows, got {array.shape}")
        out[name] = array
    return out


def _checked_headings(
    headings: Mapping[str, FloatArray] | None, points: dict[str, FloatArray]
) -> dict[str, FloatArray] | None:
    """Each robot's node headings (radians), one finite yaw per position; DataError otherwise."""
    if headings is None:
        return None
    out = {}
    for name, xyz in points.items():
        yaw = np.asarray(headings.get(name, ()), dtype=float).reshape(-1)
        if len(yaw) != len(xyz) or not np.all(np.isfinite(yaw)):
            raise DataError(f"robot {name}: {len(yaw)} finite headings needed, one per node ({len(xyz)})")
        out[name] = yaw
    return out


def _facing(yaw: float, others: FloatArray, field_of_view_deg: float) -> np.ndarray:
    """Which of ``others`` (headings, radians) differ from ``yaw`` by less than the field of view."""
    apart = np.abs((others - yaw + np.pi) % (2.0 * np.pi) - np.pi)
    return np.asarray(apart < np.radians(field_of_view_deg))


def revisit_nodes(
    positions: Mapping[str, FloatArray],
    radius_m: float,
    skip_recent_m: float,
    headings: Mapping[str, FloatArray] | None = None,
    field_of_view_deg: float = 360.0,
) -> dict[str, np.ndarray]:
    """Which nodes of each robot are revisits (a boolean array per robot; the module docstring says how).

    ``positions`` holds each robot's true node positions in the order the nodes were added; travel
    is measured along them. ``headings`` (each node's true yaw, radians) with a field of view under
    360 deg leave out pairs that faced apart.
    """
    if not (np.isfinite(radius_m) and radius_m > 0 and np.isfinite(skip_recent_m) and skip_recent_m >= 0):
        raise DataError(f"radius {radius_m} m must be > 0 and skip {skip_recent_m} m >= 0, both finite")
    if not 0.0 < field_of_view_deg <= 360.0:
        raise DataError(f"a field of view is over 0 and at most 360 deg, got {field_of_view_deg}")
    points = _checked_positions(positions)
    yaws = _checked_headings(headings, points) if field_of_view_deg < 360.0 else None
    trees = {name: cKDTree(xyz) for name, xyz in points.items() if len(xyz)}
    out = {}
    for name, xyz in points.items():
        revisit = np.zeros(len(xyz), dtype=bool)
        if len(xyz):
            travel = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
            for other, tree in trees.items():
                for i, near in enumerate(tree.query_ball_point(xyz, radius_m)):
                    if revisit[i] or not near:
                        continue
                    near = np.asarray(near, dtype=int)
                    if other == name:  # its own earlier path, far enough back along it
                        near = near[travel[i] - travel[near] >= skip_recent_m]
                    if len(near) and yaws is not None:
                        near = near[_facing(yaws[name][i], yaws[other][near], field_of_view_deg)]
                    revisit[i] = len(near) > 0
        out[name] = revisit
    return out


def revisit_recall(
    positions: Mapping[str, FloatArray],
    true_closures: Iterable[tuple[NodeRef, NodeRef]],
    radius_m: float,
    skip_recent_m: float,
    window: int = 3,
    headings: Mapping[str, FloatArray] | None = None,
    field_of_view_deg: float = 360.0,
) -> RevisitRecall:
    """The recall of ``true_closures`` (accepted closures the truth confirms) over the true revisits.

    ``positions``, ``headings`` and ``field_of_view_deg`` as for ``revisit_nodes``; each closure is
    its two ends as (robot, node index).
    """
    if window < 0:
        raise DataError(f"the window is a number of nodes >= 0, got {window}")
    revisits = revisit_nodes(positions, radius_m, skip_recent_m, headings, field_of_view_deg)
    reached = {name: np.zeros(len(flags), dtype=bool) for name, flags in revisits.items()}
    for ends in true_closures:
        for name, index in ends:
            if name not in reached or not 0 <= index < len(reached[name]):
                raise DataError(f"a closure names node {index} of robot {name!r}, which has no such node")
            reached[name][max(index - window, 0) : index + window + 1] = True
    return RevisitRecall(
        {name: (int(flags.sum()), int((flags & reached[name]).sum())) for name, flags in revisits.items()}
    )
