"""The link's codec: exact round trips of real robot outputs and of every message kind, the refusal
reasons, a fuzz of random and damaged bytes (only WireError may come out), and its speed."""

from __future__ import annotations

import inspect
import struct
import time
import zlib
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from openlamp.core.graph import Edge, EdgeKind, IncrementalGraph, Node, PoseGraph
from openlamp.core.keys import make_key
from openlamp.core.messages import (
    Ack,
    GraphUpdate,
    KeyedScan,
    LoopSeed,
    ManualLoopClosure,
    MatchQuality,
    OperatorCommand,
    RobotPose,
)
from openlamp.errors import DataError, WireError
from openlamp.io import wire
from openlamp.io.wire import HEADER_BYTES, MAX_MESSAGE_BYTES, REASONS, WIRE_VERSION, decode, encode
from openlamp.nodes.outputs import StepOutput
from openlamp.runtime.replay import replay_robots
from openlamp.sim.mission import Mission

FUZZ = settings(
    max_examples=300,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


# ------------------------------------------------------------------------------------------ helpers
def _bits(value: Any) -> tuple[str, bytes]:
    """What a value is, bit for bit: its type and its numbers' bytes (poses by their matrices)."""
    if isinstance(value, gtsam.Pose2 | gtsam.Pose3):
        return type(value).__name__, np.asarray(value.matrix()).tobytes()
    if isinstance(value, np.ndarray):
        return f"ndarray{value.dtype.str}{value.shape}", value.tobytes()
    return type(value).__name__, repr(value).encode()


def assert_same_increment(a: IncrementalGraph, b: IncrementalGraph) -> None:
    assert (a.since, a.version) == (b.since, b.version)
    assert len(a.nodes) == len(b.nodes) and len(a.edges) == len(b.edges)
    for n, m in zip(a.nodes, b.nodes, strict=True):
        assert (n.key, n.stamp, _bits(n.estimate)) == (m.key, m.stamp, _bits(m.estimate))
    for e, f in zip(a.edges, b.edges, strict=True):
        assert (e.kind, e.keys, e.index, e.stamp, e.source) == (f.kind, f.keys, f.index, f.stamp, f.source)
        assert _bits(e.measurement) == _bits(f.measurement)
        assert _bits(e.information) == _bits(f.information)


def assert_same_body(a: Any, b: Any) -> None:
    assert type(a) is type(b)
    if isinstance(a, GraphUpdate):
        assert (a.robot, a.stamp) == (b.robot, b.stamp)
        assert_same_increment(a.increment, b.increment)
    elif isinstance(a, dict):
        assert a == b
    else:
        for name in a.__dataclass_fields__:
            assert _bits(getattr(a, name)) == _bits(getattr(b, name)), name


def reseal(data: bytes | bytearray) -> bytes:
    """The message with its CRC made right again: what a hostile peer (not a damaged link) sends."""
    out = bytearray(data)
    if len(out) >= HEADER_BYTES:
        crc = zlib.crc32(bytes(out[HEADER_BYTES:]), zlib.crc32(bytes(out[: HEADER_BYTES - 4])))
        out[HEADER_BYTES - 4 : HEADER_BYTES] = struct.pack("<I", crc)
    return bytes(out)


def refused(data: Any) -> str:
    with pytest.raises(WireError) as err:
        decode(data)
    assert isinstance(err.value, DataError) and err.value.reason in REASONS
    return err.value.reason


def pose3(rng: np.random.Generator) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 10)


