"""Tests of openlamp.io.g2o: reading the real benchmark files, exact write/read round trips, bad input."""

from __future__ import annotations

import io
import math
import re
import tracemalloc
from collections import Counter
from pathlib import Path

import gtsam
import numpy as np
import pytest

from openlamp.backend.factors import build_problem
from openlamp.core.geometry import pose2_to_xyt, pose3_to_xyz_quat, poses_equal
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import format_key, key_prefix, make_key
from openlamp.core.noise import gtsam_information_to_g2o
from openlamp.errors import DataError
from openlamp.io.g2o import read_g2o, reading_progress, write_g2o

# file, dimension, poses, edges: the table of ../shared/data/README.md
POSEGRAPHS = [
    pytest.param("intel.g2o", 2, 1728, 2512, id="intel"),
    pytest.param("CSAIL.g2o", 2, 1045, 1172, id="CSAIL"),
    pytest.param("MIT.g2o", 2, 808, 827, id="MIT"),
    pytest.param("M3500.g2o", 2, 3500, 5453, id="M3500"),
    pytest.param("sphere2500.g2o", 3, 2500, 4949, id="sphere2500"),
    pytest.param("parking-garage.g2o", 3, 1661, 6275, id="parking-garage"),
    pytest.param("cubicle.g2o", 3, 5750, 16869, id="cubicle", marks=pytest.mark.slow),
    pytest.param("tinyGrid3D.g2o", 3, 9, 11, id="tinyGrid3D"),
    pytest.param("smallGrid3D.g2o", 3, 125, 297, id="smallGrid3D"),
]

ROUND_TRIP_FILES = [
    pytest.param("intel.g2o", id="intel-SE2"),
    pytest.param("CSAIL.g2o", id="CSAIL-SE2-no-vertices"),
    pytest.param("smallGrid3D.g2o", id="smallGrid3D-SE3"),
    pytest.param("parking-garage.g2o", id="parking-garage-SE3"),
]

VERTEX_SE2 = "VERTEX_SE2 {} 0 0 0"
VERTEX_SE3 = "VERTEX_SE3:QUAT {} 0 0 0 0 0 0 1"
EDGE_SE2 = "EDGE_SE2 {} {} 1 0 0 1 0 0 1 0 1"
EDGE_SE3 = "EDGE_SE3:QUAT {} {} 1 0 0 0 0 0 1 " + " ".join(
    str(v) for v in np.eye(6)[np.triu_indices(6)].astype(int)
)


def round_trip(graph: PoseGraph) -> tuple[PoseGraph, str]:
    """Write ``graph`` to a text stream and read it back; return the new graph and the text."""
    buffer = io.StringIO()
    write_g2o(graph, buffer)
    text = buffer.getvalue()
    return read_g2o(io.StringIO(text)), text


def pose_params(pose: gtsam.Pose2 | gtsam.Pose3) -> np.ndarray:
    return pose2_to_xyt(pose) if isinstance(pose, gtsam.Pose2) else pose3_to_xyz_quat(pose)


def write_file(tmp_path: Path, text: str, name: str = "bad.g2o") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def where(path: Path, line: int) -> str:
    return re.escape(f"{path}:{line}: ")


# ---- real files -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "dim", "poses", "edges"), POSEGRAPHS)
def test_read_g2o_gives_the_node_and_edge_counts_of_the_data_readme(
    shared_data: Path, name: str, dim: int, poses: int, edges: int
) -> None:
    graph = read_g2o(shared_data / "posegraphs" / name)
    assert len(graph) == poses
    assert len(graph.edges) == edges
    assert graph.pose_dim == dim
    pose_type = gtsam.Pose2 if dim == 2 else gtsam.Pose3
    assert all(isinstance(node.estimate, pose_type) for node in graph.nodes())
    assert all(edge.information.shape == (3 * (dim - 1), 3 * (dim - 1)) for edge in graph.edges)
    assert {edge.source for edge in graph.edges} == {"g2o"}
    assert {edge.kind for edge in graph.edges} <= {EdgeKind.ODOMETRY, EdgeKind.LOOP_CLOSURE}


