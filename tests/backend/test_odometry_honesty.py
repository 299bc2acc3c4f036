"""Tests of openlamp.backend.odometry_honesty: the odometry's sigma factors from the robot's own data.

Synthetic robots drive laps of a rectangle with odometry whose noise is drawn with known factors on
the sigmas it claims (white, or with a slow scale drift), loop closures at every lap (true, and a few
false ones), and registrations of consecutive nodes; the estimate must recover the factors. The
median of n chi-square(3) values scatters by about 1.8/sqrt(n) in log (0.13 at n = 20, nine times in
ten within 0.81-1.21 of the factor), so the tolerances below are 35 % with 20 to 30 checks.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openlamp.backend.odometry_honesty import (
    CHI2_3_MEDIAN,
    ChainCheck,
    _rows,
    chain_check,
    chain_checks,
    compose_chain,
    odometry_honesty,
    window_checks,
)
from openlamp.core import lie
from openlamp.core.geometry import pose_from_matrix, pose_to_matrix
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key
from openlamp.core.noise import (
    compose_covariance,
    information_from_covariance,
    pose_covariance,
)
from openlamp.core.records import Trajectory
from openlamp.errors import DataError, GraphError
from openlamp.eval.truth_scores import odometry_consistency

LAP_M = 80  # a 30 x 10 m rectangle, one node a metre
SIGMA_R = 0.002  # claimed rotation sigma of a 1 m step (rad, each axis)
SIGMA_T = 0.01  # claimed translation sigma of a 1 m step (m, each axis)
CLAIMED = pose_covariance(3, SIGMA_R, SIGMA_T)
CLOSURE = pose_covariance(3, np.radians(0.1), 0.05)
REGISTRATION = pose_covariance(3, 0.001, 0.003)


def exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) of a [rotation, translation] perturbation (small)."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    out[:3, 3] = xi[3:]
    return out


def rectangle_steps(laps: int) -> np.ndarray:
    """True 1 m steps round a 30 x 10 m rectangle, turning 90 degrees at each corner."""
    steps = []
    for _ in range(laps):
        for side in (30, 10, 30, 10):
            for k in range(side):
                step = np.eye(4)
                step[0, 3] = 1.0
                if k == side - 1:
                    step[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
                steps.append(step)
    return np.array(steps)


@dataclass
class Robot:
    """A synthetic robot: its graph, its true poses, its closures' edge ids and its step checks."""

    graph: PoseGraph
    keys: list[int]
    true: np.ndarray
    closures: list[int]
    false_closures: list[int]
    steps: list[ChainCheck]


def simulate(
    rotation_factor: float,
    translation_factor: float,
    laps: int = 10,
    scale_walk: float = 0.0,
    false_closures: int = 0,
    seed: int = 0,
) -> Robot:
    """A robot driving ``laps`` laps with odometry noise of the given factors on its claimed sigmas.

    ``scale_walk``: a slow along-track scale error, a random walk of this much per step (the
    simulated visual odometry's scale drift).
    """
    rng = np.random.default_rng(seed)
    true_steps = rectangle_steps(laps)
    n = len(true_steps) + 1
    true = np.empty((n, 4, 4))
    true[0] = np.eye(4)
    for k, step in enumerate(true_steps):
        true[k + 1] = true[k] @ step
    sigmas = np.r_[np.full(3, SIGMA_R * rotation_factor), np.full(3, SIGMA_T * translation_factor)]
    scale = np.cumsum(rng.normal(0.0, scale_walk, len(true_steps))) if scale_walk else np.zeros(n - 1)
    graph = PoseGraph()
    keys = [make_key("a", k) for k in range(n)]
    odometry = np.eye(4)
    graph.add_node(keys[0], pose_from_matrix(odometry), 0.0)
    measured_steps = []
    for k, step in enumerate(true_steps):
        measured = step.copy()
        measured[:3, 3] *= 1.0 + scale[k]
        measured = measured @ exp(rng.normal(size=6) * sigmas)
        measured_steps.append(measured)
        odometry = odometry @ measured
        graph.add_node(keys[k + 1], pose_from_matrix(odometry), float(k + 1))
        edge = Edge(
            EdgeKind.ODOMETRY,
            (keys[k], keys[k + 1]),
            pose_from_matrix(measured),
            information_from_covariance(CLAIMED),
        )
        graph.add_edge(edge)
    closures = []
    for j in range(LAP_M, n, 20):  # four closures a lap, each onto the lap before
        i = j - LAP_M
        T = lie.inverse(true[i][None])[0] @ true[j] @ exp(rng.normal(size=6) * np.sqrt(np.diag(CLOSURE)))
        closures.append(_closure(graph, keys[i], keys[j], T))
    wrong = []
    for m in range(false_closures):  # two metres and ten degrees off
        i, j = 10 + 13 * m, 10 + 13 * m + LAP_M
        off = exp(np.r_[0.0, 0.0, np.radians(10.0), 2.0, 0.0, 0.0])
        wrong.append(_closure(graph, keys[i], keys[j], lie.inverse(true[i][None])[0] @ true[j] @ off, 1))
    steps = []
    for k, step in enumerate(true_steps):
        registered = step @ exp(rng.normal(size=6) * np.sqrt(np.diag(REGISTRATION)))
        steps.append(
            chain_check(measured_steps[k], CLAIMED, registered, REGISTRATION, 1.0, (keys[k], keys[k + 1]))
        )
    return Robot(graph, keys, true, closures, wrong, steps)


