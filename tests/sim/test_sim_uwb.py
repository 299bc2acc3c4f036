"""UWB: beacons dropped at junctions, ranges with centimetre noise in sight and longer out of it."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from openlamp.errors import DataError
from openlamp.sim.routes import RouteConfig, network_graph, plan_routes, route_trajectory
from openlamp.sim.uwb import Beacon, UwbConfig, drop_beacons, measure_ranges
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels


def corridor() -> World:
    box = trimesh.creation.box(extents=[80.0, 4.0, 3.0])
    box.apply_translation([0.0, 0.0, 1.5])
    box.invert()
    return World(box)


def test_ranges_in_line_of_sight_carry_centimetre_noise() -> None:
    beacon = Beacon("b", "a", 0.0, np.array([10.0, 0.5, 0.3]))
    rng = np.random.default_rng(0)
    ranges = [
        measure_ranges(corridor(), 1.0, np.array([0.0, 0.0, 1.0]), [beacon], UwbConfig(), rng)
        for _ in range(2000)
    ]
    values = np.array([r[0].range_m for r in ranges])
    assert all(r[0].line_of_sight for r in ranges)
    true = float(np.linalg.norm([10.0, 0.5, -0.7]))
    assert np.mean(values) == pytest.approx(true, abs=0.005)
    assert np.std(values) == pytest.approx(0.05, rel=0.1)


def test_ranges_without_line_of_sight_are_longer_or_lost() -> None:
    hidden = Beacon("h", "a", 0.0, np.array([10.0, 5.0, 1.0]))  # beyond the wall at y = 2
    rng = np.random.default_rng(1)
    config = UwbConfig()
    got = [
        r
        for _ in range(2000)
        for r in measure_ranges(corridor(), 1.0, np.array([0.0, 0.0, 1.0]), [hidden], config, rng)
    ]
    assert len(got) / 2000 == pytest.approx(1 - config.nlos_loss, abs=0.05)
    true = float(np.hypot(10.0, 5.0))
    excess = np.array([r.range_m for r in got]) - true
    assert not any(r.line_of_sight for r in got)
    assert excess.min() > config.nlos_bias_m[0] - 4 * config.range_noise_m
    assert excess.mean() == pytest.approx(np.mean(config.nlos_bias_m), abs=0.15)


def test_no_range_to_a_beacon_out_of_reach_or_not_yet_dropped() -> None:
    far = Beacon("f", "a", 0.0, np.array([35.0, 0.0, 1.0]))
    later = Beacon("l", "a", 50.0, np.array([5.0, 0.0, 1.0]))
    found = measure_ranges(
        corridor(),
        10.0,
        np.array([-30.0, 0.0, 1.0]),
        [far, later],
        UwbConfig(radio_range_m=40.0),
        np.random.default_rng(0),
    )
    assert found == []
    with pytest.raises(DataError, match="finite 3-vector"):
        measure_ranges(
            corridor(), 0.0, np.array([np.nan, 0.0, 0.0]), [far], UwbConfig(), np.random.default_rng(0)
        )


def test_robots_drop_their_beacons_at_junctions_they_pass_one_per_junction() -> None:
    world = procedural_tunnels(TunnelConfig(resolution_m=2.0), seed=3)
    route_config = RouteConfig(rate_hz=10.0)
    routes = {
        name: route_trajectory(world, r, route_config)
        for name, r in zip("abc", plan_routes(world, 3, route_config, seed=3), strict=True)
    }
    config = UwbConfig(beacons_per_robot=3)
    beacons = drop_beacons(world, routes, config)
    assert beacons, "robots that drive through junctions drop beacons"
    junctions, _ = network_graph(world)
    for b in beacons:
        assert np.min(np.linalg.norm(junctions - b.position[:2], axis=1)) < config.drop_radius_m
        assert b.position[2] == pytest.approx(float(world.floor_z(b.position[None, :2])[0]) + 0.3)
    nearest = [int(np.argmin(np.linalg.norm(junctions - b.position[:2], axis=1))) for b in beacons]
    assert len(set(nearest)) == len(nearest)
    for robot in routes:
        assert sum(b.robot == robot for b in beacons) <= 3
    assert [b.stamp for b in beacons] == sorted(b.stamp for b in beacons)
