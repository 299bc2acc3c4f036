"""Mission folders (sim.recording writes them, io.ground_truth reads their truth back): every documented
file, ground truth that reads back, re-creation from mission.yaml."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from scipy.spatial.transform import Rotation

import openlamp.sim.recording as mission_io
from openlamp.core import lie
from openlamp.core.messages import ArtifactDetection
from openlamp.errors import ConfigError, DataError
from openlamp.io.folder_record import RECORD, read_record, record_problem
from openlamp.io.ground_truth import read_ground_truth
from openlamp.io.ros import bag_topics
from openlamp.sim.mission import Mission, MissionConfig, simulate_mission
from openlamp.sim.recording import mission_yaml, read_mission_config, write_ground_truth, write_mission
from openlamp.sim.world_loader import load_world


def documented_layout() -> dict[str, str]:
    """The files the module docstring promises, each with its description."""
    doc = mission_io.__doc__ or ""
    block = doc.split("Layout of a mission folder::", 1)[1]
    entries = {}
    for line in block.splitlines():
        if line.startswith("    ") and line.strip():
            name, _, description = line.strip().partition(" ")
            entries[name] = description.strip()
    return entries


def make_mission(config: MissionConfig) -> Mission:
    return simulate_mission(config, load_world(config.world, config.tunnels, config.seed))


@pytest.fixture(scope="module")
def mission(one_robot_60s: Mission) -> Mission:
    """A small mission: one robot for 60 s."""
    return one_robot_60s


@pytest.fixture(scope="module")
def written(one_robot_60s_folder: tuple[Path, Mapping[str, int]]) -> tuple[Path, Mapping[str, int]]:
    """That mission's folder and the counts per topic write_mission returned."""
    return one_robot_60s_folder


@pytest.fixture(scope="module")
def rich(two_robots_240s_seeded: Mission) -> Mission:
    """A mission with beacons, true and false loop seeds and odometry failures (the small one has
    neither beacons nor seeds); only its ground truth is written."""
    return two_robots_240s_seeded


def test_write_mission_writes_every_documented_file(
    written: tuple[Path, Mapping[str, int]], mission: Mission
) -> None:
    folder, counts = written
    layout = documented_layout()
    assert len(layout) == 11 and "mission.yaml" in layout and "lamp.json" in layout and "bag/" in layout
    for entry in layout:
        names = (
            [entry.replace("<robot>", robot) for robot in mission.robots] if "<robot>" in entry else [entry]
        )
        for name in names:
            path = folder / name
            if name.endswith("/"):
                assert path.is_dir(), name
            else:
                assert path.is_file() and path.stat().st_size > 0, name
    assert sorted(p.name for p in (folder / "bag").iterdir()) == ["bag.mcap", "metadata.yaml"]
    # The csv files start with the columns the docstring lists.
    for entry, description in layout.items():
        if entry.endswith(".csv"):
            header = (folder / entry).read_text().splitlines()[0]
            assert header == description.split()[0], entry
    # The returned counts are what the bag holds.
    assert {topic: count for topic, (_, count) in bag_topics(folder / "bag").items()} == counts
    assert counts["/alpha/imu"] > 5000 and counts["/alpha/points"] > 50


def test_the_ground_truth_trajectories_read_back_at_20_hz_and_match_the_mission(
    written: tuple[Path, Mapping[str, int]], mission: Mission
) -> None:
    folder, _ = written
    truth = read_ground_truth(folder)
    assert set(truth.trajectories) == set(mission.robots)
    assert read_ground_truth(folder / "ground_truth").trajectories.keys() == truth.trajectories.keys()
    for name, robot in mission.robots.items():
        back, t = truth.trajectories[name], robot.trajectory
        steps = np.diff(back.stamps)
        assert steps.max() <= 0.1 + 1e-6  # at least 10 Hz
        assert np.median(steps) == pytest.approx(1.0 / mission_io.TRUTH_RATE_HZ, abs=1e-6)
        assert back.stamps[0] == t.stamps[0] and t.stamps[-1] - back.stamps[-1] < 0.05 + 1e-6
        expected = lie.interpolate(t.stamps, t.poses, back.stamps)
        np.testing.assert_allclose(back.poses, expected, atol=1e-9)


def test_artifact_truth_reads_back_exactly(written: tuple[Path, Mapping[str, int]], mission: Mission) -> None:
    folder, _ = written
    artifacts = read_ground_truth(folder).artifacts
    assert len(artifacts) == len(mission.artifacts) == mission.config.artifacts
    for (ident, cls, position), artifact in zip(artifacts, mission.artifacts, strict=True):
        assert (ident, cls) == (artifact.id, artifact.cls)
        np.testing.assert_array_equal(position, artifact.position)


