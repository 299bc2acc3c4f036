"""Sessions: exact round trips of a two-robot graph with every edge kind, deterministic bytes, bad files."""

from __future__ import annotations

import gzip
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openlamp.backend.solvers import optimize_lm
from openlamp.core.geometry import pose_from_matrix, poses_equal
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key
from openlamp.core.records import Session
from openlamp.errors import DataError, GraphError
from openlamp.io.session import FILENAME, read_session, write_session

POSES_PER_ROBOT = 100
ROBOTS = {"a": "husky1", "A": "husky1", "b": "spot2", "B": "spot2"}
EPOCH = 1_700_000_000.0

Built = tuple[PoseGraph, set[int], list[tuple[str, str, tuple[int, ...]]]]
"""A graph, the ids of its rejected edges and its artifacts (id, class, members)."""


def spd(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    """A full (not diagonal) positive-definite information, so that any mix-up of its entries shows."""
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + n * np.eye(n))


def transform(rng: np.random.Generator, step_m: float, turn_rad: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * turn_rad).as_matrix()
    T[:3, 3] = rng.normal(size=3) * step_m + [step_m, 0.0, 0.0]
    return T


def between(ta: np.ndarray, tb: np.ndarray) -> gtsam.Pose3:
    pose = pose_from_matrix(np.linalg.inv(ta) @ tb)
    assert isinstance(pose, gtsam.Pose3)
    return pose


def in_body(T: np.ndarray, point: np.ndarray) -> np.ndarray:
    return np.asarray(T[:3, :3].T @ (point - T[:3, 3]), dtype=float)


def noisy(rng: np.random.Generator, T: np.ndarray, sigma: float = 0.01) -> np.ndarray:
    """``T`` moved by a small random transform (``sigma`` metres and radians)."""
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * sigma).as_matrix()
    delta[:3, 3] = rng.normal(size=3) * sigma
    return np.asarray(T @ delta)


