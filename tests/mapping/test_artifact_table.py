"""Revisable artifact association on small graphs with the simulator's detector noise."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openlamp.backend.robust import RobustConfig, robust_optimize
from openlamp.backend.solvers import SolverConfig
from openlamp.core.geometry import pose_from_matrix, pose_to_matrix
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key
from openlamp.core.noise import pose_covariance
from openlamp.mapping.artifact_table import (
    AssociationConfig,
    artifacts,
    associate,
    landmark_estimates,
)


def a(i: int) -> int:
    return make_key("a", i)


def A(i: int) -> int:
    return make_key("A", i)


def route() -> np.ndarray:
    """True poses T_world_a_i: 20 m out along x, a turn, 20 m back 1 m to the side (41 nodes)."""
    poses = []
    for i in range(41):
        T = np.eye(4)
        if i <= 20:
            T[:3, 3] = [float(i), 0.0, 0.0]
        else:
            T[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
            T[:3, 3] = [float(40 - i), 1.0, 0.0]
        poses.append(T)
    return np.array(poses)


def detector_covariance(local: np.ndarray) -> np.ndarray:
    """The simulator's detection noise: 5 % of the range along the line of sight, 0.02 rad across."""
    d = np.linalg.norm(local)
    basis = np.linalg.svd((local / d)[None])[2]
    basis[0] = local / d
    return basis.T @ np.diag([(0.05 * d) ** 2, (0.02 * d) ** 2, (0.02 * d) ** 2]) @ basis


class Scene:
    """A graph built like RobotLamp builds one: odometry, a prior, and noisy artifact sightings."""

    def __init__(self, drift: np.ndarray | None = None, seed: int = 0) -> None:
        self.truth = route()
        self.rng = np.random.default_rng(seed)
        # The estimate before any loop closure: the return leg carries the odometry's drift.
        self.drift = np.eye(4) if drift is None else drift
        self.graph = PoseGraph()
        for i in range(len(self.truth)):
            self.graph.add_node(a(i), pose_from_matrix(self.estimated(i)), float(i))
        for i in range(40):
            rel = np.linalg.inv(self.estimated(i)) @ self.estimated(i + 1)
            sigma = 3.0 if i == 20 else 0.05  # the robot slipped in the turn, and the fusion said so
            info = np.linalg.inv(pose_covariance(3, 0.01 if i != 20 else 0.2, sigma))
            self.graph.add_edge(Edge(EdgeKind.ODOMETRY, (a(i), a(i + 1)), pose_from_matrix(rel), info))
        self.graph.add_edge(
            Edge(EdgeKind.PRIOR, (a(0),), pose_from_matrix(self.truth[0]), np.eye(6) * 1e6, source="fiducial")
        )
        self.landmarks = 0

    def estimated(self, i: int) -> np.ndarray:
        return self.truth[i] if i <= 20 else self.drift @ self.truth[i]

    def landmark(self, label: str, world: np.ndarray, nodes: range | list[int], frame_s: float = 0.0) -> int:
        """A landmark seen from ``nodes`` of an object at ``world``; its first estimate from the first.

        Each sighting is a camera frame ``frame_s`` after its node's stamp (``i`` seconds).
        """
        key = A(self.landmarks)
        self.landmarks += 1
        first = True
        for i in nodes:
            local = np.linalg.inv(self.truth[i])[:3] @ np.r_[world, 1.0]
            cov = detector_covariance(local) + np.eye(3) * 0.02**2
            z = self.rng.multivariate_normal(local, cov)
            if first:
                self.graph.add_node(key, (self.estimated(i) @ np.r_[z, 1.0])[:3], float(i))
                first = False
            index = self.graph.next_parallel_index(EdgeKind.LANDMARK, (a(i), key))
            self.graph.add_edge(
                Edge(
                    EdgeKind.LANDMARK,
                    (a(i), key),
                    z,
                    np.linalg.inv(cov),
                    index,
                    i + frame_s,
                    f"artifact:{label}",
                )
            )
        return key

    def correct(self) -> None:
        """What a loop closure does: the return leg's estimate goes back to the truth."""
        self.graph.update_estimates({a(i): pose_from_matrix(self.truth[i]) for i in range(41)})


