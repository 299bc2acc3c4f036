"""A bag's point clouds without point times get them from their azimuth, as far as the clouds allow.

The sweeps are the simulator's VLP-16 and Mid-70, cast along a robot's route while it moves, so
their true point times are known; each is then given as a driver without a time field gives it.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from openlamp.core.messages import Odometry, PointCloud
from openlamp.io.ros import BagWriter
from openlamp.runs.settings import suggest_settings
from openlamp.runtime.replay import read_messages
from openlamp.runtime.untimed_sweeps import with_sweep_times
from openlamp.sim.lidar import lidar_model, simulate_scan, sweep_poses
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.world import TunnelConfig, procedural_tunnels


def _sweeps(name: str, count: int, every_s: float) -> list[PointCloud]:
    """``count`` sweeps of lidar ``name`` along a route, one each ``every_s``, with their true times."""
    world = procedural_tunnels(TunnelConfig(), 4)
    route = simulate_mission(MissionConfig(robots=1, seed=4, artifacts=0, duration_s=30), world)
    trajectory = route.robots["alpha"].trajectory
    lidar = lidar_model(name)
    start = float(trajectory.stamps[len(trajectory.stamps) // 2])
    out = []
    for k in range(count):
        stamp = start + k * every_s
        scan = simulate_scan(
            world, sweep_poses(trajectory, stamp, np.eye(4), lidar), lidar, np.random.default_rng(k)
        )
        out.append(PointCloud("alpha", stamp, scan.points, scan.intensity, scan.ring, scan.time_s))
    return out


@pytest.fixture(scope="module")
def vlp16() -> list[PointCloud]:
    return _sweeps("vlp16", 6, 0.1)


def _untimed(clouds: list[PointCloud]) -> list[PointCloud]:
    return [replace(c, time_s=np.zeros_like(c.time_s)) for c in clouds]


def test_every_sweep_but_the_first_gets_its_true_times_from_the_clouds_rate(vlp16: list[PointCloud]) -> None:
    out = list(with_sweep_times(_untimed(vlp16)))
    assert not np.any(out[0].time_s)  # nothing to read a duration from yet
    for timed, truth in zip(out[1:], vlp16[1:], strict=True):
        duration = float(np.max(truth.time_s))
        assert np.percentile(np.abs(timed.time_s - truth.time_s), 99) < 0.02 * duration
        np.testing.assert_array_equal(timed.points, truth.points)


def test_given_times_a_set_duration_and_zero_are_obeyed(vlp16: list[PointCloud]) -> None:
    given = list(with_sweep_times(vlp16))
    assert all(a is b for a, b in zip(given, vlp16, strict=True))  # the driver's own times stay
    untimed = _untimed(vlp16)
    assert all(a is b for a, b in zip(with_sweep_times(untimed, 0.0), untimed, strict=True))
    first = next(iter(with_sweep_times(untimed[:1], 0.1)))  # a duration set: the first sweep too
    assert np.percentile(np.abs(first.time_s - vlp16[0].time_s), 99) < 0.002


def test_a_thinned_bag_and_a_narrow_lidar_are_left_as_they_are_with_one_line_each(
    caplog: pytest.LogCaptureFixture,
) -> None:
    thinned = _untimed(_sweeps("vlp16", 4, 0.6))  # one sweep every 0.6 s: not every sweep
    narrow = [replace(c, robot="bravo") for c in _untimed(_sweeps("mid70", 4, 0.1))]
    messages = sorted(thinned + narrow, key=lambda m: m.stamp)
    with caplog.at_level(logging.WARNING, logger="openlamp.runtime.untimed_sweeps"):
        out = list(with_sweep_times(messages))
    assert all(a is b for a, b in zip(out, messages, strict=True))
    lines = [r.getMessage() for r in caplog.records if r.name == "openlamp.runtime.untimed_sweeps"]
    assert len(lines) == 2, lines
    assert any(line.startswith("alpha:") and "0.60 s apart" in line for line in lines), lines
    assert any(line.startswith("bravo:") and "not a spinning lidar" in line for line in lines), lines


def test_a_bag_without_point_times_is_read_with_them(vlp16: list[PointCloud], tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    with BagWriter(bag) as writer:
        for stamp in np.arange(vlp16[0].stamp - 1.0, vlp16[-1].stamp + 0.5, 0.05):
            writer.write(Odometry("alpha", float(stamp), "lidar", np.eye(4), np.eye(6) * 1e-4))
        for cloud in _untimed(vlp16):
            writer.write(cloud)
    clouds = [m for m in read_messages(bag) if isinstance(m, PointCloud)]
    assert len(clouds) == len(vlp16) and not np.any(clouds[0].time_s)
    for read, truth in zip(clouds[1:], vlp16[1:], strict=True):
        assert np.percentile(np.abs(read.time_s - truth.time_s), 99) < 0.002
    # The robots' setting reaches the reader: 0 leaves the bag's clouds as they are.
    assert not any(
        np.any(m.time_s) for m in read_messages(bag, sweep_period_s=0.0) if isinstance(m, PointCloud)
    )


def test_an_empty_sweep_passes_without_a_word(caplog: pytest.LogCaptureFixture) -> None:
    empty = PointCloud(
        "alpha",
        1.0,
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.float32),
        np.zeros(0, np.uint16),
        np.zeros(0, np.float32),
    )
    later = replace(empty, stamp=1.1)
    with caplog.at_level(logging.INFO, logger="openlamp.runtime.untimed_sweeps"):
        out = list(with_sweep_times([empty, later]))
    assert out[0] is empty and out[1] is later
    assert not [r for r in caplog.records if r.name == "openlamp.runtime.untimed_sweeps"]


def test_lamp_settings_and_inspect_say_what_a_run_will_do_about_the_point_times(
    vlp16: list[PointCloud], tmp_path: Path
) -> None:
    notes = {}
    for name, clouds in (("untimed", _untimed(vlp16)), ("timed", vlp16)):
        bag = tmp_path / name
        with BagWriter(bag) as writer:
            for cloud in clouds:
                writer.write(cloud)
        notes[name] = [n for n in suggest_settings(bag, "alpha")[1] if "point times" in n]
    assert notes["timed"] == []
    assert (
        len(notes["untimed"]) == 1
        and "read from its azimuth (a spinning lidar, 0.100 s a sweep)" in (notes["untimed"][0])
    ), notes


def test_a_robot_whose_few_sweeps_cannot_be_timed_is_told_how_many(
    vlp16: list[PointCloud], caplog: pytest.LogCaptureFixture
) -> None:
    untimed = _untimed(vlp16)
    shuffled = untimed[3].points[np.random.default_rng(0).permutation(len(untimed[3].points))]
    untimed[3] = replace(untimed[3], points=shuffled)  # listed in no firing order
    with caplog.at_level(logging.INFO, logger="openlamp.runtime.untimed_sweeps"):
        out = list(with_sweep_times(untimed))
    assert [bool(np.any(c.time_s)) for c in out] == [False, True, True, False, True, True]
    lines = [r.getMessage() for r in caplog.records if r.name == "openlamp.runtime.untimed_sweeps"]
    assert any("4 of its 5 sweeps without point times were timed" in line for line in lines), lines
