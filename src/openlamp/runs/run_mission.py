"""Running a mission as ``lamp run`` and ``lamp demo`` do: replay its bag, then write every output.

Each run is two calls, the replay and the writing, so that a caller can show a progress bar over
the first and a spinner over the second; ``progress`` gets the mission time of each message read.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from openlamp.core.records import GroundTruth
from openlamp.errors import DataError
from openlamp.io.bag_open import as_paths, bag_name
from openlamp.io.files import json_safe, write_text
from openlamp.io.ground_truth import read_ground_truth
from openlamp.io.kitti import KittiSequence, is_kitti_sequence
from openlamp.io.ros import BagReport, bag_robots, bag_topics
from openlamp.io.scan_folder import ScanFolder, is_scan_folder
from openlamp.nodes.robot import RobotLamp
from openlamp.runs.run_folders import mission_bags
from openlamp.runs.run_outputs import write_robot_outputs, write_run_outputs
from openlamp.runs.settings import FILENAME, RunSettings, write_settings
from openlamp.runtime.replay import (
    FOLDER_SOURCES,
    FolderSource,
    MissionReplay,
    ReplayReport,
    read_messages,
    replay_bag,
    replay_robots,
)
from openlamp.sim.mission import Mission, MissionConfig, simulate_mission
from openlamp.sim.world_loader import find_mine, load_world

Progress = Callable[[float], None]


@dataclass
class ReplayedRun:
    """A full replay of a mission (robots and base station), its ground truth and what the bag held."""

    replay: MissionReplay
    truth: GroundTruth | None
    bag_report: BagReport


@dataclass
class ReplayedRobots:
    """Every robot of a mission replayed alone, its ground truth and what the bag held."""

    robots: dict[str, RobotLamp]
    replay: ReplayReport
    truth: GroundTruth | None
    bag_report: BagReport


@dataclass(frozen=True)
class MissionFiles:
    """A mission's bag (a path, or several read as one) or folder source, and its ground truth, if any."""

    bag: Path | tuple[Path, ...] | FolderSource
    truth: GroundTruth | None


def open_mission(
    mission: Path | Sequence[Path],
    topics: Mapping[str, str] | None = None,
    truth: Path | None = None,
    split: int | None = None,
) -> MissionFiles:
    """The bag of a mission folder (or the bag itself, or several bags) and the ground truth, if any.

    The ground truth is ``truth`` (a mission folder or its ground_truth folder) when given, else the
    one beside a single mission folder; several bags have none unless given. A path that is not a
    bag is a DataError now, before any replay starts; with ``topics`` (a settings' topics map, ``{}``
    for none) so is a bag whose topics name no robot. A KITTI sequence folder is one robot, or
    ``split`` robots (``io.kitti``), its truth from its ``poses.txt`` unless ``truth`` is given; a
    folder of scans and a trajectory is one robot (``io.scan_folder``).
    """
    source = open_folder_source(mission, split)
    if source is not None:
        return MissionFiles(source, source.ground_truth() if truth is None else read_ground_truth(truth))
    bag = mission_bags(mission)
    bag_topics(bag)
    if topics is not None:
        bag_robots(bag, topics)
    given = as_paths(mission)
    if truth is None and len(given) == 1 and (given[0] / "ground_truth").is_dir():
        truth = given[0]
    return MissionFiles(bag, None if truth is None else read_ground_truth(truth))


def open_folder_source(mission: Path | Sequence[Path], split: int | None = None) -> FolderSource | None:
    """The KITTI sequence or scan folder ``mission`` is, checked (None for bags); ``split`` only for
    a KITTI sequence (a DataError otherwise)."""
    given = as_paths(mission)
    source: FolderSource | None = None
    if len(given) == 1 and is_kitti_sequence(given[0]):
        source = KittiSequence(given[0], split or 1)
    elif len(given) == 1 and split is None and is_scan_folder(given[0]):
        source = ScanFolder(given[0])
    if source is not None:
        source.check()
        return source
    if split is not None:
        raise DataError(
            f"--split cuts one KITTI sequence (a folder with velodyne/): {bag_name(mission)} is not one"
        )
    return None