def test_csail_without_vertex_lines_is_initialised_by_chaining_odometry(shared_data: Path) -> None:
    graph = read_g2o(shared_data / "posegraphs" / "CSAIL.g2o")
    first = graph.edge(0)
    assert first.keys == (0, 1)
    assert first.kind == EdgeKind.ODOMETRY
    assert poses_equal(graph.estimate(0), gtsam.Pose2(), tol=0.0)
    assert poses_equal(graph.estimate(1), graph.estimate(0).compose(first.measurement), tol=0.0)
    # Every pose follows from the previous one by its odometry measurement.
    for edge_id in graph.edge_ids(EdgeKind.ODOMETRY):
        edge = graph.edge(edge_id)
        k0, k1 = edge.keys
        assert poses_equal(graph.estimate(k1), graph.estimate(k0).compose(edge.measurement), tol=1e-9)


def test_read_g2o_keeps_the_file_estimates_of_vertex_lines(shared_data: Path) -> None:
    graph = read_g2o(shared_data / "posegraphs" / "tinyGrid3D.g2o")
    # VERTEX_SE3:QUAT 1 1.033099 0.093536 -0.037961 0.3171845 -0.2366641 0.1427899 0.9071908
    expected = gtsam.Rot3.Quaternion(0.9071908, 0.3171845, -0.2366641, 0.1427899)
    pose = graph.estimate(1)
    np.testing.assert_array_equal(pose.translation(), [1.033099, 0.093536, -0.037961])
    np.testing.assert_allclose(pose.rotation().matrix(), expected.matrix(), atol=1e-7)


def test_read_g2o_reorders_se3_information_into_gtsam_order(shared_data: Path, tmp_path: Path) -> None:
    # g2o order is [t, R]: put 1, 2, 3 on translation and 10, 20, 30 on rotation.
    info = np.diag([1.0, 2.0, 3.0, 10.0, 20.0, 30.0])
    upper = " ".join(repr(float(v)) for v in info[np.triu_indices(6)])
    path = write_file(
        tmp_path,
        f"{VERTEX_SE3.format(0)}\n{VERTEX_SE3.format(1)}\nEDGE_SE3:QUAT 0 1 1 2 3 0 0 0 1 {upper}\n",
        "info.g2o",
    )
    graph = read_g2o(path)
    np.testing.assert_array_equal(np.diag(graph.edge(0).information), [10.0, 20.0, 30.0, 1.0, 2.0, 3.0])
    np.testing.assert_array_equal(graph.edge(0).measurement.translation(), [1.0, 2.0, 3.0])


# ---- round trips ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ROUND_TRIP_FILES)
def test_write_then_read_reproduces_keys_translations_and_information_exactly(
    shared_data: Path, name: str
) -> None:
    graph = read_g2o(shared_data / "posegraphs" / name)
    back, _ = round_trip(graph)
    assert back.keys() == graph.keys()
    assert back.pose_dim == graph.pose_dim
    for node in graph.nodes():
        assert np.array_equal(np.asarray(back.estimate(node.key).translation()), node.estimate.translation())
    assert len(back.edges) == len(graph.edges)
    for e, f in zip(graph.edges, back.edges, strict=True):
        assert f.identity == e.identity
        assert np.array_equal(f.information, e.information)
        assert np.array_equal(np.asarray(f.measurement.translation()), e.measurement.translation())


@pytest.mark.parametrize("name", ROUND_TRIP_FILES)
def test_write_then_read_reproduces_rotations_to_a_few_ulps(shared_data: Path, name: str) -> None:
    graph = read_g2o(shared_data / "posegraphs" / name)
    back, _ = round_trip(graph)
    for node in graph.nodes():
        np.testing.assert_allclose(
            back.estimate(node.key).matrix(), node.estimate.matrix(), rtol=0, atol=4e-15
        )
    for e, f in zip(graph.edges, back.edges, strict=True):
        np.testing.assert_allclose(f.measurement.matrix(), e.measurement.matrix(), rtol=0, atol=4e-15)


