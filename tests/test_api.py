"""The Python API of the README: one import gives the settings reader, the replay and the nodes."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

import openlamp
from openlamp import BaseStationLamp, RobotLamp, read_settings, replay_bag


def test_every_name_the_package_exports_is_there() -> None:
    missing = [name for name in openlamp.__all__ if not hasattr(openlamp, name)]
    assert not missing
    for name in ("RobotLamp", "BaseStationLamp", "RobotConfig", "BaseConfig", "replay_bag", "read_settings"):
        assert name in openlamp.__all__


def test_the_readme_example_replays_a_bag_with_a_settings_file(
    one_robot_60s_folder: tuple[Path, Mapping[str, int]], tmp_path: Path
) -> None:
    folder, _ = one_robot_60s_folder
    settings_file = tmp_path / "my.yaml"
    settings_file.write_text("robot:\n  node_spacing_m: 2.0\nbase:\n  intra_robot: false\n")
    settings = read_settings(settings_file)
    assert settings.robot.node_spacing_m == 2.0 and settings.base.intra_robot is False

    run = replay_bag(folder / "bag", 2, settings.robot, settings.base, topics=settings.topics)

    base = run.base
    assert isinstance(base, BaseStationLamp) and isinstance(run.robots["alpha"], RobotLamp)
    assert run.robots["alpha"].config.node_spacing_m == 2.0
    counts = base.closure_counts()
    assert {"total", "accepted", "rejected"} <= set(counts)
    stamps, poses = base.trajectory("alpha")
    # Nodes every 2 m of travel (a scan makes a node at 75 % of the spacing): about half as many as metres.
    travelled = run.robots["alpha"].travelled_m
    assert len(stamps) == len(poses) == len(run.robots["alpha"].node_keys())
    assert 0.4 * travelled / 2.0 < len(stamps) < 1.6 * travelled / 2.0
    assert poses.shape[1:] == (4, 4) and np.all(np.isfinite(poses))
    xyz, robot_index, robots = base.map.points()
    assert robots == ["alpha"] and len(xyz) > 1000 and set(np.unique(robot_index)) == {0}
    for artifact in base.artifacts():
        assert artifact.label and np.all(np.isfinite(artifact.position)) and artifact.sigma_m > 0
