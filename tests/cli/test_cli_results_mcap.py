"""`lamp run`'s results.mcap read back: the trajectories, map, artifacts and closures of its other files."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.io.folder_record import read_record
from openlamp.io.pointcloud import read_ply
from openlamp.io.ros import bag_topics, open_bags
from openlamp.io.ros_codec import transform_matrix
from openlamp.io.trajectory import read_tum

runner = CliRunner()


def _messages(path: Path) -> dict[str, tuple[int, Any]]:
    """Each topic's one message, decoded with its log time."""
    out: dict[str, tuple[int, Any]] = {}
    with open_bags(path) as reader:
        for connection, stamp, raw in reader.messages():
            assert connection.topic not in out, f"{connection.topic} holds more than one message"
            out[connection.topic] = (stamp, reader.deserialize(raw, connection))
    return out


def _seconds(time: Any) -> float:
    return float(time.sec) + 1e-9 * float(time.nanosec)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as stream:
        return list(csv.DictReader(stream))


def test_results_mcap_lists_standard_topics_and_is_in_the_record(full_run: Any) -> None:
    assert full_run.exit_code == 0, full_run.output
    results = full_run.folder / "results.mcap"
    topics = bag_topics(results)
    robots = sorted(p.stem for p in (full_run.folder / "trajectories").glob("*.tum"))
    assert robots
    expected = {"/map": "sensor_msgs/msg/PointCloud2"}
    expected["/artifacts"] = expected["/loop_closures"] = "visualization_msgs/msg/MarkerArray"
    for robot in robots:
        expected[f"/{robot}/path"] = expected[f"/{robot}/odometry_path"] = "nav_msgs/msg/Path"
    assert {topic: kind for topic, (kind, _) in topics.items()} == expected
    assert all(count == 1 for _, count in topics.values())
    record = read_record(full_run.folder)
    assert record is not None
    assert "results.mcap" in {entry["path"] for entry in record["outputs"]}
    assert not list(full_run.folder.glob(".results-mcap-*"))  # the rosbag2 folder it came from is gone


def test_paths_are_the_trajectory_files_in_the_map_frame(full_run: Any) -> None:
    messages = _messages(full_run.folder / "results.mcap")
    ends = {stamp for stamp, _ in messages.values()}
    assert len(ends) == 1  # every message at the mission's end
    (end_ns,) = ends
    for tum in sorted((full_run.folder / "trajectories").glob("*.tum")):
        truth = read_tum(tum)
        _, path = messages[f"/{tum.stem}/path"]
        assert path.header.frame_id == "map" and round(_seconds(path.header.stamp) * 1e9) == end_ns
        assert len(path.poses) == len(truth.stamps) > 10
        stamps = np.array([_seconds(p.header.stamp) for p in path.poses])
        np.testing.assert_allclose(stamps, truth.stamps, atol=1e-6)
        assert end_ns >= stamps[-1] * 1e9 - 1
        assert {p.header.frame_id for p in path.poses} == {"map"}
        poses = np.array([transform_matrix(p.pose.position, p.pose.orientation) for p in path.poses])
        np.testing.assert_allclose(poses, truth.poses, atol=1e-5)
        _, odometry = messages[f"/{tum.stem}/odometry_path"]
        assert len(odometry.poses) > 10


def test_map_cloud_is_map_ply(full_run: Any) -> None:
    _, cloud = _messages(full_run.folder / "results.mcap")["/map"]
    ply = read_ply(full_run.folder / "map.ply")
    assert cloud.header.frame_id == "map"
    assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [
        ("x", 0, 7),
        ("y", 4, 7),
        ("z", 8, 7),
        ("robot", 12, 2),
    ]
    layout = np.dtype(
        {
            "names": ["x", "y", "z", "robot"],
            "formats": ["<f4", "<f4", "<f4", "u1"],
            "offsets": [0, 4, 8, 12],
            "itemsize": cloud.point_step,
        }
    )
    points = np.frombuffer(np.asarray(cloud.data, dtype=np.uint8).tobytes(), dtype=layout)
    assert cloud.width * cloud.height == len(points) == len(ply["x"]) > 1000
    for name in ("x", "y", "z"):
        np.testing.assert_allclose(points[name], ply[name], atol=1e-4)
    np.testing.assert_array_equal(points["robot"], ply["robot"])