# A 4 m drift to the side and a 3 degree turn on the way back: above the 3 m gate at the revisit.
DRIFT = np.eye(4)
DRIFT[:3, :3] = Rotation.from_euler("z", 3, degrees=True).as_matrix()
DRIFT[:3, 3] = [0.0, 4.0, 0.0]
DRILL = np.array([10.0, 3.0, 0.3])


def split_scene() -> tuple[Scene, int, int]:
    """One drill seen going out (A0) and again coming back (A1) as the handler would have split it."""
    scene = Scene(DRIFT)
    first = scene.landmark("drill", DRILL, range(3, 8))
    again = scene.landmark("drill", DRILL, range(26, 31))
    return scene, first, again


def test_landmark_estimates_fuse_each_landmarks_own_sightings() -> None:
    scene, first, again = split_scene()
    estimates = landmark_estimates(scene.graph)
    assert set(estimates) == {first, again}
    e = estimates[first]
    assert e.label == "drill" and e.sightings == 5 and e.poses == frozenset(a(i) for i in range(3, 8))
    assert e.robots == frozenset({"a"})  # the pose prefix, without a robot_of
    assert np.linalg.norm(e.position - DRILL) < 0.3
    # The same fusion written out one sighting at a time.
    info, eta = np.zeros((3, 3)), np.zeros(3)
    for edge in scene.graph.edges:
        if edge.keys[1:] == (first,):
            T = pose_to_matrix(scene.graph.estimate(edge.keys[0]))
            w = T[:3, :3] @ edge.information @ T[:3, :3].T
            info += w
            eta += w @ (T[:3, :3] @ edge.measurement + T[:3, 3])
    np.testing.assert_allclose(e.covariance, np.linalg.inv(info), rtol=1e-9)
    np.testing.assert_allclose(e.position, np.linalg.solve(info, eta), atol=1e-9)
    # The return leg's landmark sits where the drifted poses put it.
    assert np.linalg.norm(estimates[again].position - DRILL) > 3.5
    named = landmark_estimates(scene.graph, robot_of=lambda key: "alpha")
    assert named[first].robots == frozenset({"alpha"})


def test_rejected_sightings_do_not_count() -> None:
    scene, first, _ = split_scene()
    ids = [i for i, e in enumerate(scene.graph.edges) if e.keys[1:] == (first,)]
    estimates = landmark_estimates(scene.graph, rejected=set(ids[:3]))
    assert estimates[first].sightings == 2 and estimates[first].poses == frozenset({a(6), a(7)})
    assert first not in landmark_estimates(scene.graph, rejected=set(ids))


def test_split_landmarks_merge_once_the_poses_are_corrected() -> None:
    scene, first, again = split_scene()
    assert associate(landmark_estimates(scene.graph)) == {}  # 4 m apart: two artifacts for now
    scene.correct()
    assert associate(landmark_estimates(scene.graph)) == {again: first}
    (artifact,) = artifacts(scene.graph, {again: first})
    assert artifact.id == "A0" and artifact.key == first and artifact.members == (first, again)
    assert artifact.label == "drill" and artifact.observations == 10 and artifact.robots == frozenset({"a"})
    assert np.linalg.norm(artifact.position - DRILL) < 0.3
    assert 0.0 < artifact.sigma_m < 0.3


