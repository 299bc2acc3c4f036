"""Run settings: the robots' and the base station's configuration as one YAML file, and its sources.

``lamp run MISSION -o OUT --settings FILE`` reads it, and every run writes the settings it used to
``OUT/settings.yaml``, so a run can be made again, or changed, from its own folder. The file has
three sections, ``robot`` (``RobotConfig``, the same for every robot), ``base`` (``BaseConfig``)
and ``topics`` (a bag's own topic names mapped to ``/<robot>/<kind>``), and holds only what it
changes: a missing section or key keeps its default, while an unknown key or a value out of range
is a ConfigError that names it (``settings.yaml: robot.node_spacing_m: ...``).
``lamp settings`` prints every key with its default and its one-sentence doc as a comment.

A run's settings are laid over one another (``resolve_settings``): openlamp's defaults, a profile
(a settings file that ships with the package, in ``openlamp/profiles/``, each value with its
reason), a settings file, then single settings (``--set robot.node_spacing_m=2``). A renamed
setting is read under its old name for one release, with a ``RenamedSetting`` warning.
"""

from __future__ import annotations

import ast
import inspect
import itertools
import re
import textwrap
import warnings
from collections.abc import Iterable, Sequence
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

from openlamp.errors import ConfigError, DataError
from openlamp.io.bag_open import BagPaths, bag_name
from openlamp.io.commented_yaml import Entry, commented_yaml
from openlamp.io.files import load_yaml, read_text, validated, write_text
from openlamp.io.ros import topic_map
from openlamp.nodes.config import BaseConfig, RobotConfig, move_renamed

FILENAME = "settings.yaml"
"""The name of the settings file a run writes into its output folder."""

DEMO_PROFILE = "simulated"
"""The profile ``lamp demo`` runs with (``openlamp/profiles/simulated.yaml``)."""


class RenamedSetting(FutureWarning):
    """A setting was given under a name it had before a release; it is read under its new one."""


class RunSettings(BaseModel):
    """Everything a run can be told: the robots' settings and the base station's."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    robot: RobotConfig = Field(default_factory=RobotConfig)
    """The settings of every robot (the same for each)."""
    base: BaseConfig = Field(default_factory=BaseConfig)
    """The settings of the base station."""
    topics: dict[str, str] = Field(default_factory=dict)
    """The bag's topics renamed to ``/<robot>/<kind>`` before reading (``io.ros.topic_map``).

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


_SECTIONS: dict[str, type[RobotConfig] | type[BaseConfig]] = {"robot": RobotConfig, "base": BaseConfig}
"""The sections whose settings were renamed (``RENAMED`` of each model)."""


def _read_old_names(data: dict[Any, Any], name: str) -> dict[Any, Any]:
    """``data`` (a settings file's) with renamed settings under their new names, each with a warning."""
    out = dict(data)
    for section, model in _SECTIONS.items():
        part = out.get(section)
        if not isinstance(part, dict):
            continue
        try:
            out[section], moves = move_renamed(part, model.RENAMED)
        except ValueError as err:
            raise ConfigError(f"{name}: {section}: {err}") from None
        for old, new in moves:
            _warn_renamed(f"{name}: {section}.{old} is now {section}.{new}")
    return out


def _warn_renamed(what: str) -> None:
    warnings.warn(f"{what} (the old name is read until the next release)", RenamedSetting, stacklevel=3)


def parse_settings(text: str, name: str = "settings", defaults: RunSettings | None = None) -> RunSettings:
    """Read settings from YAML ``text``: its keys over ``defaults`` (by default openlamp's own)."""
    data = load_yaml(name, text)
    if data is None:  # an empty file changes nothing
        data = {}
    if not isinstance(data, dict):
        raise DataError(f"{name} does not hold a mapping of settings")
    base = (defaults or RunSettings()).model_dump(mode="json")
    return validated(RunSettings, _merged(base, _read_old_names(data, name)), name)


def read_settings(source: str | Path, defaults: RunSettings | None = None) -> RunSettings:
    """Read a settings file (``parse_settings``); an unreadable file is a DataError."""
    name, text = read_text(source, "settings file")
    return parse_settings(text, name, defaults)


def profile_names() -> list[str]:
    """The names of the profiles that ship with openlamp (``openlamp/profiles/NAME.yaml``)."""
    folder = resources.files("openlamp") / "profiles"
    return sorted(p.name.removesuffix(".yaml") for p in folder.iterdir() if p.name.endswith(".yaml"))


def read_profile(profile: str | Path, defaults: RunSettings | None = None) -> RunSettings:
    """A profile's settings over ``defaults``: a file of that path, else one of openlamp's by name.

    A profile is a settings file (``parse_settings``) with a reason beside each value; a name that
    is neither a file nor a profile of openlamp's is a ConfigError that lists them.
    """
    if Path(profile).is_file():
        return read_settings(profile, defaults)
    name = str(profile).removesuffix(".yaml")
    packaged = resources.files("openlamp") / "profiles" / f"{name}.yaml"
    if "/" in name or not packaged.is_file():
        known = ", ".join(profile_names())
        raise ConfigError(f"no profile {profile}: neither a file nor one of openlamp's profiles ({known})")
    return parse_settings(packaged.read_text(encoding="utf-8"), f"profile {name}", defaults)