def test_one_marker_and_label_per_artifact(full_run: Any) -> None:
    _, array = _messages(full_run.folder / "results.mcap")["/artifacts"]
    rows = _rows(full_run.folder / "artifacts.csv")
    spheres = [m for m in array.markers if m.ns == "artifacts"]
    labels = [m for m in array.markers if m.ns == "artifact_labels"]
    assert len(spheres) == len(labels) == len(rows)  # none here: see tests/io/test_results_mcap.py
    assert len(array.markers) == 2 * len(rows)
    for sphere, label, row in zip(spheres, labels, rows, strict=True):
        assert sphere.type == 2 and label.type == 9 and sphere.header.frame_id == "map"
        position = [sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z]
        np.testing.assert_allclose(position, [float(row[k]) for k in "xyz"], atol=1e-3)
        assert label.text == f"{row['class']} {row['id']}"


def test_closure_lines_match_loop_closures_csv(full_run: Any) -> None:
    _, array = _messages(full_run.folder / "results.mcap")["/loop_closures"]
    rows = _rows(full_run.folder / "loop_closures.csv")
    lines = {m.ns: len(m.points) // 2 for m in array.markers}
    assert all(m.type == 5 and len(m.points) % 2 == 0 and m.points for m in array.markers)
    for verdict, accepted in (("accepted", "True"), ("rejected", "False")):
        for kind in ("inter", "intra"):
            counted = sum(1 for r in rows if r["accepted"] == accepted and r["type"] == kind)
            assert lines.get(f"{verdict}/{kind}", 0) == counted, (verdict, kind)
    assert lines.get("accepted/inter", 0) > 0
    colours = {m.ns.split("/")[0]: (m.color.r, m.color.g) for m in array.markers}
    assert colours["accepted"][1] > colours["accepted"][0]  # green
    if "rejected" in colours:
        assert colours["rejected"][0] > colours["rejected"][1]  # red


def test_robots_only_run_has_a_results_file_per_robot(mission_folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(mission_folder), "-o", str(out), "--robots-only"])
    assert result.exit_code == 0, result.output
    for folder in sorted((out / "robots").iterdir()):
        robot = folder.name
        messages = _messages(folder / "results.mcap")
        assert set(messages) == {f"/{robot}/path", f"/{robot}/odometry_path", "/artifacts", "/loop_closures"}
        own = read_tum(folder / "trajectory.tum")
        _, path = messages[f"/{robot}/path"]
        poses = np.array([transform_matrix(p.pose.position, p.pose.orientation) for p in path.poses])
        np.testing.assert_allclose(poses, own.poses, atol=1e-5)
        rows = _rows(folder / "loop_closures.csv")
        lines = {m.ns: len(m.points) // 2 for m in messages["/loop_closures"][1].markers}
        assert set(lines) <= {"accepted/intra", "rejected/intra"}
        for verdict, accepted in (("accepted", "True"), ("rejected", "False")):
            assert lines.get(f"{verdict}/intra", 0) == sum(1 for r in rows if r["accepted"] == accepted)
        summary = json.loads((folder / "summary.json").read_text())
        spheres = [m for m in messages["/artifacts"][1].markers if m.ns == "artifacts"]
        assert len(spheres) == len(summary["artifacts"])


def test_a_results_file_is_shown_as_results_and_refused_as_a_recording(full_run: Any, tmp_path: Path) -> None:
    results = full_run.folder / "results.mcap"
    inspected = runner.invoke(app, ["inspect", str(results), "--json"])
    assert inspected.exit_code == 0, inspected.output
    report = json.loads(inspected.output)
    assert report["proposed"] is None  # its /map is no robot's lidar
    assert report["notes"] and "a run's results file" in report["notes"][0]
    for command in (
        ["run", str(results), "-o", str(tmp_path / "again")],
        ["settings", "--bag", str(results)],
    ):
        refused = runner.invoke(app, command, env={"COLUMNS": "300"})
        assert refused.exit_code == 1
        lines = [line for line in refused.output.splitlines() if line.startswith("error: ")]
        assert len(lines) == 1 and "not a recording: open it in Foxglove or RViz" in lines[0]
    assert not (tmp_path / "again").exists()
