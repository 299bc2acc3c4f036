"""The base station's intake: a simulated 3-robot mission's robot outputs, encoded, with 10,000 malformed
or hostile messages mixed in, decoded, admitted and handed to a BaseStationLamp: nothing raises, every
hostile message is counted under a reason, and the final graph is the clean stream's."""

from __future__ import annotations

import struct
import zlib
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any

import gtsam
import numpy as np
import pytest

from openlamp.core.graph import IncrementalGraph, Node
from openlamp.core.keys import RobotRegistry, key_index, key_prefix, make_key
from openlamp.core.messages import Ack, GraphUpdate, KeyedScan, LoopSeed, OperatorCommand, RobotPose
from openlamp.errors import ConfigError
from openlamp.io.wire import HEADER_BYTES, REASONS, Envelope, decode, encode
from openlamp.nodes.base_station import BaseStationLamp
from openlamp.nodes.config import BaseConfig
from openlamp.runtime.intake import INTAKE_REASONS, Intake, IntakeLimits, describe, hand_to_base
from openlamp.runtime.replay import replay_robots
from openlamp.sim.lidar import LidarConfig
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.odometry import OdometryConfig
from openlamp.sim.world import procedural_tunnels

# Three robots for 30 s, two seconds apart, coarse sweeps and slower odometry: about 5 s of CPU to
# simulate and replay, and still every kind of robot output (odometry, fixes, gate priors, attitude,
# landmarks, the robots' own loop closures, keyed scans with their match quality, poses).
MISSION = MissionConfig(
    robots=3,
    duration_s=30,
    seed=4,
    start_interval_s=2,
    lidar=LidarConfig(azimuth_resolution_deg=4.0),
    wheel_odometry=OdometryConfig(kind="wheel", rate_hz=10.0),
    visual_odometry=OdometryConfig(kind="visual", rate_hz=10.0),
)
HOSTILE = 10_000
MAX_SCAN_POINTS = 5_000  # a test bound, so that an oversized scan stays cheap to build


@dataclass
class Stream:
    """The robots' outputs as the link carries them: (robot, seq, body) in order, in ticks of 0.1 s."""

    ticks: list[list[tuple[str, int, Any]]]
    robots: dict[str, str]  # name -> pose-key prefix


@pytest.fixture(scope="module")
def stream() -> Stream:
    mission = simulate_mission(MISSION, procedural_tunnels(MISSION.tunnels, MISSION.seed))
    registry = RobotRegistry()
    ticks: list[list[tuple[str, int, Any]]] = [[]]
    seqs: Counter[str] = Counter()

    def listen(name: str, out: Any) -> None:
        stamp = out.pose.stamp if out.pose is not None else 0.0
        items: list[Any] = [GraphUpdate(name, stamp, out.graph)] if len(out.graph) else []
        for body in [*items, *out.scans]:
            seqs[name] += 1
            ticks[-1].append((name, seqs[name], body))
        if out.pose is not None:
            ticks[-1].append((name, 0, out.pose))

    replay_robots(mission.messages(), listener=listen, progress=lambda _: ticks.append([]), registry=registry)
    return Stream(ticks, {name: registry[name].pose_prefix for name in registry})


def _feed(ticks: list[list[Any]], base: BaseStationLamp, deliver: Any) -> None:
    """Hand every tick's messages to ``deliver``; step the base station every second of ticks."""
    for index, tick in enumerate(ticks):
        for item in tick:
            deliver(item)
        if index % 10 == 9:
            base.step(index * 0.1)
    base.finish(len(ticks) * 0.1)


def _clean_base(stream: Stream) -> BaseStationLamp:
    """The base station of the clean stream, given the robots' objects directly (no codec, no intake)."""
    base = BaseStationLamp(BaseConfig())

    def deliver(item: tuple[str, int, Any]) -> None:
        _, seq, body = item
        hand_to_base(Envelope("graph_update", body.robot, seq, body), base)

    _feed(stream.ticks, base, deliver)
    return base


# -------------------------------------------------------------------------------- hostile messages
def _reseal(data: bytearray) -> bytes:
    crc = zlib.crc32(bytes(data[HEADER_BYTES:]), zlib.crc32(bytes(data[: HEADER_BYTES - 4])))
    data[HEADER_BYTES - 4 : HEADER_BYTES] = struct.pack("<I", crc)
    return bytes(data)


