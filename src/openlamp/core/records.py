"""Records that several rooms share: trajectories, stored runs, surveyed landmarks and fixes, ground truth.

They are plain values; the files they are read from and written to are ``openlamp.io``'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import PoseGraph
from openlamp.errors import DataError


@dataclass(frozen=True)
class Trajectory:
    """Time-stamped poses ``T_world_body``: stamps (N,) and poses (N, 4, 4)."""

    stamps: FloatArray
    poses: FloatArray

    def __post_init__(self) -> None:
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4) or len(self.stamps) != len(self.poses):
            raise DataError(
                f"a trajectory needs N stamps and (N, 4, 4) poses, got {self.stamps.shape}, "
                f"{self.poses.shape}"
            )
        if not (np.all(np.isfinite(self.poses)) and np.all(np.isfinite(self.stamps))):
            raise DataError("a trajectory has non-finite stamps or poses")

    def __len__(self) -> int:
        return len(self.stamps)

    @property
    def positions(self) -> FloatArray:
        """Return the (N, 3) positions."""
        return np.asarray(self.poses[:, :3, 3], dtype=float)


@dataclass
class Session:
    """A stored run: the graph, who owns which keys, the rejected edges and the artifacts."""

    graph: PoseGraph
    robots: dict[str, str] = field(default_factory=dict)
    """Key prefix -> robot name."""
    rejected: set[int] = field(default_factory=set)
    """Edge ids (in ``graph``) the run did not accept."""
    artifacts: dict[str, tuple[str, tuple[int, ...]]] = field(default_factory=dict)
    """Artifact id -> (class, landmark keys of its cluster)."""

    def accepted_edges(self) -> list[int]:
        """The ids of the edges the run accepted."""
        return [i for i in range(len(self.graph.edges)) if i not in self.rejected]


@dataclass(frozen=True)
class SurveyedLandmark:
    """A landmark whose world position a total station measured (an artifact or a tag)."""

    id: str
    xyz: FloatArray
    sigma_m: float | None = None


@dataclass(frozen=True)
class RobotFix:
    """A total-station position of a robot's prism at one moment."""

    robot: str
    stamp: float
    xyz: FloatArray
    sigma_m: float | None = None


@dataclass(frozen=True)
class GroundTruth:
    """The ground truth of a mission folder, as read back."""

    trajectories: dict[str, Trajectory]
    artifacts: list[tuple[str, str, FloatArray]]  # id, class, position
    sightings: dict[str, int] | None = None
    """True detections per artifact id when the folder says (a simulated mission's does)."""
