"""Property-based fuzzing of every file reader: whatever bytes a file holds, a reader either returns or
raises the library's own error (an OpenLampError), never anything else.

Each reader gets three kinds of input: arbitrary bytes, a valid file with bytes replaced, cut and
inserted, and lines built from its own format's words and awkward numbers (NaN, inf, 1e308, -1, huge
counts), which reach deeper into a parser than random bytes do. The runs are derandomised (the same
examples every time, so CI is repeatable) and keep no example database in the tree.
"""

from __future__ import annotations

import gzip
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from openlamp.core.geometry import pose_from_matrix
from openlamp.core.graph import Edge, EdgeKind, PoseGraph
from openlamp.core.keys import make_key
from openlamp.errors import OpenLampError
from openlamp.io.anchors import read_fixes, read_landmarks
from openlamp.io.g2o import read_g2o
from openlamp.io.pointcloud import read_pcd, read_ply, write_pcd, write_ply
from openlamp.io.session import read_session, write_session
from openlamp.io.survey import read_map_tags, read_measurements, read_prisms, read_station
from openlamp.io.trajectory import read_kitti, read_tum
from openlamp.runs.settings import parse_settings

EXAMPLES = int(os.environ.get("OPENLAMP_FUZZ_EXAMPLES", "120"))
"""Examples per reader and kind of input (3 kinds): the whole file runs in well under a minute; set
OPENLAMP_FUZZ_EXAMPLES for a deeper run."""
FUZZ = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
NUMBERS = [
    "0",
    "1",
    "-1",
    "2",
    "1.5",
    "-0",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e-320",
    "3e9",
    "99999999999",
]
JUNK = ["", " ", ",", "#", "\t", "x", "é", "\x00", "[red]", "{", "}", ":", "-", "..", "0x1F"]


def _write(data: bytes, name: str) -> Path:
    """``data`` in a fresh temporary file called ``name`` (Hypothesis cannot use pytest's tmp_path)."""
    path = Path(tempfile.mkdtemp(prefix="openlamp-fuzz-")) / name
    path.write_bytes(data)
    return path


def _must_parse_or_refuse(read: Callable[[Path], Any], data: bytes, name: str) -> None:
    """Read ``data`` as a file; only an OpenLampError may come out."""
    path = _write(data, name)
    try:
        read(path)
    except OpenLampError:
        pass
    finally:
        path.unlink(missing_ok=True)
        path.parent.rmdir()


@st.composite
def _mutated(draw: st.DrawFn, sample: bytes) -> bytes:
    """``sample`` with a few bytes replaced, a piece cut out or repeated, or its end cut off."""
    data = bytearray(sample)
    for _ in range(draw(st.integers(0, 6))):
        if not data:
            break
        at = draw(st.integers(0, len(data) - 1))
        kind = draw(st.sampled_from(["flip", "cut", "repeat", "insert", "truncate"]))
        if kind == "flip":
            data[at] = draw(st.integers(0, 255))
        elif kind == "cut":
            del data[at : at + draw(st.integers(1, 16))]
        elif kind == "repeat":
            data[at:at] = data[at : at + draw(st.integers(1, 64))]
        elif kind == "insert":
            data[at:at] = draw(st.sampled_from(NUMBERS + JUNK)).encode()
        else:
            del data[at:]
    return bytes(data)


def _lines(words: list[str], width: int = 14) -> st.SearchStrategy[bytes]:
    """Lines of a format's own words and awkward numbers, separated as its files are."""
    token = st.sampled_from(words + NUMBERS + JUNK)
    line = st.lists(token, max_size=width).map(" ".join)
    return st.lists(line, max_size=12).map(lambda ls: "\n".join(ls).encode())