def demo_settings() -> RunSettings:
    """``lamp demo``'s settings: openlamp's defaults under the ``simulated`` profile."""
    return read_profile(DEMO_PROFILE)


def apply_setting(settings: RunSettings, text: str) -> RunSettings:
    """``settings`` with the one setting ``text`` (``section.key=value``, a YAML value) changed.

    ``robot.gicp.max_iterations=60``, ``base.gicp.second_opinion_shift_m=null``,
    ``topics./odom=/husky/odometry/wheel``; an unknown key or a bad value is a ConfigError naming it.
    """
    key, equals, raw = text.partition("=")
    key = key.strip()
    if not equals or not key or not raw.strip():
        raise ConfigError(
            f"--set {text}: give section.key=value, e.g. robot.node_spacing_m=2 (null for none)"
        )
    path = _setting_path(key, text)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        raise ConfigError(
            f"--set {text}: {raw!r} is not a value (a number, true/false, null, [a, b], text)"
        ) from None
    change: Any = value
    for part in reversed(path):
        change = {part: change}
    return validated(RunSettings, _merged(settings.model_dump(mode="json"), change), f"--set {text}")


def _setting_path(key: str, text: str) -> list[str]:
    """The path of a ``--set`` key (its old name's new one), or a ConfigError for a key that is none."""
    section, _, rest = key.partition(".")
    if section == "topics":
        if not rest:
            raise ConfigError(f"--set {text}: give topics.<bag topic>=/<robot>/<kind>")
        return ["topics", rest]  # a topic name may hold dots: the rest of the key is one
    model = _SECTIONS.get(section)
    if model is None or not rest:
        raise ConfigError(f"--set {text}: a key begins with its section, robot, base or topics")
    if rest in model.RENAMED:
        _warn_renamed(f"--set {section}.{rest}: {section}.{rest} is now {section}.{model.RENAMED[rest]}")
        rest = model.RENAMED[rest]
    path = [section, *rest.split(".")]
    current: type[BaseModel] | None = model
    i = 1
    while i < len(path):
        if current is None:
            raise ConfigError(f"--set {text}: {'.'.join(path[:i])} is a value, not a section")
        field = current.model_fields.get(path[i])
        if field is None:
            where = ".".join(path[:i])
            raise ConfigError(f"--set {text}: {where} has no setting {path[i]} (`lamp settings` lists them)")
        current, keyed = _section_of(field.annotation)
        i += 2 if keyed else 1  # in a mapping of sections (fusion.motion_noise.lidar) the next key is free
    return path


def _section_of(annotation: Any) -> tuple[type[BaseModel] | None, bool]:
    """The settings model a field holds (or holds a mapping of: then True), or None for a value."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation, False
    args = get_args(annotation)
    if getattr(annotation, "__origin__", None) is dict and len(args) == 2:
        inner, _ = _section_of(args[1])
        return inner, inner is not None
    for arg in args:  # Optional[Model]
        inner, keyed = _section_of(arg)
        if inner is not None:
            return inner, keyed
    return None, False


def resolve_settings(
    profile: str | Path | None = None,
    settings_file: str | Path | None = None,
    sets: Sequence[str] = (),
    defaults: RunSettings | None = None,
) -> RunSettings:
    """A run's settings: ``defaults`` (openlamp's), then the profile, the file and each set over them."""
    settings = defaults or RunSettings()
    if profile is not None:
        settings = read_profile(profile, settings)
    if settings_file is not None:
        settings = read_settings(settings_file, settings)
    for text in sets:
        settings = apply_setting(settings, text)
    return settings


def settings_yaml(settings: RunSettings, notes: Iterable[str] = ()) -> str:
    """Every setting written out as YAML, each with its doc as a comment, under a header that says
    how to use the file (and ``notes``)."""
    header = (
        "# openlamp run settings: `lamp run MISSION -o OUT --settings settings.yaml` runs with them.\n"
        "# Keep only what you change; a missing key keeps its default. topics maps a bag's own topics\n"
        "# to the names openlamp reads, /<robot>/<kind>: {/velodyne_points: /husky/points, /imu/data:\n"
        "# /husky/imu, /odom: /husky/odometry/wheel} (kinds: points, imu, odometry/lidar|visual|wheel).\n"
    )
    header += "".join(f"# note: {note}\n" for note in notes)
    return header + commented_yaml(_entries(settings))


def write_settings(settings: RunSettings, target: str | Path, notes: Iterable[str] = ()) -> None:
    """Write ``settings_yaml(settings, notes)`` to a file (its folder created)."""
    write_text(target, settings_yaml(settings, notes))


def _entries(model: BaseModel, comments: bool = True) -> tuple[Entry, ...]:
    """A model's fields as commented YAML entries (each section's fields under it)."""
    values = model.model_dump(mode="json")
    out = []
    for name in type(model).model_fields:
        held = getattr(model, name)
        comment = _in_yaml_words(field_doc(type(model), name)) if comments else ""
        if isinstance(held, BaseModel):
            out.append(Entry(name, comment=comment, children=_entries(held, comments)))
        elif isinstance(held, dict):
            children = tuple(
                Entry(str(key), children=_entries(item, comments and i == 0))  # one section's docs once
                if isinstance(item, BaseModel)
                else Entry(str(key), values[name][key])
                for i, (key, item) in enumerate(held.items())
            )
            out.append(Entry(name, comment=comment, children=children))
        else:
            out.append(Entry(name, values[name], comment))
    return tuple(out)


def _in_yaml_words(doc: str) -> str:
    """A docstring's sentence as a YAML comment says it: null, true and false, no reST quotes."""
    words = {"None": "null", "True": "true", "False": "false"}
    return re.sub(r"\b(None|True|False)\b", lambda m: words[m.group(1)], doc.replace("``", ""))