def _shifted_keys(inc: IncrementalGraph, by: int) -> IncrementalGraph:
    def move(key: int) -> int:
        return make_key(key_prefix(key), key_index(key) + by) if key_prefix(key) else key

    nodes = tuple(Node(move(n.key), n.estimate, n.stamp) for n in inc.nodes)
    edges = tuple(replace(e, keys=tuple(move(k) for k in e.keys)) for e in inc.edges)
    return replace(inc, nodes=nodes, edges=edges)


def _moved_node(inc: IncrementalGraph) -> IncrementalGraph:
    node = inc.nodes[0]
    estimate = node.estimate
    if isinstance(estimate, gtsam.Pose3):
        estimate = estimate.compose(gtsam.Pose3(gtsam.Rot3(), np.array([0.5, 0.0, 0.0])))
    else:
        estimate = np.asarray(estimate) + 0.5
    return replace(inc, nodes=(Node(node.key, estimate, node.stamp), *inc.nodes[1:]))


def _nan_node(inc: IncrementalGraph) -> IncrementalGraph:
    node = inc.nodes[0]
    bad = gtsam.Pose3(gtsam.Rot3(), np.array([np.nan, 0.0, np.inf]))
    return replace(inc, nodes=(Node(node.key, bad, node.stamp), *inc.nodes[1:]))


Sent = list[tuple[str, int, Any, bytes]]


