"""The robot's own estimate of its odometry's honesty, as it drives: the wiring of the calibration."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core.graph import EdgeKind
from openlamp.core.noise import covariance_from_information, scale_sigmas
from openlamp.eval.truth_scores import odometry_consistency
from openlamp.nodes.config import RobotConfig
from openlamp.nodes.odometry_calibration import OdometryCalibration
from openlamp.runtime.replay import replay_robots
from openlamp.sim.mission import Mission


def _step(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3] = x
    return T


def test_a_closure_is_checked_against_the_chain_of_the_edges_between_its_ends() -> None:
    calibration = OdometryCalibration()
    covariance = np.diag([1e-4, 1e-4, 1e-4, 1e-2, 1e-2, 1e-2])
    for key in range(6):
        calibration.add_node(key)
        if key:
            calibration.add_edge(key - 1, key, _step(1.0, 10.0), covariance)
    chain = _step(1.0, 10.0) @ _step(1.0, 10.0) @ _step(1.0, 10.0)
    check = calibration.closure_check(1, 4, chain, np.eye(6) * 1e-4)
    assert check is not None and check.keys == (1, 4) and check.travelled_m == pytest.approx(3.0)
    np.testing.assert_allclose(check.T_chain, chain, atol=1e-12)
    rotation, translation = check.error()
    assert np.abs(rotation).max() < 1e-9 and np.abs(translation).max() < 1e-9
    # Three edges of 0.1 m sigma and their turns: more than one edge's, less than three without lever.
    assert 3 * 1e-2 < np.trace(check.chain_covariance()[3:, 3:]) < 3 * 3 * 1e-2 * 3
    assert (
        calibration.closure_check(4, 1, np.linalg.inv(chain), np.eye(6) * 1e-4) is None
    )  # not the robot's way
    assert calibration.closure_check(1, 9, chain, np.eye(6)) is None  # an unknown node


def test_a_gap_in_the_odometry_gives_no_check_and_a_bad_covariance_is_counted() -> None:
    calibration = OdometryCalibration()
    for key in range(4):
        calibration.add_node(key)
    calibration.add_edge(0, 1, _step(1.0), np.eye(6) * 1e-3)
    calibration.add_edge(2, 3, _step(1.0), np.eye(6) * 1e-3)  # no edge into 2: a gap
    assert calibration.closure_check(0, 3, _step(3.0), np.eye(6) * 1e-4) is None
    calibration.add_step(1, _step(1.0), np.full((6, 6), np.nan))
    assert calibration.skipped == 1 and not calibration.steps
    calibration.add_step(3, _step(1.02), np.eye(6) * 1e-5)
    assert len(calibration.steps) == 1
    # A closure whose measurement is not a pose is counted and left out, not raised.
    assert calibration.closure_check(0, 1, _step(np.nan), np.eye(6)) is None
    assert calibration.skipped == 2


@pytest.fixture(scope="module")
def calibrated(one_robot_300s: Mission) -> tuple[object, object, object]:
    """The 300 s tunnel robot replayed with its sources' sigmas, and again applying its own estimate."""
    messages = list(one_robot_300s.messages(workers=0))
    plain = replay_robots(iter(messages), config=RobotConfig(odometry_self_calibration=False))[0]["alpha"]
    applying = replay_robots(iter(messages), config=RobotConfig())[0]["alpha"]  # applied by default
    return plain, applying, one_robot_300s.robots["alpha"].trajectory


@pytest.mark.slow
def test_the_robot_estimates_the_factors_its_ground_truth_measures(calibrated) -> None:
    # On 18 simulated robots (mine and tunnels, seeds 0, 7, 11) the translation estimate was within
    # a factor 2 of the truth's for 15 of 17 and the rotation's within 2 for all 14 (see
    # backend.odometry_honesty); a factor of 2 still tells "several times too small" from "honest".
    plain, _, route = calibrated
    truth = odometry_consistency(plain.graph, plain.node_keys(), route)
    estimate = plain.odometry_estimate()
    assert len(plain.calibration.steps) > 0.8 * len(plain.node_keys())  # nearly every node registered
    assert truth.sigma_scale > 3.0
    assert estimate.translation_factor is not None and estimate.rotation_factor is not None
    assert 0.5 * truth.sigma_scale <= estimate.translation_factor <= 2.0 * truth.sigma_scale
    assert 0.5 * truth.rotation_sigma_scale <= estimate.rotation_factor <= 1.5 * truth.rotation_sigma_scale
    assert plain.odometry_factors == (1.0, 1.0)  # estimated, not applied


@pytest.mark.slow
def test_applying_the_estimate_widens_the_new_odometry_edges_by_it(calibrated) -> None:
    plain, applying, route = calibrated
    rotation, translation = applying.odometry_factors
    assert translation > 2.0 and rotation < 1.0  # the sources claim too little translation noise
    keys = applying.node_keys()
    last = applying.graph.edge(applying.graph.find_edge(EdgeKind.ODOMETRY, (keys[-2], keys[-1])))
    raw = plain.graph.edge(plain.graph.find_edge(EdgeKind.ODOMETRY, (keys[-2], keys[-1])))
    widened = covariance_from_information(last.information)
    expected = scale_sigmas(covariance_from_information(raw.information), rotation, translation)
    np.testing.assert_allclose(widened, expected, rtol=1e-3, atol=1e-9)
    # The first edges, before the first estimate (20 m), keep the configured factor.
    first = applying.graph.edge(applying.graph.find_edge(EdgeKind.ODOMETRY, (keys[0], keys[1])))
    first_raw = plain.graph.edge(plain.graph.find_edge(EdgeKind.ODOMETRY, (keys[0], keys[1])))
    np.testing.assert_allclose(first.information, first_raw.information)
    # The graph with honest odometry sigmas is about as honest as the truth says: within a factor 2.
    truth = odometry_consistency(applying.graph, keys, route)
    assert 0.5 < truth.sigma_scale < 2.0