def check_damage(mission: Path | Sequence[Path]) -> None:
    """``--strict``: a DataError at the first damaged part of a mission's bags (a folder source has none)."""
    from openlamp.io.ros import check_bag

    bag = open_mission(mission).bag
    if not isinstance(bag, FOLDER_SOURCES):
        check_bag(bag)


def replay_run(
    mission: MissionFiles,
    settings: RunSettings,
    processes: int = 2,
    progress: Progress | None = None,
    base_listener: Any = None,
) -> ReplayedRun:
    """Replay a mission through every robot (in ``processes`` worker processes) and the base station."""
    report = BagReport()
    replay = replay_bag(
        mission.bag,
        processes,
        settings.robot,
        settings.base,
        progress=progress,
        base_listener=base_listener,
        bag_report=report,
        topics=settings.topics,
    )
    return ReplayedRun(replay, mission.truth, report)


def write_run(done: ReplayedRun, output: Path, settings: RunSettings) -> dict[str, Any]:
    """Write a full run's outputs and the settings it used; return its summary."""
    summary = write_run_outputs(done.replay, output, done.truth)
    write_settings(settings, output / FILENAME)
    summary["messages"] = sum(done.replay.report.messages.values())
    summary["skipped_messages"] = sum(done.bag_report.skipped.values())
    summary["skipped_by_reason"] = dict(done.bag_report.skipped)
    if done.bag_report.skipped:  # what the bag lost (a damaged chunk) marks the run on disk too
        write_text(output / "summary.json", json.dumps(json_safe(summary), indent=2) + "\n")
    return summary


def replay_robots_alone(
    mission: MissionFiles, settings: RunSettings, progress: Progress | None = None
) -> ReplayedRobots:
    """Replay every robot of a mission alone, with no base station."""
    report = BagReport()
    messages = read_messages(
        mission.bag, report=report, topics=settings.topics, sweep_period_s=settings.robot.sweep_period_s
    )
    robots, replay = replay_robots(messages, config=settings.robot, progress=progress)
    return ReplayedRobots(robots, replay, mission.truth, report)


def write_robots_alone(
    done: ReplayedRobots, output: Path, settings: RunSettings
) -> dict[str, dict[str, Any]]:
    """Write each robot's outputs under ``output/robots/`` and the settings used; return the summaries."""
    summaries = {}
    for name, robot in done.robots.items():
        reference = None if done.truth is None else done.truth.trajectories.get(name)
        summaries[name] = write_robot_outputs(
            robot, output / "robots" / name, reference, done.replay.realtime_factor
        )
    write_settings(settings, output / FILENAME)
    return summaries


def demo_world(world: str | None) -> str:
    """The world ``lamp demo`` simulates: ``world``, else the mine when its map is found, else tunnels."""
    if world is not None:
        return world
    return "mine" if find_mine() is not None else "tunnels"


def simulated_mission(config: MissionConfig) -> Mission:
    """Build the world ``config`` names and simulate the mission in it."""
    return simulate_mission(config, load_world(config.world, config.tunnels, config.seed))


def mission_config(base: MissionConfig, **options: Any) -> MissionConfig:
    """``base`` with the options given (not None) over it, as ``lamp simulate`` takes them.

    ``distance`` (metres per robot) replaces the duration, ``duration`` (seconds) the distance,
    ``gate_error_deg`` is the fiducial gate's rotation error and ``lidar`` the name of a lidar model
    (``sim.lidar.LIDAR_MODELS``); the others are MissionConfig fields.
    """
    from openlamp.sim.lidar import lidar_model

    given = {key: value for key, value in options.items() if value is not None}
    if "lidar" in given:
        given["lidar"] = lidar_model(given["lidar"]).model_dump()
    distance, duration = given.pop("distance", None), given.pop("duration", None)
    if distance is not None:
        given.update(distance_m=distance, duration_s=None)
    elif duration is not None:
        given.update(duration_s=duration, distance_m=None)
    gate_error_deg = given.pop("gate_error_deg", None)
    if gate_error_deg is not None:
        given["gate"] = base.gate.model_copy(update={"rotation_error_deg": gate_error_deg}).model_dump()
    return MissionConfig.model_validate({**base.model_dump(), **given})
