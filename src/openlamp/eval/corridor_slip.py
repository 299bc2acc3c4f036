"""When anchoring fails (thesis 4.5.3): lidar slip in a featureless corridor, a loop closure, few anchors.

One robot drives a rectangle: 30 m east, 120 m north (the middle 100 m a featureless corridor where
lidar odometry slips: it reports only ``1 - slip`` of the distance), 30 m west and 120 m south back
to the gate, where a loop closure tells it that it is home. Landmarks stand along the featured
parts; three of them are the survey. The run's graph is optimised (gate prior, odometry, the loop
closure, the landmark sightings): the loop closure has to absorb the slip.

* With *confident* corridor odometry (the covariance the lidar claimed), the optimiser spreads the
  missing 20 m over every edge, and the three anchors then bend the map instead of stretching the
  corridor: the corrected graph is wrong far from the anchors.
* With *honest* (stretchy) corridor odometry, as openlamp's fusion reports when the surfaces leave
  the corridor axis free, the corridor alone stretches, and anchoring works.
* Two more landmarks, one at each end of the corridor, fix it even with confident odometry.

``corridor_slip`` builds the graph as a ``Session`` with its truth, so ``lamp evaluate`` runs on it
unchanged (``benchmarks/evaluation.py`` prints the numbers, ``tests/eval`` checks them).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import gtsam
import numpy as np

from openlamp.backend.factors import build_problem
from openlamp.backend.solvers import SolverConfig, run_lm
from openlamp.core.geometry import FloatArray, pose_from_matrix
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key
from openlamp.core.noise import pose_covariance
from openlamp.core.records import Session, SurveyedLandmark, Trajectory

EAST_M = 30.0
NORTH_M = 120.0
CORRIDOR_M = (10.0, 110.0)
"""Where along the northbound leg the featureless corridor starts and ends."""
SURVEY = {"L1": (0.0, -3.0), "L2": (15.0, -3.0), "L3": (-3.0, 60.0)}
CORRIDOR_ENDS = {"L4": (33.0, CORRIDOR_M[0]), "L5": (33.0, CORRIDOR_M[1])}
OTHER = {"L6": (-3.0, 20.0), "L7": (-3.0, 100.0), "L8": (15.0, NORTH_M + 3.0)}
SIGHTING_RANGE_M = 8.0


@dataclass(frozen=True)
class SlipScenario:
    """The run's session, its true trajectory, and the surveyed landmarks (the three and the two)."""

    session: Session
    truth: dict[str, Trajectory]
    survey: list[SurveyedLandmark]
    corridor_ends: list[SurveyedLandmark]
    corridor: tuple[int, int]
    """First and last node index of the corridor."""


def _inv(matrix: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.inv(matrix), dtype=float)


def _route(step_m: float) -> FloatArray:
    """True poses along the rectangle, one per ``step_m``, heading along the leg."""
    corners = [(0.0, 0.0), (EAST_M, 0.0), (EAST_M, NORTH_M), (0.0, NORTH_M), (0.0, 0.0)]
    poses = []
    for (x0, y0), (x1, y1) in itertools.pairwise(corners):
        length = float(np.hypot(x1 - x0, y1 - y0))
        yaw = float(np.arctan2(y1 - y0, x1 - x0))
        for s in np.arange(0.0, length, step_m):
            T = np.eye(4)
            T[:3, :3] = gtsam.Rot3.Yaw(yaw).matrix()
            T[:3, 3] = [x0 + s * np.cos(yaw), y0 + s * np.sin(yaw), 0.0]
            poses.append(T)
    last = poses[0].copy()
    last[:3, :3] = poses[-1][:3, :3]
    poses.append(last)
    return np.stack(poses)


