"""lamp simulate, run for real: a mission folder, its re-creation from mission.yaml, and one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner, Result

from openlamp.cli.main import app
from openlamp.io.ros import bag_topics
from openlamp.sim.recording import read_mission_config

runner = CliRunner()
ARGS = ["--robots", "1", "--duration", "60", "--seed", "3"]


def simulate(*args: str, env: dict[str, str] | None = None) -> Result:
    return runner.invoke(app, ["simulate", *args], env=env)


def same_bag(a: Path, b: Path) -> bool:
    return all(
        (a / "bag" / n).read_bytes() == (b / "bag" / n).read_bytes() for n in ("bag.mcap", "metadata.yaml")
    )


def assert_one_line_error(result: Result, *words: str) -> None:
    assert result.exit_code == 1, result.output
    assert isinstance(result.exception, SystemExit)  # a clean exit, not an exception escaping
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for word in words:
        assert word in lines[0]


@pytest.fixture(scope="module")
def first(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Result]:
    out = tmp_path_factory.mktemp("cli") / "mission"
    return out, simulate("-o", str(out), *ARGS)


def test_lamp_simulate_writes_the_mission_folder_and_prints_its_table(first: tuple[Path, Result]) -> None:
    out, result = first
    assert result.exit_code == 0, result.output
    for name in ("mission.yaml", "bag/bag.mcap", "bag/metadata.yaml", "ground_truth/alpha.tum"):
        assert (out / name).is_file(), name
    config = read_mission_config(out / "mission.yaml")
    assert (config.robots, config.duration_s, config.seed, config.world) == (1, 60.0, 3, "tunnels")
    topics = bag_topics(out / "bag")
    assert {t.split("/")[1] for t in topics} == {"alpha"}
    text = result.output
    assert "lamp simulate: tunnels, seed 3" in text
    for column in ("robot", "distance", "duration", "scans"):
        assert column in text
    (row,) = [line for line in text.splitlines() if "alpha" in line]
    cells = [c.strip() for c in row.strip("│┃| ").split("│")]
    assert cells[0] == "alpha" and 45 <= int(cells[2].removesuffix(" s")) <= 60
    assert int(cells[3]) == topics["/alpha/points"][1] > 50
    assert f"{sum(count for _, count in topics.values()):,} messages" in text


def test_lamp_simulate_config_re_creates_the_same_bag(first: tuple[Path, Result], tmp_path: Path) -> None:
    out, _ = first
    again = tmp_path / "again"
    # The options given the first time are given again (see the next test for why).
    result = simulate("--config", str(out / "mission.yaml"), "-o", str(again), "--robots", "1", "--seed", "3")
    assert result.exit_code == 0, result.output
    assert same_bag(out, again)
    assert (again / "mission.yaml").read_text() == (out / "mission.yaml").read_text()


def test_lamp_simulate_config_alone_re_creates_the_same_bag(
    first: tuple[Path, Result], tmp_path: Path
) -> None:
    out, _ = first
    again = tmp_path / "again"
    result = simulate("--config", str(out / "mission.yaml"), "-o", str(again))
    assert result.exit_code == 0, result.output
    assert same_bag(out, again)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--robots", "0"], ["bad option robots"]),
        (["--robots", "9"], ["bad option robots"]),
        (["--duration", "-5"], ["bad option duration_s", "greater than 0"]),
        (["--world", "nosuchfile"], ["--world nosuchfile"]),
        (["--config", "nosuch.yaml"], ["cannot read mission settings", "nosuch.yaml"]),
    ],
)
def test_bad_options_exit_1_with_a_one_line_error(tmp_path: Path, args: list[str], words: list[str]) -> None:
    out = tmp_path / "mission"
    assert_one_line_error(simulate("-o", str(out), *args), *words)
    assert not out.exists()


def test_a_bad_mission_yaml_is_a_one_line_error(tmp_path: Path) -> None:
    config = tmp_path / "mission.yaml"
    config.write_text("robots: 1\nrobotz: 2\n")
    assert_one_line_error(simulate("-o", str(tmp_path / "out"), "--config", str(config)), "robotz")


def test_world_mine_without_the_map_says_how_to_fix_it_in_one_line(tmp_path: Path) -> None:
    out = tmp_path / "out"
    missing = tmp_path / "nowhere" / "mine_jinchuan_a.pcd"
    result = simulate("-o", str(out), "--world", "mine", env={"OPENLAMP_MINE": str(missing)})
    # Long, and still one line (rich would wrap it at 80 columns without soft wrapping).
    assert_one_line_error(result, "OPENLAMP_MINE=", "no such file", "mine_jinchuan_a.pcd")
    assert len(result.output.strip()) > 100
    assert not out.exists()
