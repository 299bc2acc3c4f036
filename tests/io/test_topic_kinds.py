"""Topic maps name only kinds openlamp reads, and a topic is read only when its type is its kind's."""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from openlamp.core.messages import Imu, Odometry
from openlamp.errors import ConfigError
from openlamp.io.ros import BagReport, BagWriter, bag_robots, read_bag, topic_map
from openlamp.io.ros_codec import TOPICS

EPOCH = 1_700_000_000.0


@pytest.fixture
def bag(tmp_path: Path) -> Path:
    """Ten IMU readings and ten wheel odometry poses of robot alpha."""
    with BagWriter(tmp_path / "bag") as writer:
        for k in range(10):
            writer.write(Imu("alpha", EPOCH + 0.1 * k, np.zeros(3), np.array([0.0, 0.0, 9.81])))
            writer.write(Odometry("alpha", EPOCH + 0.1 * k + 0.05, "wheel", np.eye(4), np.eye(6) * 1e-3))
    return tmp_path / "bag"


def test_a_topic_mapped_to_an_unknown_kind_is_refused_with_the_known_kinds() -> None:
    with pytest.raises(ConfigError) as err:
        topic_map({"/odom": "/robot/odometry/flying"})
    message = str(err.value)
    assert "'odometry/flying' is not a kind openlamp reads" in message and "\n" not in message
    assert all(kind in message for kind in TOPICS)
    for kind in TOPICS:  # every known kind still maps
        assert topic_map({"/x": f"/robot/{kind}"}) == {"/x": f"/robot/{kind}"}


def test_an_odometry_topic_mapped_to_imu_is_one_clear_refusal(bag: Path) -> None:
    mapping = {"/alpha/odometry/wheel": "/robot/imu", "/alpha/imu": "/robot/odometry/wheel"}
    expected = re.escape(
        "topic /alpha/odometry/wheel is mapped to /robot/imu, a imu topic of type sensor_msgs/msg/Imu, "
        "but it carries nav_msgs/msg/Odometry"
    )
    with pytest.raises(ConfigError, match=expected):
        bag_robots(bag, mapping)
    with pytest.raises(ConfigError, match=expected):
        list(read_bag(bag, topics=mapping))


def test_a_bag_topic_whose_type_is_not_its_kinds_is_counted_not_read(
    bag: Path, tmp_path: Path, renamed_copy: Callable[..., Path], caplog: pytest.LogCaptureFixture
) -> None:
    # The bag itself names its odometry /alpha/imu: nothing is mapped, the name alone is wrong.
    copy = renamed_copy(
        bag, tmp_path / "swapped", {"/alpha/odometry/wheel": "/alpha/imu", "/alpha/imu": "/a/x"}
    )
    report = BagReport()
    with caplog.at_level(logging.WARNING, logger="openlamp.io.ros"):
        back = list(read_bag(copy, report=report))
    assert not any(isinstance(m, Odometry) for m in back)
    assert len(back) == 10 and all(isinstance(m, Imu) and m.robot == "a" for m in back)
    reason = "/alpha/imu: a imu topic must carry sensor_msgs/msg/Imu, not nav_msgs/msg/Odometry"
    assert report.skipped == {reason: 10}
    assert [r.getMessage() for r in caplog.records] == [f"{reason}: its 10 messages are not read"]