def corridor_slip(
    honest: bool,
    slip: float = 0.2,
    step_m: float = 1.0,
    sigma_m: float = 0.02,
    sigma_rad: float = 0.002,
    stretch_sigma_m: float = 0.3,
    heading_bias_deg_per_m: float = 0.0,
    seed: int = 0,
) -> SlipScenario:
    """Build the scenario; ``honest`` gives the corridor's odometry its stretchy covariance.

    ``heading_bias_deg_per_m`` adds a gyro-like heading bias to every odometry step: with
    ``slip=0`` it is a mission with uniform drift, where anchoring should work.
    """
    rng = np.random.default_rng(seed)
    truth = _route(step_m)
    n = len(truth)
    north_start = round(EAST_M / step_m)
    first = north_start + round(CORRIDOR_M[0] / step_m)
    last = north_start + round(CORRIDOR_M[1] / step_m)
    graph = PoseGraph()
    keys = [make_key("a", i) for i in range(n)]
    estimate = truth[0].copy()
    for i, key in enumerate(keys):
        graph.add_node(key, pose_from_matrix(estimate if i == 0 else np.eye(4)), float(i))
    graph.add_edge(
        Edge(
            EdgeKind.PRIOR,
            (keys[0],),
            pose_from_matrix(truth[0]),
            _inv(pose_covariance(3, 0.001, 0.01)),
        )
    )
    confident = _inv(pose_covariance(3, sigma_rad, sigma_m))
    stretchy = _inv(pose_covariance(3, sigma_rad, (stretch_sigma_m, sigma_m, sigma_m)))
    for i in range(n - 1):
        relative = _inv(truth[i]) @ truth[i + 1]
        in_corridor = first <= i < last
        if in_corridor:
            relative[0, 3] *= 1.0 - slip
        relative[:3, 3] += rng.normal(0.0, sigma_m / 2, 3)
        if heading_bias_deg_per_m:
            turn = np.radians(heading_bias_deg_per_m) * float(np.linalg.norm(relative[:3, 3]))
            relative[:3, :3] = relative[:3, :3] @ gtsam.Rot3.Yaw(turn).matrix()
        info = stretchy if (in_corridor and honest) else confident
        graph.add_edge(Edge(EdgeKind.ODOMETRY, (keys[i], keys[i + 1]), pose_from_matrix(relative), info))
    # Home again: the loop closure at the gate (exact, as a good registration would give).
    closure = _inv(truth[0]) @ truth[-1]
    graph.add_edge(
        Edge(
            EdgeKind.LOOP_CLOSURE,
            (keys[0], keys[-1]),
            pose_from_matrix(closure),
            _inv(pose_covariance(3, 0.002, 0.02)),
        )
    )
    landmarks = {**SURVEY, **CORRIDOR_ENDS, **OTHER}
    sight = _inv(np.diag([0.05**2] * 3))
    positions = {}
    for number, (name, (x, y)) in enumerate(sorted(landmarks.items())):
        key = make_key("L", number + 1)
        xyz = np.array([x, y, 1.0])
        positions[name] = (key, xyz)
        graph.add_node(key, np.zeros(3))
        for i in np.flatnonzero(np.linalg.norm(truth[:, :3, 3] - xyz, axis=1) < SIGHTING_RANGE_M).tolist():
            if first <= i <= last:
                continue  # the corridor is featureless: nothing to see there
            local = truth[i][:3, :3].T @ (xyz - truth[i][:3, 3]) + rng.normal(0.0, 0.02, 3)
            graph.add_edge(Edge(EdgeKind.LANDMARK, (keys[i], key), local, sight))
    _initialise(graph, keys)
    session = Session(graph, {"a": "alpha"})
    stamps = np.arange(n, dtype=float)
    names = {name: f"L{number + 1}" for number, name in enumerate(sorted(landmarks))}

    def surveyed(group: dict[str, tuple[float, float]]) -> list[SurveyedLandmark]:
        return [SurveyedLandmark(names[name], positions[name][1], 0.01) for name in sorted(group)]

    return SlipScenario(
        session,
        {"alpha": Trajectory(stamps, truth)},
        surveyed(SURVEY),
        surveyed(CORRIDOR_ENDS),
        (first, last),
    )


def _initialise(graph: PoseGraph, keys: list[int]) -> None:
    """Chain the odometry for a start, then optimise the run's graph (what SLAM would publish)."""
    values = gtsam.Values()
    pose = graph.estimate(keys[0])
    assert isinstance(pose, gtsam.Pose3)
    values.insert(keys[0], pose)
    odometry = {graph.edge(i).keys[0]: graph.edge(i) for i in graph.edge_ids(EdgeKind.ODOMETRY)}
    for a, b in itertools.pairwise(keys):
        step = odometry[a].measurement
        assert isinstance(step, gtsam.Pose3)
        pose = pose.compose(step)
        values.insert(b, pose)
    for i in graph.edge_ids(EdgeKind.LANDMARK):
        edge = graph.edge(i)
        if not values.exists(edge.keys[1]):
            seen = values.atPose3(edge.keys[0])
            values.insert(edge.keys[1], seen.transformFrom(np.asarray(edge.measurement, dtype=float)))
    graph.update_estimates(values)
    result = run_lm(build_problem(graph), SolverConfig(max_iterations=100))
    graph.update_estimates(result.values)
