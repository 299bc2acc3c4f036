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

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

from openlamp.errors import ConfigError, DataError
from openlamp.io.files import load_yaml, read_text, validated, write_text
from openlamp.io.ros import topic_map
from openlamp.lamp.base import BaseConfig
from openlamp.lamp.robot import RobotConfig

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

    def changed(self, robot: dict[str, Any] | None = None, base: dict[str, Any] | None = None) -> RunSettings:
        """These settings with some top-level keys of ``robot`` and ``base`` replaced (validated)."""
        data = self.model_dump(mode="json")
        data["robot"].update(robot or {})
        data["base"].update(base or {})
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


def settings_yaml(settings: RunSettings) -> str:
    """Every setting written out as YAML, with a header that says how to use the file."""
    header = (
        "# openlamp run settings: `lamp run MISSION -o OUT --settings settings.yaml` runs with them.\n"
        "# Keep only what you change; a missing key keeps its default. topics maps a bag's own topics\n"
        "# to the names openlamp reads, /<robot>/<kind>: {/velodyne_points: /husky/points, /imu/data:\n"
        "# /husky/imu, /odom: /husky/odometry/wheel} (kinds: points, imu, odometry/lidar|visual|wheel).\n"
    )
    return header + str(yaml.safe_dump(settings.model_dump(mode="json"), sort_keys=False))


def write_settings(settings: RunSettings, target: str | Path) -> None:
    """Write ``settings_yaml(settings)`` to a file (its folder created)."""
    write_text(target, settings_yaml(settings))


def _merged(defaults: dict[str, Any], changes: dict[Any, Any]) -> dict[Any, Any]:
    """``defaults`` with ``changes`` laid over it, mapping into mapping; other values replace."""
    out: dict[Any, Any] = dict(defaults)
    for key, value in changes.items():
        inner = out.get(key)
        out[key] = _merged(inner, value) if isinstance(inner, dict) and isinstance(value, dict) else value
    return out