@pytest.mark.parametrize("name", ROUND_TRIP_FILES)
def test_write_g2o_writes_every_number_at_full_double_precision(shared_data: Path, name: str) -> None:
    graph = read_g2o(shared_data / "posegraphs" / name)
    buffer = io.StringIO()
    assert write_g2o(graph, buffer) == len(graph.edges)
    lines = buffer.getvalue().splitlines()
    assert len(lines) == len(graph) + len(graph.edges)
    size = 3 if graph.pose_dim == 2 else 6
    for line, node in zip(lines, graph.nodes(), strict=False):
        tokens = line.split()
        assert int(tokens[1]) == node.key
        params = pose_params(node.estimate)
        if graph.pose_dim == 3:
            params = params[[0, 1, 2, 4, 5, 6, 3]]  # g2o: x y z qx qy qz qw
        assert np.array_equal(np.array(tokens[2:], dtype=float), params)
    for line, edge in zip(lines[len(graph) :], graph.edges, strict=True):
        tokens = line.split()
        assert (int(tokens[1]), int(tokens[2])) == edge.keys
        values = np.array(tokens[3:], dtype=float)
        n = 3 if graph.pose_dim == 2 else 7
        params = pose_params(edge.measurement)
        info = edge.information
        if graph.pose_dim == 3:
            params = params[[0, 1, 2, 4, 5, 6, 3]]
            info = gtsam_information_to_g2o(info)
        assert np.array_equal(values[:n], params)
        assert np.array_equal(values[n:], info[np.triu_indices(size)])


def test_write_g2o_to_a_path_round_trips_and_creates_the_folder(shared_data: Path, tmp_path: Path) -> None:
    graph = read_g2o(shared_data / "posegraphs" / "tinyGrid3D.g2o")
    target = tmp_path / "out" / "nested" / "tiny.g2o"
    assert write_g2o(graph, target) == 11
    back = read_g2o(target)
    assert back.keys() == graph.keys()
    assert [e.identity for e in back.edges] == [e.identity for e in graph.edges]


@pytest.mark.parametrize(
    ("name", "is_3d"),
    [pytest.param("tinyGrid3D.g2o", True, id="tinyGrid3D"), pytest.param("intel.g2o", False, id="intel")],
)
def test_written_file_has_the_initial_error_gtsam_finds_in_the_original(
    shared_data: Path, name: str, is_3d: bool
) -> None:
    original = shared_data / "posegraphs" / name
    written, _ = round_trip(read_g2o(original))
    ours = build_problem(written, anchor=False).factors.error(written.values())
    factors, values = gtsam.readG2o(str(original), is_3d)
    theirs = factors.error(values)
    assert factors.size() == len(written.edges)
    assert values.size() == len(written)
    assert theirs > 0
    assert ours == pytest.approx(theirs, rel=1e-12)


def test_symbol_ids_survive_a_round_trip(shared_data: Path) -> None:
    path = shared_data / "outliers" / "robot_a.g2o"
    graph = read_g2o(path)
    assert len(graph) == 50
    assert {key_prefix(n.key) for n in graph.nodes()} == {"a"}
    assert graph.keys() == [make_key("a", i) for i in range(50)]
    assert format_key(graph.keys()[0]) == "a0"
    assert graph.keys()[0] == gtsam.Symbol("a", 0).key() == 6989586621679009792
    kinds = Counter(e.kind for e in graph.edges)
    assert kinds == {EdgeKind.ODOMETRY: 49, EdgeKind.LOOP_CLOSURE: 3}
    back, text = round_trip(graph)
    assert text.splitlines()[0].split()[1] == "6989586621679009792"
    assert back.keys() == graph.keys()
    assert [e.identity for e in back.edges] == [e.identity for e in graph.edges]
    assert set(back.trajectories().values()) == {make_key("a", 0)}


