"""Run settings: the robots' and the base station's configuration as one YAML file.

``lamp run MISSION -o OUT --settings FILE`` reads it, and every run writes the settings it used to
``OUT/settings.yaml``, so a run can be made again, or changed, from its own folder. The file has
three sections, ``robot`` (``RobotConfig``, the same for every robot), ``base`` (``BaseConfig``)
and ``topics`` (a bag's own topic names mapped to ``/<robot>/<kind>``), and holds only what it
changes: a missing section or key keeps its default, while an unknown key or a value out of range
is a ConfigError that names it (``settings.yaml: robot.node_spacing_m: ...``).
``lamp settings`` prints every key with its default.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

from openlamp.errors import ConfigError, DataError
from openlamp.io.files import load_yaml, read_text, validated, write_text
from openlamp.io.ros import topic_map
from openlamp.nodes.config import BaseConfig, RobotConfig

FILENAME = "settings.yaml"
"""The name of the settings file a run writes into its output folder."""


class RunSettings(BaseModel):
    """Everything a run can be told: the robots' settings and the base station's."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    robot: RobotConfig = Field(default_factory=RobotConfig)
    base: BaseConfig = Field(default_factory=BaseConfig)
    topics: dict[str, str] = Field(default_factory=dict)
    """The bag's topics renamed to ``/<robot>/<kind>`` before reading (``io.ros.topic_map``):
    ``/velodyne_points: /husky/points`` reads a bare topic as robot husky's lidar."""

    @field_validator("topics", mode="before")
    @classmethod
    def _topics_checked(cls, value: Any) -> Any:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ValueError("topics must map each bag topic to /<robot>/<kind>")
        try:
            return topic_map(value)
        except ConfigError as err:  # a ValueError, so that pydantic names the field
            raise ValueError(str(err)) from None

    def changed(
        self,
        robot: dict[str, Any] | None = None,
        base: dict[str, Any] | None = None,
        topics: dict[str, str] | None = None,
    ) -> RunSettings:
        """These settings with some top-level keys of ``robot`` and ``base`` replaced, and ``topics``
        when given (validated; every other field kept)."""
        data = self.model_dump(mode="json")
        data["robot"].update(robot or {})
        data["base"].update(base or {})
        if topics is not None:
            data["topics"] = topics
        return RunSettings.model_validate(data)


def parse_settings(text: str, name: str = "settings", defaults: RunSettings | None = None) -> RunSettings:
    """Read settings from YAML ``text``: its keys over ``defaults`` (by default openlamp's own)."""
    data = load_yaml(name, text)
    if data is None:  # an empty file changes nothing
        data = {}
    if not isinstance(data, dict):
        raise DataError(f"{name} does not hold a mapping of settings")
    base = (defaults or RunSettings()).model_dump(mode="json")
    return validated(RunSettings, _merged(base, data), name)


def read_settings(source: str | Path, defaults: RunSettings | None = None) -> RunSettings:
    """Read a settings file (``parse_settings``); an unreadable file is a DataError."""
    name, text = read_text(source, "settings file")
    return parse_settings(text, name, defaults)


def settings_yaml(settings: RunSettings, notes: Iterable[str] = ()) -> str:
    """Every setting written out as YAML, with a header that says how to use the file (and ``notes``)."""
    header = (
        "# openlamp run settings: `lamp run MISSION -o OUT --settings settings.yaml` runs with them.\n"
        "# Keep only what you change; a missing key keeps its default. topics maps a bag's own topics\n"
        "# to the names openlamp reads, /<robot>/<kind>: {/velodyne_points: /husky/points, /imu/data:\n"
        "# /husky/imu, /odom: /husky/odometry/wheel} (kinds: points, imu, odometry/lidar|visual|wheel).\n"
    )
    header += "".join(f"# note: {note}\n" for note in notes)
    return header + str(yaml.safe_dump(settings.model_dump(mode="json"), sort_keys=False))


def write_settings(settings: RunSettings, target: str | Path, notes: Iterable[str] = ()) -> None:
    """Write ``settings_yaml(settings, notes)`` to a file (its folder created)."""
    write_text(target, settings_yaml(settings, notes))


def _merged(defaults: dict[str, Any], changes: dict[Any, Any]) -> dict[Any, Any]:
    """``defaults`` with ``changes`` laid over it, mapping into mapping; other values replace."""
    out: dict[Any, Any] = dict(defaults)
    for key, value in changes.items():
        inner = out.get(key)
        out[key] = _merged(inner, value) if isinstance(inner, dict) and isinstance(value, dict) else value
    return out