def _closure(graph: PoseGraph, a: int, b: int, T: np.ndarray, index: int = 0) -> int:
    edge = Edge(
        EdgeKind.LOOP_CLOSURE, (a, b), pose_from_matrix(T), information_from_covariance(CLOSURE), index
    )
    edge_id = graph.add_edge(edge)
    assert edge_id is not None
    return edge_id


def truth_factor(robot: Robot) -> float:
    """The ground truth's translation factor over 20 m windows (as ``lamp run`` measures it)."""
    truth = Trajectory(np.arange(len(robot.keys), dtype=float), robot.true)
    return odometry_consistency(robot.graph, robot.keys, truth).sigma_scale


# ------------------------------------------------------------------------------- the checks
def test_a_composed_chain_has_the_covariance_of_composing_its_edges_one_by_one() -> None:
    rng = np.random.default_rng(1)
    steps = np.array([exp(rng.normal(size=6) * 0.3) for _ in range(12)])
    covs = np.array([np.cov(rng.normal(size=(6, 20))) for _ in range(12)])
    T, parts = compose_chain(steps, covs)
    expected_T, expected = np.eye(4), np.zeros((6, 6))
    for step, cov in zip(steps, covs, strict=True):
        expected = compose_covariance(expected, step, cov)
        expected_T = expected_T @ step
    np.testing.assert_allclose(T, expected_T, atol=1e-12)
    np.testing.assert_allclose(parts.sum(axis=0), expected, atol=1e-12)


def test_the_parts_scale_the_edges_rotation_and_translation_sigmas_apart() -> None:
    rng = np.random.default_rng(2)
    steps = np.array([exp(rng.normal(size=6) * 0.3) for _ in range(6)])
    covs = np.array([np.cov(rng.normal(size=(6, 20))) for _ in range(6)])
    _, parts = compose_chain(steps, covs)
    widen = np.r_[np.full(3, 0.5), np.full(3, 3.0)]
    _, scaled = compose_chain(steps, covs * np.outer(widen, widen))
    check = chain_check(steps[0], parts, steps[0], np.eye(6), 6.0)
    np.testing.assert_allclose(check.chain_covariance(0.5, 3.0), scaled.sum(axis=0), atol=1e-12)


def test_a_closure_measured_either_way_round_gives_the_same_check() -> None:
    robot = simulate(1.0, 1.0, laps=2)
    edge = robot.graph.edge(robot.closures[0])
    a, b = edge.keys
    assert isinstance(edge.measurement, gtsam.Pose3)
    T = pose_to_matrix(edge.measurement)
    ad = lie.adjoint(T[None])[0]
    reversed_cov = ad @ np.linalg.inv(edge.information) @ ad.T
    flipped = Edge(
        EdgeKind.LOOP_CLOSURE,
        (b, a),
        pose_from_matrix(lie.inverse(T[None])[0]),
        information_from_covariance(reversed_cov),
    )
    flipped_id = robot.graph.add_edge(flipped)
    assert flipped_id is not None
    one, other = chain_checks(robot.graph, [robot.closures[0], flipped_id], robot.keys)
    assert one.keys == other.keys == (a, b)
    for x, y in zip(one.error(), other.error(), strict=True):
        np.testing.assert_allclose(x, y, atol=1e-9)
    np.testing.assert_allclose(one.measured_covariance, other.measured_covariance, rtol=1e-6, atol=1e-15)
    assert one.travelled_m == pytest.approx(float(LAP_M), rel=0.01)