def every_edge_kind_graph() -> IncrementalGraph:
    """A graph with every edge kind, pose and point nodes, stamps and none, parallel indices."""
    rng = np.random.default_rng(4)
    g = PoseGraph()
    a = [make_key("a", i) for i in range(4)]
    for i, key in enumerate(a):
        g.add_node(key, pose3(rng), 100.0 + i * 0.1 if i != 2 else None)
    art, beacon = make_key("A", 0), make_key("u", 7)
    g.add_node(art, rng.normal(size=3))
    g.add_node(beacon, rng.normal(size=3), 3.25)
    info6 = np.diag(rng.uniform(1, 100, size=6))
    g.add_edge(Edge(EdgeKind.ODOMETRY, (a[0], a[1]), pose3(rng), info6, 0, 100.1, "lidar"))
    g.add_edge(Edge(EdgeKind.ODOMETRY, (a[0], a[1]), pose3(rng), info6 * 2, 1, None, "wheel"))
    g.add_edge(Edge(EdgeKind.LOOP_CLOSURE, (a[0], a[3]), pose3(rng), info6, 0, 101.0, "radius"))
    g.add_edge(Edge(EdgeKind.PRIOR, (a[0],), pose3(rng), info6))
    g.add_edge(
        Edge(EdgeKind.LANDMARK, (a[1], art), rng.normal(size=3), np.eye(3) * 4.0, 0, 100.2, "detector")
    )
    g.add_edge(Edge(EdgeKind.UWB_RANGE, (a[2], beacon), 7.125, np.eye(1) * 25.0))
    g.add_edge(Edge(EdgeKind.UWB_DROP, (a[3], beacon), rng.normal(size=3), np.eye(3)))
    g.add_edge(Edge(EdgeKind.ATTITUDE, (a[2],), np.array([0.01, -0.02, 0.999]), np.eye(2) * 9.0))
    g.add_edge(Edge(EdgeKind.POSITION_FIX, (a[3],), rng.normal(size=3), np.eye(3) * 1e4))
    assert {e.kind for e in g.edges} == set(EdgeKind)
    return g.diff(0)


# ------------------------------------------------------------------------------------- real outputs
@pytest.fixture(scope="module")
def robot_outputs(one_robot_60s: Mission) -> list[tuple[str, StepOutput]]:
    """Every step output of the 60 s one-robot mission's robot node."""
    outputs: list[tuple[str, StepOutput]] = []
    replay_robots(one_robot_60s.messages(), listener=lambda name, out: outputs.append((name, out)))
    return outputs


def real_messages(outputs: list[tuple[str, StepOutput]]) -> list[Any]:
    messages: list[Any] = []
    for name, out in outputs:
        stamp = out.pose.stamp if out.pose is not None else 0.0
        if len(out.graph):
            messages.append(GraphUpdate(name, stamp, out.graph))
        messages.extend(out.scans)
        if out.pose is not None:
            messages.append(out.pose)
    return messages


def test_every_output_of_a_real_robot_comes_back_exactly(robot_outputs: list[tuple[str, StepOutput]]) -> None:
    messages = real_messages(robot_outputs)
    kinds = {type(m).__name__ for m in messages}
    assert {"GraphUpdate", "KeyedScan", "RobotPose"} <= kinds
    assert any(s.match is not None for s in messages if isinstance(s, KeyedScan))
    for seq, message in enumerate(messages, start=1):
        envelope = decode(encode(message, "alpha", seq))
        assert (envelope.robot, envelope.seq) == ("alpha", seq)
        assert envelope.kind == wire.kind_of(message)
        assert_same_body(message, envelope.body)
    scans = [m for m in messages if isinstance(m, KeyedScan)]
    assert scans[0].points.dtype == decode(encode(scans[0], "alpha", 1)).body.points.dtype


def test_every_edge_kind_and_node_kind_comes_back_exactly() -> None:
    increment = every_edge_kind_graph()
    update = GraphUpdate("alpha", 101.5, replace(increment, since=17, version=17 + len(increment)))
    back = decode(encode(update, "alpha", 9)).body
    assert isinstance(back, GraphUpdate)
    assert_same_increment(update.increment, back.increment)
    merged = PoseGraph()
    assert not merged.merge(back.increment).rejected  # what comes back is a graph the base can take