def test_reading_several_sources_merges_two_robots_and_their_loop_closures(shared_data: Path) -> None:
    folder = shared_data / "outliers"
    graph = read_g2o(
        folder / "CSAIL_robot1.g2o",
        folder / "CSAIL_robot2.g2o",
        folder / "CSAIL_interrobot_loop_closures.g2o",
    )
    assert len(graph) == 1045
    assert len(graph.edges) == 522 + 521 + 128
    assert graph.keys() == list(range(1045))
    kinds = Counter(e.kind for e in graph.edges)
    assert kinds == {EdgeKind.ODOMETRY: 522 + 521, EdgeKind.LOOP_CLOSURE: 128}
    # Edge 522->523 was removed: the odometry chains are the two robots.
    labels = graph.trajectories()
    assert {labels[k] for k in range(523)} == {0}
    assert {labels[k] for k in range(523, 1045)} == {523}


def test_reading_several_streams_is_like_reading_one_file(shared_data: Path) -> None:
    text = (shared_data / "posegraphs" / "tinyGrid3D.g2o").read_text().splitlines(keepends=True)
    vertices = "".join(line for line in text if line.startswith("VERTEX"))
    edges = "".join(line for line in text if line.startswith("EDGE"))
    split = read_g2o(io.StringIO(vertices), io.StringIO(edges))
    whole = read_g2o(shared_data / "posegraphs" / "tinyGrid3D.g2o")
    assert split.keys() == whole.keys()
    for e, f in zip(whole.edges, split.edges, strict=True):
        assert e.same_as(f, tol=0.0)


# ---- small synthetic files ------------------------------------------------------------------------


def test_comments_blank_lines_and_fix_are_skipped(tmp_path: Path) -> None:
    path = write_file(
        tmp_path,
        f"# a comment\n\n{VERTEX_SE2.format(0)}\nFIX 0\n   \n"
        f"{VERTEX_SE2.format(1)}\n{EDGE_SE2.format(0, 1)}\n",
    )
    graph = read_g2o(path)
    assert graph.keys() == [0, 1]
    assert len(graph.edges) == 1


def test_a_repeated_consecutive_edge_becomes_a_parallel_loop_closure(tmp_path: Path) -> None:
    path = write_file(
        tmp_path,
        f"{VERTEX_SE2.format(0)}\n{VERTEX_SE2.format(1)}\n{EDGE_SE2.format(0, 1)}\n{EDGE_SE2.format(0, 1)}\n",
    )
    graph = read_g2o(path)
    assert [e.identity for e in graph.edges] == [
        (EdgeKind.ODOMETRY, (0, 1), 0),
        (EdgeKind.LOOP_CLOSURE, (0, 1), 0),
    ]


def test_an_edge_to_a_landmark_key_is_a_landmark_edge(tmp_path: Path) -> None:
    beacon = make_key("u", 0)
    path = write_file(
        tmp_path, f"{VERTEX_SE3.format(0)}\n{VERTEX_SE3.format(beacon)}\n{EDGE_SE3.format(0, beacon)}\n"
    )
    graph = read_g2o(path)
    assert graph.edge(0).kind == EdgeKind.LANDMARK


def test_a_stream_is_named_in_error_messages() -> None:
    with pytest.raises(DataError, match=re.escape("<stream>:1: unsupported g2o tag")):
        read_g2o(io.StringIO("NOPE 1 2 3\n"))


# ---- malformed input ------------------------------------------------------------------------------

