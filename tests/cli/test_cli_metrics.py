"""lamp metrics ate / rpe, run for real on KITTI 00 and on small files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.records import Trajectory
from openlamp.io.trajectory import read_kitti, write_kitti, write_tum

runner = CliRunner()
# A wide terminal, so that rich does not wrap a long error line (tmp paths are long).
WIDE = {"COLUMNS": "500"}


def kitti_args(shared_data: Path) -> list[str]:
    folder = shared_data / "trajectories"
    times = str(folder / "KITTI_00_gt_times.txt")
    return [
        str(folder / "KITTI_00_ORB.txt"),
        str(folder / "KITTI_00_gt.txt"),
        "--est-times",
        times,
        "--ref-times",
        times,
    ]


def square(n: int = 40) -> Trajectory:
    """A small non-planar loop with stamps at 10 Hz."""
    k = np.arange(n, dtype=float)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.column_stack([np.cos(0.2 * k) * 5, np.sin(0.2 * k) * 3, 0.1 * k])
    return Trajectory(10.0 + 0.1 * k, poses)


def run_json(args: list[str]) -> dict[str, object]:
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    data: dict[str, object] = json.loads(result.stdout)  # exactly one JSON object, nothing else
    return data


def test_metrics_ate_json_on_kitti_00_gives_evo_numbers(shared_data: Path) -> None:
    data = run_json(["metrics", "ate", *kitti_args(shared_data)])
    assert f"{data['rmse']:.6f}" == "1.303450"
    assert f"{data['mean']:.6f}" == "1.156997"
    assert f"{data['max']:.6f}" == "3.587949"
    assert data["count"] == 4541
    assert data["align"] == "se3" and data["metric"] == "ate"
    for key in ("median", "std", "min", "max_diff_s", "est", "ref"):
        assert key in data


def test_metrics_rpe_json_on_kitti_00_gives_evo_numbers(shared_data: Path) -> None:
    data = run_json(["metrics", "rpe", *kitti_args(shared_data), "--delta", "10"])
    assert f"{data['rmse']:.6f}" == "0.226261"
    assert data["count"] == 353
    assert (data["align"], data["delta"], data["delta_unit"], data["part"]) == ("none", 10.0, "m", "trans")


def test_metrics_kitti_without_times_matches_by_index(shared_data: Path) -> None:
    folder = shared_data / "trajectories"
    args = ["metrics", "ate", str(folder / "KITTI_00_ORB.txt"), str(folder / "KITTI_00_gt.txt")]
    data = run_json(args)
    assert data["match"] == "index"
    assert f"{data['rmse']:.6f}" == "1.303450"


def test_metrics_on_tum_files_written_by_write_tum_give_the_same_answers(
    shared_data: Path, tmp_path: Path
) -> None:
    folder = shared_data / "trajectories"
    times = folder / "KITTI_00_gt_times.txt"
    est, ref = tmp_path / "orb.tum", tmp_path / "gt.txt"  # the second is recognised by its 8 columns
    write_tum(read_kitti(folder / "KITTI_00_ORB.txt", times), est)
    write_tum(read_kitti(folder / "KITTI_00_gt.txt", times), ref)
    ate_data = run_json(["metrics", "ate", str(est), str(ref)])
    assert (ate_data["est_format"], ate_data["ref_format"]) == ("tum", "tum")
    assert f"{ate_data['rmse']:.6f}" == "1.303450"
    rpe_data = run_json(["metrics", "rpe", str(est), str(ref), "--delta", "10"])
    assert f"{rpe_data['rmse']:.6f}" == "0.226261" and rpe_data["count"] == 353


def test_metrics_tum_against_kitti_with_times_matches_by_stamp(tmp_path: Path) -> None:
    traj = square()
    est, ref, times = tmp_path / "est.tum", tmp_path / "ref.txt", tmp_path / "times.txt"
    write_tum(traj, est)
    write_kitti(traj, ref)
    times.write_text("".join(f"{float(t)!r}\n" for t in traj.stamps))
    data = run_json(["metrics", "ate", str(est), str(ref), "--ref-times", str(times), "--align", "sim3"])
    assert data["match"] == "stamp" and data["count"] == 40
    assert data["rmse"] == pytest.approx(0.0, abs=1e-9)


def test_metrics_rpe_options_reach_the_metric(tmp_path: Path) -> None:
    est = tmp_path / "est.tum"
    write_tum(square(), est)
    frames = run_json(["metrics", "rpe", str(est), str(est), "--delta", "5", "--delta-unit", "frames"])
    assert frames["count"] == 7 and frames["rmse"] == pytest.approx(0.0, abs=1e-9)
    rot = run_json(["metrics", "rpe", str(est), str(est), "--delta", "2", "--part", "rot"])
    assert rot["unit"] == "deg" and rot["part"] == "rot"


def test_metrics_ate_prints_a_table_without_json(shared_data: Path) -> None:
    result = runner.invoke(app, ["metrics", "ate", *kitti_args(shared_data)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "rmse" in result.stdout and "1.303450 m" in result.stdout and "4541" in result.stdout


def bad_cases(tmp_path: Path) -> dict[str, tuple[list[str], str]]:
    good = tmp_path / "good.tum"
    write_tum(square(), good)
    shifted = tmp_path / "shifted.tum"
    moved = square()
    write_tum(Trajectory(moved.stamps + 100.0, moved.poses), shifted)
    malformed = tmp_path / "bad.txt"
    malformed.write_text("1 2 3 4 5 6 7 8\n1 2 3 4 5 6 7\n")
    seven = tmp_path / "seven.txt"
    seven.write_text("1 2 3 4 5 6 7\n")
    kitti = tmp_path / "k.txt"
    write_kitti(square(), kitti)
    g, k = str(good), str(kitti)
    return {
        "missing file": (["ate", str(tmp_path / "nope.tum"), g], "cannot read trajectory"),
        "malformed line": (["ate", str(malformed), g], "bad.txt:2"),
        "unknown columns": (["ate", str(seven), g], "7 columns"),
        "no common stamps": (["ate", str(shifted), g], "no timestamps in common"),
        "one untimed kitti": (["ate", k, g], "no times"),
        "times for tum": (["ate", g, g, "--est-times", k], "for KITTI files"),
        "bad align": (["ate", g, g, "--align", "affine"], "bad option --align"),
        "bad format": (["ate", g, g, "--format", "csv"], "bad option --format"),
        "bad delta unit": (["rpe", g, g, "--delta-unit", "s"], "bad option --delta-unit"),
        "bad part": (["rpe", g, g, "--part", "full"], "bad option --part"),
        "delta too long": (["rpe", g, g, "--delta", "1000"], "no pose pairs"),
        "negative delta": (["rpe", g, g, "--delta", "-1"], "delta must be"),
    }


BAD_CASES = [
    "missing file",
    "malformed line",
    "unknown columns",
    "no common stamps",
    "one untimed kitti",
    "times for tum",
    "bad align",
    "bad format",
    "bad delta unit",
    "bad part",
    "delta too long",
    "negative delta",
]


@pytest.mark.parametrize("case", BAD_CASES)
def test_metrics_bad_input_prints_one_error_line_and_exits_1(tmp_path: Path, case: str) -> None:
    cases = bad_cases(tmp_path)
    assert sorted(cases) == sorted(BAD_CASES)
    args, message = cases[case]
    result = runner.invoke(app, ["metrics", *args, "--json"], env=WIDE)
    assert result.exit_code == 1, result.output
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error:") and message in lines[0]


def test_metrics_ate_refuses_an_absurd_coordinate_with_its_file_and_line_instead_of_hanging(
    tmp_path: Path,
) -> None:
    # One coordinate of 1.7e308 overflowed in the alignment and its SVD never returned: a subprocess
    # with a timeout, so that the hang fails the test instead of stopping the suite.
    rows = ["0 0 0 0 0 0 0 1", "1 1 1 0 0 0 0 1", "2 2 0 1 0 0 0 1", "3 3 2 0 0 0 0 1", "4 0 5 3 0 0 0 1"]
    ref, est = tmp_path / "ref.tum", tmp_path / "est.tum"
    ref.write_text("\n".join(rows) + "\n")
    rows[2] = "2 1.7e308 0 1 0 0 0 1"
    est.write_text("\n".join(rows) + "\n")
    done = subprocess.run(
        [sys.executable, "-m", "openlamp", "metrics", "ate", str(est), str(ref)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **WIDE},
    )
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines() or done.stdout.strip().splitlines()
    assert len(lines) == 1, done.stdout + done.stderr
    assert f"{est}:3" in lines[0] and "1.7e+308 m" in lines[0] and "1e+07 m" in lines[0]