def test_a_planar_graph_and_an_empty_one_come_back_exactly() -> None:
    g = PoseGraph()
    for i in range(5):
        g.add_node(make_key("b", i), gtsam.Pose2(i * 1.5, -0.25 * i, 0.7 * i - 3.0), float(i))
    g.add_node(make_key("B", 1), np.array([1.0, 2.0]))
    for i in range(4):
        g.add_edge(
            Edge(
                EdgeKind.ODOMETRY, (make_key("b", i), make_key("b", i + 1)), gtsam.Pose2(1, 0, 4.0), np.eye(3)
            )
        )
    g.add_edge(Edge(EdgeKind.LANDMARK, (make_key("b", 0), make_key("B", 1)), np.array([0.5, 0.5]), np.eye(2)))
    for inc in (g.diff(0), IncrementalGraph(3, 3, (), ())):
        back = decode(encode(GraphUpdate("beta", 2.0, inc), "beta", 1)).body
        assert isinstance(back, GraphUpdate)
        assert_same_increment(inc, back.increment)


@pytest.mark.parametrize(
    ("body", "robot"),
    [
        (KeyedScan("alpha", make_key("a", 3), 5.5, np.arange(30, dtype=np.float32).reshape(10, 3)), "alpha"),
        (KeyedScan("alpha", make_key("a", 4), 5.5, np.ones((0, 3)), MatchQuality(0.9, 0.3, 0.25)), "alpha"),
        (RobotPose("alpha", 7.0, np.eye(4) * 1.5, np.eye(4)), "alpha"),
        (LoopSeed("alpha", 10.0, "beta", 4.5, 0.75), "alpha"),
        (ManualLoopClosure(3.0, make_key("a", 1), make_key("b", 2)), ""),
        (ManualLoopClosure(3.0, make_key("a", 1), make_key("b", 2), np.diag([1.0, 1.0, 1.0, 1.0])), ""),
        (OperatorCommand(4.0, "reject", make_key("a", 1), make_key("b", 2)), ""),
        (OperatorCommand(4.0, "ignore_robot", robot="beta"), ""),
        (Ack("alpha", 41), ""),
        ({"robots": {"alpha": {"last_node": "a41", "backlog": 0}}, "refused": {"checksum": 2}}, ""),
    ],
)
def test_every_other_kind_comes_back_exactly(body: Any, robot: str) -> None:
    envelope = decode(encode(body, robot, 0))
    assert envelope.kind == wire.kind_of(body) and envelope.robot == robot and envelope.seq == 0
    assert_same_body(body, envelope.body)


def test_encode_refuses_what_the_link_does_not_carry() -> None:
    with pytest.raises(WireError, match="schema"):
        encode(KeyedScan("beta", 1, 0.0, np.zeros((1, 3))), "alpha", 1)  # another robot's scan
    with pytest.raises(WireError, match="schema"):
        encode(Node(1, np.zeros(3)), "alpha")  # type: ignore[arg-type]
    odd = Edge(EdgeKind.LANDMARK, (1, 2), np.zeros((3, 1)), np.eye(3))
    with pytest.raises(WireError, match="schema"):
        encode(GraphUpdate("alpha", 0.0, IncrementalGraph(0, 1, (), (odd,))), "alpha", 1)


def test_encode_refuses_a_message_over_the_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(wire, "MAX_MESSAGE_BYTES", 4096)
    scan = KeyedScan("alpha", make_key("a", 1), 0.0, np.zeros((1000, 3)))
    with pytest.raises(WireError) as err:
        encode(scan, "alpha", 1)
    assert err.value.reason == "oversized"


# -------------------------------------------------------------------------------------- refusals
def _scan_bytes() -> bytes:
    points = np.random.default_rng(1).normal(size=(200, 3))
    return encode(KeyedScan("alpha", make_key("a", 2), 12.0, points, MatchQuality(0.8, 0.4, 0.3)), "alpha", 5)


def test_a_newer_version_is_refused_with_a_clear_reason() -> None:
    data = bytearray(_scan_bytes())
    struct.pack_into("<H", data, 4, WIRE_VERSION + 1)
    with pytest.raises(WireError, match="newer: upgrade") as err:
        decode(reseal(data))
    assert err.value.reason == "version"
    struct.pack_into("<H", data, 4, 0)
    assert refused(reseal(data)) == "version"