def field_doc(model: type[BaseModel], name: str) -> str:
    """The first sentence of a settings field's docstring (or description), or "" when it has none."""
    field = model.model_fields[name]
    text = field.description or next((d[name] for d in map(_attribute_docs, model.__mro__) if name in d), "")
    paragraph = " ".join(textwrap.dedent(text).strip().split("\n\n")[0].split())
    return re.split(r"(?<=[.!?])\s+(?=[A-Z`(])", paragraph, maxsplit=1)[0]


@cache
def _attribute_docs(cls: type) -> dict[str, str]:
    """The docstrings written under the fields of a class's own body (``name: type = ...`` then a string)."""
    if not (isinstance(cls, type) and issubclass(cls, BaseModel)) or cls is BaseModel:
        return {}
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):  # no source to read (a frozen install)
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs = {}
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = after.value.value
    return docs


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


def suggest_topics(path: BagPaths, robot: str = "robot") -> tuple[dict[str, str], list[str]]:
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
    path: BagPaths, robot: str = "robot", defaults: RunSettings | None = None
) -> tuple[RunSettings, list[str]]:
    """Settings proposed for a one-robot bag, and notes on them: ``defaults`` with its topics map
    (``suggest_topics``) and, from its ``/tf_static``, where its lidar and IMU sit on the base.

    The base frame is the ``child_frame_id`` of its odometry; a sensor whose frame is the base
    frame needs no mount, and one the static tree does not reach from it gets a note instead.
    """
    from scipy.spatial.transform import Rotation

    from openlamp.io.results_mcap import NOT_A_RECORDING, is_results_bag
    from openlamp.io.ros import bag_topics, frame_ids, static_transforms, transform_between

    if is_results_bag(bag_topics(path)):
        raise DataError(f"{bag_name(path)}: {NOT_A_RECORDING}")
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
    if any(kind == "sensor_msgs/msg/PointCloud2" for kind, _ in bag_topics(path).values()):
        note = _point_times(path, topics, chosen.robot.sweep_period_s)
        notes += [note] if note else []
    return chosen.changed(robot=mounts, topics=topics), notes


def _point_times(path: BagPaths, topics: dict[str, str], sweep_period_s: float | None) -> str | None:
    """What a run would do about the point times of the bag's first clouds (None: they carry them)."""
    import itertools

    from openlamp.core.messages import PointCloud
    from openlamp.io.ros import read_bag
    from openlamp.runtime.untimed_sweeps import RATE_SAMPLES, point_time_note

    clouds = (m for m in read_bag(path, topics=topics, warn=False) if isinstance(m, PointCloud))
    return point_time_note(itertools.islice(clouds, RATE_SAMPLES + 1), sweep_period_s)


def old_flag_sets(
    odometry_sigma_scale: float | None = None,
    odometry_rotation_sigma_scale: float | None = None,
    max_closure_sigma: float | None = None,
    second_opinion: float | None = None,
) -> list[tuple[str, str]]:
    """The deprecated options given, each with the ``--set`` that does what it did."""
    given = [
        ("--odometry-sigma-scale", "robot.odometry_sigma_scale", odometry_sigma_scale),
        (
            "--odometry-rotation-sigma-scale",
            "robot.odometry_rotation_sigma_scale",
            odometry_rotation_sigma_scale,
        ),
        ("--max-closure-sigma", "robot.max_closure_sigma_m", max_closure_sigma),
        (
            "--second-opinion",
            "base.gicp.second_opinion_shift_m",
            None if second_opinion is None else second_opinion or "null",
        ),
    ]
    return [
        (flag, f"{key}={value!r}" if isinstance(value, float) else f"{key}={value}")
        for flag, key, value in given
        if value is not None
    ]
