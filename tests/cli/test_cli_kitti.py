"""`lamp run` on KITTI odometry sequences: the real KITTI frames as one robot, a simulated sequence split
into three robots, and malformed folders as one error line."""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.messages import PointCloud
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.io.trajectory import read_tum
from openlamp.sim.lidar import LidarConfig
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.world import TunnelConfig, procedural_tunnels

runner = CliRunner()


def _graph_poses(graph: Path) -> np.ndarray:
    """The keyframe poses of the kitti07 folder's ``graph.txt`` (``vN x y z qx qy qz qw``)."""
    poses = []
    for line in graph.read_text().splitlines():
        if line.strip():
            values = [float(v) for v in line.split()[1:]]
            T = np.eye(4)
            T[:3, 3] = values[:3]
            T[:3, :3] = Rotation.from_quat(values[3:]).as_matrix()
            poses.append(T)
    return np.array(poses)


@pytest.fixture(scope="module")
def real_sequence(
    shared_data: Path, kitti_sequence: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, np.ndarray]:
    """The five real HDL-64E keyframes of KITTI 07 in KITTI layout, a second apart; their true poses."""
    source = shared_data / "real_sensors" / "kitti07_keyframes"
    poses = _graph_poses(source / "graph.txt")
    sweeps = [np.fromfile(source / f"{i:06d}.bin", np.float32).reshape(-1, 3) for i in range(len(poses))]
    folder = kitti_sequence(tmp_path_factory.mktemp("kitti07") / "07", sweeps, np.arange(len(poses)), poses)
    return folder, poses


def test_the_real_kitti_frames_run_as_one_robot_scored_against_poses_txt(
    real_sequence: tuple[Path, np.ndarray], tmp_path: Path
) -> None:
    folder, poses = real_sequence
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(folder), "-o", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    robot = json.loads((out / "summary.json").read_text())["robots"]["kitti"]
    assert robot["nodes"] >= 4
    # The run scored its trajectory against poses.txt read back through calib.txt's Tr: the same ATE
    # as against the keyframes' own poses (re-based on the first, as KITTI's poses start).
    truth = Trajectory(np.arange(len(poses), dtype=float), np.linalg.inv(poses[0]) @ poses)
    own = ate(read_tum(out / "trajectories" / "kitti.tum"), truth, align="none", max_diff_s=0.06).rmse
    assert robot["ate_m"] == pytest.approx(own, abs=1e-6)


# A simulated sequence from inside the tunnel network (past the featureless entrance corridor, where a
# lidar-only odometry slips): 45 s of one robot's sweeps at 5 Hz, a coarse lidar, about 75 m. (The
# route depends on the mission's length: this one's has the robot in the network over these 45 s.)
SIMULATED = MissionConfig(
    robots=1,
    duration_s=142,
    seed=4,
    lidar=LidarConfig(azimuth_resolution_deg=1.0),
    full_rate=True,
    artifacts=0,
    dwell_s=1.0,
)
FROM_S, TO_S = 60.0, 105.0


