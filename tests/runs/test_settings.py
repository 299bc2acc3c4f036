"""Run settings: partial files over defaults, profiles, --set, the commented file's round trip, old names
and clear errors."""

from __future__ import annotations

from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Any, get_args

import pytest
import yaml
from pydantic import BaseModel

from openlamp.errors import ConfigError, DataError
from openlamp.frontend.fusion import MotionNoise
from openlamp.nodes.config import BaseConfig, BaseExperiments, RobotConfig
from openlamp.runs.settings import (
    RenamedSetting,
    RunSettings,
    apply_setting,
    demo_settings,
    field_doc,
    parse_settings,
    profile_names,
    read_profile,
    read_settings,
    resolve_settings,
    settings_yaml,
    write_settings,
)


def test_a_partial_file_changes_only_its_keys_nested_ones_included() -> None:
    text = """
robot:
  node_spacing_m: 2
  scan_filter:
    target_points: 2000
base:
  gicp:
    second_opinion_shift_m: null
  budget_per_step: 6
"""
    settings = parse_settings(text, "partial.yaml")
    defaults = RunSettings()
    assert settings.robot.node_spacing_m == 2.0
    assert settings.robot.scan_filter.target_points == 2000
    assert settings.base.gicp.second_opinion_shift_m is None and settings.base.budget_per_step == 6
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
    assert settings.robot.max_closure_sigma_m == demo.robot.max_closure_sigma_m
    assert settings.robot.odometry_rotation_sigma_scale == demo.robot.odometry_rotation_sigma_scale


