"""`lamp settings`, `--profile`, `--set` and the deprecated options of `lamp run` and `lamp demo`, on the
command line (each run here stops at its settings or at a folder that is not a bag, before any replay)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner, Result

from openlamp.cli.main import app
from openlamp.runs.settings import RunSettings, demo_settings, parse_settings, read_settings

runner = CliRunner()
WIDE = {"COLUMNS": "250"}


def _lines(result: Result) -> list[str]:
    return [line for line in result.output.splitlines() if line.strip()]


@pytest.fixture
def junk(tmp_path: Path) -> Path:
    """A folder that is not a bag: `lamp run` on it reads its settings, then stops with one error."""
    folder = tmp_path / "junk"
    folder.mkdir()
    return folder


def test_lamp_settings_prints_a_profile_by_name_or_by_file(tmp_path: Path) -> None:
    by_name = runner.invoke(app, ["settings", "--profile", "simulated"])
    assert by_name.exit_code == 0, by_name.output
    assert parse_settings(by_name.output) == demo_settings()
    assert runner.invoke(app, ["settings", "--demo"]).output == by_name.output
    mine = tmp_path / "mine.yaml"
    mine.write_text("robot:\n  node_spacing_m: 2.5  # a slow survey\n")
    by_file = runner.invoke(app, ["settings", "--profile", str(mine), "-o", str(tmp_path / "out.yaml")])
    assert by_file.exit_code == 0 and by_file.output == ""
    assert read_settings(tmp_path / "out.yaml") == RunSettings().changed(robot={"node_spacing_m": 2.5})


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["settings", "--profile", "nope"], "error: no profile nope: neither a file nor one of openlamp's"),
        (["settings", "--demo", "--profile", "simulated"], "error: --demo is --profile simulated: give one"),
    ],
)
def test_lamp_settings_refuses_a_missing_profile_in_one_line(args: list[str], message: str) -> None:
    result = runner.invoke(app, args, env=WIDE)
    assert result.exit_code == 1 and len(_lines(result)) == 1 and _lines(result)[0].startswith(message)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            ["--profile", "nope"],
            "error: no profile nope: neither a file nor one of openlamp's profiles (simulated)",
        ),
        (
            ["--set", "robot.node_spacin_m=2"],
            "error: --set robot.node_spacin_m=2: robot has no setting node_spacin_m",
        ),
        (
            ["--set", "robot.node_spacing_m=0"],
            "error: --set robot.node_spacing_m=0: robot.node_spacing_m = 0 m: Input",
        ),
        (["--set", "robot.node_spacing_m"], "error: --set robot.node_spacing_m: give section.key=value"),
    ],
)
def test_a_bad_profile_or_set_is_one_error_before_anything_runs(
    junk: Path, tmp_path: Path, extra: list[str], message: str
) -> None:
    for command in (
        ["run", str(junk), "-o", str(tmp_path / "never")],
        ["demo", "-o", str(tmp_path / "never")],
    ):
        result = runner.invoke(app, [*command, *extra], env=WIDE)
        assert result.exit_code == 1, result.output
        assert len(_lines(result)) == 1 and _lines(result)[0].startswith(message), result.output
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize(
    ("option", "value", "instead"),
    [
        ("--odometry-sigma-scale", "3", "--set robot.odometry_sigma_scale=3.0"),
        ("--odometry-rotation-sigma-scale", "0.5", "--set robot.odometry_rotation_sigma_scale=0.5"),
        ("--max-closure-sigma", "0.3", "--set robot.max_closure_sigma_m=0.3"),
        ("--second-opinion", "1.5", "--set base.gicp.second_opinion_shift_m=1.5"),
        ("--second-opinion", "0", "--set base.gicp.second_opinion_shift_m=null"),
    ],
)
def test_a_deprecated_option_still_works_and_says_what_replaces_it(
    junk: Path, tmp_path: Path, option: str, value: str, instead: str
) -> None:
    result = runner.invoke(app, ["run", str(junk), "-o", str(tmp_path / "o"), option, value], env=WIDE)
    assert result.exit_code == 1  # the folder is not a bag: the settings were read before that
    deprecation, error = _lines(result)
    assert deprecation == f"deprecated: {option} goes in the next release: use {instead}"
    assert error.startswith("error: ") and str(junk) in error


def test_a_settings_file_of_old_names_runs_with_one_line_for_each(junk: Path, tmp_path: Path) -> None:
    old = tmp_path / "old.yaml"
    old.write_text("robot:\n  max_translation_sigma_m: 0.7\nbase:\n  warm_solves: false\n")
    args = [
        "run",
        str(junk),
        "-o",
        str(tmp_path / "o"),
        "--settings",
        str(old),
        "--set",
        "robot.degeneracy=0.04",
    ]
    result = runner.invoke(app, args, env=WIDE)
    lines = _lines(result)
    assert result.exit_code == 1 and len(lines) == 4 and lines[-1].startswith("error: "), result.output
    tail = "(the old name is read until the next release)"
    assert lines[:3] == [
        f"deprecated: {old}: robot.max_translation_sigma_m is now robot.max_closure_sigma_m {tail}",
        f"deprecated: {old}: base.warm_solves is now base.experiments.warm_solves {tail}",
        f"deprecated: --set robot.degeneracy: robot.degeneracy is now robot.odometry_degeneracy_share {tail}",
    ]
