"""Firing times read from a spinning lidar's azimuths, on real sweeps and on every simulated model.

The real OS1-64 sweeps of Newer College carry their true point times, so the estimate is measured
against them; the real VLP-16 and XT32 frames carry none that count from the sweep's start (the
VLP-16's restart every packet), so they show only that real drivers' lists are read as sweeps in
firing order. Errors are judged as shares of the sweep, so the tests hold for any rate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openlamp.frontend.firing_times import azimuth_times, full_sweep_start
from openlamp.io.pointcloud import read_scan, xyz
from openlamp.sim.lidar import (
    LIDAR_MODELS,
    LidarScan,
    horizontal_fov_deg,
    lidar_model,
    simulate_scan,
    sweep_poses,
)
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.world import TunnelConfig, procedural_tunnels

NEWER = Path("real_sensors", "newer_college06")
DECODED = Path("real_sensors", "decoded_frames")


def _newer(shared_data: Path, index: int) -> tuple[np.ndarray, np.ndarray]:
    raw = np.fromfile(shared_data / NEWER / f"raw_{index:02d}.bin", dtype="<f4").reshape(-1, 3)
    times = np.fromfile(shared_data / NEWER / f"times_{index:02d}.bin", dtype="<f4")
    return raw.astype(float), times.astype(float) - float(times.min())


@pytest.mark.parametrize("index", [0, 1, 2])
def test_the_real_os1_64_sweeps_times_are_read_from_their_azimuths(shared_data: Path, index: int) -> None:
    raw, times = _newer(shared_data, index)
    duration = float(times.max())
    found = azimuth_times(raw, duration)
    assert found is not None
    error = np.abs(found - times) / duration
    # Measured: 0.6 to 0.9 % of the sweep (median), under 2 % at the 99th percentile; 0.3 % of the
    # points more than a tenth of the sweep off (the first column's beams that point behind the first
    # point listed and its neighbours do not rescue). Not deskewed, every point is up to a sweep off.
    assert np.median(error) < 0.015 and np.percentile(error, 99) < 0.03 and np.mean(error > 0.1) < 0.01
    assert found.min() >= 0.0 and found.max() <= duration * (1 + 1e-6)


def test_a_cloud_in_another_order_or_of_part_of_the_circle_gets_no_times(shared_data: Path) -> None:
    raw, _ = _newer(shared_data, 0)
    shuffled = raw[np.random.default_rng(0).permutation(len(raw))]
    assert azimuth_times(shuffled, 0.1) is None  # not in firing order
    ahead = raw[raw[:, 0] > np.abs(raw[:, 1])]  # a 90 deg cone, in its own order
    assert azimuth_times(ahead, 0.1) is None
    assert azimuth_times(raw[:500], 0.1) is None  # too few to tell
    assert azimuth_times(raw, 0.0) is None and azimuth_times(raw, float("nan")) is None


@pytest.mark.parametrize("name", ["velodyne_vlp16", "hesai_xt32"])
def test_real_vlp16_and_xt32_frames_read_as_sweeps_turning_clockwise(shared_data: Path, name: str) -> None:
    points = xyz(read_scan(shared_data / DECODED / f"{name}.pcd")).astype(float)
    found = azimuth_times(points, 0.1)
    assert found is not None
    valid = np.hypot(points[:, 0], points[:, 1]) > 0.3
    times, azimuth = found[valid], np.arctan2(points[valid, 1], points[valid, 0])
    # Both heads turn clockwise seen from above: the time grows as the azimuth falls, and the whole
    # sweep is one steady turn along the list.
    later = np.diff(times) > 0.0
    falling = np.mod(np.diff(azimuth) + np.pi, 2 * np.pi) - np.pi < 0.0
    moved = np.abs(np.diff(times)) > 1e-6
    assert np.mean(later[moved] == falling[moved]) > 0.99
    assert np.mean(np.diff(times) < -0.01) < 0.001 and times.max() - times.min() > 0.099


@pytest.fixture(scope="module")
def sweeps() -> dict[str, LidarScan]:
    """One sweep of each simulated lidar model, cast along a robot's route through the tunnels while
    it moves, with the simulator's true point times."""
    world = procedural_tunnels(TunnelConfig(), 4)
    mission = simulate_mission(MissionConfig(robots=1, seed=4, artifacts=0, duration_s=30), world)
    route = mission.robots["alpha"].trajectory
    middle = float(route.stamps[len(route.stamps) // 2])
    out = {}
    for name in LIDAR_MODELS:
        lidar = lidar_model(name)
        firing = sweep_poses(route, middle, np.eye(4), lidar)
        out[name] = simulate_scan(world, firing, lidar, np.random.default_rng(0))
    return out


@pytest.mark.parametrize("name", list(LIDAR_MODELS))
def test_every_simulated_model_is_timed_by_its_azimuth_or_refused(
    sweeps: dict[str, LidarScan], name: str
) -> None:
    sweep = sweeps[name]
    duration = float(np.max(sweep.time_s))
    found = azimuth_times(np.asarray(sweep.points), duration)
    if horizontal_fov_deg(lidar_model(name)) < 300.0:
        assert found is None  # the Mid-70's cone: no turn of a head to read
        return
    assert found is not None
    error = np.abs(found - sweep.time_s) / duration
    # The simulator's beams of a column share its azimuth and its lists go ring by ring: the list's
    # order is read for what it is (one turn a ring) and the times are the true ones.
    assert np.percentile(error, 99) < 0.01, name


def test_a_sweep_whose_first_firings_met_nothing_is_timed_from_where_full_sweeps_start(
    sweeps: dict[str, LidarScan],
) -> None:
    sweep = sweeps["vlp16"]
    points, truth = np.asarray(sweep.points), np.asarray(sweep.time_s)
    duration = float(truth.max())
    start = full_sweep_start(points)
    assert start is not None
    # Its first fifth met nothing (a portal, an open cavern): its first return is not its first firing.
    late = truth > 0.2 * duration
    alone = azimuth_times(points[late], duration)
    assert alone is not None and np.median(np.abs(alone - truth[late])) > 0.15 * duration
    assert full_sweep_start(points[late]) is None  # nor does it say where sweeps start
    timed = azimuth_times(points[late], duration, start)
    assert timed is not None and np.percentile(np.abs(timed - truth[late]), 99) < 0.01 * duration
    # Half the circle, from where sweeps start: timed; alone it is not a sweep of the whole circle.
    half = (truth > 0.3 * duration) & (truth < 0.8 * duration)
    assert azimuth_times(points[half], duration) is None
    timed = azimuth_times(points[half], duration, start)
    assert timed is not None and np.percentile(np.abs(timed - truth[half]), 99) < 0.01 * duration
    # A full sweep that starts at its first point keeps it, however the usual start is given.
    near = azimuth_times(points, duration, start + 0.05)
    assert near is not None and np.percentile(np.abs(near - truth), 99) < 0.01 * duration