def test_a_merge_is_undone_when_the_estimates_move_apart() -> None:
    scene, first, again = split_scene()
    scene.correct()
    assert associate(landmark_estimates(scene.graph)) == {again: first}
    # A later solve moves the return leg 4 m off again (say a loop closure was found false).
    scene.graph.update_estimates({a(i): pose_from_matrix(DRIFT @ scene.truth[i]) for i in range(21, 41)})
    assert associate(landmark_estimates(scene.graph)) == {}
    assert len(artifacts(scene.graph, {})) == 2


def test_two_drills_4_m_apart_stay_two() -> None:
    scene = Scene()
    left = scene.landmark("drill", DRILL, range(3, 9))
    right = scene.landmark("drill", DRILL + np.array([4.0, 0.0, 0.0]), range(7, 13))
    estimates = landmark_estimates(scene.graph)
    assert max(np.sqrt(np.linalg.eigvalsh(e.covariance)).max() for e in estimates.values()) < 0.3
    assert associate(estimates) == {}
    assert [a.key for a in artifacts(scene.graph, {}, estimates)] == [left, right]


def test_the_mahalanobis_gate_keeps_apart_close_well_seen_artifacts() -> None:
    # 2 m apart, inside the Euclidean gate, but each seen from ten poses: their covariances say no.
    scene = Scene()
    scene.landmark("backpack", DRILL, range(1, 11))
    scene.landmark("backpack", DRILL + np.array([0.0, 0.0, 2.0]), range(12, 20))
    estimates = landmark_estimates(scene.graph)
    assert associate(estimates) == {}
    # With a floor as large as the distance the two would be one.
    assert len(associate(estimates, AssociationConfig(sigma_floor_m=2.0))) == 1


def test_two_landmarks_seen_in_one_frame_are_never_merged() -> None:
    scene = Scene()
    one = scene.landmark("survivor", DRILL, [5, 6, 7])
    two = scene.landmark("survivor", DRILL + np.array([0.3, 0.0, 0.0]), [7, 8, 9])  # both in a7's frame
    estimates = landmark_estimates(scene.graph)
    assert (a(7), 7.0) in estimates[one].frames & estimates[two].frames
    assert associate(estimates, AssociationConfig(sigma_floor_m=1.0)) == {}
    # A third, seen elsewhere, joins the nearer of the two and not both.
    three = scene.landmark("survivor", DRILL + np.array([0.25, 0.0, 0.0]), [30, 31])
    aliases = associate(landmark_estimates(scene.graph), AssociationConfig(sigma_floor_m=1.0))
    assert aliases == {three: two}
    assert one not in aliases


def test_one_pose_may_see_one_object_twice_in_two_frames() -> None:
    # The gate split it at a7 (say the first sighting was far off); two frames of a7 are not one look.
    scene = Scene()
    one = scene.landmark("survivor", DRILL, [5, 6, 7])
    two = scene.landmark("survivor", DRILL, [7, 8, 9], frame_s=0.5)
    estimates = landmark_estimates(scene.graph)
    assert estimates[one].poses & estimates[two].poses == {a(7)}
    assert associate(estimates) == {two: one}


def test_a_misclassification_joins_the_artifact_it_was_taken_for() -> None:
    scene = Scene()
    drill = scene.landmark("drill", DRILL, range(3, 11))
    vent = scene.landmark("vent", DRILL, [6], frame_s=0.5)  # one frame of a6 called the drill a vent
    estimates = landmark_estimates(scene.graph)
    aliases = associate(estimates)
    assert aliases == {vent: drill}
    (artifact,) = artifacts(scene.graph, aliases, estimates)
    assert artifact.label == "drill" and artifact.observations == 9
    assert associate(estimates, AssociationConfig(confusion_share=0.0)) == {}  # classes kept apart


def test_two_well_seen_artifacts_of_two_classes_at_one_place_stay_two() -> None:
    scene = Scene()
    scene.landmark("drill", DRILL, range(3, 9))
    scene.landmark("vent", DRILL + np.array([0.3, 0.0, 0.0]), range(4, 10), frame_s=0.5)
    assert associate(landmark_estimates(scene.graph)) == {}


