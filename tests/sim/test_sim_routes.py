"""Robot routes: from the gate through the tunnels and back, inside the walls, at robot speeds."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from openlamp.errors import ConfigError, DataError
from openlamp.sim.routes import RouteConfig, plan_routes, route_trajectory
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels

CONFIG = RouteConfig(rate_hz=20.0)


@pytest.fixture(scope="module")
def world() -> World:
    return procedural_tunnels(TunnelConfig(), seed=3)


@pytest.fixture(scope="module")
def trajectories(world: World) -> list:  # type: ignore[type-arg]
    return [route_trajectory(world, route, CONFIG) for route in plan_routes(world, 3, CONFIG, seed=3)]


def test_every_robot_leaves_from_the_gate_and_comes_back_to_it(world: World, trajectories: list) -> None:  # type: ignore[type-arg]
    gate = np.asarray(world.gate_xy)
    for trajectory in trajectories:
        assert np.linalg.norm(trajectory.positions[0, :2] - gate) < 1.0
        assert np.linalg.norm(trajectory.positions[-1, :2] - gate) < 1.0
        assert trajectory.stamps[-1] > 60.0  # minutes of driving, not a stub


def test_the_robots_stay_inside_the_tunnels_at_sensor_height(world: World, trajectories: list) -> None:  # type: ignore[type-arg]
    for trajectory in trajectories:
        points = trajectory.positions[::10]
        up = world.raycast(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), 50.0)
        down = world.raycast(points, np.tile([0.0, 0.0, -1.0], (len(points), 1)), 50.0)
        assert np.isfinite(up).all() and np.isfinite(down).all()  # a floor below and a ceiling above
        assert np.all(np.abs(down - CONFIG.sensor_height_m) < 0.5)


def test_speeds_stay_within_robot_limits_and_the_robot_faces_where_it_goes(trajectories: list) -> None:  # type: ignore[type-arg]
    slow, fast = CONFIG.speed_m_s
    for trajectory in trajectories:
        velocity = np.diff(trajectory.positions, axis=0) * CONFIG.rate_hz
        speed = np.linalg.norm(velocity, axis=1)
        assert speed.max() <= fast * 1.01
        assert slow <= np.mean(speed) <= fast
        moving = speed > 0.3
        forward = trajectory.poses[:-1, :3, 0][moving]
        alignment = np.einsum("ij,ij->i", forward, velocity[moving] / speed[moving, None])
        assert np.mean(alignment > 0.9) > 0.95
        rot = trajectory.poses[:, :3, :3]
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)


def test_robots_share_the_entrance_but_explore_different_branches(trajectories: list) -> None:  # type: ignore[type-arg]
    starts = [t.positions[: int(20 * CONFIG.rate_hz), :2] for t in trajectories]  # the first 20 s
    for other in starts[1:]:
        np.testing.assert_allclose(other, starts[0], atol=1e-6)
    ends = {
        tuple(np.round(t.positions[np.argmax(np.linalg.norm(t.positions[:, :2], axis=1)), :2]))
        for t in trajectories
    }
    assert len(ends) == 3  # each robot's farthest point is somewhere else


def test_the_same_seed_gives_the_same_routes(world: World) -> None:
    a = plan_routes(world, 2, CONFIG, seed=9)
    b = plan_routes(world, 2, CONFIG, seed=9)
    for ra, rb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ra, rb)


def test_routes_need_robots_and_a_procedural_world() -> None:
    with pytest.raises(ConfigError, match="at least one robot"):
        plan_routes(
            procedural_tunnels(TunnelConfig(grid=(2, 2), resolution_m=3.0), seed=0), 0, CONFIG, seed=0
        )
    box = trimesh.creation.box(extents=[10.0, 10.0, 10.0])
    with pytest.raises(DataError, match="no corridor layout"):
        plan_routes(World(box), 1, CONFIG, seed=0)


def test_a_mission_top_view_is_saved_as_a_png(world: World, trajectories: list, tmp_path) -> None:  # type: ignore[no-untyped-def, type-arg]
    from openlamp.viz.plot import plot_world_top_view

    out = plot_world_top_view(world, tmp_path / "mission.png", trajectories, ["a", "b", "c"], "mission")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
