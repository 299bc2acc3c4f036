"""The artifact handler: sightings placed on the fused trajectory, gated to landmarks of their class."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.core.graph import EdgeKind
from openlamp.core.keys import make_key
from openlamp.core.messages import ArtifactDetection
from openlamp.handlers.artifact_detections import ARTIFACT_SOURCE, ArtifactHandler
from openlamp.mapping import artifact_table as mapping_artifacts

# A backpack 6 m ahead and 1 m to the left: the simulator's detector noise there (5 % of the range
# along the line of sight, 0.02 rad across it).
POSITION = np.array([6.0, 1.0, 0.2])


def _covariance(p: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(p)
    los = p / d
    basis = np.linalg.svd(los[None])[2]
    basis[0] = los
    return basis.T @ np.diag([(0.05 * d) ** 2, (0.02 * d) ** 2, (0.02 * d) ** 2]) @ basis


def _detection(stamp: float = 101.4, label: str = "backpack", **kw) -> ArtifactDetection:
    fields = {"position_base": POSITION, "covariance": _covariance(POSITION)} | kw
    return ArtifactDetection("alpha", stamp, label, fields["position_base"], fields["covariance"])


def test_a_first_sighting_starts_a_landmark_seen_from_the_node_before(context) -> None:
    data = ArtifactHandler().handle(_detection(), context)
    assert data.rejected is None and not data.absolute
    (node,) = data.nodes
    (edge,) = data.edges
    assert node.key == make_key("A", 0) and node.stamp == 101.4
    assert edge.kind == EdgeKind.LANDMARK and edge.keys == (context.keys[1], node.key) and edge.index == 0
    assert edge.source == "artifact:backpack"
    assert mapping_artifacts.artifact_label(edge.source) == "backpack"
    T = context.offset(context.keys[1], 101.4)  # 0.4 s of fused travel after node a1
    local = T[:3, :3] @ POSITION + T[:3, 3]
    np.testing.assert_allclose(edge.measurement, local)
    cov = T[:3, :3] @ _covariance(POSITION) @ T[:3, :3].T + np.eye(3) * (0.02 + 0.02 * 0.4) ** 2
    np.testing.assert_allclose(edge.information, np.linalg.inv(cov), rtol=1e-3)
    world = context.pose(context.keys[1]) @ np.r_[local, 1.0]
    np.testing.assert_allclose(node.estimate, world[:3])


def test_a_sighting_near_a_landmark_of_its_class_joins_it(context) -> None:
    first = ArtifactHandler().handle(_detection(), context)
    context.apply(first)
    key = first.nodes[0].key
    context.labelled["backpack"] = {key: np.asarray(first.nodes[0].estimate) + np.array([1.0, 1.0, 0.0])}
    again = ArtifactHandler().handle(_detection(), context)
    assert again.nodes == ()
    assert again.edges[0].keys == (context.keys[1], key)
    assert again.edges[0].index == 1  # a parallel sighting from the same node


def test_the_gate_and_the_class_keep_landmarks_apart(context) -> None:
    first = ArtifactHandler(gate_m=3.0).handle(_detection(), context)
    world = np.asarray(first.nodes[0].estimate)
    context.labelled["backpack"] = {make_key("A", 0): world + np.array([3.1, 0.0, 0.0])}
    context.labelled["drill"] = {make_key("A", 1): world}
    context.landmark_count = 2
    far = ArtifactHandler(gate_m=3.0).handle(_detection(), context)
    assert far.nodes[0].key == make_key("A", 2)
    drill = ArtifactHandler(gate_m=3.0).handle(_detection(label="drill"), context)
    assert drill.nodes == () and drill.edges[0].keys[1] == make_key("A", 1)


def test_the_nearest_landmark_in_the_gate_wins(context) -> None:
    world = np.asarray(ArtifactHandler().handle(_detection(), context).nodes[0].estimate)
    context.labelled["backpack"] = {
        make_key("A", 0): world + np.array([2.0, 0, 0]),
        make_key("A", 1): world + np.array([0.5, 0, 0]),
    }
    data = ArtifactHandler().handle(_detection(), context)
    assert data.edges[0].keys[1] == make_key("A", 1)


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"position_base": np.array([np.nan, 0.0, 0.0])}, "non-finite position or covariance"),
        ({"position_base": np.array([1.0, 2.0])}, "non-finite position or covariance"),
        ({"position_base": "here"}, "non-finite position or covariance"),
        ({"covariance": np.full((3, 3), np.inf)}, "non-finite position or covariance"),
        ({"covariance": np.eye(2)}, "non-finite position or covariance"),
        ({"covariance": -np.eye(3)}, "not symmetric positive semi-definite"),
        (
            {"covariance": np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]])},
            "not symmetric positive semi-definite",
        ),
    ],
)
def test_bad_detections_are_refused(context, refused, fields, reason) -> None:
    refused(ArtifactHandler().handle(_detection(**fields), context), reason)


@pytest.mark.parametrize("label", ["", "back:pack"])
def test_a_detection_needs_a_plain_class(context, refused, label) -> None:
    refused(ArtifactHandler().handle(_detection(label=label), context), "class label")


def test_a_detection_before_the_first_node_is_refused(empty_context, refused) -> None:
    refused(ArtifactHandler().handle(_detection(), empty_context), "before the first node")


def test_the_handler_and_the_association_agree_on_the_edge_source() -> None:
    assert ARTIFACT_SOURCE == mapping_artifacts.ARTIFACT_SOURCE
