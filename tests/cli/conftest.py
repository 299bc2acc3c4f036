"""A small simulated mission and its full `lamp run`, shared by the CLI tests that need them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.sim.mission import Mission
from openlamp.sim.recording import write_mission


@dataclass(frozen=True)
class FullRun:
    """The output folder of `lamp run MISSION -o OUT` and what it printed."""

    folder: Path
    exit_code: int
    output: str


@pytest.fixture(scope="session")
def mission_folder(two_robots_80s: Mission, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two robots, 80 s, procedural tunnels (no shared data needed), as a mission folder."""
    folder = tmp_path_factory.mktemp("mission")
    write_mission(two_robots_80s, folder, workers=0)
    return folder


@pytest.fixture(scope="session")
def full_run(mission_folder: Path, tmp_path_factory: pytest.TempPathFactory) -> FullRun:
    """The mission through robots and base station, once for every test that reads the outputs."""
    out = tmp_path_factory.mktemp("run") / "full"
    result = CliRunner().invoke(app, ["run", str(mission_folder), "-o", str(out)], env={"COLUMNS": "200"})
    return FullRun(out, result.exit_code, result.output)