def test_chain_checks_take_the_robots_keys_from_the_graph_when_none_are_given() -> None:
    robot = simulate(1.0, 1.0, laps=2)
    with_keys = chain_checks(robot.graph, robot.closures, robot.keys)
    without = chain_checks(robot.graph, robot.closures)
    assert len(with_keys) == len(without) == len(robot.closures)
    for x, y in zip(with_keys, without, strict=True):
        np.testing.assert_allclose(x.T_chain, y.T_chain)


def test_closures_between_robots_or_across_a_gap_give_no_check() -> None:
    robot = simulate(1.0, 1.0, laps=2)
    graph = robot.graph
    other = make_key("b", 0)
    graph.add_node(other, gtsam.Pose3(), 0.0)
    between = _closure(graph, robot.keys[3], other, np.eye(4))
    gap = PoseGraph()  # the same robot with one odometry edge missing
    for node in graph.nodes():
        gap.add_node(node.key, node.estimate, node.stamp)
    ids: dict[int, int] = {}
    for edge_id, edge in enumerate(graph.edges):
        if edge.kind == EdgeKind.ODOMETRY and edge.keys[0] == robot.keys[100]:
            continue
        added = gap.add_edge(edge)
        assert added is not None
        ids[edge_id] = added
    spans = [tuple(robot.keys.index(k) for k in graph.edge(i).keys) for i in robot.closures]
    expected = sum(1 for i, j in spans if not i <= 100 < j)
    checks = chain_checks(gap, [ids[i] for i in robot.closures] + [ids[between]])
    assert 0 < expected < len(robot.closures) and len(checks) == expected
    assert all(
        c.keys is not None and not robot.keys.index(c.keys[0]) <= 100 < robot.keys.index(c.keys[1])
        for c in checks
    )


def test_chain_checks_refuse_an_edge_that_is_not_a_loop_closure() -> None:
    robot = simulate(1.0, 1.0, laps=1)
    odometry = robot.graph.edge_ids(EdgeKind.ODOMETRY)[0]
    with pytest.raises(GraphError, match="is not a loop closure"):
        chain_checks(robot.graph, [odometry])


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("T_chain", np.full((4, 4), np.nan), "chain's transform must be a finite 4x4"),
        ("T_measured", np.eye(3), "measured transform must be a finite 4x4"),
        ("chain_covariance", np.full((6, 6), np.nan), "chain's covariance must be a finite 6x6"),
        ("measured_covariance", -np.eye(6), "measured covariance is not positive semi-definite"),
        ("measured_covariance", np.eye(5), "measured covariance must be a finite 6x6"),
        ("travelled_m", -1.0, "travelled distance must be finite and not negative"),
    ],
)
def test_chain_check_refuses_a_non_finite_or_indefinite_input(
    field: str, value: object, message: str
) -> None:
    args: dict[str, object] = {
        "T_chain": np.eye(4),
        "chain_covariance": CLAIMED,
        "T_measured": np.eye(4),
        "measured_covariance": REGISTRATION,
        "travelled_m": 1.0,
    }
    args[field] = value
    with pytest.raises(DataError, match=message):
        chain_check(**args)  # type: ignore[arg-type]