def test_a_misclassified_cluster_cannot_pull_in_a_real_artifact_of_its_class() -> None:
    # A survivor absorbs the one frame that called it a drill; a real drill beside it stays apart.
    scene = Scene()
    survivor = scene.landmark("survivor", DRILL, range(2, 12))
    confused = scene.landmark("drill", DRILL, [7], frame_s=0.5)
    drill = scene.landmark("drill", DRILL + np.array([0.0, 0.0, 0.6]), range(4, 11), frame_s=0.25)
    aliases = associate(landmark_estimates(scene.graph), AssociationConfig(sigma_floor_m=0.5))
    assert confused in aliases
    assert aliases.get(drill) != survivor and aliases.get(survivor) != drill


def test_rarely_seen_artifacts_are_not_reported_when_asked() -> None:
    scene = Scene()
    scene.landmark("drill", DRILL, range(3, 8))
    scene.landmark("gas", DRILL + np.array([0.0, 8.0, 0.0]), [12])  # a false detection, once
    assert [a.label for a in artifacts(scene.graph, {})] == ["drill", "gas"]
    assert [a.label for a in artifacts(scene.graph, {}, min_observations=2)] == ["drill"]


@pytest.mark.parametrize("field", ["gate_m", "chi2_gate"])
def test_the_config_is_checked(field: str) -> None:
    with pytest.raises(ValueError):
        AssociationConfig(**{field: 0.0})
    with pytest.raises(ValueError):
        AssociationConfig(gate=3.0)  # type: ignore[call-arg]


def test_the_aliased_graph_solves_and_the_merged_artifact_closes_the_loop() -> None:
    # The drift this time is inside what the floor allows, so the split landmarks already match.
    drift = np.eye(4)
    drift[:3, 3] = [0.0, 0.8, 0.0]
    scene = Scene(drift, seed=1)
    first = scene.landmark("drill", DRILL, range(3, 8))
    again = scene.landmark("drill", DRILL, range(26, 31))
    aliases = associate(landmark_estimates(scene.graph))
    assert aliases == {again: first}
    config = RobustConfig(solver=SolverConfig(init="given"))
    merged = scene.graph.aliased(aliases)
    result = robust_optimize(merged, config)
    # The robust back-end speaks of edge ids, which are the original graph's.
    assert all(scene.graph.edge(i).kind == merged.edge(i).kind for i in result.accepted)
    assert not any(scene.graph.edge(i).kind == EdgeKind.LANDMARK for i in result.rejected)
    assert result.pcm is not None and f"landmark {'A0'}" in result.pcm.groups
    assert result.pcm.groups["landmark A0"].candidates == 10
    scene.graph.update_estimates(result.values)
    scene.graph.update_estimates({again: np.asarray(result.values.atPoint3(first))})
    np.testing.assert_allclose(scene.graph.estimate(again), scene.graph.estimate(first))

    def return_error(graph: PoseGraph) -> float:
        return max(
            float(np.linalg.norm(pose_to_matrix(graph.estimate(a(i)))[:3, 3] - scene.truth[i][:3, 3]))
            for i in range(26, 31)
        )

    # Solved apart, nothing ties the return leg to the first visit; solved as one, the drill does.
    apart = Scene(drift, seed=1)
    apart.landmark("drill", DRILL, range(3, 8))
    apart.landmark("drill", DRILL, range(26, 31))
    apart.graph.update_estimates(robust_optimize(apart.graph, config).values)
    assert return_error(apart.graph) > 0.6
    assert return_error(scene.graph) < 0.5 * return_error(apart.graph)


def test_no_sightings_no_estimates() -> None:
    graph = PoseGraph()
    graph.add_node(a(0), gtsam.Pose3(), 0.0)
    assert landmark_estimates(graph) == {}
    assert associate({}) == {}
    assert artifacts(graph, {}) == []
