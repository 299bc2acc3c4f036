"""What the two nodes hand out and record: step outputs, loop-closure records, counters.

The robot's (``StepOutput``, ``LoopClosureRecord``) and the base station's (``BaseOutput``,
``ClosureRecord``, ``BaseCounters``) in one place, read by the runtime, the run outputs and the
live view. ``openlamp.nodes.robot`` and ``openlamp.nodes.base_station`` export them too.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Literal

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import IncrementalGraph
from openlamp.core.keys import key_prefix
from openlamp.core.messages import KeyedScan, RobotPose
from openlamp.handlers.robot_graph import Gap

__all__ = [
    "BaseCounters",
    "BaseOutput",
    "ClosureKind",
    "ClosureRecord",
    "LoopClosureRecord",
    "StepOutput",
    "closure_kind",
]

ClosureKind = Literal["intra", "inter"]


# ------------------------------------------------------------------ robot
@dataclass
class LoopClosureRecord:
    """One loop-closure attempt of a robot: the two keys, how it was proposed, and the verdict."""

    key: int
    other_key: int
    proposed_by: str  # "radius" or "seed"
    accepted: bool
    reason: str
    edge_id: int | None = None


@dataclass
class StepOutput:
    """What one robot step produced: the new part of the graph, new keyed scans, the current pose."""

    graph: IncrementalGraph
    scans: list[KeyedScan]
    pose: RobotPose | None


# ----------------------------------------------------------- base station
@dataclass
class ClosureRecord:
    """One loop closure seen by the base: who proposed it and the latest verdict."""

    key: int
    other_key: int
    kind: ClosureKind
    proposed_by: str  # "robot:radius", "base:radius", "base:descriptor", "manual", ...
    accepted: bool
    reason: str
    edge_id: int | None = None
    stamp: float = 0.0
    refused_pose: FloatArray | None = None
    """T_other_key that a refused registration ended at (None: accepted, whose edge has it, or never
    registered): with ground truth it tells a refused true closure from a refused false one."""


@dataclass
class BaseOutput:
    """What one base step produced."""

    merged_nodes: int
    merged_edges: int
    verified: int
    accepted: int
    solved: bool
    gaps: list[Gap]
    moved: dict[int, FloatArray] = field(default_factory=dict)
    """Pose nodes whose estimate changed in this step's solve (4x4 in the map frame)."""


@dataclass
class BaseCounters:
    """Counts of what the base station did and rejected."""

    rejected: Counter[str] = field(default_factory=Counter)
    dropped_candidates: int = 0
    """Candidates dropped because the verification queue was full."""
    verified: int = 0
    solves: int = 0
    solve_time_s: float = 0.0


def closure_kind(a: int, b: int) -> ClosureKind:
    """Whether a closure between two pose keys joins one robot or two."""
    return "intra" if key_prefix(a) == key_prefix(b) else "inter"