MALFORMED = [
    pytest.param(
        f"{VERTEX_SE2.format(0)}\nVERTEX_XYZ 1 0 0 0\n",
        2,
        "unsupported g2o tag 'VERTEX_XYZ'",
        id="unknown-tag",
    ),
    pytest.param(
        f"{VERTEX_SE2.format(0)}\nVERTEX_SE2 1 0 0\n",
        2,
        "VERTEX_SE2 needs 4 fields, got 3",
        id="vertex-fields",
    ),
    pytest.param(
        f"{VERTEX_SE2.format(0)}\n{VERTEX_SE2.format(1)}\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1 7\n",
        3,
        "EDGE_SE2 needs 11 fields, got 12",
        id="edge-fields",
    ),
    pytest.param(f"{VERTEX_SE3.format(0)} 1\n", 1, "VERTEX_SE3:QUAT needs 8 fields, got 9", id="se3-fields"),
    pytest.param("VERTEX_SE2 x 0 0 0\n", 1, "id 'x' is not an integer", id="non-numeric-id"),
    pytest.param(
        f"{VERTEX_SE2.format(0)}\nEDGE_SE2 0 1.5 1 0 0 1 0 0 1 0 1\n",
        2,
        "id '1.5' is not an integer",
        id="float-id",
    ),
    pytest.param("VERTEX_SE2 -1 0 0 0\n", 1, "id -1 is not a 64-bit unsigned integer", id="negative-id"),
    pytest.param(
        f"VERTEX_SE2 {2**64} 0 0 0\n", 1, f"id {2**64} is not a 64-bit unsigned integer", id="huge-id"
    ),
    pytest.param(
        "VERTEX_SE2 0 0 abc 0\n", 1, "could not convert string to float: 'abc'", id="non-numeric-value"
    ),
    pytest.param(
        f"{VERTEX_SE2.format(0)}\n{VERTEX_SE2.format(1)}\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 one\n",
        3,
        "could not convert string to float: 'one'",
        id="non-numeric-information",
    ),
    pytest.param("VERTEX_SE2 0 0 nan 0\n", 1, "non-finite number", id="nan-value"),
    pytest.param(
        f"{VERTEX_SE3.format(0)}\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 inf\n", 2, "non-finite number", id="inf-value"
    ),
    pytest.param(
        f"{VERTEX_SE2.format(0)}\n{VERTEX_SE2.format(1)}\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 NaN\n",
        3,
        "non-finite number",
        id="nan-information",
    ),
    pytest.param(
        f"{VERTEX_SE2.format(0)}\n{VERTEX_SE2.format(1)}\n{VERTEX_SE2.format(0)}\n",
        3,
        "vertex 0 is defined twice",
        id="duplicate-vertex",
    ),
    pytest.param(
        f"{VERTEX_SE2.format(0)}\n{EDGE_SE2.format(0, 0)}\n",
        2,
        "edge connects node 0 to itself",
        id="self-loop",
    ),
    pytest.param(
        f"{VERTEX_SE2.format(0)}\n{VERTEX_SE3.format(1)}\n",
        2,
        r"VERTEX_SE3:QUAT mixes SE(2) and SE(3)",
        id="mix-vertices",
    ),
    pytest.param(
        f"{VERTEX_SE3.format(0)}\n{VERTEX_SE3.format(1)}\n{EDGE_SE2.format(0, 1)}\n",
        3,
        "EDGE_SE2 mixes SE(2) and SE(3)",
        id="mix-edge",
    ),
    pytest.param("VERTEX_SE3:QUAT 0 1 2 3 0 0 0 0\n", 1, "has zero length", id="zero-quaternion-vertex"),
    pytest.param(
        f"{VERTEX_SE3.format(0)}\n{VERTEX_SE3.format(1)}\n"
        + EDGE_SE3.format(0, 1).replace(" 0 0 0 1 ", " 0 0 0 0 ", 1)
        + "\n",
        3,
        "has zero length",
        id="zero-quaternion-edge",
    ),
    pytest.param(
        f"{VERTEX_SE2.format(0)}\n{VERTEX_SE2.format(1)}\nEDGE_SE2 0 1 1 0 0 1 0 0 -1 0 1\n",
        3,
        "negative diagonal entry",
        id="diagonal-indefinite-information",
    ),
]