def test_bytes_that_are_not_a_message_are_refused_by_their_reason() -> None:
    data = _scan_bytes()
    assert refused(b"") == "truncated"
    assert refused(b"GIF89a" + data[6:]) == "bad_magic"
    assert all(refused(data[:cut]) == "truncated" for cut in range(0, len(data), 7))
    assert refused(data + b"\0") == "schema"  # bytes past the announced end
    assert refused(reseal(data + b"\0")) == "schema"
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x10
    assert refused(bytes(flipped)) == "checksum"
    assert refused("not bytes") == "schema"
    big = bytearray(data)
    struct.pack_into("<Q", big, 20, MAX_MESSAGE_BYTES)  # an array section announced over the limit
    assert refused(reseal(big)) == "oversized"
    assert refused(bytes(MAX_MESSAGE_BYTES + 1)) == "oversized"


def test_nan_and_infinite_numbers_are_refused_as_non_finite() -> None:
    nan_pose = gtsam.Pose3(gtsam.Rot3(), np.array([np.nan, 0.0, 0.0]))
    update = GraphUpdate("alpha", 1.0, IncrementalGraph(0, 1, (Node(make_key("a", 0), nan_pose, 1.0),), ()))
    assert refused(encode(update, "alpha", 1)) == "non_finite"
    stamp = GraphUpdate("alpha", float("inf"), every_edge_kind_graph())
    assert refused(encode(stamp, "alpha", 1)) == "non_finite"
    points = np.zeros((5, 3))
    points[3, 1] = -np.inf
    assert refused(encode(KeyedScan("alpha", make_key("a", 0), 1.0, points), "alpha", 1)) == "non_finite"
    pose = RobotPose("alpha", 1.0, np.full((4, 4), np.nan), np.eye(4))
    assert refused(encode(pose, "alpha")) == "non_finite"
    assert refused(encode(LoopSeed("alpha", 1.0, "beta", float("nan")), "alpha", 1)) == "non_finite"


def test_documents_that_do_not_fit_their_kind_are_refused_as_schema() -> None:
    good = encode(GraphUpdate("alpha", 1.0, every_edge_kind_graph()), "alpha", 1)
    meta_len = struct.unpack_from("<I", good, 16)[0]
    meta = good[HEADER_BYTES : HEADER_BYTES + meta_len]
    for old, new in [
        (b'"since":0', b'"since":-1'),
        (b'"robot":"alpha"', b'"robot":17'),
        (b'"<u8"', b'"<c8"'),
        (b'"lidar"', b'["li"]'),
        (b'"version":', b'"versio":'),
    ]:
        assert old in meta, old
        changed = meta.replace(old, new, 1)
        data = bytearray(good[:HEADER_BYTES] + changed + good[HEADER_BYTES + meta_len :])
        struct.pack_into("<I", data, 16, len(changed))
        assert refused(reseal(data)) == "schema", new
    kind = bytearray(good)
    kind[6] = 99
    assert refused(reseal(kind)) == "schema"
    # a pose whose rotation is not one
    bent = Node(make_key("a", 0), gtsam.Pose3(gtsam.Rot3(np.diag([1.0, 1.0, 1.01])), np.zeros(3)))
    assert (
        refused(encode(GraphUpdate("alpha", 1.0, IncrementalGraph(0, 1, (bent,), ())), "alpha", 1))
        == "schema"
    )


def test_the_codec_has_no_pickle() -> None:
    source = inspect.getsource(wire)
    assert "pickle" not in source.replace("Nothing is unpickled", "") and "eval(" not in source


# ------------------------------------------------------------------------------------------- fuzz
def _only_wire_errors(data: bytes) -> None:
    try:
        decode(data)
    except WireError as err:
        assert err.reason in REASONS


SAMPLES: list[bytes] = []