# Words in a driver's odometry topic that say which source it is (checked in this order); any other
# odometry (``/odom``, ``/wheel_odom``, ``/encoder``) is taken for the wheels'.
_SOURCE_WORDS = (
    ("visual", ("visual", "vio", "vins", "orb", "camera", "stereo", "t265", "zed")),
    ("lidar", ("lidar", "laser", "lio", "loam", "locus", "kiss", "icp")),
)
# The kinds a topic of each type is read as; odometry is named by ``_SOURCE_WORDS``. Poses with a
# covariance and points are not proposed: in a robot's own bag they are seldom a gate calibration or
# a total-station fix (amcl's pose, a clicked point).
_KIND_OF_TYPE = {"sensor_msgs/msg/PointCloud2": "points", "sensor_msgs/msg/Imu": "imu"}


def suggest_topics(path: str | Path, robot: str = "robot") -> tuple[dict[str, str], list[str]]:
    """A ``topics`` map for a one-robot bag, from its topics' types and names, and notes on it.

    Each point-cloud, IMU and odometry topic is proposed as ``/<robot>/<kind>``; where two topics
    would be read as one kind, the one with more messages is, and a note names the other. The
    proposal is a start: check it (``lamp settings --bag``) before a run.
    """
    from openlamp.io.ros import bag_topics
    from openlamp.io.ros_codec import TOPICS, robot_of_topic

    if not robot.isidentifier():
        raise ConfigError(f"a robot name must be an identifier, got {robot!r}")
    found = bag_topics(path)
    # Robots whose topics already follow /<robot>/<kind> need no map (a mission bag's).
    named = sorted(
        {
            robot_of_topic(t)
            for t, (msgtype, _) in found.items()
            if TOPICS.get(t.strip("/").partition("/")[2]) == msgtype
        }
    )
    chosen: dict[str, tuple[str, int]] = {}  # kind -> (topic, messages)
    notes: list[str] = []
    if named:
        notes.append(f"already named /<robot>/<kind>, and left as they are: {', '.join(named)}")
    for topic, (msgtype, count) in sorted(found.items()):
        if robot_of_topic(topic) in named:
            continue
        kind = _KIND_OF_TYPE.get(msgtype)
        if msgtype == "nav_msgs/msg/Odometry":
            name = topic.lower()
            source = next((s for s, words in _SOURCE_WORDS if any(w in name for w in words)), "wheel")
            kind = f"odometry/{source}"
        if kind is None:
            continue
        if kind in chosen:
            keep, drop = sorted([chosen[kind], (topic, count)], key=lambda c: -c[1])
            notes.append(f"{drop[0]} ({drop[1]} messages) is also {kind}: {keep[0]} ({keep[1]}) is read")
            chosen[kind] = keep
        else:
            chosen[kind] = (topic, count)
    topics = {topic: f"/{robot}/{kind}" for kind, (topic, _) in sorted(chosen.items())}
    if "points" not in chosen and (chosen or not named):
        notes.append("no point cloud: the robot will make no node (a node needs a keyed scan)")
    return topics, notes


def suggest_settings(
    path: str | Path, robot: str = "robot", defaults: RunSettings | None = None
) -> tuple[RunSettings, list[str]]:
    """Settings proposed for a one-robot bag, and notes on them: ``defaults`` with its topics map
    (``suggest_topics``) and, from its ``/tf_static``, where its lidar and IMU sit on the base.

    The base frame is the ``child_frame_id`` of its odometry; a sensor whose frame is the base
    frame needs no mount, and one the static tree does not reach from it gets a note instead.
    """
    from scipy.spatial.transform import Rotation

    from openlamp.io.ros import frame_ids, static_transforms, transform_between

    topics, notes = suggest_topics(path, robot)
    chosen = defaults or RunSettings()
    by_kind = {target.split("/", 2)[2]: source for source, target in topics.items()}
    odometry = [by_kind[k] for k in ("odometry/wheel", "odometry/lidar", "odometry/visual") if k in by_kind]
    mount_of = (("points", "lidar_mount"), ("imu", "imu_mount"))
    sensors = {key: by_kind[kind] for kind, key in mount_of if kind in by_kind}
    mounts: dict[str, tuple[float, ...]] = {}
    if sensors:
        frames = frame_ids(path, [*sensors.values(), *odometry])
        base = next((frames[t][1] for t in odometry if t in frames and frames[t][1]), None)
        tree = static_transforms(path) if base is not None else {}
        for key, topic in sensors.items():
            frame = frames.get(topic, ("", ""))[0]
            if base is None:
                notes.append(f"no odometry names the base frame (child_frame_id): set robot.{key} yourself")
                continue
            if not frame or frame == base:
                continue  # already in the base frame
            T = transform_between(tree, base, frame)
            if T is None:
                notes.append(f"no static transform from {base} to {frame} ({topic}): set robot.{key}")
                continue
            rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
            value = [*T[:3, 3], *rpy] if key == "lidar_mount" else list(rpy)
            mounts[key] = tuple(round(float(v), 6) for v in value)
            notes.append(f"robot.{key} from /tf_static: {base} to {frame}")
    return chosen.changed(robot=mounts, topics=topics), notes