@pytest.mark.parametrize(("text", "line", "message"), MALFORMED)
def test_malformed_input_raises_data_error_with_file_and_line(
    tmp_path: Path, text: str, line: int, message: str
) -> None:
    path = write_file(tmp_path, text)
    with pytest.raises(DataError, match=where(path, line) + ".*" + re.escape(message)):
        read_g2o(path)


def test_a_duplicated_vertex_error_names_the_first_definition(tmp_path: Path) -> None:
    path = write_file(tmp_path, f"{VERTEX_SE2.format(0)}\n{VERTEX_SE2.format(1)}\n{VERTEX_SE2.format(0)}\n")
    with pytest.raises(DataError, match=re.escape(f"(first at {path}:1)")):
        read_g2o(path)


def test_an_error_in_a_second_source_names_that_source_and_its_line(tmp_path: Path) -> None:
    good = write_file(tmp_path, f"{VERTEX_SE2.format(0)}\n{VERTEX_SE2.format(1)}\n", "good.g2o")
    bad = write_file(tmp_path, f"{EDGE_SE2.format(0, 1)}\n{EDGE_SE2.format(1, 1)}\n", "second.g2o")
    with pytest.raises(DataError, match=where(bad, 2) + "edge connects node 1 to itself"):
        read_g2o(good, bad)


def test_a_vertex_defined_in_two_sources_is_a_duplicate(tmp_path: Path) -> None:
    first = write_file(tmp_path, f"{VERTEX_SE2.format(0)}\n", "first.g2o")
    second = write_file(tmp_path, f"{VERTEX_SE2.format(1)}\n{VERTEX_SE2.format(0)}\n", "second.g2o")
    with pytest.raises(
        DataError, match=where(second, 2) + re.escape(f"vertex 0 is defined twice (first at {first}:1)")
    ):
        read_g2o(first, second)


@pytest.mark.parametrize(
    "text", ["", "\n\n", "# only a comment\n", "FIX 0\n"], ids=["empty", "blank", "comment", "fix"]
)
def test_a_file_without_vertices_or_edges_raises_data_error_naming_it(tmp_path: Path, text: str) -> None:
    path = write_file(tmp_path, text, "empty.g2o")
    with pytest.raises(DataError, match=re.escape(f"{path}: no vertices and no edges")):
        read_g2o(path)


def test_a_missing_file_raises_data_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "missing.g2o"
    with pytest.raises(DataError, match=re.escape(f"cannot read g2o file {path}")):
        read_g2o(path)
    with pytest.raises(DataError, match=re.escape(f"cannot read g2o file {path}")):
        read_g2o(str(path))


def test_read_g2o_needs_at_least_one_source() -> None:
    with pytest.raises(DataError, match="read_g2o needs at least one file"):
        read_g2o()


def test_an_id_with_a_prefix_byte_that_is_not_a_letter_raises_data_error_with_file_and_line(
    tmp_path: Path,
) -> None:
    key = 1 << 62  # prefix byte 64, '@'
    path = write_file(
        tmp_path, f"{VERTEX_SE2.format(key)}\n{VERTEX_SE2.format(key + 1)}\n{EDGE_SE2.format(key, key + 1)}\n"
    )
    with pytest.raises(DataError, match=where(path, 1)):
        read_g2o(path)


def test_a_negative_definite_information_matrix_raises_data_error_with_file_and_line(tmp_path: Path) -> None:
    path = write_file(
        tmp_path, f"{VERTEX_SE2.format(0)}\n{VERTEX_SE2.format(1)}\nEDGE_SE2 0 1 1 0 0 -1 0 0 -1 0 -1\n"
    )
    with pytest.raises(DataError, match=where(path, 3)):
        read_g2o(path)


# ---- write_g2o refusals ---------------------------------------------------------------------------


def _se3_pair() -> PoseGraph:
    graph = PoseGraph()
    graph.add_node(make_key("a", 0), gtsam.Pose3())
    graph.add_node(make_key("a", 1), gtsam.Pose3())
    graph.add_edge(Edge(EdgeKind.ODOMETRY, (make_key("a", 0), make_key("a", 1)), gtsam.Pose3(), np.eye(6)))
    return graph