def _hostile(
    kind: int, sent: Sent, updates: Sent, scans: Sent, rng: np.random.Generator, robots: dict[str, str]
) -> tuple[bytes, set[str]]:
    """One hostile message made from what was sent so far (all of it, the graph updates with nodes,
    the keyed scans), and the reasons it may be refused under."""
    if kind == 0:  # random bytes
        return rng.bytes(int(rng.integers(0, 300))), set(REASONS)
    robot, seq, body, data = sent[int(rng.integers(len(sent)))]
    if kind == 1:  # cut short
        return data[: int(rng.integers(0, len(data)))], {"truncated"}
    if kind == 2:  # bits flipped on the way
        flipped = bytearray(data)
        for at in rng.integers(0, len(flipped), size=int(rng.integers(1, 4))):
            flipped[at] ^= 1 << int(rng.integers(8))
        return bytes(flipped), set(REASONS)
    if kind == 3:  # a newer layout version
        newer = bytearray(data)
        struct.pack_into("<H", newer, 4, 2 + int(rng.integers(0, 100)))
        return _reseal(newer), {"version"}
    if kind == 4:  # NaN and infinite poses or stamps
        r, s, update, _ = updates[int(rng.integers(len(updates)))]
        if rng.random() < 0.5:
            return encode(replace(update, increment=_nan_node(update.increment)), r, s), {"non_finite"}
        pose = RobotPose(r, float("nan"), np.full((4, 4), np.inf), np.eye(4))
        return encode(pose, r), {"non_finite"}
    if kind == 5:  # a robot the base does not know
        stranger = "zeta" if rng.random() < 0.5 else "epsilon"
        return encode(replace(body, robot=stranger), stranger, seq), {"unknown_robot"}
    if kind == 6:  # another robot's keys
        r, _, update, _ = updates[int(rng.integers(len(updates)))]
        thief = [n for n in robots if n != r][int(rng.integers(len(robots) - 1))]
        return encode(replace(update, robot=thief), thief, seq + 1), {"wrong_prefix"}
    if kind == 7:  # a node sent again with another pose
        r, s, update, _ = updates[int(rng.integers(len(updates)))]
        return encode(replace(update, increment=_moved_node(update.increment)), r, s), {"conflict"}
    if kind == 8:  # keys from the future
        r, s, update, _ = updates[int(rng.integers(len(updates)))]
        inc = _shifted_keys(update.increment, 1_000_000)
        return encode(replace(update, increment=inc), r, s), {"future"}
    if kind == 9:  # stamps from the future
        r, s, scan, _ = scans[int(rng.integers(len(scans)))]
        return encode(replace(scan, stamp=scan.stamp + 1e7), r, s), {"future"}
    if kind == 10:  # a scan too large to be a keyed scan
        r, s, scan, _ = scans[int(rng.integers(len(scans)))]
        big = np.tile(scan.points, (MAX_SCAN_POINTS // len(scan.points) + 1, 1))
        return encode(replace(scan, points=big), r, s), {"oversized_scan"}
    if kind == 11:  # a valid duplicate of a stream item (the base drops it and counts it)
        raw = (updates + scans)[int(rng.integers(len(updates) + len(scans)))][3]
        return raw, {"duplicate"}
    if kind == 12:  # kinds a robot does not send the base, or a pose with a sequence number
        if rng.random() < 0.5:
            return encode(Ack(robot, seq), robot), {"unexpected_kind"}
        return encode(RobotPose(robot, 0.0, np.eye(4), np.eye(4)), robot, 7), {"schema"}
    # a loop seed naming a robot that does not exist
    return encode(LoopSeed(robot, 0.0, "omega", 0.0), robot, max(seq, 1)), {"unknown_robot"}


HOSTILE_KINDS = 14


def _mixed(stream: Stream, seed: int = 11) -> tuple[list[list[tuple[bytes, set[str] | None]]], Counter[int]]:
    """The clean stream's bytes with HOSTILE hostile messages spread over it, each made from what was
    sent before it; the reasons each may be refused under (None: a clean one)."""
    rng = np.random.default_rng(seed)
    per_tick = np.bincount(rng.integers(1, len(stream.ticks), size=HOSTILE), minlength=len(stream.ticks))
    sent: Sent = []
    updates: Sent = []
    scans: Sent = []
    ticks: list[list[tuple[bytes, set[str] | None]]] = []
    kinds: Counter[int] = Counter()
    for tick, extra in zip(stream.ticks, per_tick.tolist(), strict=True):
        # Made from what earlier ticks sent: a copy never arrives before its original.
        hostile = []
        for _ in range(extra):
            kind = int(rng.integers(HOSTILE_KINDS)) if scans and updates else 0
            kinds[kind] += 1
            hostile.append(_hostile(kind, sent, updates, scans, rng, stream.robots))
        out: list[tuple[bytes, set[str] | None]] = []
        for robot, seq, body in tick:
            data = encode(body, robot, seq)
            out.append((data, None))
            sent.append((robot, seq, body, data))
            if isinstance(body, KeyedScan):
                scans.append(sent[-1])
            elif isinstance(body, GraphUpdate) and body.increment.nodes:
                updates.append(sent[-1])
        for item in hostile:
            out.insert(int(rng.integers(len(out) + 1)), item)
        ticks.append(out)
    return ticks, kinds


# ------------------------------------------------------------------------------------------ tests
def _graph_of(base: BaseStationLamp) -> tuple[Any, ...]:
    """The base's final graph as comparable values: nodes, edges and keyed scans, bit for bit."""
    nodes = []
    for node in base.graph.nodes():
        est = node.estimate
        values = np.asarray(est.matrix() if isinstance(est, gtsam.Pose2 | gtsam.Pose3) else est)
        nodes.append((node.key, node.stamp, values.tobytes()))
    edges = []
    for edge in base.graph.edges:
        meas = edge.measurement
        values = np.asarray(meas.matrix() if isinstance(meas, gtsam.Pose2 | gtsam.Pose3) else meas)
        edges.append((edge.identity, edge.stamp, edge.source, values.tobytes(), edge.information.tobytes()))
    scans = sorted((key, base.scans.points(key).tobytes()) for key in base.scans.keys())
    return tuple(nodes), tuple(edges), tuple(scans)


def test_ten_thousand_hostile_messages_are_counted_and_leave_the_graph_as_the_clean_stream_made_it(
    stream: Stream,
) -> None:
    clean = _clean_base(stream)
    ticks, kinds = _mixed(stream)
    assert sum(kinds.values()) == HOSTILE and len(kinds) == HOSTILE_KINDS  # every kind of hostility
    base = BaseStationLamp(BaseConfig())
    intake = Intake(stream.robots, IntakeLimits(max_scan_points=MAX_SCAN_POINTS))
    expected: Counter[str] = Counter()
    wrong: list[tuple[str | None, set[str]]] = []

    def deliver(item: tuple[bytes, set[str] | None]) -> None:
        data, reasons = item
        before = intake.refusals(base)
        envelope = intake.receive(data, base)
        if envelope is not None:
            hand_to_base(envelope, base)
        if reasons is None:
            assert envelope is not None, f"a clean message was refused: {intake.counts}"
            return
        if "duplicate" in reasons:  # the base station refuses those when it steps: counted below
            expected["duplicate"] += 1
            return
        got = set((intake.refusals(base) - before).elements())
        if len(got) != 1 or not got <= reasons:
            wrong.append((None if not got else got.pop(), reasons))

    _feed(ticks, base, deliver)
    assert not wrong, wrong[:5]
    refusals = intake.refusals(base) - clean_refusals(clean, stream)
    assert sum(refusals.values()) == HOSTILE, describe(refusals)
    assert refusals["duplicate"] == expected["duplicate"]
    assert set(refusals) <= set(REASONS) | set(INTAKE_REASONS)
    print(describe(refusals))
    assert _graph_of(base) == _graph_of(clean)
    assert len(base.graph) > 50 and len(base.graph.edges) > 50 and len(base.scans.keys()) > 50
    assert base.closure_counts() == clean.closure_counts()


def clean_refusals(clean: BaseStationLamp, stream: Stream) -> Counter[str]:
    """What the base refused of the clean stream itself (nothing is expected)."""
    return Intake(stream.robots).refusals(clean)


def test_the_clean_stream_goes_through_the_codec_and_the_intake_untouched(stream: Stream) -> None:
    base = BaseStationLamp(BaseConfig())
    intake = Intake(stream.robots)
    admitted = Counter[str]()
    for tick in stream.ticks:
        for robot, seq, body in tick:
            envelope = intake.receive(encode(body, robot, seq), base)
            assert envelope is not None, intake.counts
            admitted[envelope.kind] += 1
    assert not intake.counts
    assert {"graph_update", "keyed_scan", "robot_pose"} <= set(admitted)


# ------------------------------------------------------------------------------ single checks
ROBOTS = {"alpha": "a", "beta": "b"}


def _update(robot: str, prefix: str, first: int, count: int, stamp: float = 100.0) -> GraphUpdate:
    nodes = tuple(
        Node(make_key(prefix, first + i), gtsam.Pose3(gtsam.Rot3(), np.array([i, 0.0, 0.0])), stamp + i)
        for i in range(count)
    )
    return GraphUpdate(robot, stamp, IncrementalGraph(first, first + count, nodes, ()))


def test_each_check_refuses_with_its_reason() -> None:
    base = BaseStationLamp(BaseConfig())
    intake = Intake(ROBOTS, IntakeLimits(max_scan_points=100, max_stamp_ahead_s=60.0, max_keys_ahead=50))
    first = _update("alpha", "a", 0, 3)
    assert intake.admit(Envelope("graph_update", "alpha", 1, first), base) is None
    cases = [
        (Envelope("graph_update", "gamma", 1, replace(first, robot="gamma")), "unknown_robot"),
        (Envelope("graph_update", "alpha", 2, _update("alpha", "b", 0, 1)), "wrong_prefix"),
        (Envelope("graph_update", "alpha", 2, _update("alpha", "B", 0, 1)), "wrong_prefix"),
        (Envelope("graph_update", "alpha", 2, _update("alpha", "a", 100, 1)), "future"),
        (Envelope("graph_update", "alpha", 2, _update("alpha", "a", 3, 1, stamp=1e6)), "future"),
        (Envelope("graph_update", "alpha", 2, _update("alpha", "a", 2, 1, stamp=100.5)), "conflict"),
        (Envelope("graph_update", "alpha", 2, replace(first, stamp=float("nan"))), "non_finite"),
        (Envelope("graph_update", "alpha", 0, _update("alpha", "a", 3, 1)), "schema"),
        (Envelope("keyed_scan", "alpha", 2, _update("alpha", "a", 3, 1)), "schema"),
        (
            Envelope("keyed_scan", "beta", 2, KeyedScan("alpha", make_key("a", 0), 100.0, np.zeros((5, 3)))),
            "schema",
        ),
        (
            Envelope(
                "keyed_scan", "alpha", 2, KeyedScan("alpha", make_key("a", 0), 100.0, np.zeros((101, 3)))
            ),
            "oversized_scan",
        ),
        (
            Envelope("keyed_scan", "alpha", 2, KeyedScan("alpha", make_key("a", 0), 100.0, np.zeros((5, 2)))),
            "schema",
        ),
        (Envelope("loop_seed", "alpha", 2, LoopSeed("alpha", 100.0, "omega", 50.0)), "unknown_robot"),
        (Envelope("ack", "alpha", 0, Ack("alpha", 1)), "unexpected_kind"),
        (Envelope("status", "", 0, {}), "unexpected_kind"),
        (Envelope("operator_command", "", 0, OperatorCommand(float("inf"), "reject", 1, 2)), "non_finite"),
    ]
    for envelope, reason in cases:
        assert intake.admit(envelope, base) == reason, envelope
    assert sum(intake.counts.values()) == len(cases)
    # what is still fine: the next nodes, a re-send of the same nodes, another robot's own, a seed, a command
    for envelope in [
        Envelope("graph_update", "alpha", 2, _update("alpha", "a", 3, 2)),
        Envelope("graph_update", "alpha", 1, first),
        Envelope("graph_update", "beta", 1, _update("beta", "b", 0, 2, stamp=130.0)),
        Envelope("loop_seed", "beta", 2, LoopSeed("beta", 131.0, "alpha", 100.0)),
        Envelope("operator_command", "", 0, OperatorCommand(1.0, "ignore_robot", robot="beta")),
        Envelope("robot_pose", "alpha", 0, RobotPose("alpha", 104.0, np.eye(4), np.eye(4))),
    ]:
        assert intake.admit(envelope, base) is None, envelope


def test_the_base_stations_own_refusals_are_filed_under_the_same_reasons() -> None:
    base = BaseStationLamp(BaseConfig())
    intake = Intake(ROBOTS)
    update = _update("alpha", "a", 0, 3)
    scan = KeyedScan("alpha", make_key("a", 1), 101.0, np.random.default_rng(0).normal(size=(300, 3)))
    for seq, body in enumerate([update, scan, update, scan], start=1):
        envelope = Envelope(
            "graph_update" if isinstance(body, GraphUpdate) else "keyed_scan", "alpha", seq, body
        )
        assert intake.admit(envelope, base) is None
        hand_to_base(envelope, base)
    base.step(200.0)
    assert intake.refusals(base) == Counter({"duplicate": 2})
    assert not intake.counts  # the intake itself refused nothing: the base station counted the repeats
    assert describe(intake.refusals(base)) == "duplicate 2" and describe({}) == "nothing refused"


def test_a_robot_registry_names_the_robots_and_limits_must_be_positive() -> None:
    registry = RobotRegistry()
    registry.add_default("alpha")
    intake = Intake(registry)
    base = BaseStationLamp(BaseConfig())
    assert intake.admit(Envelope("graph_update", "alpha", 1, _update("alpha", "A", 0, 1)), base) is None
    with pytest.raises(ConfigError):
        IntakeLimits(max_scan_points=0)


def test_a_restarted_intake_that_notes_the_logged_items_refuses_as_before() -> None:
    base = BaseStationLamp(BaseConfig())
    first = Intake(ROBOTS, IntakeLimits(max_keys_ahead=50))
    logged = [Envelope("graph_update", "alpha", 1, _update("alpha", "a", 0, 3))]
    assert first.admit(logged[0], base) is None
    again = Intake(ROBOTS, IntakeLimits(max_keys_ahead=50))
    for envelope in logged:
        again.note(envelope)
    moved = Envelope("graph_update", "alpha", 2, _update("alpha", "a", 2, 1, stamp=102.0))
    assert moved.body.increment.nodes[0].stamp == 102.0  # a2's stamp, with another pose
    far = Envelope("graph_update", "alpha", 2, _update("alpha", "a", 90, 1))
    for intake in (first, again):
        assert intake.admit(moved, base) == "conflict"
        assert intake.admit(far, base) == "future"
    assert Intake(ROBOTS, IntakeLimits(max_keys_ahead=50)).admit(moved, base) is None  # knew nothing


def test_receive_counts_the_codecs_refusals() -> None:
    intake = Intake(ROBOTS)
    base = BaseStationLamp(BaseConfig())
    assert intake.receive(b"junk", base) is None and intake.receive(b"", base) is None
    assert intake.counts == Counter({"bad_magic": 1, "truncated": 1})
    assert decode(encode(_update("alpha", "a", 0, 1), "alpha", 1)).kind == "graph_update"
