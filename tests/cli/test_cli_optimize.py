"""The lamp command, run for real on small real graphs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.graph import EdgeKind
from openlamp.io.g2o import read_g2o

runner = CliRunner()


def test_lamp_version_prints_the_package_version() -> None:
    result = runner.invoke(app, ["version"])
    assert result.exit_code == 0
    assert "openlamp 0.1.0" in result.output


def test_lamp_optimize_writes_every_vertex_and_a_report_with_the_documented_fields(
    shared_data: Path, tmp_path: Path
) -> None:
    out, report = tmp_path / "out.g2o", tmp_path / "report.json"
    result = runner.invoke(
        app,
        [
            "optimize",
            str(shared_data / "posegraphs" / "tinyGrid3D.g2o"),
            "-o",
            str(out),
            "--report",
            str(report),
        ],
    )
    assert result.exit_code == 0, result.output
    written = read_g2o(out)
    assert len(written) == 9 and len(written.edges) == 11
    data = json.loads(report.read_text())
    for field in ("initial_error", "final_error", "iterations", "time_s", "loop_closures", "rejected_edges"):
        assert field in data
    assert data["final_error"] <= data["initial_error"]
    assert data["loop_closures"] == {"total": 3, "accepted": 3, "rejected": 0}


def test_lamp_optimize_leaves_the_250_false_closures_of_csail_out_of_the_output(
    shared_data: Path, tmp_path: Path
) -> None:
    out, report, plot = tmp_path / "out.g2o", tmp_path / "r.json", tmp_path / "top.png"
    outliers = shared_data / "outliers"
    args = [
        "optimize",
        str(outliers / "CSAIL_robot1.g2o"),
        str(outliers / "CSAIL_robot2.g2o"),
        str(outliers / "CSAIL_interrobot_loop_closures_outliers.g2o"),
        "-o",
        str(out),
        "--report",
        str(report),
        "--plot",
        str(plot),
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "128 accepted, 250 rejected" in result.output
    data = json.loads(report.read_text())
    assert data["loop_closures"] == {"total": 378, "accepted": 128, "rejected": 250}
    assert len(data["rejected_edges"]) == 250
    assert all(r["reason"].startswith("pcm:") or r["reason"].startswith("gnc:") for r in data["rejections"])
    written = read_g2o(out)
    assert len(written) == 1045
    assert len(written.edge_ids(EdgeKind.LOOP_CLOSURE)) == 128
    # The rejected pairs are reported in the file's own ids and none of them is in the output.
    kept = {e.keys for e in written.edges}
    assert not any(tuple(pair) in kept for pair in data["rejected_edges"] if pair[1] - pair[0] != 1)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("mode", ["none", "pcm", "gnc", "pcm+gnc"])
def test_lamp_optimize_accepts_every_robust_mode(shared_data: Path, tmp_path: Path, mode: str) -> None:
    out = tmp_path / "out.g2o"
    graph = shared_data / "outliers" / "robot_a.g2o"
    result = runner.invoke(app, ["optimize", str(graph), "-o", str(out), "--robust", mode, "-q"])
    assert result.exit_code == 0, result.output
    assert result.output == ""
    assert len(read_g2o(out)) == 50


def test_lamp_optimize_reports_a_missing_file_in_one_line_and_exits_1(tmp_path: Path) -> None:
    result = runner.invoke(app, ["optimize", str(tmp_path / "nope.g2o"), "-o", str(tmp_path / "o.g2o")])
    assert result.exit_code == 1
    assert "error: cannot read g2o file" in result.output
    assert "Traceback" not in result.output


def test_lamp_optimize_reports_a_malformed_line_with_file_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0\n")
    result = runner.invoke(app, ["optimize", str(bad), "-o", str(tmp_path / "o.g2o")])
    assert result.exit_code == 1
    assert "bad.g2o:3" in result.output


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [("--robust", "magic", "mode"), ("--test", "vibes", "test"), ("--init", "random", "init")],
)
def test_lamp_optimize_rejects_an_unknown_option_value(
    shared_data: Path, tmp_path: Path, option: str, value: str, message: str
) -> None:
    graph = shared_data / "posegraphs" / "tinyGrid3D.g2o"
    result = runner.invoke(app, ["optimize", str(graph), "-o", str(tmp_path / "o.g2o"), option, value])
    assert result.exit_code == 1
    assert "bad option" in result.output and message in result.output


def test_python_dash_m_openlamp_runs_the_command() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "openlamp", "version"], capture_output=True, text=True, check=True
    )
    assert "openlamp" in done.stdout
