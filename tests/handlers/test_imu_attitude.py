"""The gravity handler: an attitude factor once the robot has stood still a second at its last node."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core.graph import EdgeKind
from openlamp.handlers.imu_attitude import GravityHandler, StandingStill

rng = np.random.default_rng(3)
# One second of a resting IMU at 100 Hz, tilted by 3 degrees about x, with 0.02 m/s^2 of noise.
TILT = np.radians(3.0)
UP = 9.81 * np.array([0.0, np.sin(TILT), np.cos(TILT)])
READINGS = UP + rng.normal(0, 0.02, (100, 3))


def _still(context, **kw) -> StandingStill:
    fields = {"key": context.keys[2], "moved_m": 0.0, "still_ticks": 12, "accelerations": READINGS} | kw
    return StandingStill(
        "alpha", 102.5, fields["key"], fields["moved_m"], fields["still_ticks"], fields["accelerations"]
    )


def test_a_second_at_rest_gives_the_down_direction(context) -> None:
    data = GravityHandler().handle(_still(context), context)
    (edge,) = data.edges
    assert edge.kind == EdgeKind.ATTITUDE and edge.keys == (context.keys[2],) and edge.source == "imu"
    down = -UP / np.linalg.norm(UP)
    assert np.degrees(np.arccos(np.clip(edge.measurement @ down, -1, 1))) < 0.1
    np.testing.assert_allclose(edge.information, np.eye(2) / np.radians(1.0) ** 2)


def test_one_attitude_factor_per_node(context) -> None:
    context.apply(GravityHandler().handle(_still(context), context))
    data = GravityHandler().handle(_still(context), context)
    assert data.empty and data.rejected is None  # not an error: the robot still stands there


@pytest.mark.parametrize(
    "fields",
    [
        {"moved_m": 0.05},
        {"still_ticks": 9},
        {"accelerations": READINGS[:9]},
        {"accelerations": np.zeros((0, 3))},
    ],
)
def test_nothing_while_it_is_not_due(context, fields) -> None:
    data = GravityHandler().handle(_still(context, **fields), context)
    assert data.empty and data.rejected is None


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"accelerations": np.full((20, 3), np.nan)}, "non-finite specific force"),
        ({"accelerations": np.zeros((20, 2))}, "not (N, 3)"),
        ({"accelerations": np.zeros((20, 3))}, "no specific force"),
        ({"key": 12345}, "unknown node"),
    ],
)
def test_bad_readings_are_refused(context, refused, fields, reason) -> None:
    refused(GravityHandler().handle(_still(context, **fields), context), reason)
