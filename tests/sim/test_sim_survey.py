"""Fiducial-gate calibration and total-station fixes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openlamp.errors import DataError
from openlamp.sim.instruments import (
    GateConfig,
    TotalStationConfig,
    calibrate_at_gate,
    station_position,
    total_station_fixes,
)
from openlamp.sim.routes import RouteConfig, plan_routes, route_trajectory
from openlamp.sim.world import TunnelConfig, procedural_tunnels


def test_gate_calibration_errors_have_the_configured_size_and_covariance() -> None:
    rng = np.random.default_rng(0)
    config = GateConfig(rotation_error_deg=8.0, translation_error_m=0.1)
    start = np.eye(4)
    start[:3, 3] = [1.0, 2.0, 0.5]
    calibrations = [calibrate_at_gate(start, config, rng) for _ in range(3000)]
    errors = np.array([np.linalg.inv(c.T_world_start_true) @ c.T_world_start_reported for c in calibrations])
    angles = Rotation.from_matrix(errors[:, :3, :3]).as_rotvec()
    assert np.std(angles) == pytest.approx(np.radians(8.0), rel=0.05)
    assert np.std(errors[:, :3, 3]) == pytest.approx(0.1, rel=0.05)
    np.testing.assert_allclose(np.diag(calibrations[0].covariance)[:3], np.radians(8.0) ** 2)
    np.testing.assert_array_equal(calibrations[0].T_world_start_true, start)
    with pytest.raises(DataError, match="finite 4x4"):
        calibrate_at_gate(np.zeros((3, 3)), config, rng)


def test_the_total_station_sees_a_robot_only_while_it_is_in_the_entrance_line_of_sight() -> None:
    world = procedural_tunnels(TunnelConfig(resolution_m=2.0), seed=3)
    route_config = RouteConfig(rate_hz=10.0)
    route = route_trajectory(world, plan_routes(world, 1, route_config, seed=3)[0], route_config)
    config = TotalStationConfig()
    fixes = total_station_fixes(world, "a", route, config, np.random.default_rng(0))
    assert len(fixes) > 20
    station = station_position(world, config)
    truth = {round(s, 6): p for s, p in zip(route.stamps, route.poses, strict=True)}
    for fix in fixes:
        pose = truth[round(fix.stamp, 6)]
        prism = pose[:3, 3] + pose[:3, 2] * config.prism_height_m
        assert np.linalg.norm(fix.position - prism) < 6 * config.noise_m
        # Seen from the station, the prism is not behind a wall.
        offset = prism - station
        distance = np.linalg.norm(offset)
        assert world.raycast(station[None], (offset / distance)[None], 500.0)[0] >= distance - 0.05
    # Deep in the network the robot is out of sight: fixes come in two runs, going in and coming back.
    stamps = np.array([f.stamp for f in fixes])
    assert np.max(np.diff(stamps)) > 30.0
