"""Run settings files: partial files over defaults, a full round trip, and clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from openlamp.cli.run_cmd import demo_settings
from openlamp.errors import ConfigError, DataError
from openlamp.nodes.config import BaseConfig, RobotConfig
from openlamp.runs.settings import RunSettings, parse_settings, read_settings, settings_yaml, write_settings


def test_a_partial_file_changes_only_its_keys_nested_ones_included() -> None:
    text = """
robot:
  node_spacing_m: 2
  scan_filter:
    target_points: 2000
base:
  gicp:
    ambiguity_shift_m: null
  budget_per_step: 6
"""
    settings = parse_settings(text, "partial.yaml")
    defaults = RunSettings()
    assert settings.robot.node_spacing_m == 2.0
    assert settings.robot.scan_filter.target_points == 2000
    assert settings.base.gicp.ambiguity_shift_m is None and settings.base.budget_per_step == 6
    # Everything else, down to the siblings of the changed nested keys, keeps its default.
    assert settings.robot.scan_filter.voxel_m == defaults.robot.scan_filter.voxel_m
    assert settings.base.gicp.max_iterations == defaults.base.gicp.max_iterations
    expected_robot = defaults.robot.model_dump()
    expected_robot["node_spacing_m"] = 2.0
    expected_robot["scan_filter"]["target_points"] = 2000
    assert settings.robot.model_dump() == expected_robot


def test_topics_are_read_with_their_slashes_and_written_back() -> None:
    settings = parse_settings("topics:\n  velodyne_points: husky/points\n  /odom: /husky/odometry/wheel\n")
    assert settings.topics == {"/velodyne_points": "/husky/points", "/odom": "/husky/odometry/wheel"}
    assert parse_settings(settings_yaml(settings)) == settings
    assert RunSettings().topics == {} and parse_settings("topics:\n") == RunSettings()


def test_an_empty_file_or_a_missing_section_keeps_the_defaults() -> None:
    assert parse_settings("", "empty.yaml") == RunSettings()
    assert parse_settings("# nothing but a comment\n", "c.yaml") == RunSettings()
    only_base = parse_settings("base:\n  min_solve_gap_s: 20\n", "b.yaml")
    assert only_base.robot == RobotConfig() and only_base.base.min_solve_gap_s == 20.0


def test_the_file_goes_over_the_given_defaults_not_openlamps() -> None:
    demo = demo_settings()
    settings = parse_settings("robot:\n  odometry_sigma_scale: 2\n", "d.yaml", demo)
    assert settings.robot.odometry_sigma_scale == 2.0
    # the demo's other robot settings stay
    assert settings.robot.max_translation_sigma_m == demo.robot.max_translation_sigma_m
    assert settings.robot.odometry_rotation_sigma_scale == demo.robot.odometry_rotation_sigma_scale


def test_written_settings_read_back_equal_every_field(tmp_path: Path) -> None:
    changed = parse_settings(
        "robot:\n  node_spacing_m: 1.5\n  max_translation_sigma_m: 0.8\nbase:\n  descriptor_candidates: 3\n"
    )
    for settings in (RunSettings(), demo_settings(), changed):
        path = tmp_path / "settings.yaml"
        write_settings(settings, path)
        assert read_settings(path) == settings
        text = path.read_text()
        assert text.startswith("# openlamp run settings")
        # every field is written out, so the file documents the run by itself
        data = yaml.safe_load(text)
        assert set(data) == {"robot", "base", "topics"}
        assert set(data["robot"]) == set(RobotConfig.model_fields)
        assert set(data["base"]) == set(BaseConfig.model_fields)
    assert settings_yaml(changed) != settings_yaml(RunSettings())


@pytest.mark.parametrize(
    ("text", "kind", "expected"),
    [
        ("robot:\n  node_spacing: 2\n", ConfigError, "bad.yaml: robot.node_spacing: Extra inputs"),
        ("robot:\n  node_spacing_m: -1\n", ConfigError, "bad.yaml: robot.node_spacing_m: Input should be"),
        ("robot:\n  node_spacing_m: two\n", ConfigError, "bad.yaml: robot.node_spacing_m:"),
        ("base:\n  gicp:\n    max_iterations: 0\n", ConfigError, "bad.yaml: base.gicp.max_iterations:"),
        ("robots:\n  node_spacing_m: 2\n", ConfigError, "bad.yaml: robots: Extra inputs"),
        ("robot: 3\n", ConfigError, "bad.yaml: robot: Input should be a valid dictionary"),
        ("topics:\n  /odom: /odometry\n", ConfigError, "bad.yaml: topics: Value error, topic /odom"),
        ("topics:\n  - /odom\n", ConfigError, "bad.yaml: topics: Value error, topics must map"),
        ("- robot\n- base\n", DataError, "bad.yaml does not hold a mapping"),
        ("robot: [\n", DataError, "bad.yaml is not valid YAML (line 2)"),
    ],
)
def test_a_bad_file_is_one_error_that_names_the_key(text: str, kind: type[Exception], expected: str) -> None:
    with pytest.raises(kind) as caught:
        parse_settings(text, "bad.yaml")
    assert str(caught.value).startswith(expected), str(caught.value)


def test_a_file_that_cannot_be_read_is_a_data_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"cannot read settings file .*missing\.yaml"):
        read_settings(tmp_path / "missing.yaml")


def test_changed_settings_are_validated() -> None:
    settings = RunSettings().changed(robot={"odometry_sigma_scale": 3.0})
    assert settings.robot.odometry_sigma_scale == 3.0 and settings.base == BaseConfig()
    with pytest.raises(ValueError, match="node_spacing_m"):
        RunSettings().changed(robot={"node_spacing_m": 0.0})