def test_write_g2o_of_a_graph_with_a_point_node_raises_and_writes_nothing() -> None:
    graph = _se3_pair()
    graph.add_node(make_key("A", 0), np.array([1.0, 2.0, 3.0]))
    target = io.StringIO()
    with pytest.raises(DataError, match="node A0 is a point; g2o SE2/SE3 files cannot hold it"):
        write_g2o(graph, target)
    assert target.getvalue() == ""


@pytest.mark.parametrize(
    ("kind", "measurement", "information"),
    [
        (EdgeKind.PRIOR, gtsam.Pose3(), np.eye(6)),
        (EdgeKind.ATTITUDE, np.array([0.0, 0.0, -1.0]), np.eye(2)),
        (EdgeKind.POSITION_FIX, np.array([1.0, 2.0, 3.0]), np.eye(3)),
    ],
    ids=["prior", "attitude", "position_fix"],
)
def test_write_g2o_of_a_graph_with_a_non_pose_edge_raises_and_writes_nothing(
    tmp_path: Path, kind: EdgeKind, measurement: gtsam.Pose3 | np.ndarray, information: np.ndarray
) -> None:
    graph = _se3_pair()
    graph.add_edge(Edge(kind, (make_key("a", 1),), measurement, information))
    with pytest.raises(DataError, match=re.escape(f"g2o SE2/SE3 files cannot hold a {kind.value} edge")):
        write_g2o(graph, tmp_path / "out.g2o")
    assert not (tmp_path / "out.g2o").exists()
    # Leaving that edge out is fine.
    buffer = io.StringIO()
    assert write_g2o(graph, buffer, edge_ids=[0]) == 1
    assert read_g2o(io.StringIO(buffer.getvalue())).keys() == graph.keys()


def test_write_g2o_of_a_range_edge_to_a_beacon_raises() -> None:
    graph = _se3_pair()
    graph.add_node(make_key("u", 0), gtsam.Pose3())
    graph.add_edge(Edge(EdgeKind.UWB_RANGE, (make_key("a", 0), make_key("u", 0)), 3.5, np.eye(1)))
    with pytest.raises(DataError, match="cannot hold a uwb_range edge"):
        write_g2o(graph, io.StringIO())


def _long_chain(path: Path, n: int) -> None:
    """An SE(2) chain of ``n`` poses and ``n - 1`` odometry edges, numbers at full precision."""
    with path.open("w") as out:
        for i in range(n):
            out.write(f"VERTEX_SE2 {i} {i * 1.0000000000000002!r} {math.sin(i)!r} {0.001 * i!r}\n")
        for i in range(n - 1):
            out.write(f"EDGE_SE2 {i} {i + 1} 1.0000000000000002 0.123456789 0.001 100 0 0 100 0 1000\n")


def test_read_g2o_streams_a_large_file_and_reports_its_progress(tmp_path: Path) -> None:
    # A 10-million-line file took 5.2 GB and printed nothing: the reader held the whole text, a list
    # of its lines and a record per line beside the graph. Streamed into arrays, what reading costs
    # beyond the graph it returns is about the size of the file (the text and its lines were 4x).
    path = tmp_path / "chain.g2o"
    _long_chain(path, 10_000)
    size = path.stat().st_size
    calls: list[tuple[str, int, int]] = []
    tracemalloc.start()
    try:
        with reading_progress(lambda what, done, total: calls.append((what, done, total))):
            graph = read_g2o(path)
        retained, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(graph) == 10_000 and len(graph.edges) == 9_999
    assert peak - retained < 2 * size, f"reading took {peak - retained} bytes beyond the graph's, file {size}"
    reading = [c for c in calls if c[0] == "reading chain.g2o"]
    assert len(reading) >= 2 and reading[-1][1:] == (size, size)
    assert [c[1] for c in reading] == sorted(c[1] for c in reading)
    assert calls[-1] == ("building the graph", 9_999, 9_999)
