"""Shared fixtures of the openlamp test suite."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

# The repo root is the parent of tests/; the real data lives in its sibling folder ../shared/data.
SHARED_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Return the shared real-data folder, or skip the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent: real-data tests need the shared data folder")
    return SHARED_DATA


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
        added: dict[str, object] = {}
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
