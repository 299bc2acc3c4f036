"""What the two nodes hand out and record: step outputs, loop-closure records, counters.

The robot's (``StepOutput``, ``LoopClosureRecord``) and the base station's (``BaseOutput``,
``ClosureRecord``, ``BaseCounters``) in one place, read by the runtime, the run outputs and the
live view. ``openlamp.nodes.robot`` and ``openlamp.nodes.base_station`` export them too.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import IncrementalGraph
from openlamp.core.keys import key_prefix
from openlamp.core.messages import KeyedScan, LoopSeed, RobotPose
from openlamp.core.noise import information_from_covariance
from openlamp.handlers.robot_graph import Gap

__all__ = [
    "BaseCounters",
    "BaseOutput",
    "ClosureKind",
    "ClosureRecord",
    "LoopClosureRecord",
    "StepOutput",
    "closure_counts",
    "closure_information",
    "closure_kind",
    "describe_base",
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
    """What one robot step produced: the new part of the graph, new keyed scans, the current pose, and
    the loop seeds naming another robot's place (the base station verifies those)."""

    graph: IncrementalGraph
    scans: list[KeyedScan]
    pose: RobotPose | None
    seeds: list[LoopSeed] = field(default_factory=list)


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


def closure_counts(closures: list[ClosureRecord]) -> dict[str, int]:
    """Loop closures by verdict and kind: accepted/rejected, intra/inter (every key, zeros too)."""
    out: Counter[str] = Counter(
        {f"{v}{k}": 0 for v in ("accepted", "rejected") for k in ("", "_intra", "_inter")}
    )
    for record in closures:
        verdict = "accepted" if record.accepted else "rejected"
        out[f"{verdict}_{record.kind}"] += 1
        out[verdict] += 1
    out["total"] = len(closures)
    return dict(out)


def describe_base(robots: int, nodes: int, closures: list[ClosureRecord], solves: int) -> str:
    """The base station's one-line summary for logs."""
    counts = closure_counts(closures)
    return (
        f"base: {robots} robots, {nodes} pose nodes, "
        f"{counts.get('accepted_inter', 0)} inter-robot and {counts.get('accepted_intra', 0)} "
        f"intra-robot closures accepted, {solves} solves"
    )


def closure_information(covariance: FloatArray) -> FloatArray:
    """Information of a registration covariance, symmetrised and floored so that it inverts."""
    cov = np.asarray(covariance, dtype=float)
    return information_from_covariance(0.5 * (cov + cov.T) + np.eye(cov.shape[0]) * 1e-9)


def closure_kind(a: int, b: int) -> ClosureKind:
    """Whether a closure between two pose keys joins one robot or two."""
    return "intra" if key_prefix(a) == key_prefix(b) else "inter"
