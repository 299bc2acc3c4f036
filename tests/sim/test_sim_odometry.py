"""Odometry sources: exact without noise, and each failure mode where and how it should happen."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.sim.odometry import OdometryConfig, OdometryStream, simulate_odometry
from openlamp.sim.routes import RouteConfig, plan_routes, route_trajectory
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels


@pytest.fixture(scope="module")
def world() -> World:
    return procedural_tunnels(TunnelConfig(resolution_m=2.0), seed=5)


@pytest.fixture(scope="module")
def truth(world: World) -> Trajectory:
    config = RouteConfig(rate_hz=100.0)
    return route_trajectory(world, plan_routes(world, 1, config, seed=5)[0], config)


def increments(poses: np.ndarray) -> np.ndarray:
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def errors_per_metre(stream: OdometryStream, truth: Trajectory) -> tuple[float, float]:
    """Translation error per metre travelled, inside and outside the failing increments."""
    true = increments(truth.poses[:: len(truth) // (len(stream.trajectory) - 1)][: len(stream.trajectory)])
    measured = increments(stream.trajectory.poses)
    err = np.linalg.norm(true[:, :3, 3] - measured[:, :3, 3], axis=1)
    dist = np.linalg.norm(true[:, :3, 3], axis=1)
    f = stream.failing
    return float(err[f].sum() / dist[f].sum()), float(err[~f].sum() / dist[~f].sum())


QUIET = {"translation_noise": 0.0, "rotation_noise": 0.0}


def test_a_noise_free_source_without_failures_reproduces_the_route(world: World, truth: Trajectory) -> None:
    config = OdometryConfig(kind="visual", loss_per_100m=0.0, scale_drift=0.0, **QUIET)
    stream = simulate_odometry(truth, world, config, np.random.default_rng(0))
    np.testing.assert_allclose(stream.trajectory.poses, truth.poses[::10], atol=1e-9)
    assert not stream.failing.any()


def test_lidar_odometry_slips_in_the_featureless_corridor_several_times_more_than_elsewhere(
    world: World, truth: Trajectory
) -> None:
    stream = simulate_odometry(truth, world, OdometryConfig(kind="lidar"), np.random.default_rng(1))
    assert 0.05 < stream.failing.mean() < 0.6  # the entrance corridor, driven out and back
    inside, outside = errors_per_metre(stream, truth)
    assert inside > 3.0 * outside
    # It under-runs the corridor: the odometry's distance there is shorter than the truth's.
    true = increments(truth.poses[::10])[stream.failing]
    measured = increments(stream.trajectory.poses)[stream.failing]
    assert measured[:, 0, 3].sum() < 0.8 * true[:, 0, 3].sum()


def test_lidar_reports_its_degeneracy_only_when_configured(world: World, truth: Trajectory) -> None:
    honest = simulate_odometry(truth, world, OdometryConfig(kind="lidar"), np.random.default_rng(2))
    silent = simulate_odometry(
        truth, world, OdometryConfig(kind="lidar", reports_degeneracy=False), np.random.default_rng(2)
    )
    along = honest.covariances[:, 3, 3]
    assert np.median(along[honest.failing]) > 10 * np.median(along[~honest.failing])
    np.testing.assert_allclose(
        np.median(silent.covariances[silent.failing, 3, 3]),
        np.median(silent.covariances[~silent.failing, 3, 3]),
        rtol=0.5,
    )


def test_visual_odometry_stalls_then_jumps_and_reports_it(world: World, truth: Trajectory) -> None:
    config = OdometryConfig(kind="visual", loss_per_100m=2.0, **QUIET, scale_drift=0.0)
    stream = simulate_odometry(truth, world, config, np.random.default_rng(3))
    assert stream.failing.any()
    measured = increments(stream.trajectory.poses)
    np.testing.assert_allclose(measured[stream.failing, :3, 3], 0.0, atol=1e-12)  # a stall
    recovered = np.flatnonzero(stream.failing[:-1] & ~stream.failing[1:]) + 1
    jumps = np.linalg.norm(
        measured[recovered, :3, 3] - increments(truth.poses[::10])[recovered, :3, 3], axis=1
    )
    np.testing.assert_allclose(jumps, config.jump_m, atol=1e-9)
    assert np.all(
        stream.covariances[stream.failing, 3, 3] > 1e3 * np.median(stream.covariances[~stream.failing, 3, 3])
    )


def test_wheel_odometry_over_counts_distance_when_the_wheels_slip(world: World, truth: Trajectory) -> None:
    config = OdometryConfig(kind="wheel", slip_events_per_100m=5.0, vertical_noise=0.0, **QUIET)
    stream = simulate_odometry(truth, world, config, np.random.default_rng(4))
    assert stream.failing.any()
    true = np.linalg.norm(increments(truth.poses[::10])[stream.failing, :3, 3], axis=1).sum()
    measured = np.linalg.norm(increments(stream.trajectory.poses)[stream.failing, :3, 3], axis=1).sum()
    assert measured > 1.08 * true


def test_the_same_seed_gives_the_same_odometry(world: World, truth: Trajectory) -> None:
    for kind in ("lidar", "visual", "wheel"):
        a = simulate_odometry(truth, world, OdometryConfig(kind=kind), np.random.default_rng(7))
        b = simulate_odometry(truth, world, OdometryConfig(kind=kind), np.random.default_rng(7))
        np.testing.assert_array_equal(a.trajectory.poses, b.trajectory.poses)


def test_odometry_needs_a_route(world: World) -> None:
    with pytest.raises(DataError, match="at least two poses"):
        simulate_odometry(
            Trajectory(np.zeros(1), np.eye(4)[None]), world, OdometryConfig(), np.random.default_rng(0)
        )