def _csv_lines(header: str) -> st.SearchStrategy[bytes]:
    """A header (sometimes) and comma-separated rows of numbers, ids and junk."""
    cell = st.sampled_from(NUMBERS + JUNK + ["p0", "p1", "alpha"])
    row = st.lists(cell, max_size=9).map(",".join)
    head = st.sampled_from([header, header.replace(",", ";"), header[: len(header) // 2], ""])
    return st.tuples(head, st.lists(row, max_size=8)).map(lambda hr: "\n".join([hr[0], *hr[1]]).encode())


def _three(
    read: Callable[[Path], Any], name: str, sample: bytes, lines: st.SearchStrategy[bytes]
) -> list[Any]:
    """The reader's three fuzz tests: arbitrary bytes, ``sample`` mutated, and format-word lines."""

    @FUZZ
    @given(st.binary(max_size=600))
    def arbitrary(data: bytes) -> None:
        _must_parse_or_refuse(read, data, name)

    @FUZZ
    @given(_mutated(sample))
    def mutated(data: bytes) -> None:
        _must_parse_or_refuse(read, data, name)

    @FUZZ
    @given(lines)
    def worded(data: bytes) -> None:
        _must_parse_or_refuse(read, data, name)

    return [arbitrary, mutated, worded]


# ------------------------------------------------------------------ valid samples of every format
G2O_2D = b"VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0.1\nEDGE_SE2 0 1 1 0 0.1 100 0 0 100 0 400\nFIX 0\n"
G2O_3D = (
    b"VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
    b"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 "
    + b" ".join(b"1" if i in (0, 6, 11, 15, 18, 20) else b"0" for i in range(21))
)
TUM = b"# t x y z qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n3.0 2 0.5 0 0 0 0.1 0.995\n"
KITTI = b"1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n"
SETTINGS = (
    b"robot:\n  node_spacing_m: 2\n  fusion:\n    tick_s: 0.1\n  lidar_mount: [0, 0, 0.5, 0, 0, 90]\n"
    b"base:\n  gicp:\n    second_opinion_shift_m: null\ntopics:\n  /odom: /husky/odometry/wheel\n"
)
PRISMS = (
    b"id,x,y,z,range_m,horizontal_deg,vertical_deg\n"
    b"p0,10,0,0,10,0,0\np1,0,10,0,10,90,0\np2,-10,0,1,10.05,180,5.7\n"
)
TAGS = b"id,mx,my,mz,sx,sy,sz\nt0,1,2,3,1,2,3\nt1,4,5,6,4,5,6\nt2,7,8,1,7,8,1\n"
MEASUREMENTS = b"id,stamp,robot,sx,sy,sz\nm0,1.5,alpha,1,2,3\nm1,2.5,bravo,4,5,6\n"
STATION = (
    b"T_world_station:\n  matrix: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n"
    b"covariance: [[1,0,0,0,0,0],[0,1,0,0,0,0],[0,0,1,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]]\n"
    b"sigma_rotation_deg: [0.1, 0.1, 0.1]\nsigma_translation_m: [0.01, 0.01, 0.01]\nrms_m: 0.002\n"
    b"residuals_m: {p0: [0, 0, 0]}\nsigma_m: 0.003\n"
)
LANDMARKS = b"id,x,y,z,sigma_m\ng0,0,0,0,0.01\ng1,10,0,0,\n"
FIXES = b"robot,stamp,x,y,z,sigma_m\nalpha,1.0,0,0,0,0.01\nalpha,2.0,1,0,0,\n"


def _cloud_bytes(write: Callable[..., None]) -> bytes:
    cloud = {
        "x": np.arange(4, dtype=np.float32),
        "y": np.ones(4, np.float32),
        "z": np.zeros(4, np.float32),
        "intensity": np.full(4, 7.0, np.float32),
    }
    path = Path(tempfile.mkdtemp(prefix="openlamp-fuzz-")) / "cloud"
    write(cloud, path)
    return path.read_bytes()


def _session_json() -> bytes:
    """A small valid session (two poses, one odometry edge, a landmark and its detection) as JSON text."""
    graph = PoseGraph()
    a, b, landmark = make_key("a", 0), make_key("a", 1), make_key("l", 0)
    graph.add_node(a, pose_from_matrix(np.eye(4)), 1.0)
    T = np.eye(4)
    T[0, 3] = 1.0
    graph.add_node(b, pose_from_matrix(T), 2.0)
    graph.add_node(landmark, np.array([1.0, 2.0, 0.5]), None)
    graph.add_edge(Edge(EdgeKind.ODOMETRY, (a, b), pose_from_matrix(T), np.eye(6) * 100.0))
    graph.add_edge(Edge(EdgeKind.LANDMARK, (b, landmark), np.array([0.0, 2.0, 0.5]), np.eye(3)))
    path = write_session(Path(tempfile.mkdtemp(prefix="openlamp-fuzz-")) / "s.json.gz", graph, {"a": "alpha"})
    with gzip.open(path, "rt") as handle:
        return json.dumps(json.load(handle)).encode()


def _read_gz_session(path: Path) -> Any:
    """The session reader on ``path``'s bytes gzipped (a session file is gzipped JSON)."""
    packed = path.with_name("session.json.gz")
    packed.write_bytes(gzip.compress(path.read_bytes(), mtime=0))
    try:
        return read_session(packed)
    finally:
        packed.unlink()


def _settings(path: Path) -> Any:
    return parse_settings(path.read_bytes().decode("utf-8", errors="surrogateescape"), path.name)


G2O_WORDS = ["VERTEX_SE2", "EDGE_SE2", "VERTEX_SE3:QUAT", "EDGE_SE3:QUAT", "FIX", "VERTEX_XY", "EDGE_SE2_XY"]
SETTINGS_WORDS = [
    "robot:", "base:", "topics:", "  node_spacing_m:", "  fusion:", "    tick_s:", "  gicp:", "[", "]",
    "null",
    "  lidar_mount:", "/odom:", "/x/imu", "- a", "&a", "*a", "!!python/object", "'", '"', "true",
]  # fmt: skip
SESSION_WORDS = [
    '{"format":',
    '"openlamp-session"',
    '"version":',
    '"nodes":',
    '"edges":',
    "[",
    "]",
    "{",
    "}",
    ",",
]

READERS: dict[str, tuple[Callable[[Path], Any], str, bytes, st.SearchStrategy[bytes]]] = {
    "g2o 2D": (read_g2o, "graph.g2o", G2O_2D, _lines(G2O_WORDS)),
    "g2o 3D": (read_g2o, "graph.g2o", G2O_3D, _lines(G2O_WORDS, 32)),
    "TUM": (read_tum, "traj.tum", TUM, _lines(["#", "0", "1"], 9)),
    "KITTI": (read_kitti, "traj.kitti", KITTI, _lines(["0", "1"], 13)),
    "PCD": (
        read_pcd,
        "cloud.pcd",
        _cloud_bytes(write_pcd),
        _lines(
            [
                "VERSION",
                "FIELDS",
                "SIZE",
                "TYPE",
                "COUNT",
                "WIDTH",
                "HEIGHT",
                "POINTS",
                "DATA",
                "ascii",
                "binary",
                "binary_compressed",
                "x",
                "y",
                "z",
                "F",
                "U",
                "I",
                "4",
                "8",
            ]
        ),
    ),
    "PLY": (
        read_ply,
        "cloud.ply",
        _cloud_bytes(write_ply),
        _lines(
            [
                "ply",
                "format",
                "ascii",
                "binary_little_endian",
                "1.0",
                "element",
                "vertex",
                "face",
                "property",
                "float",
                "uchar",
                "list",
                "x",
                "y",
                "z",
                "end_header",
                "comment",
            ]
        ),
    ),
    "settings YAML": (_settings, "settings.yaml", SETTINGS, _lines(SETTINGS_WORDS, 4)),
    "prisms CSV": (
        read_prisms,
        "prisms.csv",
        PRISMS,
        _csv_lines("id,x,y,z,range_m,horizontal_deg,vertical_deg"),
    ),
    "map tags CSV": (read_map_tags, "tags.csv", TAGS, _csv_lines("id,mx,my,mz,sx,sy,sz")),
    "measurements CSV": (read_measurements, "m.csv", MEASUREMENTS, _csv_lines("id,stamp,robot,sx,sy,sz")),
    "station YAML": (
        read_station,
        "station.yaml",
        STATION,
        _lines(["T_world_station:", "matrix:", "[", "]"], 6),
    ),
    "landmarks CSV": (read_landmarks, "landmarks.csv", LANDMARKS, _csv_lines("id,x,y,z,sigma_m")),
    "fixes CSV": (read_fixes, "fixes.csv", FIXES, _csv_lines("robot,stamp,x,y,z,sigma_m")),
    "session": (_read_gz_session, "session.json", _session_json(), _lines(SESSION_WORDS, 20)),
    "session (raw bytes)": (
        read_session,
        "session.json.gz",
        gzip.compress(_session_json(), mtime=0),
        st.just(b""),
    ),
}


@pytest.mark.parametrize("kind", ["arbitrary", "mutated", "worded"])
@pytest.mark.parametrize("reader", list(READERS))
def test_a_reader_parses_or_raises_only_its_own_errors(reader: str, kind: str) -> None:
    read, name, sample, lines = READERS[reader]
    arbitrary, mutated, worded = _three(read, name, sample, lines)
    {"arbitrary": arbitrary, "mutated": mutated, "worded": worded}[kind]()


@pytest.mark.parametrize("reader", list(READERS))
def test_each_sample_is_valid_so_the_mutations_start_from_a_real_file(reader: str) -> None:
    read, name, sample, _ = READERS[reader]
    path = _write(sample, name)
    read(path)


def test_what_the_fuzzing_found_stays_fixed() -> None:
    # A TUM quaternion component of 1e308: its norm overflowed to inf, the quaternion divided to zero
    # and scipy raised a ValueError (found by a 1,500-example run of the mutated TUM sample).
    tum = b"1.0 0 0 0 0 0 0 1\n2.0 1 0 0 1e308 0 0 1\n"
    path = _write(tum, "found.tum")
    assert read_tum(path).poses.shape == (2, 4, 4)


@pytest.mark.parametrize(
    ("name", "data", "message"),
    [
        # Found by the 1,500-example runs: numpy refused a record with a column named twice (ValueError).
        (
            "twice.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nelement vertex 1\n"
            b"property float x\nend_header\n\0\0\0\0\0\0\0\0",
            "two vertex elements",
        ),
        (
            "twice.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x\nend_header\n1 2\n",
            "vertex property x is given more than once",
        ),
        (
            "twice.pcd",
            b"FIELDS x x z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\n"
            b"DATA ascii\n1 2 3\n",
            "PCD field x is given more than once",
        ),
    ],
)
def test_clouds_with_a_column_named_twice_are_refused(name: str, data: bytes, message: str) -> None:
    read = read_ply if name.endswith(".ply") else read_pcd
    with pytest.raises(OpenLampError, match=message):
        read(_write(data, name))


def test_a_session_key_too_large_for_an_integer_is_refused() -> None:
    # Found by the 1,500-example run: a node key of inf overflowed int() (OverflowError).
    doc = json.loads(_session_json())
    doc["nodes"][1][0] = float("inf")  # JSON text 1e3086...: a float too large, read as inf
    path = _write(gzip.compress(json.dumps(doc).encode(), mtime=0), "big.json.gz")
    with pytest.raises(OpenLampError, match="malformed session"):
        read_session(path)
