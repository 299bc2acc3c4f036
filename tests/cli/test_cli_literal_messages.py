"""Messages print paths and file contents literally: no rich markup ([red]) and no emoji codes (:smile:)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app

runner = CliRunner()
WIDE = {"COLUMNS": "250"}
ODD = "[red]x:smile:[bold]"  # a folder name rich would read as two styles and an emoji


@pytest.fixture
def odd(tmp_path: Path) -> Path:
    folder = tmp_path / ODD
    folder.mkdir()
    return folder


def test_an_error_naming_an_odd_path_keeps_it_and_its_line_number(odd: Path) -> None:
    graph = odd / "g.g2o"
    graph.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 oops\n")
    result = runner.invoke(app, ["optimize", str(graph), "-o", str(odd / "o.g2o")], env=WIDE)
    assert result.exit_code == 1
    assert f"error: {graph}:3: EDGE_SE2 needs 11 fields" in result.output, result.output


def test_a_bad_settings_file_under_an_odd_path_is_named_literally(odd: Path, tmp_path: Path) -> None:
    settings = odd / "bad.yaml"
    settings.write_text("robot: [\n")
    args = ["run", str(tmp_path / "mission"), "-o", str(tmp_path / "out"), "--settings", str(settings)]
    result = runner.invoke(app, args, env=WIDE)
    assert result.exit_code == 1
    assert f"{settings} is not valid YAML (line 2)" in result.output, result.output


def test_a_table_and_a_wrote_line_show_an_odd_path_literally(odd: Path) -> None:
    graph = odd / "ok.g2o"
    graph.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n")
    result = runner.invoke(app, ["optimize", str(graph), "-o", str(odd / "o.g2o")], env=WIDE)
    assert result.exit_code == 0, result.output
    assert f"{odd / 'o.g2o'}" in result.output, result.output
    assert "\U0001f604" not in result.output
