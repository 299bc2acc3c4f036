"""`lamp run` on a folder of scans named by stamp and a TUM trajectory from another SLAM: one robot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.io.trajectory import read_tum, write_tum

runner = CliRunner()


def test_real_scans_and_another_slams_trajectory_run_as_one_robot(shared_data: Path, tmp_path: Path) -> None:
    source = shared_data / "real_sensors" / "kitti07_keyframes"
    rows = [line.split() for line in (source / "graph.txt").read_text().splitlines() if line.strip()]
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for pose, row in zip(poses, rows, strict=True):
        pose[:3, 3] = [float(v) for v in row[1:4]]
        pose[:3, :3] = Rotation.from_quat([float(v) for v in row[4:8]]).as_matrix()
    poses = np.linalg.inv(poses[0]) @ poses  # another SLAM's frame: its first pose
    folder = tmp_path / "kitti07"
    folder.mkdir()
    stamps = 1000.0 + np.arange(len(rows), dtype=np.float64)
    for stamp, index in zip(stamps, range(len(rows)), strict=True):
        np.save(
            folder / f"{stamp:.3f}.npy", np.fromfile(source / f"{index:06d}.bin", np.float32).reshape(-1, 3)
        )
    given = Trajectory(stamps, poses)
    write_tum(given, folder / "trajectory.tum")
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(folder), "-o", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    robot = json.loads((out / "summary.json").read_text())["robots"]["kitti07"]
    assert robot["nodes"] >= len(rows) - 1  # keyframes 3 to 12 m apart: a node for each, but for at most one
    # The robot's graph follows the trajectory it was given (its lidar odometry), scans and all.
    followed = ate(read_tum(out / "trajectories" / "kitti07.tum"), given, align="none", max_diff_s=0.06)
    assert followed.rmse < 0.05, followed