def test_written_settings_read_back_equal_every_field(tmp_path: Path) -> None:
    changed = parse_settings(
        "robot:\n  node_spacing_m: 1.5\n  max_closure_sigma_m: 0.8\nbase:\n  descriptor_candidates: 3\n"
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
        (
            "robot:\n  node_spacing_m: -1\n",
            ConfigError,
            "bad.yaml: robot.node_spacing_m = -1 m: Input should be greater than 0 "
            "(allowed: more than 0 and at most 10000 m)",
        ),
        ("robot:\n  node_spacing_m: two\n", ConfigError, "bad.yaml: robot.node_spacing_m = 'two':"),
        (
            "base:\n  gicp:\n    max_iterations: 0\n",
            ConfigError,
            "bad.yaml: base.gicp.max_iterations = 0: Input should be greater than or equal to 1 "
            "(allowed: 1 to 100000)",
        ),
        ("robots:\n  node_spacing_m: 2\n", ConfigError, "bad.yaml: robots: Extra inputs"),
        ("robot: 3\n", ConfigError, "bad.yaml: robot = 3: Input should be a valid dictionary"),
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


# ------------------------------------------------------------------------------------ profiles


def test_a_profile_by_name_is_the_packaged_file_over_the_defaults() -> None:
    assert "simulated" in profile_names()
    simulated = read_profile("simulated")
    assert read_profile("simulated.yaml") == simulated == demo_settings()
    # lamp demo needs nothing beyond lamp run's defaults: the robots calibrate their own odometry.
    assert simulated == RunSettings()
    assert simulated.base == BaseConfig() and simulated.topics == {}


def test_every_value_of_a_packaged_profile_has_its_reason_in_a_comment() -> None:
    for name in profile_names():
        lines = (resources.files("openlamp") / "profiles" / f"{name}.yaml").read_text().splitlines()
        for i, line in enumerate(lines):
            is_value = ":" in line and not line.lstrip().startswith("#") and not line.rstrip().endswith(":")
            if is_value:
                assert lines[i - 1].lstrip().startswith("# "), (name, line)


def test_a_profile_by_file_and_a_missing_profile(tmp_path: Path) -> None:
    mine = tmp_path / "mine.yaml"
    mine.write_text("robot:\n  node_spacing_m: 2  # keyed scans 2 m apart: a long, slow survey\n")
    assert read_profile(mine).robot.node_spacing_m == 2.0
    given = RunSettings().changed(robot={"odometry_sigma_scale": 4.0})
    assert read_profile(str(mine), given).robot.odometry_sigma_scale == 4.0  # over the defaults given
    with pytest.raises(
        ConfigError, match=r"no profile nope: neither a file nor one of openlamp's .*simulated"
    ):
        read_profile("nope")
    with pytest.raises(ConfigError, match="no profile"):
        read_profile(tmp_path / "missing.yaml")


def test_defaults_then_profile_then_file_then_each_set(tmp_path: Path) -> None:
    settings_file = tmp_path / "s.yaml"
    settings_file.write_text("robot:\n  odometry_sigma_scale: 2\n  node_spacing_m: 1.5\n")
    profile = tmp_path / "profile.yaml"
    profile.write_text(
        "robot:\n  # sigmas known to be 4x too small\n  odometry_sigma_scale: 4\n"
        "  # and rotation ones right\n  odometry_rotation_sigma_scale: 1\n"
    )
    assert resolve_settings() == RunSettings()
    assert resolve_settings("simulated") == demo_settings()
    over = resolve_settings(str(profile), settings_file)
    assert over.robot.odometry_sigma_scale == 2.0  # the file over the profile
    assert over.robot.odometry_rotation_sigma_scale == 1.0  # the profile where the file is silent
    sets = [
        "robot.odometry_sigma_scale=3",
        "robot.odometry_sigma_scale=2.5",
        "base.gicp.second_opinion_shift_m=null",
    ]
    last = resolve_settings(str(profile), settings_file, sets)
    assert last.robot.odometry_sigma_scale == 2.5  # each set over the file, the last one last
    assert last.robot.node_spacing_m == 1.5 and last.base.gicp.second_opinion_shift_m is None
    assert resolve_settings(defaults=demo_settings()) == demo_settings()


# ----------------------------------------------------------------------------------------- --set


@pytest.mark.parametrize(
    ("text", "check"),
    [
        ("robot.node_spacing_m=2", lambda s: s.robot.node_spacing_m == 2.0),
        ("base.gicp.second_opinion_shift_m=0.5", lambda s: s.base.gicp.second_opinion_shift_m == 0.5),
        ("base.descriptors=null", lambda s: s.base.descriptors is None),
        ("robot.lidar_mount=[0, 0, 0.2, 0, 0, 90]", lambda s: s.robot.lidar_mount == (0, 0, 0.2, 0, 0, 90)),
        (
            "robot.fusion.motion_noise.wheel.always=true",
            lambda s: s.robot.fusion.motion_noise["wheel"].always,
        ),
        ("robot.experiments.incremental_pcm=false", lambda s: not s.robot.experiments.incremental_pcm),
        ("topics./odom=/husky/odometry/wheel", lambda s: s.topics == {"/odom": "/husky/odometry/wheel"}),
        (" robot.scan_filter.voxel_m = 0.3", lambda s: s.robot.scan_filter.voxel_m == 0.3),
    ],
)
def test_a_set_changes_one_setting_and_keeps_the_rest(text: str, check: Any) -> None:
    changed = apply_setting(RunSettings(), text)
    assert check(changed)
    key = text.strip().partition("=")[0].strip()
    section = key.partition(".")[0]
    others = [s for s in ("robot", "base", "topics") if s != section]
    assert all(getattr(changed, s) == getattr(RunSettings(), s) for s in others)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("robot.node_spacin_m=2", "--set robot.node_spacin_m=2: robot has no setting node_spacin_m"),
        (
            "robot.gicp.max_iteration=3",
            "--set robot.gicp.max_iteration=3: robot.gicp has no setting max_iteration",
        ),
        ("robots.node_spacing_m=2", "a key begins with its section, robot, base or topics"),
        ("robot=3", "a key begins with its section"),
        ("robot.node_spacing_m.x=1", "robot.node_spacing_m is a value, not a section"),
        ("robot.node_spacing_m", "give section.key=value"),
        ("robot.node_spacing_m=", "give section.key=value"),
        (
            "robot.node_spacing_m=-1",
            "--set robot.node_spacing_m=-1: robot.node_spacing_m = -1 m: Input should be greater",
        ),
        (
            "robot.node_spacing_m=two",
            "--set robot.node_spacing_m=two: robot.node_spacing_m = 'two': Input should be",
        ),
        ("robot.lidar_mount=[0, 1", "is not a value"),
        ("topics./odom=/odometry", "topics: Value error, topic /odom"),
    ],
)
def test_a_bad_set_is_one_error_that_names_it(text: str, expected: str) -> None:
    with pytest.raises(ConfigError) as caught:
        apply_setting(RunSettings(), text)
    assert expected in str(caught.value) and "\n" not in str(caught.value), str(caught.value)