@pytest.fixture(scope="module")
def simulated_sequence(kitti_sequence: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    mission = simulate_mission(SIMULATED, procedural_tunnels(TunnelConfig(), SIMULATED.seed))
    truth = next(iter(mission.robots.values())).trajectory
    sweeps, stamps = [], []
    for index, message in enumerate(m for m in mission.messages(workers=0) if isinstance(m, PointCloud)):
        if message.stamp - mission.start_s >= TO_S:
            break  # the sweeps are cast as they come: none after the window is cast
        if index % 2 == 0 and message.stamp - mission.start_s >= FROM_S:
            sweeps.append(np.hstack([message.points, message.intensity[:, None]]))
            stamps.append(message.stamp)
    nearest = np.searchsorted(truth.stamps, np.array(stamps) - 1e-6)
    folder = tmp_path_factory.mktemp("simulated") / "00"
    return kitti_sequence(folder, sweeps, np.array(stamps) - stamps[0], truth.poses[nearest])


@pytest.mark.slow
def test_a_split_simulated_sequence_runs_three_robots_from_unknown_starts(
    simulated_sequence: Path, tmp_path: Path
) -> None:
    out = tmp_path / "split"
    result = runner.invoke(
        app, ["run", str(simulated_sequence), "-o", str(out), "--split", "3"], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["robots"]) == ["kitti0", "kitti1", "kitti2"]
    first = summary["robots"]["kitti0"]
    # The first robot's frame is the truth's: its own drive scores as an odometry does.
    assert first["ate_m"] < 0.02 * first["distance_m"] + 0.2, first
    # The base station's place recognition finds true matches between robots whose frames disagree by
    # tens of metres. Such closures are held until three from distinct places agree on where one frame
    # lies in the other (loop_closure.frame_ties); kitti1 drives back over kitti0's route, so their
    # frames tie, kitti1 moves onto kitti0's frame and the closures go to the back-end, which keeps them.
    # (Before, the back-end refused every true one: measured against estimates tens of metres apart.)
    with (out / "loop_closures.csv").open() as rows:
        inter = [row for row in csv.DictReader(rows) if row["type"] == "inter"]
    accepted = [row for row in inter if row["accepted"] == "True"]
    assert len(accepted) >= 3, inter
    assert ("a", "b") in {tuple(sorted((row["from"][0], row["to"][0]))) for row in accepted}
    # Scored against poses.txt, every accepted closure is true (none 0.5 m off), and no false one got in.
    assert max(float(row["true_error_m"]) for row in accepted) < 0.5, accepted
    assert summary["loop_closures"]["false_accepted"] == 0, summary["loop_closures"]
    second = summary["robots"]["kitti1"]
    assert second["ate_m"] < 0.02 * second["distance_m"] + 0.3, second
    # kitti1's frame was tied to the map's: the base's estimate of it is scored as it is, its own graph
    # and odometry (in the frame it started in) from their first poses.
    assert (first["frame"], second["frame"]) == ("map", "map")
    assert first["ate_alignment"] == {"base": "none", "robot_only": "none", "odometry": "none"}
    assert second["ate_alignment"] == {"base": "none", "robot_only": "origin", "odometry": "origin"}
    # A robot whose frame was never tied is scored from its first pose too: an ATE is then its drift,
    # not the offset between its frame and the truth's (tens of metres).
    for robot in summary["robots"].values():
        if robot["frame"] == "own":
            assert robot["ate_alignment"]["base"] == "origin"
            assert robot["ate_m"] < 0.05 * robot["distance_m"] + 1.0, robot
    # Look-alike places gave matches tens of metres off (a-c, b-c): each held, none tied a frame.
    held = [row for row in inter if row["reason"].startswith("frame tie:")]
    assert any(float(row["true_error_m"] or 0) > 10 for row in held), held


def _one_error_line(args: list[str]) -> str:
    result = runner.invoke(app, args, env={"COLUMNS": "200"})
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def test_a_malformed_kitti_folder_is_one_error_line(
    tmp_path: Path, kitti_sequence: Callable[..., Path]
) -> None:
    sweeps = [np.random.default_rng(i).uniform(-5, 5, (30, 3)) for i in range(4)]
    folder = kitti_sequence(tmp_path / "00", sweeps, np.arange(4.0), np.tile(np.eye(4), (4, 1, 1)))
    out = tmp_path / "out"
    (folder / "times.txt").write_text("0.0\n0.1\n0.2\n")
    assert "times.txt: 3 stamps for 4 sweeps in velodyne/" in _one_error_line(
        ["run", str(folder), "-o", str(out)]
    )
    (folder / "times.txt").unlink()
    assert "no times.txt (one stamp per sweep)" in _one_error_line(["run", str(folder), "-o", str(out)])
    (folder / "times.txt").write_text("0\n1\n2\n3\n")
    (folder / "calib.txt").write_text("Tr: 1 0 0\n")
    line = _one_error_line(["run", str(folder), "-o", str(out), "--robots-only"])
    assert "calib.txt:1: Tr must be 12 finite numbers" in line
    (folder / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    np.zeros(5, np.float32).tofile(folder / "velodyne" / "000001.bin")
    line = _one_error_line(["run", str(folder), "-o", str(out)])
    assert "000001.bin: a KITTI sweep is float32 x,y,z,reflectance: 20 bytes is not 16 a point" in line
    np.full((3, 4), np.nan, np.float32).tofile(folder / "velodyne" / "000001.bin")
    for processes in ("0", "2"):  # read in this process, or in a robot process
        line = _one_error_line(["run", str(folder), "-o", str(out), "-q", "--processes", processes])
        assert "000001.bin: the sweep holds non-finite values" in line
    assert not out.exists()


def test_split_is_for_a_kitti_sequence_only(tmp_path: Path) -> None:
    bag = tmp_path / "x.mcap"
    bag.write_bytes(b"")
    line = _one_error_line(["run", str(bag), "-o", str(tmp_path / "out"), "--split", "2"])
    assert "--split cuts one KITTI sequence (a folder with velodyne/)" in line and str(bag) in line
