"""results.mcap's format on small hand-made results: artifacts, closures, an empty run, bad input."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.io.results_mcap import ArtifactMark, ClosureLine, Results, write_results_mcap
from openlamp.io.ros import bag_topics, open_bags


def _read(path: Path) -> dict[str, Any]:
    with open_bags(path) as reader:
        return {c.topic: reader.deserialize(raw, c) for c, _, raw in reader.messages()}


def _line(accepted: bool, kind: str, x: float) -> ClosureLine:
    return ClosureLine(np.array([x, 0.0, 0.0]), np.array([x, 5.0, 1.0]), accepted, kind)


def _results(**values: Any) -> Results:
    poses = np.repeat(np.eye(4)[None], 4, axis=0)
    poses[:, 0, 3] = [0.0, 1.0, 2.0, 3.0]
    defaults: dict[str, Any] = {"end_s": 12.5, "paths": {"alpha": Trajectory(np.arange(4.0) + 1.0, poses)}}
    return Results(**(defaults | values))


def test_artifacts_are_a_sphere_and_a_label_each(tmp_path: Path) -> None:
    artifacts = [
        ArtifactMark("A1", "backpack", np.array([1.0, 2.0, 3.0])),
        ArtifactMark("A7", "survivor", np.array([-4.0, 0.5, 0.0])),
    ]
    write_results_mcap(tmp_path / "results.mcap", _results(artifacts=artifacts))
    markers = _read(tmp_path / "results.mcap")["/artifacts"].markers
    spheres = [m for m in markers if m.ns == "artifacts"]
    labels = [m for m in markers if m.ns == "artifact_labels"]
    assert [m.type for m in spheres] == [2, 2] and [m.type for m in labels] == [9, 9]
    assert [m.text for m in labels] == ["backpack A1", "survivor A7"]
    assert [m.id for m in spheres] == [0, 1]
    for sphere, artifact in zip(spheres, artifacts, strict=True):
        where = [sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z]
        np.testing.assert_allclose(where, artifact.position)
        assert sphere.header.frame_id == "map" and sphere.pose.orientation.w == 1.0
    assert labels[0].pose.position.z > spheres[0].pose.position.z  # the label above its sphere


def test_closures_are_one_line_list_per_verdict_and_kind(tmp_path: Path) -> None:
    closures = [_line(True, "inter", 0.0), _line(True, "inter", 1.0), _line(False, "intra", 2.0)]
    write_results_mcap(tmp_path / "results.mcap", _results(closures=closures))
    markers = {m.ns: m for m in _read(tmp_path / "results.mcap")["/loop_closures"].markers}
    assert sorted(markers) == ["accepted/inter", "rejected/intra"]
    accepted, rejected = markers["accepted/inter"], markers["rejected/intra"]
    assert accepted.type == rejected.type == 5
    assert [(p.x, p.y, p.z) for p in accepted.points] == [(0, 0, 0), (0, 5, 1), (1, 0, 0), (1, 5, 1)]
    assert len(rejected.points) == 2
    assert accepted.color.g > accepted.color.r and rejected.color.r > rejected.color.g
    assert accepted.scale.x > rejected.scale.x  # inter-robot lines are the wider


def test_an_empty_run_still_has_every_topic_but_paths(tmp_path: Path) -> None:
    target = tmp_path / "results.mcap"
    counts = write_results_mcap(target, Results(end_s=0.0))
    assert dict(counts) == {"/map": 1, "/artifacts": 1, "/loop_closures": 1}
    messages = _read(target)
    assert messages["/map"].width == 0 and messages["/artifacts"].markers == []
    assert messages["/loop_closures"].markers == []
    assert [p.name for p in tmp_path.iterdir()] == ["results.mcap"]  # no rosbag2 folder left beside it


def test_paths_keep_node_stamps_under_a_header_at_the_end(tmp_path: Path) -> None:
    odometry = _results().paths["alpha"]
    write_results_mcap(tmp_path / "results.mcap", _results(odometry_paths={"alpha": odometry}, map_xyz=None))
    topics = bag_topics(tmp_path / "results.mcap")
    assert "/map" not in topics  # a robot's own results have no map
    assert topics["/alpha/path"] == topics["/alpha/odometry_path"] == ("nav_msgs/msg/Path", 1)
    path = _read(tmp_path / "results.mcap")["/alpha/path"]
    assert (path.header.stamp.sec, path.header.stamp.nanosec) == (12, 500_000_000)
    assert [p.header.stamp.sec for p in path.poses] == [1, 2, 3, 4]
    assert [p.pose.position.x for p in path.poses] == [0.0, 1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"map_xyz": np.zeros((3, 3)), "map_robot": np.zeros(2, np.uint8)}, "3 points but 2 robot"),
        ({"map_xyz": np.full((1, 3), np.nan), "map_robot": np.zeros(1, np.uint8)}, "non-finite"),
        ({"end_s": float("inf")}, "non-finite"),
    ],
)
def test_bad_results_are_one_error_and_no_file(tmp_path: Path, values: dict[str, Any], message: str) -> None:
    with pytest.raises(DataError, match=message):
        write_results_mcap(tmp_path / "results.mcap", _results(**values))
    assert not list(tmp_path.iterdir())