# ----------------------------------------------------------------------------------- commented YAML


def _models(model: type[BaseModel]) -> Iterator[type[BaseModel]]:
    """``model`` and every settings model under it."""
    yield model
    for field in model.model_fields.values():
        for arg in (field.annotation, *get_args(field.annotation)):
            for inner in (arg, *get_args(arg)):
                if isinstance(inner, type) and issubclass(inner, BaseModel):
                    yield from _models(inner)


def test_every_setting_has_a_one_sentence_doc() -> None:
    missing, long = [], []
    for model in set(_models(RunSettings)):
        for name in model.model_fields:
            doc = field_doc(model, name)
            if not doc:
                missing.append(f"{model.__name__}.{name}")
            elif len(doc) > 160:
                long.append(f"{model.__name__}.{name}: {doc}")
    assert not missing, missing
    assert not long, long


def test_lamp_settings_writes_each_doc_as_a_comment_above_its_key() -> None:
    text = settings_yaml(demo_settings())
    lines = text.splitlines()
    keyed = [i for i, line in enumerate(lines) if line.strip() and not line.lstrip().startswith("#")]
    assert (
        lines[keyed[0]] == "robot:"
        and lines[keyed[0] - 1] == "# The settings of every robot (the same for each)."
    )
    spacing = next(i for i in keyed if lines[i].strip().startswith("node_spacing_m:"))
    assert lines[spacing - 1] == "  # " + field_doc(RobotConfig, "node_spacing_m")
    # Every key has its comment, but the sources of the fusion's motion noise (a mapping of one
    # section), whose keys are commented under the first source only.
    bare = [lines[i].strip() for i in keyed if not lines[i - 1].lstrip().startswith("#")]
    noise = [f"{name}: {value}" for name, value in MotionNoise().model_dump(mode="json").items()]
    assert bare[:2] == ["lidar:", "visual:"] and bare[-len(noise) - 1] == "wheel:"
    expected = ["lidar:", "visual:", *[n.split(":")[0] + ":" for n in noise], "wheel:"]
    assert [line.split(":")[0] + ":" for line in bare] == [*expected, *expected[2:-1]]
    assert "``" not in text and "None" not in text  # YAML's words: null, true and false
    assert "mount: [0.0, 0.0, 0.0" in text  # a list beside its key


@pytest.mark.parametrize("which", ["defaults", "demo", "changed"])
def test_the_commented_file_reads_back_as_the_same_settings(which: str, tmp_path: Path) -> None:
    settings = {
        "defaults": RunSettings(),
        "demo": demo_settings(),
        "changed": resolve_settings(
            sets=[
                "robot.lidar_mount=[0.1, 0, 0.25, 0, 0, 90]",
                "base.descriptors=null",
                "robot.fusion.motion_noise.wheel.translation_sigma_m=1.0e-7",
                "topics./velodyne_points=/husky/points",
                "topics./imu/data=/husky/imu",
            ]
        ),
    }[which]
    assert parse_settings(settings_yaml(settings, ["a note: with a colon"])) == settings
    write_settings(settings, tmp_path / "s.yaml")
    assert read_settings(tmp_path / "s.yaml") == settings


# ------------------------------------------------------------------------------------- old names