def test_windows_compose_twenty_metres_of_consecutive_steps_and_restart_at_a_gap() -> None:
    robot = simulate(1.0, 1.0, laps=1)
    steps = robot.steps[:45] + robot.steps[50:]  # a registration refused between nodes 45 and 50
    windows = window_checks(steps, 19.9)  # twenty 1 m steps (the odometry's are a few mm off)
    assert [w.keys for w in windows[:3]] == [
        (robot.keys[0], robot.keys[20]),
        (robot.keys[20], robot.keys[40]),
        (robot.keys[50], robot.keys[70]),
    ]
    assert all(w.travelled_m == pytest.approx(20.0, abs=0.1) for w in windows)
    first = windows[0]
    # The window shares the odometry's rotation: no rotation error, no rotation covariance.
    np.testing.assert_allclose(first.error()[0], 0.0, atol=1e-12)
    assert (
        np.count_nonzero(first.chain_parts[0]) == 0 and np.count_nonzero(first.measured_covariance[:3]) == 0
    )
    increments = sum(s.T_chain[:3, 3] - s.T_measured[:3, 3] for s in steps[:20])
    # first order: the window's translation error is the sum of the steps' (they go straight to node 20)
    np.testing.assert_allclose(first.T_chain[:3, :3] @ first.error()[1], increments, atol=2e-3)
    with pytest.raises(DataError, match="window must be positive"):
        window_checks(steps, 0.0)


# ------------------------------------------------------------------------------- the estimate
@pytest.mark.parametrize(
    ("rotation_factor", "translation_factor", "seed"), [(0.6, 3.0, 0), (1.0, 1.0, 1), (2.0, 0.5, 2)]
)
def test_white_odometry_noise_gives_back_the_factors_it_was_drawn_with(
    rotation_factor: float, translation_factor: float, seed: int
) -> None:
    robot = simulate(rotation_factor, translation_factor, seed=seed)
    closures = chain_checks(robot.graph, robot.closures, robot.keys)
    windows = window_checks(robot.steps)
    result = odometry_honesty(closures + windows)
    print(result)
    assert result.rotation_factor == pytest.approx(rotation_factor, rel=0.35)
    assert result.translation_factor == pytest.approx(translation_factor, rel=0.35)
    assert result.pairs == len(closures) + len(windows)
    assert result.rotation_pairs >= 20 and result.translation_pairs >= 15
    assert result.enough and result.reason == ""


def test_the_translation_factor_does_not_absorb_the_lever_arm_of_a_dishonest_rotation() -> None:
    # The rotation is 3 times worse than claimed, the translation honest: over an 80 m lap the
    # heading error moves the chain's end by metres. Closures alone must not blame the translation.
    robot = simulate(3.0, 1.0, seed=3)
    closures = chain_checks(robot.graph, robot.closures, robot.keys)
    result = odometry_honesty(closures + window_checks(robot.steps))
    assert result.rotation_factor == pytest.approx(3.0, rel=0.35)
    assert result.translation_factor == pytest.approx(1.0, rel=0.35)
    alone = odometry_honesty(closures)
    assert alone.translation_factor is None or alone.translation_factor < 2.0
    assert "translation" in alone.reason or alone.translation_factor is not None


def test_a_slow_scale_drift_is_seen_over_twenty_metre_windows_as_the_truth_sees_it() -> None:
    robot = simulate(1.0, 1.0, scale_walk=0.002, seed=0)
    truth = truth_factor(robot)
    assert truth > 2.5  # the drift makes 20 m of travel much worse than white noise of factor 1
    windows = odometry_honesty(window_checks(robot.steps))
    assert windows.translation_factor == pytest.approx(truth, rel=0.35)
    # Registrations one step at a time see the white part only: the reason for windows.
    single = odometry_honesty(robot.steps)
    assert single.translation_factor is not None and single.translation_factor < 0.6 * truth


def test_a_few_false_closures_leave_the_rotation_factor_where_it_was() -> None:
    honest = simulate(0.6, 3.0, seed=5)
    spoiled = simulate(0.6, 3.0, false_closures=3, seed=5)
    assert len(spoiled.false_closures) == 3
    clean = odometry_honesty(chain_checks(honest.graph, honest.closures))
    dirty = odometry_honesty(chain_checks(spoiled.graph, spoiled.closures + spoiled.false_closures))
    assert clean.rotation_factor is not None and dirty.rotation_factor is not None
    assert dirty.rotation_factor == pytest.approx(0.6, rel=0.35)
    assert dirty.rotation_factor == pytest.approx(clean.rotation_factor, rel=0.15)