def test_artifact_sightings_count_true_detections_and_read_back(rich: Mission, tmp_path: Path) -> None:
    mission = rich
    folder = tmp_path / "rich"
    write_ground_truth(mission, folder / "ground_truth")
    truth = read_ground_truth(folder)
    assert truth.sightings == mission.sightings
    assert set(mission.sightings) == {a.id for a in mission.artifacts}
    # The light messages only: casting every lidar sweep of the mission would take long.
    detections = sum(isinstance(m, ArtifactDetection) for m in mission.light_messages())
    assert 0 < sum(mission.sightings.values()) <= detections  # the rest are false detections
    reach = mission.config.detector.max_range_m
    for artifact in mission.artifacts:
        closest = min(
            float(np.min(np.linalg.norm(r.trajectory.positions - artifact.position, axis=1)))
            for r in mission.robots.values()
        )
        if closest > reach:  # never in range: a camera cannot have seen it
            assert mission.sightings[artifact.id] == 0, artifact.id
    # A file without the detections column reads (no sightings); a bad count is refused with its line.
    truth_dir = tmp_path / "old" / "ground_truth"
    truth_dir.mkdir(parents=True)
    for tum in (folder / "ground_truth").glob("*.tum"):
        (truth_dir / tum.name).write_bytes(tum.read_bytes())
    (truth_dir / "artifacts.csv").write_text("id,class,x,y,z\na,drill,1,2,3\n")
    assert read_ground_truth(tmp_path / "old").sightings is None
    bad = "id,class,x,y,z,detections\na,drill,1,2,3,4\nb,gas,1,2,3,-1\n"
    (truth_dir / "artifacts.csv").write_text(bad)
    with pytest.raises(DataError, match=r"artifacts\.csv:3"):
        read_ground_truth(tmp_path / "old")


def _pose(entry: dict[str, list[float]]) -> np.ndarray:
    w, x, y, z = entry["quat_wxyz"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = entry["xyz"]
    return T


def test_calibration_yaml_has_the_true_and_reported_start_poses(
    written: tuple[Path, Mapping[str, int]], mission: Mission
) -> None:
    folder, _ = written
    calibration = yaml.safe_load((folder / "ground_truth" / "calibration.yaml").read_text())
    assert set(calibration) == set(mission.robots)
    for name, robot in mission.robots.items():
        entry = calibration[name]
        true, reported = _pose(entry["true"]), _pose(entry["reported"])
        np.testing.assert_allclose(true, robot.calibration.T_world_start_true, atol=1e-9)
        np.testing.assert_allclose(true, robot.trajectory.poses[0], atol=1e-9)
        np.testing.assert_allclose(reported, robot.calibration.T_world_start_reported, atol=1e-9)
        gate = mission.config.gate
        assert entry["sigma_rotation_deg"] == gate.rotation_error_deg
        assert entry["sigma_translation_m"] == gate.translation_error_m
        # The reported pose is off by about the configured error, not by nothing and not by much more.
        error = np.linalg.inv(true) @ reported
        angle = np.degrees(Rotation.from_matrix(error[:3, :3]).magnitude())
        assert 0.0 < angle < 5 * gate.rotation_error_deg
        assert 0.0 < np.linalg.norm(error[:3, 3]) < 5 * gate.translation_error_m


def _rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


def test_the_other_truth_files_hold_the_mission(rich: Mission, tmp_path: Path) -> None:
    mission = rich
    assert mission.beacons and any(s.true for s in mission.seeds) and any(not s.true for s in mission.seeds)
    folder = tmp_path / "ground_truth"
    write_ground_truth(mission, folder)
    beacons = _rows(folder / "beacons.csv")
    assert [(b["id"], b["robot"], float(b["stamp"])) for b in beacons] == [
        (b.id, b.robot, b.stamp) for b in mission.beacons
    ]
    np.testing.assert_array_equal(
        [[float(b[k]) for k in "xyz"] for b in beacons], [b.position for b in mission.beacons]
    )
    (station,) = _rows(folder / "total_station.csv")
    np.testing.assert_array_equal([float(station[k]) for k in "xyz"], mission.station)
    seeds = _rows(folder / "loop_seeds.csv")
    assert [(s["robot"], float(s["stamp"]), float(s["other_stamp"]), s["true"]) for s in seeds] == [
        (s.seed.robot, s.seed.stamp, s.seed.other_stamp, str(s.true)) for s in mission.seeds
    ]
    failures = _rows(folder / "odometry_failures.csv")
    expected = [
        (name, source, start, end)
        for name, robot in mission.robots.items()
        for source, episodes in robot.failures.items()
        for start, end in episodes
    ]
    assert (
        expected
        and [(f["robot"], f["source"], float(f["start"]), float(f["end"])) for f in failures] == expected
    )
    mesh = trimesh.load(folder / "world.ply", force="mesh", process=False)
    assert mesh.faces.shape == mission.world.mesh.faces.shape
    np.testing.assert_allclose(mesh.vertices, mission.world.mesh.vertices, atol=1e-5)


def test_mission_yaml_re_creates_the_same_bag(
    tmp_path: Path, written: tuple[Path, Mapping[str, int]], mission: Mission
) -> None:
    folder, counts = written
    text = (folder / "mission.yaml").read_text()
    assert text == mission_yaml(mission.config)
    config = read_mission_config(folder / "mission.yaml")
    assert config == mission.config == read_mission_config(folder)  # a folder holding mission.yaml works too
    again = tmp_path / "again" / "mission"
    assert write_mission(make_mission(config), again) == counts
    for name in ("bag/bag.mcap", "bag/metadata.yaml", "mission.yaml"):
        assert (again / name).read_bytes() == (folder / name).read_bytes(), name
    for path in sorted((folder / "ground_truth").iterdir()):
        assert (again / "ground_truth" / path.name).read_bytes() == path.read_bytes(), path.name


def test_a_mission_is_not_written_over_another(
    written: tuple[Path, Mapping[str, int]], mission: Mission
) -> None:
    folder, _ = written
    before = (folder / "bag" / "bag.mcap").read_bytes()
    with pytest.raises(DataError, match="bag exists"):
        write_mission(mission, folder)
    assert (folder / "bag" / "bag.mcap").read_bytes() == before


def test_ground_truth_alone_can_be_written_and_a_folder_without_it_is_an_error(
    tmp_path: Path, mission: Mission
) -> None:
    write_ground_truth(mission, tmp_path / "truth")
    assert read_ground_truth(tmp_path / "truth").trajectories.keys() == mission.robots.keys()
    with pytest.raises(DataError, match="no ground-truth trajectories"):
        read_ground_truth(tmp_path / "empty")


@pytest.mark.parametrize(
    ("text", "error", "words"),
    [
        ("robots: [1, 2\n", DataError, "is not valid YAML"),
        ("- robots\n- 2\n", DataError, "does not hold a mapping"),
        ("", DataError, "does not hold a mapping"),
        ("42\n", DataError, "does not hold a mapping"),
        ("robots: 1\nrobotz: 2\n", ConfigError, "robotz"),
        ("duration_s: -5\n", ConfigError, "duration_s"),
        ("robots: 9\n", ConfigError, "robots"),
        ("lidar:\n  azimuth_resolution_deg: zero\n", ConfigError, "azimuth_resolution_deg"),
    ],
)
def test_a_bad_mission_yaml_is_a_clear_error(tmp_path: Path, text: str, error: type, words: str) -> None:
    path = tmp_path / "mission.yaml"
    path.write_text(text)
    with pytest.raises(error) as caught:
        read_mission_config(path)
    message = str(caught.value)
    assert message.startswith(str(path)) and words in message


def test_a_missing_mission_yaml_is_a_data_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="cannot read mission settings"):
        read_mission_config(tmp_path)
    with pytest.raises(DataError, match="cannot read mission settings"):
        read_mission_config(tmp_path / "nothing.yaml")


