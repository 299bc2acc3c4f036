"""The simulator's options for the thesis' experiments: robots driving one shared route, and gate
calibrations deliberately off per robot (yaw and translation), exact and deterministic."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from openlamp.core.messages import FiducialObservation, SensorMessage
from openlamp.core.records import Trajectory
from openlamp.errors import ConfigError
from openlamp.sim.instruments import GateConfig, calibrate_at_gate
from openlamp.sim.lidar import LidarConfig
from openlamp.sim.mission import Mission, MissionConfig, simulate_mission
from openlamp.sim.routes import RouteConfig, plan_routes
from openlamp.sim.world import World

SEED = 3
COARSE = LidarConfig(azimuth_resolution_deg=10.0)  # cheap sweeps: these tests never look at them


@pytest.fixture(scope="module")
def world(tunnels_world: Callable[[int], World]) -> World:
    """The default procedural tunnels."""
    return tunnels_world(SEED)


def positions_at_travel(trajectory: Trajectory, travel: np.ndarray) -> np.ndarray:
    """Positions where the robot had driven ``travel`` metres along its route."""
    p = trajectory.positions
    along = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    moving = np.r_[True, np.diff(along) > 0]  # interp needs increasing abscissae: drop the dwell
    return np.stack([np.interp(travel, along[moving], p[moving, i]) for i in range(3)], axis=1)


def yaw_deg(rotation: np.ndarray) -> float:
    """Heading of a rotation matrix in degrees (the robots drive level: pitch is small)."""
    return float(np.degrees(np.arctan2(rotation[1, 0], rotation[0, 0])))


def fiducials(mission: Mission) -> dict[str, FiducialObservation]:
    """Each robot's gate calibration message, read from the stream (before its first sweep is due)."""
    out: dict[str, FiducialObservation] = {}
    for message in mission.messages(workers=0):
        if isinstance(message, FiducialObservation):
            out[message.robot] = message
        if len(out) == len(mission.robots):
            return out
    raise AssertionError("a robot got no FiducialObservation")


def light(mission: Mission, skip: type) -> list[SensorMessage]:
    """Every message but the IMU readings, the sweeps and those of type ``skip``, in stream order
    (cheap, and enough to tell streams apart)."""
    return [m for m in mission.light_messages() if not isinstance(m, skip)]


def test_a_shared_route_is_planned_once_for_every_robot_within_the_smallest_budget(world: World) -> None:
    config = RouteConfig(rate_hz=20.0, shared=True)
    routes = plan_routes(world, 3, config, seed=SEED, budget_m=[900.0, 700.0, 500.0])
    for route in routes[1:]:
        np.testing.assert_array_equal(route, routes[0])
    alone = plan_routes(world, 1, RouteConfig(rate_hz=20.0), seed=SEED, budget_m=500.0)[0]
    np.testing.assert_array_equal(routes[0], alone)
    assert routes[0] is not routes[1]  # copies: changing one robot's route leaves the others alone
    with pytest.raises(ConfigError, match="2 route budgets for 3 robots"):
        plan_routes(world, 3, config, seed=SEED, budget_m=[900.0, 700.0])


def test_robots_on_a_shared_route_are_where_the_first_was_at_equal_travel(world: World) -> None:
    config = MissionConfig(
        robots=2,
        duration_s=400.0,
        start_interval_s=40.0,
        seed=SEED,
        lidar=COARSE,
        route=RouteConfig(shared=True),
    )
    mission = simulate_mission(config, world)
    alpha, bravo = (mission.robots[n].trajectory for n in ("alpha", "bravo"))
    assert bravo.stamps[0] - alpha.stamps[0] == pytest.approx(config.start_interval_s, abs=1e-6)
    length = np.linalg.norm(np.diff(bravo.positions, axis=0), axis=1).sum()
    assert length > 200.0
    travel = np.linspace(0.0, length, 2000)
    gaps = np.linalg.norm(positions_at_travel(alpha, travel) - positions_at_travel(bravo, travel), axis=1)
    assert gaps.max() < 0.02
    # The route is sized for bravo, who leaves last: both drive (almost: a duration is met within 2 %,
    # and the mission's end cuts the rest) all of it, back to the gate.
    end = config.epoch_s + config.duration_s
    gate = np.asarray(world.gate_xy)
    for trajectory in (alpha, bravo):
        assert trajectory.stamps[-1] <= end
        assert np.linalg.norm(trajectory.positions[-1, :2] - gate) < 2.0
    alpha_s, bravo_s = alpha.stamps[-1] - alpha.stamps[0], bravo.stamps[-1] - bravo.stamps[0]
    assert 0.98 * alpha_s <= bravo_s <= alpha_s
    assert end - alpha.stamps[-1] > 0.8 * config.start_interval_s  # alpha had time to spare