OLD_FILE = """
robot:
  max_translation_sigma_m: 0.7
  degeneracy: 0.04
  incremental_pcm: false
  revise_artifacts: false
  gicp:
    degeneracy: 0.12
base:
  max_translation_sigma_m: 0.6
  incremental_pcm: false
  warm_solves: false
  cold_final_solve: true
  gicp:
    degeneracy: 0.11
    ambiguity_shift_m: 3.0
"""

NEW_FILE = """
robot:
  max_closure_sigma_m: 0.7
  odometry_degeneracy_share: 0.04
  experiments: {incremental_pcm: false, revise_artifacts: false}
  gicp:
    closure_degeneracy_share: 0.12
base:
  max_closure_sigma_m: 0.6
  experiments: {incremental_pcm: false, warm_solves: false, cold_final_solve: true}
  gicp:
    closure_degeneracy_share: 0.11
    second_opinion_shift_m: 3.0
"""


def test_a_settings_file_of_old_names_reads_as_the_new_with_a_warning_for_each() -> None:
    with pytest.warns(RenamedSetting) as caught:
        old = parse_settings(OLD_FILE, "old.yaml")
    assert old == parse_settings(NEW_FILE, "new.yaml") != RunSettings()
    said = sorted(str(w.message) for w in caught)
    assert len(said) == 11 and all(m.startswith("old.yaml: ") for m in said)
    tail = " (the old name is read until the next release)"
    assert f"old.yaml: robot.max_translation_sigma_m is now robot.max_closure_sigma_m{tail}" in said
    assert f"old.yaml: robot.gicp.degeneracy is now robot.gicp.closure_degeneracy_share{tail}" in said
    assert f"old.yaml: base.warm_solves is now base.experiments.warm_solves{tail}" in said
    assert f"old.yaml: base.gicp.ambiguity_shift_m is now base.gicp.second_opinion_shift_m{tail}" in said


def test_the_settings_a_run_wrote_before_the_renames_read_as_they_were() -> None:
    # The file a run of the release before wrote: every field, under the names it had then.
    data = yaml.safe_load(settings_yaml(demo_settings()))
    for section, model in (("robot", RobotConfig), ("base", BaseConfig)):
        for old, new in model.RENAMED.items():
            *parents, key = new.split(".")
            holder = data[section]
            for part in parents:
                holder = holder[part]
            value = holder.pop(key)
            *old_parents, old_key = old.split(".")
            target = data[section]
            for part in old_parents:
                target = target[part]
            target[old_key] = value
        data[section].pop("experiments")
    with pytest.warns(RenamedSetting):
        assert parse_settings(yaml.safe_dump(data), "settings.yaml") == demo_settings()


def test_an_old_and_a_new_name_together_are_refused() -> None:
    with pytest.raises(
        ConfigError, match=r"both\.yaml: robot: max_translation_sigma_m and max_closure_sigma_m"
    ):
        parse_settings("robot:\n  max_translation_sigma_m: 1\n  max_closure_sigma_m: 2\n", "both.yaml")


def test_a_set_of_an_old_name_and_old_python_keywords_still_work_with_a_warning() -> None:
    with pytest.warns(RenamedSetting, match="robot.degeneracy is now robot.odometry_degeneracy_share"):
        assert apply_setting(RunSettings(), "robot.degeneracy=0.04").robot.odometry_degeneracy_share == 0.04
    with pytest.warns(
        RenamedSetting, match="base.gicp.ambiguity_shift_m is now base.gicp.second_opinion_shift_m"
    ):
        changed = apply_setting(RunSettings(), "base.gicp.ambiguity_shift_m=null")
    assert changed.base.gicp.second_opinion_shift_m is None
    with pytest.warns(
        DeprecationWarning, match="RobotConfig: max_translation_sigma_m is now max_closure_sigma_m"
    ):
        assert RobotConfig(**{"max_translation_sigma_m": 0.5}) == RobotConfig(max_closure_sigma_m=0.5)
    with pytest.warns(DeprecationWarning, match="BaseConfig: warm_solves is now experiments.warm_solves"):
        config = BaseConfig.model_validate({"warm_solves": False})
    assert config.experiments == BaseExperiments(warm_solves=False)