def _samples() -> list[bytes]:
    """Real-looking encoded messages of every kind, made once."""
    if not SAMPLES:
        rng = np.random.default_rng(2)
        SAMPLES.extend(
            [
                encode(GraphUpdate("alpha", 1.0, every_edge_kind_graph()), "alpha", 3),
                _scan_bytes(),
                encode(RobotPose("alpha", 2.0, np.eye(4), np.eye(4)), "alpha"),
                encode(LoopSeed("alpha", 1.0, "beta", 0.5), "alpha", 4),
                encode(ManualLoopClosure(1.0, make_key("a", 1), make_key("b", 1), np.eye(4)), ""),
                encode(OperatorCommand(1.0, "restore", make_key("a", 1), make_key("b", 1)), ""),
                encode(Ack("alpha", 3), ""),
                encode({"robots": [1, 2.5, None, "x"]}, ""),
                encode(
                    KeyedScan("alpha", make_key("a", 9), 3.0, rng.normal(size=(20, 3)).astype(np.float32)),
                    "alpha",
                    1,
                ),
            ]
        )
    return SAMPLES


@FUZZ
@given(st.binary(max_size=600))
def test_fuzz_random_bytes_raise_only_wire_errors(data: bytes) -> None:
    _only_wire_errors(data)
    _only_wire_errors(wire.MAGIC + data)


@FUZZ
@given(
    st.integers(0, 8),
    st.integers(0, 10**6),
    st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), max_size=4),
)
def test_fuzz_cut_and_flipped_messages_raise_only_wire_errors(
    which: int, cut: int, flips: list[tuple[int, int]]
) -> None:
    data = bytearray(_samples()[which])
    for at, bit in flips:
        data[at % len(data)] ^= 1 << bit
    data = data[: max(0, len(data) - cut % (len(data) + 1))] if cut % 3 == 0 else data
    _only_wire_errors(bytes(data))
    _only_wire_errors(reseal(data))  # past the checksum, into the parser


@FUZZ
@given(st.integers(0, 8), st.integers(0, 10**6), st.binary(min_size=1, max_size=12))
def test_fuzz_replaced_bytes_past_the_checksum_raise_only_wire_errors(
    which: int, at: int, junk: bytes
) -> None:
    data = bytearray(_samples()[which])
    start = HEADER_BYTES + at % max(1, len(data) - HEADER_BYTES)
    data[start : start + len(junk)] = junk
    _only_wire_errors(reseal(data))


# ------------------------------------------------------------------------------------------ speed
def _cpu_ms(work: Callable[[], object], repeats: int) -> float:
    """The best of five runs' CPU time per call (ms): other processes share the two cores."""
    best = np.inf
    for _ in range(5):
        started = time.process_time()
        for _ in range(repeats):
            work()
        best = min(best, (time.process_time() - started) / repeats * 1e3)
    return float(best)


def test_a_keyed_scan_and_a_100_node_update_encode_and_decode_within_a_millisecond_or_so() -> None:
    rng = np.random.default_rng(3)
    scan = KeyedScan("alpha", make_key("a", 5), 1.0, rng.normal(size=(3000, 3)), MatchQuality(0.9, 0.2, 0.3))
    g = PoseGraph()
    for i in range(100):
        g.add_node(make_key("a", i), pose3(rng), float(i))
        if i:
            g.add_edge(
                Edge(EdgeKind.ODOMETRY, (make_key("a", i - 1), make_key("a", i)), pose3(rng), np.eye(6))
            )
    update = GraphUpdate("alpha", 100.0, g.diff(0))
    scan_ms = _cpu_ms(lambda: decode(encode(scan, "alpha", 1)), 100)
    update_ms = _cpu_ms(lambda: decode(encode(update, "alpha", 1)), 10)
    print(f"keyed scan of 3000 points: {scan_ms:.3f} ms; update of 100 nodes, 99 edges: {update_ms:.3f} ms")
    # Bounds with room for a loaded machine (docs/wire.md has the figures): raw arrays keep the scan far
    # under what 9,000 numbers as JSON would cost; the update is mostly the building of its 199 poses.
    assert scan_ms < 1.0
    assert update_ms < 10.0
