"""`lamp run` on a folder of scans named by stamp and a TUM trajectory from another SLAM: one robot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.io.trajectory import read_tum, write_tum

runner = CliRunner()


def scan_folder(kitti07_keyframes: tuple[list[np.ndarray], np.ndarray], folder: Path) -> Trajectory:
    """The real KITTI 07 keyframes as a scan folder (.npy by stamp) with a TUM trajectory; that trajectory."""
    sweeps, poses = kitti07_keyframes
    poses = np.linalg.inv(poses[0]) @ poses  # another SLAM's frame: its first pose
    folder.mkdir()
    stamps = 1000.0 + np.arange(len(sweeps), dtype=np.float64)
    for stamp, sweep in zip(stamps, sweeps, strict=True):
        np.save(folder / f"{stamp:.3f}.npy", sweep)
    given = Trajectory(stamps, poses)
    write_tum(given, folder / "trajectory.tum")
    return given


def test_real_scans_and_another_slams_trajectory_run_as_one_robot(
    kitti07_keyframes: tuple[list[np.ndarray], np.ndarray], tmp_path: Path
) -> None:
    folder = tmp_path / "kitti07"
    given = scan_folder(kitti07_keyframes, folder)
    rows = kitti07_keyframes[0]
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(folder), "-o", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    robot = json.loads((out / "summary.json").read_text())["robots"]["kitti07"]
    assert robot["nodes"] >= len(rows) - 1  # keyframes 3 to 12 m apart: a node for each, but for at most one
    # The robot's graph follows the trajectory it was given (its lidar odometry), scans and all.
    followed = ate(read_tum(out / "trajectories" / "kitti07.tum"), given, align="none", max_diff_s=0.06)
    assert followed.rmse < 0.05, followed


def test_lamp_inspect_shows_a_scan_folders_scans_trajectory_and_sweeps(
    kitti07_keyframes: tuple[list[np.ndarray], np.ndarray], tmp_path: Path
) -> None:
    folder = tmp_path / "kitti07"
    given = scan_folder(kitti07_keyframes, folder)
    result = runner.invoke(app, ["inspect", str(folder), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["bags"] == [{"path": str(folder), "kind": "scan folder"}] and report["robots"] == [
        "kitti07"
    ]
    scans, tum = report["topics"]
    assert (scans["count"], scans["reads_as"], tum["count"], tum["reads_as"]) == (
        5,
        "points",
        5,
        "odometry (lidar)",
    )
    assert scans["rate_hz"] == pytest.approx(1.0) and report["duration_s"] == pytest.approx(4.0)
    counts = [len(s) for s in kitti07_keyframes[0]]
    length = np.linalg.norm(np.diff(given.poses[:, :3, 3], axis=0), axis=1).sum()
    notes = " ".join(report["notes"])
    assert f"{min(counts):,} to {max(counts):,} points" in notes and f"its path: {length:.1f} m" in notes
    text = runner.invoke(app, ["inspect", str(folder)], env={"COLUMNS": "200"})
    assert text.exit_code == 0 and "scan folder" in text.output and "tf_static" not in text.output
    split = runner.invoke(app, ["inspect", str(folder), "--split", "2"])
    assert split.exit_code == 1 and "--split is for a KITTI sequence only" in split.output
