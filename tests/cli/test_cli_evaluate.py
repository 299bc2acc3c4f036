"""`lamp survey` and `lamp evaluate` on a real `lamp run` of a small simulated mission."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.keys import format_key
from openlamp.eval.anchoring import pose_keys
from openlamp.eval.truth_scores import truth_at
from openlamp.io.anchors import read_fixes
from openlamp.io.ground_truth import read_ground_truth
from openlamp.io.pointcloud import read_ply
from openlamp.io.session import read_session
from openlamp.io.trajectory import read_kitti, read_tum

runner = CliRunner()
WIDE = {"COLUMNS": "200"}


@pytest.fixture(scope="module")
def survey(full_run: Any, mission_folder: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    assert full_run.exit_code == 0, full_run.output
    out = tmp_path_factory.mktemp("survey")
    # 80 s reaches no artifact: the survey is the total station's fixes of the robots.
    args = ["survey", str(mission_folder), str(full_run.folder), "-o", str(out)]
    result = runner.invoke(app, [*args, "--landmarks", "0", "--fixes-every", "15"])
    assert result.exit_code == 0, result.output
    return out / "fixes.csv"


def _evaluate(full_run: Any, mission: Path, fixes: Path, out: Path, *extra: str) -> dict[str, Any]:
    args = ["evaluate", str(full_run.folder), "-o", str(out), "--fixes", str(fixes), "--truth", str(mission)]
    result = runner.invoke(app, [*args, *extra], env=WIDE)
    assert result.exit_code == 0, result.output
    assert "corrected vs truth" in result.output and "survey next" in result.output
    return dict(json.loads((out / "summary.json").read_text()))


def test_survey_writes_fixes_of_every_robot_at_the_true_positions(survey: Path) -> None:
    fixes = read_fixes(survey)
    assert {f.robot for f in fixes} == {"alpha", "bravo"} and len(fixes) >= 6


def test_evaluate_writes_every_output_and_the_summary_keys(
    full_run: Any, mission_folder: Path, survey: Path, tmp_path: Path
) -> None:
    out = tmp_path / "eval"
    summary = _evaluate(full_run, mission_folder, survey, out)
    session = read_session(full_run.folder / "session.json.gz")
    for name, entry in summary["robots"].items():
        for key in ("raw_error_rmse_m", "raw_vs_truth_rmse_m", "corrected_vs_truth_rmse_m"):
            assert np.isfinite(entry[key]), (name, key)
        assert (out / "nodes" / f"{name}.csv").is_file()
        corrected = read_tum(out / "corrected" / f"{name}.tum")
        assert len(corrected) == entry["nodes"]
        assert len(
            read_kitti(out / "corrected" / f"{name}.kitti", out / "corrected" / f"{name}.times.txt")
        ) == len(corrected)
        assert len(read_tum(out / "original" / f"{name}.tum")) == entry["nodes"]
        assert (out / f"error_{name}.png").stat().st_size > 10_000
    pose_nodes = sum(1 for n in session.graph.nodes() if not isinstance(n.estimate, np.ndarray))
    assert summary["overall"]["nodes"] == pose_nodes
    assert summary["anchors"]["fixes"] >= 6 and summary["anchors"]["residual_rms_m"] < 0.2
    for name in ("map_overlay.png", "trajectories.png", "error_histogram.png", "against_truth.png"):
        assert (out / name).stat().st_size > 10_000, name
    report = (out / "report.md").read_text()
    assert "| alpha |" in report and "![" in report and "Where to survey next" in report
    assert len(summary["advice"]) == 3
    original, moved = read_ply(full_run.folder / "map.ply"), read_ply(out / "map_corrected.ply")
    assert len(original["x"]) == len(moved["x"])
    # The run is already good to a few centimetres; the approximate ground truth is as good.
    assert summary["overall"]["corrected_vs_truth_rmse_m"] < 0.1


def test_evaluate_odometry_only_measures_the_drift_and_corrects_most_of_it(
    full_run: Any, mission_folder: Path, survey: Path, tmp_path: Path
) -> None:
    summary = _evaluate(
        full_run, mission_folder, survey, tmp_path / "dead", "--odometry-only", "--no-figures"
    )
    overall = summary["overall"]
    assert overall["raw_vs_truth_rmse_m"] > 0.2
    assert overall["corrected_vs_truth_fraction"] < 0.5
    assert overall["raw_error_rmse_m"] == pytest.approx(overall["raw_vs_truth_rmse_m"], rel=0.5)
    assert not (tmp_path / "dead" / "trajectories.png").exists()


def test_evaluate_a_g2o_file_with_pose_nodes_as_surveyed_points(
    full_run: Any, mission_folder: Path, tmp_path: Path
) -> None:
    session = read_session(full_run.folder / "session.json.gz")
    truth = read_ground_truth(mission_folder)
    rows = ["id,x,y,z"]
    for robot, keys in pose_keys(session).items():
        for key in (keys[len(keys) // 2], keys[-1]):
            stamp = session.graph.node(key).stamp
            xyz = truth_at(truth.trajectories[robot], np.array([stamp]))[0][:3, 3]
            rows.append(f"{format_key(key)},{xyz[0]},{xyz[1]},{xyz[2]}")
    gt = tmp_path / "gt.csv"
    gt.write_text("\n".join(rows) + "\n")
    out = tmp_path / "g2o"
    args = ["evaluate", str(full_run.folder / "pose_graph.g2o"), "-o", str(out), "--landmarks", str(gt)]
    result = runner.invoke(app, [*args, "--no-figures"], env=WIDE)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["anchors"]["landmarks"] == 4 and not summary["anchors"]["rejected"]
    assert set(summary["robots"]) == {"a", "b"}  # a g2o file does not name its robots
    assert summary["anchors"]["residual_rms_m"] < 0.05


def test_evaluate_refuses_bad_input_in_one_line(full_run: Any, survey: Path, tmp_path: Path) -> None:
    cases = [
        (["evaluate", str(full_run.folder), "-o", str(tmp_path / "a")], "nothing to anchor to"),
        (
            ["evaluate", str(tmp_path), "-o", str(tmp_path / "b"), "--fixes", str(survey)],
            "not a lamp run folder",
        ),
        (
            [
                "evaluate",
                str(full_run.folder / "pose_graph.g2o"),
                "-o",
                str(tmp_path / "c"),
                "--fixes",
                str(survey),
            ],
            "nothing to anchor to",
        ),
        (
            [
                "evaluate",
                str(full_run.folder),
                "-o",
                str(tmp_path / "d"),
                "--fixes",
                str(survey),
                "--kfold",
                "2",
            ],
            "needs at least 2 surveyed landmarks",
        ),
        (
            [
                *("evaluate", str(full_run.folder), "-o", str(tmp_path / "e"), "--fixes", str(survey)),
                "--odometry-only",
                "--no-closures",
            ],
            "give one of the two",
        ),
    ]
    bad = tmp_path / "bad.csv"
    bad.write_text("id,x,y,z\nA1,1,nan,3\n")
    cases.append(
        (["evaluate", str(full_run.folder), "-o", str(tmp_path / "f"), "--landmarks", str(bad)], "bad.csv:2")
    )
    for args, message in cases:
        result = runner.invoke(app, args, env=WIDE)
        assert result.exit_code == 1, (args, result.output)
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and message in lines[0], (args, result.output)