def test_different_routes_stay_the_default(world: World) -> None:
    assert RouteConfig().shared is False
    a, b = plan_routes(world, 2, RouteConfig(), seed=SEED, budget_m=600.0)
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_a_yaw_and_translation_offset_show_up_exactly_in_the_calibration_the_robot_is_told(
    world: World,
) -> None:
    gate = GateConfig(
        rotation_error_deg=0.0,
        translation_error_m=0.0,
        yaw_offsets_deg=(0.0, 8.0),
        translation_offsets_m=((0.0, 0.0, 0.0), (3.0, -2.0, 0.5)),
    )
    config = MissionConfig(robots=2, duration_s=120.0, seed=SEED, lidar=COARSE, gate=gate)
    mission = simulate_mission(config, world)
    told = fiducials(mission)
    for name, turn, shift in (("alpha", 0.0, (0.0, 0.0, 0.0)), ("bravo", 8.0, (3.0, -2.0, 0.5))):
        true = mission.robots[name].trajectory.poses[0]
        reported = told[name].T_world_base
        np.testing.assert_array_equal(reported, mission.robots[name].calibration.T_world_start_reported)
        expected = Rotation.from_euler("z", turn, degrees=True).as_matrix()
        np.testing.assert_allclose(reported[:3, :3] @ true[:3, :3].T, expected, atol=1e-12)
        assert yaw_deg(reported[:3, :3]) - yaw_deg(true[:3, :3]) == pytest.approx(turn, abs=1e-9)
        np.testing.assert_allclose(reported[:3, 3] - true[:3, 3], shift, atol=1e-12)
        # The robot is not told its calibration is off: the covariance is the random error's.
        np.testing.assert_array_equal(told[name].covariance, mission.robots[name].calibration.covariance)


def test_an_offset_comes_on_top_of_the_same_random_error_and_changes_nothing_else(world: World) -> None:
    plain = MissionConfig(robots=2, duration_s=120.0, seed=SEED, lidar=COARSE)
    offset = plain.model_copy(update={"gate": GateConfig(yaw_offsets_deg=(0.0, 25.0))})
    a, b = simulate_mission(plain, world), simulate_mission(offset, world)
    before, after = a.robots["bravo"].calibration, b.robots["bravo"].calibration
    turn = Rotation.from_euler("z", 25.0, degrees=True).as_matrix()
    np.testing.assert_allclose(
        after.T_world_start_reported[:3, :3], turn @ before.T_world_start_reported[:3, :3]
    )
    np.testing.assert_array_equal(after.T_world_start_reported[:3, 3], before.T_world_start_reported[:3, 3])
    np.testing.assert_array_equal(after.covariance, before.covariance)
    # A robot without an entry is untouched bit for bit, and so is every other message.
    np.testing.assert_array_equal(
        a.robots["alpha"].calibration.T_world_start_reported,
        b.robots["alpha"].calibration.T_world_start_reported,
    )
    rest_a, rest_b = light(a, FiducialObservation), light(b, FiducialObservation)
    assert len(rest_a) == len(rest_b) > 1000
    for m, n in zip(rest_a, rest_b, strict=True):
        assert type(m) is type(n) and m.robot == n.robot and m.stamp == n.stamp


def test_calibrate_at_gate_turns_about_the_start_position() -> None:
    start = np.eye(4)
    start[:3, :3] = Rotation.from_euler("z", 30.0, degrees=True).as_matrix()
    start[:3, 3] = [10.0, -4.0, 1.2]
    config = GateConfig(rotation_error_deg=0.0, translation_error_m=0.0, yaw_offsets_deg=(0.0, -12.5))
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(
        calibrate_at_gate(start, config, rng, robot=0).T_world_start_reported, start
    )
    reported = calibrate_at_gate(start, config, rng, robot=1).T_world_start_reported
    np.testing.assert_array_equal(reported[:3, 3], start[:3, 3])
    assert yaw_deg(reported[:3, :3]) == pytest.approx(17.5, abs=1e-9)
    # Robots past the end of the tuples have no offset.
    np.testing.assert_array_equal(
        calibrate_at_gate(start, config, rng, robot=5).T_world_start_reported, start
    )


def test_offsets_are_checked() -> None:
    with pytest.raises(ValidationError, match="finite"):
        GateConfig(yaw_offsets_deg=(float("nan"),))
    with pytest.raises(ValidationError, match="finite"):
        GateConfig(translation_offsets_m=((0.0, float("inf"), 0.0),))
    with pytest.raises(ValidationError, match="offsets for 3 robots in a mission of 2"):
        MissionConfig(robots=2, gate=GateConfig(yaw_offsets_deg=(0.0, 8.0, 1.0)))
