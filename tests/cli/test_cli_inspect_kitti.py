"""`lamp inspect` on a KITTI sequence: its sweeps per robot (whole, or cut by --split), poses.txt, and what
a run does with it."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.io.kitti import stretches

runner = CliRunner()


@pytest.fixture(scope="module")
def real_sequence(
    kitti07_keyframes: tuple[list[np.ndarray], np.ndarray],
    kitti_sequence: Callable[..., Path],
    tmp_path_factory: pytest.TempPathFactory,
) -> Path:
    """The real KITTI 07 keyframes in KITTI layout at 10 Hz, with poses.txt."""
    sweeps, poses = kitti07_keyframes
    return kitti_sequence(tmp_path_factory.mktemp("kitti07") / "07", sweeps, 0.1 * np.arange(5), poses)


def _inspect(*args: str) -> dict:
    result = runner.invoke(app, ["inspect", *args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


def test_lamp_inspect_shows_a_kitti_sequences_sweeps_ground_truth_and_what_a_run_does(
    real_sequence: Path, kitti07_keyframes: tuple[list[np.ndarray], np.ndarray]
) -> None:
    report = _inspect(str(real_sequence))
    assert report["bags"] == [{"path": str(real_sequence), "kind": "kitti"}] and report["robots"] == ["kitti"]
    sweeps, truth = report["topics"]
    assert (sweeps["count"], sweeps["robot"], sweeps["reads_as"]) == (5, "kitti", "points")
    assert sweeps["rate_hz"] == pytest.approx(10.0) and truth["reads_as"] == "ground truth"
    sweeps_in, poses = kitti07_keyframes
    length = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    notes = " ".join(report["notes"])
    assert "openlamp's own lidar odometry" in notes and f"ground truth: {length:.1f} m" in notes
    counts = [len(s) for s in sweeps_in]
    assert f"{min(counts):,} to {max(counts):,} points" in notes
    text = runner.invoke(app, ["inspect", str(real_sequence)], env={"COLUMNS": "200"})
    assert text.exit_code == 0 and "velodyne/000000.bin to 000004.bin" in text.output


def test_lamp_inspect_split_shows_each_robots_stretch_as_lamp_run_cuts_it(real_sequence: Path) -> None:
    report = _inspect(str(real_sequence), "--split", "2")
    assert report["robots"] == ["kitti0", "kitti1"]
    rows = [t for t in report["topics"] if t["reads_as"] == "points"]
    assert [t["count"] for t in rows] == [end - start for start, end in stretches(5, 2)]
    assert all(t["first_after_s"] == pytest.approx(0.0) for t in rows)  # each robot's clock starts at 0
    too_many = runner.invoke(app, ["inspect", str(real_sequence), "--split", "3"])
    assert too_many.exit_code == 1 and "too few for 3 robots" in too_many.output


def test_split_of_a_bag_is_one_error_line(tmp_path: Path) -> None:
    result = runner.invoke(app, ["inspect", str(tmp_path), "--split", "2"])
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1