def test_too_few_checks_give_no_factor_and_say_how_many_were_needed() -> None:
    robot = simulate(1.0, 1.0, laps=2)
    closures = chain_checks(robot.graph, robot.closures[:3], robot.keys)
    result = odometry_honesty(closures)
    assert result.rotation_factor is None and result.translation_factor is None
    assert not result.enough and result.pairs == 3
    assert "rotation: 3 informative checks of 3, 5 needed" in result.reason
    assert odometry_honesty([]).pairs == 0 and not odometry_honesty([]).enough
    assert odometry_honesty(closures, min_pairs=3).rotation_factor is not None


def test_checks_dominated_by_their_measurement_are_left_out_rather_than_counted_as_honest() -> None:
    # A closure as uncertain as a corridor's (5 m along it) says nothing of the odometry: with 60
    # of them among 20 informative ones, the factor is still the informative ones'.
    robot = simulate(1.0, 3.0, seed=6)
    windows = window_checks(robot.steps)
    vague = [
        replace(w, measured_covariance=w.measured_covariance + np.diag([0, 0, 0, 25.0, 25.0, 25.0]))
        for w in windows
    ]
    alone = odometry_honesty(windows)
    mixed = odometry_honesty(windows + vague * 3)
    assert mixed.translation_factor == pytest.approx(alone.translation_factor, rel=1e-9)
    assert mixed.translation_pairs == alone.translation_pairs and mixed.pairs == 4 * len(windows)


def test_non_finite_or_indefinite_checks_are_skipped_and_counted() -> None:
    robot = simulate(1.0, 3.0, seed=7)
    windows = window_checks(robot.steps)
    broken = [
        replace(windows[0], measured_covariance=np.full((6, 6), np.nan)),
        replace(windows[1], chain_parts=-windows[1].chain_parts),
        replace(windows[2], T_measured=np.full((4, 4), np.inf)),
    ]
    result = odometry_honesty(windows + broken)
    assert result.skipped == 3 and result.pairs == len(windows)
    assert result.translation_factor == pytest.approx(odometry_honesty(windows).translation_factor)
    with pytest.raises(DataError, match="min_pairs must be at least 1"):
        odometry_honesty(windows, min_pairs=0)
    with pytest.raises(DataError, match="informative_ratio must be positive"):
        odometry_honesty(windows, informative_ratio=0.0)


def test_the_estimate_makes_the_median_nees_of_its_checks_that_of_an_honest_covariance() -> None:
    robot = simulate(1.0, 2.0, seed=8)
    windows = window_checks(robot.steps)
    factor = odometry_honesty(windows).translation_factor
    assert factor is not None
    nees = []
    for w in windows:
        _, e = w.error()
        S = w.chain_covariance(1.0, factor)[3:, 3:] + w.measured_covariance[3:, 3:]
        nees.append(float(e @ np.linalg.solve(S, e)))
    assert float(np.median(nees)) == pytest.approx(CHI2_3_MEDIAN, rel=1e-3)
    summary = odometry_honesty(windows).summary()
    assert summary["translation_factor"] == pytest.approx(factor) and summary["rotation_factor"] is None


def test_closures_that_hold_their_roll_weakly_still_say_what_the_heading_drifted() -> None:
    # A forward-looking lidar's closures keep the estimate's roll, with a sigma to say so
    # (``loop_closure.observability``): in that direction the closure is no check of the odometry,
    # in the two others it is, as before.
    rng = np.random.default_rng(3)
    robot = simulate(0.6, 3.0, seed=0)
    loose = []
    for check in chain_checks(robot.graph, robot.closures, robot.keys):
        covariance = check.measured_covariance.copy()
        sigma = 50.0 * np.sqrt(np.trace(check.chain_parts[0][:3, :3]))  # the roll: no check of it
        covariance[0, 0] += sigma**2
        T = check.T_measured @ exp(np.r_[rng.normal(0.0, sigma), np.zeros(5)])
        loose.append(replace(check, T_measured=T, measured_covariance=covariance))
    result = odometry_honesty(loose + window_checks(robot.steps))
    assert result.rotation_factor == pytest.approx(0.6, rel=0.35)
    assert result.rotation_pairs == len(loose)
    assert result.translation_factor == pytest.approx(3.0, rel=0.35)
    # Asked to be informative in every direction, no closure would be.
    every = replace(_rows(loose).rotation(), by_direction=False)
    assert not every.informative(0.6, 1.0).any()