def build_graph(poses: int = POSES_PER_ROBOT, seed: int = 7) -> Built:
    """Two robots of ``poses`` poses, three landmarks, a UWB beacon and every edge kind; two rejected."""
    rng = np.random.default_rng(seed)
    graph = PoseGraph()
    truth: dict[int, np.ndarray] = {}
    rejected: set[int] = set()

    def add(kind: EdgeKind, keys: tuple[int, ...], meas: Any, info: np.ndarray, **kw: Any) -> int:
        edge_id = graph.add_edge(Edge(kind, keys, meas, info, **kw))
        assert edge_id is not None
        return edge_id

    for prefix, start in (("a", np.eye(4)), ("b", transform(rng, 3.0, 0.3))):
        T = start
        for i in range(poses):
            key = make_key(prefix, i)
            truth[key] = T
            stamp = EPOCH + 0.1 * i + rng.uniform(0.0, 1e-3)
            graph.add_node(key, pose_from_matrix(noisy(rng, T, 0.05)), stamp)
            if i:
                prev = make_key(prefix, i - 1)
                meas = between(truth[prev], noisy(rng, T))
                add(EdgeKind.ODOMETRY, (prev, key), meas, spd(rng, 6, 100.0), stamp=stamp, source=prefix)
            T = T @ transform(rng, 1.0, 0.05)
        first = make_key(prefix, 0)
        add(EdgeKind.PRIOR, (first,), pose_from_matrix(truth[first]), spd(rng, 6, 1e4), source="gate")

    def a(percent: int, plus: int = 0) -> int:
        return make_key("a", poses * percent // 100 + plus)

    def b(percent: int, plus: int = 0) -> int:
        return make_key("b", poses * percent // 100 + plus)

    # A parallel odometry edge (index 1) and loop closures within and across robots, two rejected.
    add(
        EdgeKind.ODOMETRY,
        (a(0, 4), a(0, 5)),
        between(truth[a(0, 4)], truth[a(0, 5)]),
        spd(rng, 6, 50.0),
        index=1,
    )
    for ka, kb in ((a(0, 2), a(90)), (a(10), b(40)), (b(5), b(80))):
        add(EdgeKind.LOOP_CLOSURE, (ka, kb), between(truth[ka], truth[kb]), spd(rng, 6, 20.0))
    wrong = pose_from_matrix(transform(rng, 5.0, 1.0))
    rejected.add(add(EdgeKind.LOOP_CLOSURE, (a(30), b(60)), wrong, spd(rng, 6, 20.0), source="icp"))
    rejected.add(add(EdgeKind.LOOP_CLOSURE, (a(30, 1), b(60, 1)), wrong, spd(rng, 6, 20.0), index=2))

    # Landmarks (artifacts): A0 and B0 are one backpack seen by both robots, A1 a survivor.
    landmarks = {
        make_key("A", 0): [5.0, 2.0, 0.5],
        make_key("B", 0): [5.1, 2.0, 0.4],
        make_key("A", 1): [30.0, -4.0, 1.0],
    }
    for key, xyz in landmarks.items():
        point = np.array(xyz)
        graph.add_node(key, point + rng.normal(size=3) * 0.2)
        for pose_key in rng.choice(sorted(truth), size=3, replace=False):
            rel = in_body(truth[int(pose_key)], point)
            add(EdgeKind.LANDMARK, (int(pose_key), key), rel, spd(rng, 3, 10.0), source="detector")
    # A UWB beacon dropped by robot a, ranged by both robots.
    beacon = make_key("u", 0)
    beacon_xyz = truth[a(20)][:3, 3] + [0.3, -0.2, -0.4]
    graph.add_node(beacon, beacon_xyz + 0.1, EPOCH + 2.0)
    add(EdgeKind.UWB_DROP, (a(20), beacon), in_body(truth[a(20)], beacon_xyz), spd(rng, 3, 100.0))
    for pose_key in (a(25), a(30), b(10), b(15)):
        dist = float(np.linalg.norm(truth[pose_key][:3, 3] - beacon_xyz))
        add(EdgeKind.UWB_RANGE, (pose_key, beacon), dist + 0.01, np.array([[25.0]]), source="uwb")
    # Attitude (world down seen in the body) and total-station fixes.
    for pose_key in (a(50), b(50)):
        down = truth[pose_key][:3, :3].T @ np.array([0.0, 0.0, -1.0])
        add(EdgeKind.ATTITUDE, (pose_key,), down, spd(rng, 2, 100.0))
    for pose_key in (a(70), b(70), b(70, 1)):
        add(
            EdgeKind.POSITION_FIX,
            (pose_key,),
            truth[pose_key][:3, 3] + 0.005,
            spd(rng, 3, 400.0),
            stamp=EPOCH + 7.0,
        )

    artifacts = [
        ("backpack-1", "backpack", (make_key("A", 0), make_key("B", 0))),
        ("survivor-1", "survivor", (make_key("A", 1),)),
    ]
    return graph, rejected, artifacts


@pytest.fixture(scope="module")
def built() -> Built:
    return build_graph()


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory, built: Built) -> Path:
    graph, rejected, artifacts = built
    return write_session(tmp_path_factory.mktemp("good") / FILENAME, graph, ROBOTS, rejected, artifacts)


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A good session of 20 poses a robot, to spoil in the tests of bad files."""
    graph, rejected, artifacts = build_graph(poses=20)
    return write_session(tmp_path_factory.mktemp("small") / FILENAME, graph, ROBOTS, rejected, artifacts)


@pytest.fixture(scope="module")
def session(good: Path) -> Session:
    return read_session(good)


def load(path: Path) -> dict[str, Any]:
    with gzip.open(path, "rt") as handle:
        doc: dict[str, Any] = json.load(handle)
    return doc


def mutated(source: Path, tmp_path: Path, change: Callable[[dict[str, Any]], object]) -> Path:
    doc = load(source)
    change(doc)
    path = tmp_path / "bad.json.gz"
    with gzip.open(path, "wt", compresslevel=1) as handle:
        json.dump(doc, handle)
    return path


def test_the_graph_covers_every_edge_kind_and_two_robots(built: Built) -> None:
    graph, rejected, _ = built
    assert {e.kind for e in graph.edges} == set(EdgeKind)
    assert len([k for k in graph.keys() if isinstance(graph.estimate(k), gtsam.Pose3)]) == 2 * POSES_PER_ROBOT
    assert len(rejected) == 2


def test_nodes_come_back_with_the_same_keys_stamps_and_estimates(built: Built, session: Session) -> None:
    graph = built[0]
    back = session.graph
    assert back.keys() == graph.keys()
    assert back.pose_dim == 3
    for node in graph.nodes():
        other = back.node(node.key)
        assert other.stamp == node.stamp
        if isinstance(node.estimate, gtsam.Pose3):
            assert isinstance(other.estimate, gtsam.Pose3)
            assert poses_equal(other.estimate, node.estimate, 1e-12)
        else:
            assert not isinstance(other.estimate, gtsam.Pose2 | gtsam.Pose3)
            np.testing.assert_array_equal(other.estimate, node.estimate)


def test_edges_come_back_in_order_with_every_field(built: Built, session: Session) -> None:
    graph = built[0]
    back = session.graph
    assert len(back.edges) == len(graph.edges)
    for edge, other in zip(graph.edges, back.edges, strict=True):
        assert (other.kind, other.keys, other.index, other.stamp, other.source) == (
            edge.kind,
            edge.keys,
            edge.index,
            edge.stamp,
            edge.source,
        )
        np.testing.assert_array_equal(other.information, edge.information)
        if isinstance(edge.measurement, gtsam.Pose3):
            assert isinstance(other.measurement, gtsam.Pose3)
            assert poses_equal(other.measurement, edge.measurement, 1e-12)
        elif edge.kind == EdgeKind.UWB_RANGE:
            assert isinstance(other.measurement, float)
            assert other.measurement == edge.measurement
        else:
            np.testing.assert_array_equal(other.measurement, edge.measurement)
        assert other.same_as(edge, 1e-12)


def test_rejected_edges_artifacts_and_robots_come_back(built: Built, session: Session) -> None:
    graph, rejected, artifacts = built
    assert session.rejected == rejected
    assert session.accepted_edges() == [i for i in range(len(graph.edges)) if i not in rejected]
    assert session.artifacts == {name: (label, members) for name, label, members in artifacts}
    assert session.robots == ROBOTS


def test_the_read_back_graph_optimises_to_the_same_error(built: Built, session: Session) -> None:
    graph, rejected, _ = built
    accepted = [i for i in range(len(graph.edges)) if i not in rejected]
    before = optimize_lm(graph, accepted)
    after = optimize_lm(session.graph, session.accepted_edges())
    assert before.final_error < before.initial_error
    assert after.final_error == pytest.approx(before.final_error, rel=1e-9, abs=1e-12)
    assert after.initial_error == pytest.approx(before.initial_error, rel=1e-9)


def test_writing_twice_gives_identical_bytes(built: Built, good: Path, tmp_path: Path) -> None:
    graph, rejected, artifacts = built
    again = write_session(tmp_path / "deep" / FILENAME, graph, ROBOTS, rejected, artifacts)
    assert again.read_bytes() == good.read_bytes()


def test_an_empty_session_round_trips(tmp_path: Path) -> None:
    back = read_session(write_session(tmp_path / FILENAME, PoseGraph(), {}))
    assert len(back.graph) == 0 and back.graph.edges == ()
    assert (back.robots, back.rejected, back.artifacts) == ({}, set(), {})


def test_a_planar_graph_is_refused(tmp_path: Path) -> None:
    graph = PoseGraph()
    graph.add_node(0, gtsam.Pose2(0.0, 0.0, 0.0))
    graph.add_node(1, gtsam.Pose2(1.0, 0.0, 0.1))
    graph.add_edge(Edge(EdgeKind.ODOMETRY, (0, 1), gtsam.Pose2(1.0, 0.0, 0.1), np.eye(3)))
    with pytest.raises(GraphError, match="SE\\(3\\) graphs only"):
        write_session(tmp_path / FILENAME, graph, {})
    assert not (tmp_path / FILENAME).exists()


def test_a_missing_file_is_a_data_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no such session file"):
        read_session(tmp_path / "nowhere.json.gz")


def test_a_folder_is_a_data_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not a readable session file"):
        read_session(tmp_path)


def test_a_plain_json_file_is_not_gzip(small: Path, tmp_path: Path) -> None:
    path = tmp_path / "plain.json.gz"
    path.write_text(json.dumps(load(small)))
    with pytest.raises(DataError, match=f"{path}: not a readable session file"):
        read_session(path)


def test_gzipped_text_that_is_not_json_is_a_data_error(tmp_path: Path) -> None:
    path = tmp_path / "junk.json.gz"
    path.write_bytes(gzip.compress(b"VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n"))
    with pytest.raises(DataError, match="not a readable session file"):
        read_session(path)


def test_gzipped_binary_is_a_data_error(tmp_path: Path) -> None:
    path = tmp_path / "binary.json.gz"
    path.write_bytes(gzip.compress(bytes(range(128, 256))))
    with pytest.raises(DataError, match="not a readable session file"):
        read_session(path)


@pytest.mark.parametrize("fraction", [0.5, 0.9, 0.01], ids=["half", "most", "header-only"])
def test_a_truncated_file_is_a_data_error(small: Path, tmp_path: Path, fraction: float) -> None:
    data = small.read_bytes()
    path = tmp_path / "cut.json.gz"
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(DataError, match="not a readable session file"):
        read_session(path)


def test_corrupted_compressed_bytes_are_a_data_error(small: Path, tmp_path: Path) -> None:
    data = bytearray(small.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)
    path = tmp_path / "corrupt.json.gz"
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="not a readable session file"):
        read_session(path)


def test_an_invalid_deflate_stream_is_a_data_error(tmp_path: Path) -> None:
    # A gzip header, then a deflate block of the reserved type 3: zlib.error, not an OSError.
    path = tmp_path / "deflate.json.gz"
    path.write_bytes(b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\xff\x07" + bytes(20))
    with pytest.raises(DataError, match=r"not a readable session file .*invalid block type"):
        read_session(path)


def test_json_of_another_format_is_refused(small: Path, tmp_path: Path) -> None:
    path = mutated(small, tmp_path, lambda doc: doc.update(format="openlamp-mission"))
    with pytest.raises(DataError, match="not an openlamp session"):
        read_session(path)


def test_json_that_is_not_an_object_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "list.json.gz"
    path.write_bytes(gzip.compress(b"[1, 2, 3]"))
    with pytest.raises(DataError, match="not an openlamp session"):
        read_session(path)


@pytest.mark.parametrize("version", [2, 0, "1", None])
def test_another_version_is_refused_naming_it(small: Path, tmp_path: Path, version: object) -> None:
    path = mutated(small, tmp_path, lambda doc: doc.update(version=version))
    with pytest.raises(DataError, match=f"session version {version!r}; this openlamp reads 1"):
        read_session(path)


def set_node_values(index: int, values: object) -> Callable[[dict[str, Any]], object]:
    return lambda doc: doc["nodes"][index].__setitem__(2, values)


def set_edge(index: int, **fields: object) -> Callable[[dict[str, Any]], object]:
    return lambda doc: doc["edges"][index].update(fields)


def edge_index(doc: dict[str, Any], kind: str) -> int:
    return next(i for i, e in enumerate(doc["edges"]) if e["kind"] == kind)


def append_copy(section: str, index: int) -> Callable[[dict[str, Any]], object]:
    return lambda doc: doc[section].append(json.loads(json.dumps(doc[section][index])))


NAN_POSE = [0.0, float("nan"), 0.0, 1.0, 0.0, 0.0, 0.0]
LATE_A0 = [make_key("a", 0), 1.0, [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]]

# id: (change to a good document, what the message must say)
MALFORMED: dict[str, tuple[Callable[[dict[str, Any]], object], str]] = {
    "node-nan": (set_node_values(3, NAN_POSE), "node 3: NaN or infinite value"),
    "node-inf": (set_node_values(3, [0.0, float("inf"), 0.0]), "node 3: NaN or infinite value"),
    "node-5-numbers": (
        set_node_values(4, [1.0, 2.0, 3.0, 4.0, 5.0]),
        "node 4: expected 3 or 7 numbers, got 5",
    ),
    "node-nested": (set_node_values(4, [[1.0, 2.0, 3.0]]), "node 4: expected 3 or 7 numbers"),
    "node-strings": (set_node_values(4, ["x", "y", "z"]), "node 4: expected numbers"),
    "node-zero-quaternion": (set_node_values(4, [0.0] * 7), "node 4: quaternion .* zero length"),
    "node-duplicate": (append_copy("nodes", 0), "node \\d+: key .* appears twice"),
    "node-conflicting": (lambda doc: doc["nodes"].append(LATE_A0), "node \\d+: node a0 conflicts"),
    "node-stamp-text": (lambda doc: doc["nodes"][0].__setitem__(1, "noon"), "malformed session"),
    "node-stamp-nan": (
        lambda doc: doc["nodes"][0].__setitem__(1, float("nan")),
        "node 0: .*non-finite stamp",
    ),
    "node-2-fields": (lambda doc: doc["nodes"][0].pop(), "malformed session \\(ValueError"),
    "nodes-not-list": (lambda doc: doc.update(nodes=7), "malformed session \\(TypeError"),
    "no-nodes": (lambda doc: doc.pop("nodes"), "malformed session \\(KeyError: 'nodes'\\)"),
    "no-edges": (lambda doc: doc.pop("edges"), "malformed session \\(KeyError: 'edges'\\)"),
    "edge-kind": (set_edge(0, kind="teleport"), "edge 0: unknown edge kind 'teleport'"),
    "edge-no-kind": (lambda doc: doc["edges"][0].pop("kind"), "malformed session \\(KeyError: 'kind'\\)"),
    "edge-no-keys": (lambda doc: doc["edges"][0].pop("keys"), "malformed session \\(KeyError: 'keys'\\)"),
    "edge-not-object": (lambda doc: doc["edges"].__setitem__(0, "odometry"), "malformed session"),
    "edge-unknown-node": (
        set_edge(0, keys=[make_key("a", 0), make_key("z", 3)]),
        "edge 0: .*unknown node z3",
    ),
    "edge-negative-key": (set_edge(0, keys=[-1, 5]), "malformed session .*key -1"),
    "edge-one-key": (set_edge(0, keys=[make_key("a", 0)]), "edge 0: odometry edge needs 2 key"),
    "edge-nan": (set_edge(1, measurement=NAN_POSE), "edge 1 odometry measurement: NaN or infinite"),
    "edge-4-numbers": (set_edge(1, measurement=[1.0] * 4), "edge 1 odometry measurement: expected 7 numbers"),
    "edge-zero-quaternion": (set_edge(1, measurement=[0.0] * 7), "edge 1 odometry measurement: quaternion"),
    "info-not-square": (set_edge(1, information=[1.0] * 5), "edge 1: the information matrix is not square"),
    "info-nan": (set_edge(1, information=[float("nan")] * 36), "edge 1: .* not square or not finite"),
    "info-wrong-size": (set_edge(1, information=[1.0] * 9), "edge 1: information of .* must be 6x6"),
    "info-negative": (set_edge(1, information=(-np.eye(6)).ravel().tolist()), "edge 1: .*not positive semi"),
    "info-zero": (set_edge(1, information=[0.0] * 36), "edge 1: .*carries no information"),
    "info-strings": (set_edge(1, information=["a"] * 36), "malformed session \\(ValueError"),
    "edge-duplicate": (append_copy("edges", 5), "edge \\d+: the same edge appears twice"),
    "edge-conflicting": (
        lambda doc: doc["edges"].append({**doc["edges"][5], "source": "x", "information": [2.0] * 36}),
        "edge \\d+: .*conflicts",
    ),
    "artifact-unknown-key": (
        lambda doc: doc["artifacts"][0]["members"].append(make_key("C", 9)),
        "artifact backpack-1 names landmark keys not in the graph",
    ),
    "artifact-no-class": (
        lambda doc: doc["artifacts"][0].pop("class"),
        "malformed session \\(KeyError: 'class'\\)",
    ),
    "robots-not-object": (lambda doc: doc.update(robots=["a", "b"]), "malformed session \\(AttributeError"),
}


@pytest.mark.parametrize(("change", "message"), MALFORMED.values(), ids=MALFORMED.keys())
def test_a_malformed_session_is_a_data_error_naming_the_file(
    small: Path, tmp_path: Path, change: Callable[[dict[str, Any]], object], message: str
) -> None:
    path = mutated(small, tmp_path, change)
    with pytest.raises(DataError, match=message) as caught:
        read_session(path)
    assert str(caught.value).startswith(f"{path}: ")


@pytest.mark.parametrize(
    ("kind", "wrong", "expected"),
    [
        ("uwb_range", [1.0, 2.0, 3.0], "1"),
        ("odometry", [1.0, 2.0, 3.0], "7"),
        ("prior", [1.0, 2.0, 3.0], "7"),
        ("landmark", [1.0], "3 or 7"),
        ("uwb_drop", [0.0] * 6 + [1.0], "3"),
        ("attitude", [0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0], "3"),
        ("position_fix", [1.0, 2.0], "3"),
    ],
)
def test_a_measurement_of_the_wrong_size_for_its_kind_is_refused(
    small: Path, tmp_path: Path, kind: str, wrong: list[float], expected: str
) -> None:
    index = edge_index(load(small), kind)
    path = mutated(small, tmp_path, set_edge(index, measurement=wrong))
    with pytest.raises(DataError, match=f"edge {index} {kind} measurement: expected {expected} numbers, got"):
        read_session(path)


def test_missing_optional_fields_take_their_defaults(small: Path, tmp_path: Path) -> None:
    def strip(doc: dict[str, Any]) -> None:
        for name in ("robots", "artifacts"):
            doc.pop(name)
        doc["edges"] = [e for e in doc["edges"] if e["kind"] != "loop_closure" and e["index"] == 0]
        for edge in doc["edges"]:
            for name in ("index", "stamp", "source", "accepted"):
                edge.pop(name)

    back = read_session(mutated(small, tmp_path, strip))
    assert (back.robots, back.rejected, back.artifacts) == ({}, set(), {})
    assert all((e.index, e.stamp, e.source) == (0, None, "") for e in back.graph.edges)
