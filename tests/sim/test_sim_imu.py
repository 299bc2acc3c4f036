"""The simulated IMU: exact when noise-free, gravity at rest, and noise of the configured size."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.sim.imu import GRAVITY_M_S2, ImuConfig, integrate_imu, simulate_imu
from openlamp.sim.routes import RouteConfig, plan_routes, route_trajectory
from openlamp.sim.world import TunnelConfig, procedural_tunnels

SILENT = ImuConfig(gyro_noise=0.0, gyro_bias_walk=0.0, accel_noise=0.0, accel_bias_walk=0.0)


def route(minutes: float = 2.0) -> Trajectory:
    world = procedural_tunnels(TunnelConfig(resolution_m=2.0), seed=5)
    config = RouteConfig(rate_hz=100.0)
    full = route_trajectory(world, plan_routes(world, 1, config, seed=5)[0], config)
    keep = full.stamps <= minutes * 60.0
    return Trajectory(full.stamps[keep], full.poses[keep])


def test_integrating_a_noise_free_imu_reproduces_the_ground_truth_route() -> None:
    truth = route()
    imu = simulate_imu(truth, SILENT, np.random.default_rng(0))
    back = integrate_imu(imu, truth)
    assert len(back) == len(truth)
    assert np.max(np.linalg.norm(back.positions - truth.positions, axis=1)) < 1e-3
    np.testing.assert_allclose(back.poses[:, :3, :3], truth.poses[:, :3, :3], atol=1e-8)


def test_at_rest_the_accelerometer_reads_gravity_and_the_gyro_reads_its_noise() -> None:
    stamps = np.arange(0.0, 60.0, 0.01)
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    config = ImuConfig(gyro_bias_walk=0.0, accel_bias_walk=0.0)
    imu = simulate_imu(Trajectory(stamps, poses), config, np.random.default_rng(1))
    np.testing.assert_allclose(imu.accel.mean(axis=0), [0.0, 0.0, GRAVITY_M_S2], atol=2e-3)
    assert np.std(imu.gyro) == pytest.approx(config.gyro_noise * np.sqrt(100.0), rel=0.05)
    assert np.std(imu.accel - imu.accel.mean(axis=0)) == pytest.approx(config.accel_noise * 10.0, rel=0.05)


def test_noise_makes_dead_reckoning_drift_and_the_same_seed_drifts_the_same_way() -> None:
    truth = route(minutes=1.0)
    a = integrate_imu(simulate_imu(truth, ImuConfig(), np.random.default_rng(2)), truth)
    b = integrate_imu(simulate_imu(truth, ImuConfig(), np.random.default_rng(2)), truth)
    drift = np.linalg.norm(a.positions[-1] - truth.positions[-1])
    assert drift > 0.05  # a MEMS IMU alone is lost within a minute: that is why robots fuse odometry
    np.testing.assert_array_equal(a.positions, b.positions)


def test_an_imu_needs_a_uniformly_sampled_trajectory() -> None:
    poses = np.tile(np.eye(4), (4, 1, 1))
    with pytest.raises(DataError, match="uniformly sampled"):
        simulate_imu(Trajectory(np.array([0.0, 0.01, 0.03, 0.04]), poses), SILENT, np.random.default_rng(0))
    with pytest.raises(DataError, match="at least 3 poses"):
        simulate_imu(Trajectory(np.array([0.0, 0.01]), poses[:2]), SILENT, np.random.default_rng(0))
