"""A graph whose solve needs more memory than the machine has is refused in one line, not killed."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from openlamp.backend.solve_memory import MAX_LINE_BYTES, solve_bytes
from openlamp.cli.main import app
from openlamp.io.g2o import read_g2o
from openlamp.runs.optimize_outputs import available_memory

runner = CliRunner()


def _chain(path: Path, n: int) -> None:
    lines = [f"VERTEX_SE2 {i} {i} 0 0" for i in range(n)]
    lines += [f"EDGE_SE2 {i} {i + 1} 1 0 0 100 0 0 100 0 1000" for i in range(n - 1)]
    path.write_text("\n".join(lines) + "\n")


def _one_line_error(output: str, *words: str) -> None:
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), output
    for word in words:
        assert word in lines[0], (word, lines[0])


def test_a_graph_too_large_for_the_memory_is_refused_before_the_solve(tmp_path: Path) -> None:
    graph, out = tmp_path / "g.g2o", tmp_path / "o.g2o"
    _chain(graph, 2_000)
    need = solve_bytes(3_999, 2)
    args = ["optimize", str(graph), "-o", str(out), "-q"]
    refused = runner.invoke(app, args, env={"OPENLAMP_AVAILABLE_MEMORY": str(need - 1)})
    assert refused.exit_code == 1
    _one_line_error(refused.output, "3,999 nodes and edges", "GB of memory", "is available")
    assert not out.exists()
    done = runner.invoke(app, args, env={"OPENLAMP_AVAILABLE_MEMORY": str(need)})
    assert done.exit_code == 0, done.output
    assert len(read_g2o(out)) == 2_000


def test_a_file_far_too_large_is_refused_before_it_is_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import openlamp.runs.optimize_outputs as outputs

    graph = tmp_path / "g.g2o"
    _chain(graph, 2_000)
    lines = graph.stat().st_size // MAX_LINE_BYTES  # what the size alone promises at least

    def unread(*_: object) -> None:
        raise AssertionError("the file was read")

    monkeypatch.setattr(outputs, "read_g2o", unread)
    small = str(solve_bytes(lines, 2) - 1)
    result = runner.invoke(
        app,
        ["optimize", str(graph), "-o", str(tmp_path / "o.g2o"), "-q"],
        env={"OPENLAMP_AVAILABLE_MEMORY": small},
    )
    assert result.exit_code == 1
    _one_line_error(result.output, "needs about")


def test_the_available_memory_is_the_systems_or_the_given_one(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OPENLAMP_AVAILABLE_MEMORY", raising=False)
    found = available_memory()
    assert found is None or found > 0
    monkeypatch.setenv("OPENLAMP_AVAILABLE_MEMORY", "2e9")
    assert available_memory() == 2_000_000_000
    monkeypatch.setenv("OPENLAMP_AVAILABLE_MEMORY", "lots")
    result = runner.invoke(app, ["optimize", "x.g2o", "-o", "y.g2o"])
    assert result.exit_code == 1
    _one_line_error(result.output, "OPENLAMP_AVAILABLE_MEMORY")
