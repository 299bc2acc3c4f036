"""A simulated mission on disk: the bag of what robots sensed, the ground truth, and mission.yaml.

Layout of a mission folder::

    mission.yaml                 every setting; ``simulate_mission`` re-creates the mission from it
    bag/                         ROS 2 bag (rosbag2, MCAP storage), topics /<robot>/...
    ground_truth/<robot>.tum     T_world_base at 20 Hz
    ground_truth/artifacts.csv   id,class,x,y,z,detections (true detections over all cameras)
    ground_truth/beacons.csv     id,robot,stamp,x,y,z
    ground_truth/calibration.yaml  per robot: true and reported start pose, calibration sigmas
    ground_truth/total_station.csv  id,x,y,z of the surveyed station
    ground_truth/loop_seeds.csv  robot,stamp,other_robot,other_stamp,true,distance_m
    ground_truth/odometry_failures.csv  robot,source,start,end
    ground_truth/world.ply       the world mesh
    lamp.json                    the completion record: written last (``io.folder_record``)

The folder is written beside its place (``<name>.partial-XXXX``) and moved in when whole, so a
simulation stopped half-way leaves no mission that ``lamp run`` would take for a finished one.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Sequence
from pathlib import Path

import yaml

from openlamp.core.geometry import pose_yaml
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.io.files import load_yaml, read_text, validated, write_bytes, write_text
from openlamp.io.folder_record import StagedFolder
from openlamp.io.ros import BagWriter
from openlamp.io.trajectory import write_tum
from openlamp.sim.mission import Mission, MissionConfig

TRUTH_RATE_HZ = 20.0


def write_mission(
    mission: Mission,
    folder: str | Path,
    progress: Callable[[float], None] | None = None,
    workers: int | None = None,
    *,
    overwrite: bool = False,
    finish: Callable[[Path], None] | None = None,
    inputs: Sequence[Path | None] = (),
    command: Sequence[str] | None = None,
) -> dict[str, int]:
    """Write a mission folder, whole or not at all; return the message count per topic.

    The folder must be new or empty, or (with ``overwrite``) hold a finished mission, which is then
    replaced whole. ``progress`` is called with the simulated time of each message written, for a
    progress bar. ``workers`` processes cast the lidar sweeps, as in ``Mission.messages`` (default:
    one per core, at most 4; 0 casts them here, cheaper for a short mission); the bag is the same
    either way. ``finish`` writes more files into the folder before it is complete (a figure);
    ``inputs`` (a mission.yaml read, a world file) and ``command`` (the command that asked) go into
    its record.
    """
    folder = Path(folder)
    if (folder / "bag").exists() and not overwrite:
        raise DataError(f"{folder / 'bag'} exists: write a mission into a new or empty folder")
    with StagedFolder(folder, "mission", inputs, overwrite, command) as partial:
        write_text(partial / "mission.yaml", mission_yaml(mission.config))
        write_ground_truth(mission, partial / "ground_truth")
        with BagWriter(partial / "bag") as bag:
            for message in mission.messages(workers):
                bag.write(message)
                if progress is not None:
                    progress(message.stamp)
        if finish is not None:
            finish(partial)
    return dict(bag.counts)


def mission_yaml(config: MissionConfig) -> str:
    """Return the mission settings as YAML, every field written out."""
    header = "# openlamp simulated mission: `lamp simulate --config mission.yaml` makes it again\n"
    return header + str(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))


def read_mission_config(source: str | Path) -> MissionConfig:
    """Read mission.yaml (or a mission folder holding it) into a MissionConfig."""
    path = Path(source)
    if path.is_dir():
        path = path / "mission.yaml"
    name, text = read_text(path, "mission settings")
    return validated(MissionConfig, load_yaml(name, text), name)


def _csv(rows: list[list[object]], header: list[str]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue()


def write_ground_truth(mission: Mission, folder: str | Path) -> None:
    """Write the ground-truth files of a mission into ``folder``."""
    folder = Path(folder)
    step = max(1, round(mission.config.route.rate_hz / TRUTH_RATE_HZ))
    for name, truth in mission.robots.items():
        t = truth.trajectory
        write_tum(Trajectory(t.stamps[::step], t.poses[::step]), folder / f"{name}.tum")
    write_text(
        folder / "artifacts.csv",
        _csv(
            [
                [a.id, a.cls, *(repr(float(v)) for v in a.position), mission.sightings.get(a.id, 0)]
                for a in mission.artifacts
            ],
            ["id", "class", "x", "y", "z", "detections"],
        ),
    )
    write_text(
        folder / "beacons.csv",
        _csv(
            [[b.id, b.robot, repr(b.stamp), *(repr(float(v)) for v in b.position)] for b in mission.beacons],
            ["id", "robot", "stamp", "x", "y", "z"],
        ),
    )
    calibration = {
        name: {
            "true": pose_yaml(truth.calibration.T_world_start_true),
            "reported": pose_yaml(truth.calibration.T_world_start_reported),
            "sigma_rotation_deg": mission.config.gate.rotation_error_deg,
            "sigma_translation_m": mission.config.gate.translation_error_m,
        }
        for name, truth in mission.robots.items()
    }
    write_text(folder / "calibration.yaml", yaml.safe_dump(calibration, sort_keys=False))
    write_text(
        folder / "total_station.csv",
        _csv([["station", *(repr(float(v)) for v in mission.station)]], ["id", "x", "y", "z"]),
    )
    write_text(
        folder / "loop_seeds.csv",
        _csv(
            [
                [
                    s.seed.robot,
                    repr(s.seed.stamp),
                    s.seed.other_robot,
                    repr(s.seed.other_stamp),
                    s.true,
                    f"{s.distance_m:.3f}",
                ]
                for s in mission.seeds
            ],
            ["robot", "stamp", "other_robot", "other_stamp", "true", "distance_m"],
        ),
    )
    write_text(
        folder / "odometry_failures.csv",
        _csv(
            [
                [name, source, repr(start), repr(end)]
                for name, truth in mission.robots.items()
                for source, episodes in truth.failures.items()
                for start, end in episodes
            ],
            ["robot", "source", "start", "end"],
        ),
    )
    write_bytes(folder / "world.ply", mission.world.mesh.export(file_type="ply"))
