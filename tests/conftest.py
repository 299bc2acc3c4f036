"""Shared fixtures of the openlamp test suite: the real-data folder, bag copies, the simulated missions."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pytest

from openlamp.sim.lidar import LidarConfig
from openlamp.sim.mission import Mission, MissionConfig, SeedConfig, simulate_mission
from openlamp.sim.recording import write_mission
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels

# The repo root is the parent of tests/; the real data lives in its sibling folder ../shared/data.
SHARED_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Return the shared real-data folder, or skip the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent: real-data tests need the shared data folder")
    return SHARED_DATA


@contextlib.contextmanager
def _lamp_base(args: Sequence[str], log: Path, stop_s: float = 180.0) -> Iterator[subprocess.Popen[bytes]]:
    """``lamp base ARGS`` as a process, its output in ``log``: stopped with SIGTERM when the block ends
    (exit code 0 asserted, with the log), killed when the block fails."""
    with log.open("wb") as out:
        base = subprocess.Popen(
            [sys.executable, "-m", "openlamp", "base", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        yield base
        base.send_signal(signal.SIGTERM)
        assert base.wait(timeout=stop_s) == 0, log.read_text()
    finally:
        if base.poll() is None:
            base.kill()
            base.wait(timeout=10)


@pytest.fixture(scope="session")
def lamp_base() -> Callable[..., contextlib.AbstractContextManager[subprocess.Popen[bytes]]]:
    """Run ``lamp base`` as a process for a block: ``with lamp_base(args, log) as base: ...``."""
    return _lamp_base


def _renamed_copy(
    source: Path, target: Path, names: dict[str, str], extra: tuple[tuple[str, str, int, bytes], ...] = ()
) -> Path:
    """A copy of a bag, byte for byte in each message, with some topics under other names, and the
    ``extra`` messages (topic, type, stamp in ns, CDR bytes) added."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer

    from openlamp.io.ros_codec import typestore

    store = typestore()
    with (
        AnyReader([source], default_typestore=store) as reader,
        Writer(target, version=9, storage_plugin=StoragePlugin.MCAP) as writer,
    ):
        out = {
            c.id: writer.add_connection(names.get(c.topic, c.topic), c.msgtype, typestore=store)
            for c in reader.connections
        }
        for connection, stamp, raw in reader.messages():
            writer.write(out[connection.id], stamp, raw)
        added = {}
        for topic, msgtype, stamp, raw in extra:
            if topic not in added:
                added[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(added[topic], stamp, raw)
    return target


@pytest.fixture(scope="session")
def renamed_copy() -> Callable[..., Path]:
    """Copy a bag with some topics renamed: ``renamed_copy(source, target, {old: new}[, extra])``."""
    return _renamed_copy


# How a robot's own bag might name what a mission bag calls /<robot>/...: driver names, no robot.
_OWN_NAMES = {
    "points": "/velodyne_points",
    "imu": "/imu/data",
    "odometry/lidar": "/lio/odom",
    "odometry/visual": "/vins/odometry",
    "odometry/wheel": "/odom",
    "fiducial": "/gate/pose",
    "total_station": "/prism/position",
    "artifacts": "/detections",
    "uwb/ranges": "/uwb/range",
    "uwb/drops": "/uwb/drop",
    "loop_seeds": "/place_recognition",
}


@pytest.fixture(scope="session")
def own_topic_names() -> Callable[[str], dict[str, str]]:
    """``own_topic_names(robot)``: each of the robot's mission topics to a driver's bare name."""
    return lambda robot: {f"/{robot}/{kind}": name for kind, name in _OWN_NAMES.items()}


# A real-looking KITTI calibration (sequences 04 to 12): the lidar's pose in camera 0, 3x4 row-major.
KITTI_TR = np.array(
    [
        [7.967514e-03, -9.999679e-01, -8.462264e-04, -1.377769e-02],
        [-2.771053e-03, 8.241710e-04, -9.999958e-01, -5.542117e-02],
        [9.999644e-01, 7.969825e-03, -2.764397e-03, -2.918589e-01],
    ]
)


def _kitti_sequence(
    folder: Path, sweeps: list[np.ndarray], times: np.ndarray, T_world_velo: np.ndarray | None = None
) -> Path:
    """Write a KITTI odometry sequence: (N, 3) or (N, 4) float sweeps, stamps, the lidar's true poses.

    The poses are re-based on the first (KITTI's start at identity) and written as camera-0 poses
    through KITTI_TR, so that reading them back undoes the calibration.
    """
    (folder / "velodyne").mkdir(parents=True)
    for index, sweep in enumerate(sweeps):
        if sweep.shape[1] == 3:
            sweep = np.hstack([sweep, np.zeros((len(sweep), 1))])
        sweep.astype(np.float32).tofile(folder / "velodyne" / f"{index:06d}.bin")
    (folder / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    Tr = np.vstack([KITTI_TR, [0.0, 0.0, 0.0, 1.0]])
    zeros = " ".join(["0"] * 12)
    (folder / "calib.txt").write_text(
        f"P0: {zeros}\nTr: " + " ".join(f"{v:.6e}" for v in KITTI_TR.ravel()) + "\n"
    )
    if T_world_velo is not None:
        rebased = np.linalg.inv(T_world_velo[0]) @ T_world_velo
        cam = Tr @ rebased @ np.linalg.inv(Tr)
        (folder / "poses.txt").write_text(
            "".join(" ".join(f"{v:.9e}" for v in P[:3].ravel()) + "\n" for P in cam)
        )
    return folder


@pytest.fixture(scope="session")
def kitti_sequence() -> Callable[..., Path]:
    """``kitti_sequence(folder, sweeps, times[, T_world_velo])``: write a KITTI sequence folder."""
    return _kitti_sequence


@pytest.fixture(scope="session")
def kitti07_keyframes(shared_data: Path) -> tuple[list[np.ndarray], np.ndarray]:
    """The five real HDL-64E keyframes of KITTI 07 (``real_sensors/kitti07_keyframes``): their (N, 3)
    sweeps and their poses from ``graph.txt`` (``vN x y z qx qy qz qw``), in the order of their files."""
    from scipy.spatial.transform import Rotation

    source = shared_data / "real_sensors" / "kitti07_keyframes"
    rows = [line.split() for line in (source / "graph.txt").read_text().splitlines() if line.strip()]
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for pose, row in zip(poses, rows, strict=True):
        pose[:3, 3] = [float(v) for v in row[1:4]]
        pose[:3, :3] = Rotation.from_quat([float(v) for v in row[4:8]]).as_matrix()
    sweeps = [np.fromfile(source / f"{i:06d}.bin", np.float32).reshape(-1, 3) for i in range(len(rows))]
    return sweeps, poses


# ------------------------------------------------------------------------------------------ missions
# Every simulated mission the tests need, simulated once per session. A mission fixture is shared by
# every module that asks for it, so its arrays are read-only: a test that wants to change one copies it.
# Bags are written with the sweeps cast in this process (workers=0): for missions this short that is
# several times cheaper than starting worker processes, and the messages are the same.

FINE = LidarConfig(azimuth_resolution_deg=0.4)
"""The lidar of the missions the nodes replay: fine enough for registrations to hold."""
# One robot (seed 2) in the procedural tunnels at a fine lidar: the robot node's own tests.
ONE_ROBOT_150S = MissionConfig(robots=1, duration_s=150, seed=2, lidar=FINE)
# The same robot with the simulator's place recogniser made eager: every revisit it can see, and many
# false proposals (half of them between look-alike junctions).
ONE_ROBOT_200S_SEEDED = MissionConfig(
    robots=1,
    duration_s=200,
    seed=2,
    lidar=FINE,
    seeds=SeedConfig(recall=1.0, false_per_100m=4.0, min_gap_s=30.0, spacing_m=5.0),
)
# Long enough for revisits of the artifacts it passes.
ONE_ROBOT_300S = MissionConfig(robots=1, duration_s=300, seed=2, lidar=FINE)
# Six minutes: out through the featureless entrance corridor (lidar slips), round part of the network
# (visual tracking losses, wheel slips, turns) and back; coarse sweeps, no artifacts (odometry only).
ONE_ROBOT_360S = MissionConfig(
    robots=1, duration_s=360, seed=3, lidar=LidarConfig(azimuth_resolution_deg=5.0), artifacts=0
)
# A small mission to write and read back as a folder (coarse sweeps).
ONE_ROBOT_60S = MissionConfig(robots=1, duration_s=60, seed=5, lidar=LidarConfig(azimuth_resolution_deg=2.0))
# The base station's two-robot mission: after the smooth entrance corridor (every registration there a
# degenerate refusal) the robots share a junction, where their closures hold.
TWO_ROBOTS_150S = MissionConfig(robots=2, duration_s=150, seed=3, lidar=FINE)
# Two robots long enough for beacons, loop seeds and odometry failures of every kind, with seeds from a
# recogniser that never misses a revisit, whichever way the robot faces, and errs often.
TWO_ROBOTS_240S_SEEDED = MissionConfig(
    robots=2,
    duration_s=240,
    start_interval_s=20,
    seed=3,
    lidar=LidarConfig(azimuth_resolution_deg=1.0),
    seeds=SeedConfig(recall=1.0, max_heading_deg=180.0, false_per_100m=5.0),
)
# The same two robots, whose recogniser also names places the other robot passed before (true and false).
TWO_ROBOTS_240S_BETWEEN = TWO_ROBOTS_240S_SEEDED.model_copy(
    update={"seeds": TWO_ROBOTS_240S_SEEDED.seeds.model_copy(update={"between_robots": True})}
)
# The CLI's mission: two robots through `lamp run`.
TWO_ROBOTS_80S = MissionConfig(robots=2, duration_s=80, seed=4, lidar=LidarConfig(azimuth_resolution_deg=0.5))
# The live view's mission: the second robot starts 10 s after the first, so 40 s is enough for both to move.
TWO_ROBOTS_40S = MissionConfig(
    robots=2, duration_s=40, start_interval_s=10, seed=4, lidar=LidarConfig(azimuth_resolution_deg=0.5)
)
# Three robots: a gate outvoted two to one, and robots replayed in two processes.
THREE_ROBOTS_90S = MissionConfig(robots=3, duration_s=90, seed=4, lidar=FINE)
# The live links' mission: three robots starting 10 s apart, coarse sweeps, short enough to run through
# `lamp run` and several times through `lamp base` and three `lamp robot` processes.
THREE_ROBOTS_50S = MissionConfig(
    robots=3, duration_s=50, start_interval_s=10, seed=4, lidar=LidarConfig(azimuth_resolution_deg=2.0)
)


@functools.cache
def _tunnels(seed: int) -> World:
    """The default procedural tunnels of ``seed``, built once per session."""
    return procedural_tunnels(TunnelConfig(), seed)


def _read_only(value: object) -> None:
    """Make every numpy array reachable through ``value``'s dataclass fields, lists and dicts read-only."""
    if isinstance(value, np.ndarray):
        value.flags.writeable = False
    elif isinstance(value, dict):
        for item in value.values():
            _read_only(item)
    elif isinstance(value, list | tuple):
        for item in value:
            _read_only(item)
    elif dataclasses.is_dataclass(value) and not isinstance(value, type | World):
        for f in dataclasses.fields(value):
            _read_only(getattr(value, f.name))


def _simulate(config: MissionConfig) -> Mission:
    """Simulate ``config`` in its procedural tunnels, with the mission's truth and messages read-only."""
    assert config.world == "tunnels" and config.tunnels == TunnelConfig()
    mission = simulate_mission(config, _tunnels(config.seed))
    _read_only(mission)
    return mission


def _bag(mission: Mission, tmp_path_factory: pytest.TempPathFactory, name: str) -> Path:
    """The mission written as a mission folder; its bag."""
    folder = tmp_path_factory.mktemp(name)
    write_mission(mission, folder, workers=0)
    return folder / "bag"


@pytest.fixture(scope="session")
def tunnels_world() -> Callable[[int], World]:
    """``tunnels_world(seed)``: the default procedural tunnels of that seed (shared: do not change it)."""
    return _tunnels


@pytest.fixture(scope="session")
def one_robot_150s() -> Mission:
    """One robot for 150 s (seed 2, lidar at 0.4 deg)."""
    return _simulate(ONE_ROBOT_150S)


@pytest.fixture(scope="session")
def one_robot_150s_bag(one_robot_150s: Mission, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bag of ``one_robot_150s``."""
    return _bag(one_robot_150s, tmp_path_factory, "one_robot_150s")


@pytest.fixture(scope="session")
def one_robot_200s_seeded() -> Mission:
    """One robot for 200 s (seed 2) with an eager place recogniser: many true and false loop seeds."""
    return _simulate(ONE_ROBOT_200S_SEEDED)


@pytest.fixture(scope="session")
def one_robot_300s() -> Mission:
    """One robot for 300 s (seed 2), passing artifacts more than once."""
    return _simulate(ONE_ROBOT_300S)


@pytest.fixture(scope="session")
def one_robot_360s() -> Mission:
    """One robot for six minutes (seed 3) through every kind of odometry failure; coarse sweeps."""
    return _simulate(ONE_ROBOT_360S)


@pytest.fixture(scope="session")
def one_robot_60s() -> Mission:
    """One robot for 60 s (seed 5, coarse sweeps)."""
    return _simulate(ONE_ROBOT_60S)


@pytest.fixture(scope="session")
def one_robot_60s_folder(
    one_robot_60s: Mission, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, Mapping[str, int]]:
    """``one_robot_60s`` written as a mission folder, and the counts per topic that write_mission returned."""
    folder = tmp_path_factory.mktemp("one_robot_60s") / "mission"
    return folder, MappingProxyType(write_mission(one_robot_60s, folder, workers=0))


@pytest.fixture(scope="session")
def two_robots_150s() -> Mission:
    """Two robots for 150 s (seed 3, lidar at 0.4 deg): the base station's mission."""
    return _simulate(TWO_ROBOTS_150S)


@pytest.fixture(scope="session")
def two_robots_240s_seeded() -> Mission:
    """Two robots for 240 s (seed 3) with beacons, odometry failures and many true and false loop seeds."""
    return _simulate(TWO_ROBOTS_240S_SEEDED)


@pytest.fixture(scope="session")
def two_robots_240s_between() -> Mission:
    """``two_robots_240s_seeded`` with loop seeds between the robots too (``SeedConfig.between_robots``)."""
    return _simulate(TWO_ROBOTS_240S_BETWEEN)


@pytest.fixture(scope="session")
def two_robots_80s() -> Mission:
    """Two robots for 80 s (seed 4, lidar at 0.5 deg): the mission of the CLI tests."""
    return _simulate(TWO_ROBOTS_80S)


@pytest.fixture(scope="session")
def two_robots_40s() -> Mission:
    """Two robots for 40 s, the second starting 10 s after the first (seed 4): the live view's mission."""
    return _simulate(TWO_ROBOTS_40S)


@pytest.fixture(scope="session")
def three_robots_90s() -> Mission:
    """Three robots for 90 s (seed 4, lidar at 0.4 deg)."""
    return _simulate(THREE_ROBOTS_90S)


@pytest.fixture(scope="session")
def three_robots_90s_bag(three_robots_90s: Mission, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bag of ``three_robots_90s``."""
    return _bag(three_robots_90s, tmp_path_factory, "three_robots_90s")


@pytest.fixture(scope="session")
def three_robots_50s_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three robots for 50 s, 10 s apart (seed 4, coarse sweeps), as a bag: the live links' mission."""
    return _bag(_simulate(THREE_ROBOTS_50S), tmp_path_factory, "three_robots_50s")