def test_a_mission_stopped_half_way_leaves_nothing_at_its_place(tmp_path: Path, mission: Mission) -> None:
    target = tmp_path / "mission"
    seen: list[float] = []

    def stop_after_a_while(stamp: float) -> None:
        seen.append(stamp)
        if len(seen) == 2000:  # Ctrl-C half-way through the bag
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_mission(mission, target, stop_after_a_while, workers=0)
    assert len(seen) == 2000
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []  # no partial folder left beside it either


def test_a_finished_mission_has_its_record_and_is_replaced_whole_only_when_asked(
    tmp_path: Path, written: tuple[Path, Mapping[str, int]], mission: Mission
) -> None:
    folder, _ = written
    record = read_record(folder)
    assert record is not None and record["kind"] == "mission" and record_problem(folder, "mission") is None
    listed = {entry["path"]: entry for entry in record["outputs"]}
    assert {"mission.yaml", "bag/bag.mcap", "ground_truth/world.ply"} <= set(listed)
    assert listed["bag/bag.mcap"]["size"] == (folder / "bag" / "bag.mcap").stat().st_size
    assert len(listed["bag/bag.mcap"]["sha256"]) == 64
    # a copy with a stale file of its own, replaced whole by overwrite=True
    again = tmp_path / "again"
    write_mission(mission, again, workers=0)
    (again / "ground_truth" / "charlie.tum").write_text("0 0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match="bag exists"):
        write_mission(mission, again, workers=0)
    write_mission(mission, again, workers=0, overwrite=True)
    assert not (again / "ground_truth" / "charlie.tum").exists()
    assert record_problem(again, "mission") is None
    # a file that changed after the record was written is said
    (again / "mission.yaml").write_text("robots: 1\n")
    problem = record_problem(again, "mission")
    assert problem is not None and "mission.yaml" in problem
    (again / RECORD).unlink()
    problem = record_problem(again, "mission")
    assert problem is not None and f"no {RECORD}" in problem


def test_a_mission_is_not_written_into_a_folder_lamp_did_not_write(tmp_path: Path, mission: Mission) -> None:
    (tmp_path / "notes.txt").write_text("mine\n")
    with pytest.raises(ConfigError, match="holds no finished lamp mission"):
        write_mission(mission, tmp_path, workers=0)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]
