"""The fiducial handler: a later calibration is a prior on the nearest node; the first one seeds the map."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openlamp.core.geometry import pose_to_matrix
from openlamp.core.graph import EdgeKind
from openlamp.core.messages import FiducialObservation
from openlamp.core.noise import pose_covariance
from openlamp.handlers.fiducial import FiducialHandler, check_fiducial, gate_prior

T_WORLD_BASE = np.eye(4)
T_WORLD_BASE[:3, :3] = Rotation.from_euler("zyx", [12, 1, -2], degrees=True).as_matrix()
T_WORLD_BASE[:3, 3] = [3.0, 0.5, 0.1]
COVARIANCE = pose_covariance(3, np.radians(0.5), 0.02)  # the gate's calibration: 2 cm, half a degree


def _observation(stamp: float = 101.2, T=T_WORLD_BASE, cov=COVARIANCE) -> FiducialObservation:
    return FiducialObservation("alpha", stamp, T, cov)


def test_a_calibration_is_a_prior_on_the_nearest_node(context) -> None:
    data = FiducialHandler().handle(_observation(), context)
    (edge,) = data.edges
    assert data.absolute and data.nodes == ()
    assert edge.kind == EdgeKind.PRIOR and edge.keys == (context.keys[1],) and edge.source == "fiducial"
    T_node_t = context.offset(context.keys[1], 101.2)
    np.testing.assert_allclose(
        pose_to_matrix(edge.measurement), T_WORLD_BASE @ np.linalg.inv(T_node_t), atol=1e-9
    )
    np.testing.assert_allclose(edge.information, np.linalg.inv(COVARIANCE), rtol=1e-4)


def test_one_prior_per_node(context, refused) -> None:
    context.apply(FiducialHandler().handle(_observation(), context))
    refused(FiducialHandler().handle(_observation(101.1), context), "node already has a prior")


def _bent() -> np.ndarray:
    T = T_WORLD_BASE.copy()
    T[0, 0] += 0.1
    return T


def _mirrored() -> np.ndarray:
    T = T_WORLD_BASE.copy()
    T[:3, 0] *= -1
    return T


@pytest.mark.parametrize(
    ("T", "cov", "reason"),
    [
        (np.full((4, 4), np.nan), COVARIANCE, "non-finite pose or covariance"),
        (np.eye(3), COVARIANCE, "non-finite pose or covariance"),
        (T_WORLD_BASE, np.full((6, 6), np.nan), "non-finite pose or covariance"),
        (T_WORLD_BASE, np.eye(3), "non-finite pose or covariance"),
        (_bent(), COVARIANCE, "not a rigid transform"),
        (_mirrored(), COVARIANCE, "not a rigid transform"),
        (T_WORLD_BASE, -COVARIANCE, "not symmetric positive semi-definite"),
    ],
)
def test_bad_calibrations_are_refused(context, refused, T, cov, reason) -> None:
    observation = _observation(T=T, cov=cov)
    refused(FiducialHandler().handle(observation, context), reason)
    assert reason in (check_fiducial(observation) or "")


def test_a_calibration_before_the_first_node_is_refused(empty_context, refused) -> None:
    refused(FiducialHandler().handle(_observation(), empty_context), "before the first node")
    assert check_fiducial(_observation()) is None  # the robot keeps it for its first node instead


def test_the_gate_prior_holds_the_first_node_where_the_calibration_put_it() -> None:
    data = gate_prior(7, T_WORLD_BASE, _observation())
    (edge,) = data.edges
    assert edge.keys == (7,) and edge.kind == EdgeKind.PRIOR and edge.stamp == 101.2
    np.testing.assert_allclose(pose_to_matrix(edge.measurement), T_WORLD_BASE, atol=1e-12)
    assert not data.absolute  # one node has nothing to correct: no solve is due
