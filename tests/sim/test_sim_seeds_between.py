"""The simulator's loop seeds between robots: true ones where another robot was, false ones far from it."""

from __future__ import annotations

import numpy as np

from openlamp.core import lie
from openlamp.sim.mission import Mission


def _apart_m(mission: Mission, robot: str, stamp: float, other: str, other_stamp: float) -> float:
    """How far apart the two robots truly were at the two stamps (m)."""
    here = [
        lie.interpolate(
            mission.robots[name].trajectory.stamps, mission.robots[name].trajectory.poses, np.array([t])
        )
        for name, t in ((robot, stamp), (other, other_stamp))
    ]
    return float(np.linalg.norm(here[0][0, :3, 3] - here[1][0, :3, 3]))


def test_seeds_between_robots_name_earlier_places_of_the_other_robot_with_their_truth(
    two_robots_240s_between: Mission,
) -> None:
    mission = two_robots_240s_between
    between = [s for s in mission.seeds if s.seed.robot != s.seed.other_robot]
    assert sum(s.true for s in between) >= 20 and sum(not s.true for s in between) >= 10
    radius = mission.config.seeds.revisit_radius_m
    for truth in between:
        seed = truth.seed
        assert seed.other_stamp < seed.stamp  # the other robot was there before
        apart = _apart_m(mission, seed.robot, seed.stamp, seed.other_robot, seed.other_stamp)
        assert abs(apart - truth.distance_m) < 0.5  # places sampled per metre of travel
        assert apart < radius + 0.5 if truth.true else apart > 19.5
    assert {m for m in mission.light_messages() if m in {s.seed for s in between}} == {
        s.seed for s in between
    }


def test_without_between_robots_every_seed_names_its_own_robots_place_and_they_stay_the_same(
    two_robots_240s_seeded: Mission, two_robots_240s_between: Mission
) -> None:
    assert not two_robots_240s_seeded.config.seeds.between_robots
    assert two_robots_240s_seeded.seeds
    assert all(s.seed.robot == s.seed.other_robot for s in two_robots_240s_seeded.seeds)

    def own(mission: Mission) -> list[tuple[str, float, float, bool]]:
        seeds = [s for s in mission.seeds if s.seed.robot == s.seed.other_robot]
        return sorted((s.seed.robot, s.seed.stamp, s.seed.other_stamp, s.true) for s in seeds)

    # Seeds between robots come from a random stream of their own: a robot's own seeds do not change.
    assert own(two_robots_240s_between) == own(two_robots_240s_seeded)
