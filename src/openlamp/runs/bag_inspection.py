"""What ``lamp inspect`` says of a bag (or several): what it holds and what a run would read from it.

One plain dictionary (``--json`` prints it as it is; the table is drawn from it): the files and their
kinds, each topic (type, count, rate, span, silences) with the robot and openlamp input it feeds or why
it is skipped (``io.ros.topic_use``, the rule ``lamp run`` reads by), the robots, the static transform
tree, the damaged parts, and for topics that name no robot the settings ``lamp settings --bag``
proposes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError
from openlamp.io.bag_inspect import GAP_FACTOR, Silence, TopicSummary, summarize_bag
from openlamp.io.bag_open import BagPaths
from openlamp.io.results_mcap import NOT_A_RECORDING, is_results_bag
from openlamp.io.ros import bag_robots, topic_use
from openlamp.io.ros_codec import USED_TYPES
from openlamp.runs.settings import RunSettings, suggest_settings

_MOUNTS = ("lidar_mount", "imu_mount")


def inspect_bag(
    path: BagPaths,
    settings: RunSettings | None = None,
    robot: str = "robot",
    gap_factor: float = GAP_FACTOR,
) -> dict[str, Any]:
    """Everything ``lamp inspect`` reports on a bag (one or several read as one), as plain data.

    ``settings`` (its topics map) is what a run would be given; ``robot`` names the robot of the
    proposed map when topics of types openlamp reads name no robot.
    """
    settings = settings or RunSettings()
    summary = summarize_bag(path, gap_factor)
    start = summary.start_s
    topics = []
    for t in summary.topics:
        use = topic_use(t.topic, t.msgtype, settings.topics)
        topics.append(
            {
                **report_topic(t, start),
                "robot": use.robot or None,
                "reads_as": use.kind or None,
                "skipped": use.why or None,
            }
        )
    try:
        robots, no_robot = bag_robots(path, settings.topics), None
    except DataError as err:
        robots, no_robot = [], str(err)
    unnamed = [
        t
        for t in summary.topics
        if t.msgtype in USED_TYPES and not topic_use(t.topic, t.msgtype, settings.topics).robot
    ]
    results = is_results_bag({t.topic: (t.msgtype, t.count) for t in summary.topics})
    return {
        "bags": [{"path": str(b.path), "kind": b.kind} for b in summary.bags],
        "start_s": start,
        "end_s": summary.end_s,
        "duration_s": None if start is None or summary.end_s is None else summary.end_s - start,
        "messages": sum(t.count for t in summary.topics),
        "gap_factor": gap_factor,
        "topics": topics,
        "robots": robots,
        "no_robot": no_robot,
        "static_tf": [
            _transform(child, parent, T) for child, (parent, T) in sorted(summary.static_tf.items())
        ],
        "damage": [
            {"where": d.where, "lost": {f"{topic} ({msgtype})": n for (topic, msgtype), n in d.lost.items()}}
            for d in summary.damage
        ],
        "proposed": _proposed(path, robot, settings) if unnamed and not results else None,
        "notes": [NOT_A_RECORDING] if results else [],
    }


def _relative(value: float | None, start: float | None) -> float | None:
    return None if value is None or start is None else value - start


def _silence(silence: Silence | None, start: float | None) -> dict[str, float | None] | None:
    if silence is None:
        return None
    return {
        "start_s": silence.start_s,
        "after_s": _relative(silence.start_s, start),
        "length_s": silence.length_s,
    }


def report_topic(t: TopicSummary, start: float | None) -> dict[str, Any]:
    """A topic's numbers; times both as record times (s) and as seconds after the bag's first message."""
    return {
        "topic": t.topic,
        "type": t.msgtype,
        "count": t.count,
        "read": t.read,
        "rate_hz": t.rate_hz,
        "start_s": t.start_s,
        "end_s": t.end_s,
        "first_after_s": _relative(t.start_s, start),
        "last_after_s": _relative(t.end_s, start),
        "median_period_s": t.median_period_s,
        "longest_silence": _silence(t.longest_silence, start),
        "gap_count": t.gap_count,
        "gaps": [_silence(g, start) for g in t.gaps],
    }


def _transform(child: str, parent: str, T: FloatArray) -> dict[str, Any]:
    """One static transform: parent, child, translation (m) and roll-pitch-yaw (deg, xyz)."""
    from scipy.spatial.transform import Rotation

    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    return {
        "parent": parent,
        "child": child,
        "xyz_m": [round(float(v), 6) for v in T[:3, 3]],
        "rpy_deg": [round(float(v), 4) for v in np.asarray(rpy)],
    }


def _proposed(path: BagPaths, robot: str, settings: RunSettings) -> dict[str, Any]:
    """What ``lamp settings --bag`` proposes for the bag: its topics map, the mounts found, the notes."""
    proposed, notes = suggest_settings(path, robot, settings)
    mounts = {
        key: list(getattr(proposed.robot, key))
        for key in _MOUNTS
        if getattr(proposed.robot, key) != getattr(settings.robot, key)
    }
    return {"topics": proposed.topics, "robot": mounts, "notes": notes}
