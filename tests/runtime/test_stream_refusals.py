"""A refused item does not stall its robot's stream, and a forger's copy does not cost the real item.

The robot's items are its real outputs on the live tests' mission. The robot-side checks and the
forger go over real Zenoh on loopback to a `lamp base` process; the base's rule for what it refuses
(the same bytes twice fill the seq) is checked on a ``LiveBase`` fed straight, and again after a
restart on its session log.
"""

from __future__ import annotations

import gzip
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import pytest

from openlamp.core.graph import IncrementalGraph, Node
from openlamp.core.keys import RobotRegistry, make_key
from openlamp.core.messages import GraphUpdate, KeyedScan, LoopSeed
from openlamp.io import wire
from openlamp.nodes.config import BaseConfig
from openlamp.nodes.outputs import StepOutput
from openlamp.runtime.intake import IntakeLimits, content_reason
from openlamp.runtime.live_base import LiveBase
from openlamp.runtime.live_robot import LiveRobot
from openlamp.runtime.outbox import Outbox
from openlamp.runtime.replay import MissionReplay, read_messages, replay_robots
from openlamp.runtime.stream_refusals import (
    RefusalMemory,
    emptied,
    read_refused,
    refused_record,
    stand_in_for,
    vet,
)
from openlamp.runtime.zenoh_link import STATUS_KEY, ZenohLink, stream_key
from openlamp.runtime.zenoh_router import free_local_port

Item = GraphUpdate | KeyedScan
ROBOT = "alpha"


@pytest.fixture(scope="module")
def items(three_robots_50s_bag: Path) -> list[Item]:
    """Robot alpha's sequenced items on the three-robot mission, as its live robot makes them."""
    out: list[Item] = []

    def listen(name: str, step: StepOutput) -> None:
        if name != ROBOT:
            return
        stamp = step.pose.stamp if step.pose is not None else 0.0
        out.extend([GraphUpdate(name, stamp, step.graph)] if len(step.graph) else [])
        out.extend(step.scans)

    registry = RobotRegistry()
    for name in ("alpha", "bravo", "charlie"):
        registry.add_default(name)
    replay_robots(read_messages(three_robots_50s_bag, [ROBOT]), listener=listen, registry=registry)
    return out


def nodes_of(items: list[Item]) -> set[int]:
    return {n.key for item in items if isinstance(item, GraphUpdate) for n in item.increment.nodes}


def scans_of(items: list[Item]) -> set[int]:
    return {item.key for item in items if isinstance(item, KeyedScan)}


def poisoned(items: list[Item]) -> tuple[list[Item], int, int]:
    """The items with one keyed scan holding a NaN point and one update a NaN pose; their indices."""
    scan_at = [i for i, item in enumerate(items) if isinstance(item, KeyedScan)][5]
    update_at = [i for i, item in enumerate(items) if isinstance(item, GraphUpdate) and item.increment.nodes][
        8
    ]
    out = list(items)
    scan = out[scan_at]
    assert isinstance(scan, KeyedScan)
    points = np.array(scan.points, dtype=float)
    points[0, 0] = np.nan
    out[scan_at] = replace(scan, points=points)
    update = out[update_at]
    assert isinstance(update, GraphUpdate)
    first, *rest = update.increment.nodes
    bad = Node(first.key, gtsam.Pose3(gtsam.Rot3(), np.array([np.nan, 0.0, 0.0])), first.stamp)
    out[update_at] = replace(update, increment=replace(update.increment, nodes=(bad, *rest)))
    return out, scan_at, update_at


# ---- the robot's checks ---------------------------------------------------------------------------


def test_the_robot_refuses_for_its_content_what_every_base_refuses(items: list[Item]) -> None:
    bad, scan_at, update_at = poisoned(items)
    good = vet(items[scan_at], ROBOT, 7)
    assert good.reason is None and good.payload == wire.encode(items[scan_at], ROBOT, 7)
    scan = vet(bad[scan_at], ROBOT, 7)
    assert scan == type(scan)(None, "non_finite")  # not sent: it gets no seq
    update = vet(bad[update_at], ROBOT, 8)
    assert update.reason == "non_finite" and update.payload is not None
    stand_in = wire.decode(update.payload)
    original = items[update_at]
    assert isinstance(stand_in.body, GraphUpdate) and isinstance(original, GraphUpdate)
    assert stand_in.seq == 8 and not len(stand_in.body.increment)
    assert (stand_in.body.increment.since, stand_in.body.increment.version) == (
        original.increment.since,
        original.increment.version,
    )
    flat = replace(items[scan_at], points=np.zeros((4, 2)))
    assert vet(flat, ROBOT, 9).reason == "schema"  # type: ignore[arg-type]
    small = IntakeLimits(max_scan_points=10)
    assert vet(items[scan_at], ROBOT, 9, small).reason == "oversized_scan"
    assert vet(LoopSeed(ROBOT, 1.0, "bravo", float("inf")), ROBOT, 9).payload is None
    assert emptied(replace(original, stamp=float("nan"))).stamp == 0.0  # type: ignore[arg-type]


def test_content_reason_names_what_no_state_can_make_right() -> None:
    scan = KeyedScan(ROBOT, make_key("a", 0), 1.0, np.zeros((3, 3)))
    assert content_reason(wire.Envelope("keyed_scan", ROBOT, 1, scan)) is None
    assert (
        content_reason(wire.Envelope("keyed_scan", ROBOT, 0, scan)) == "schema"
    )  # a stream item needs its seq
    assert content_reason(wire.Envelope("keyed_scan", "bravo", 1, scan)) == "schema"  # not the sender's
    assert content_reason(wire.Envelope("ack", ROBOT, 0, scan)) == "unexpected_kind"


def test_a_refused_record_is_no_wire_message_and_reads_back() -> None:
    update = GraphUpdate(ROBOT, 5.0, IncrementalGraph(3, 7, (), ()))
    envelope = wire.Envelope("graph_update", ROBOT, 4, update)
    record = refused_record("conflict", b"the bytes", stand_in_for(envelope))
    read = read_refused(record)
    assert read is not None and read.reason == "conflict" and len(read.digest) == 32
    stand_in = wire.decode(read.stand_in)
    assert isinstance(stand_in.body, GraphUpdate) and stand_in.seq == 4 and stand_in.body.stamp == 0.0
    inc = stand_in.body.increment
    assert (inc.since, inc.version, len(inc)) == (3, 7, 0)
    assert read_refused(wire.encode(update, ROBOT, 4)) is None
    scan = wire.Envelope("keyed_scan", ROBOT, 4, KeyedScan(ROBOT, make_key("a", 0), 1.0, np.zeros((1, 3))))
    assert stand_in_for(scan) == b""
    with pytest.raises(wire.WireError, match="bad_magic"):
        wire.decode(record)


def test_the_memory_says_again_only_for_the_same_bytes_and_forgets_the_oldest() -> None:
    memory = RefusalMemory(capacity=2)
    assert not memory.again(ROBOT, 3, b"forged")
    assert not memory.again(ROBOT, 3, b"real")  # other bytes: the first copy's digest is replaced
    assert memory.again(ROBOT, 3, b"real") and not memory.again(ROBOT, 3, b"real")
    for seq in (4, 5, 6):
        memory.again(ROBOT, seq, b"x")
    assert len(memory) == 2 and not memory.again(ROBOT, 4, b"x")  # 4 was forgotten


# ---- the base's rule ------------------------------------------------------------------------------


def live_base(folder: Path, link: ZenohLink) -> LiveBase:
    registry = RobotRegistry()
    registry.add_default(ROBOT)

    def write(_run: MissionReplay, _final: bool) -> None:
        pass

    return LiveBase(BaseConfig(), dict(registry), folder, link, write)


@pytest.fixture
def base_link() -> Iterator[ZenohLink]:
    with ZenohLink("base", listen=[f"tcp/127.0.0.1:{free_local_port()}"]) as opened:
        yield opened


def conflicting(items: list[Item], at: int) -> GraphUpdate:
    """Item ``at`` (an update) with an earlier node sent again at another stamp: the base refuses it
    (``conflict``) for what it holds, whatever the robot checked."""
    update, earlier = items[at], items[0]
    assert isinstance(update, GraphUpdate) and isinstance(earlier, GraphUpdate)
    node = earlier.increment.nodes[0]
    moved = Node(node.key, node.estimate, (node.stamp or 0.0) + 0.5)
    return replace(update, increment=replace(update.increment, nodes=(*update.increment.nodes, moved)))


def test_an_item_refused_for_the_base_s_state_is_taken_when_sent_again_and_the_rest_merges(
    items: list[Item], base_link: ZenohLink, tmp_path: Path
) -> None:
    at = [i for i, item in enumerate(items) if isinstance(item, GraphUpdate) and item.increment.nodes][6]
    sent = [wire.encode(item, ROBOT, seq) for seq, item in enumerate(items, start=1)]
    sent[at] = wire.encode(conflicting(items, at), ROBOT, at + 1)
    live = live_base(tmp_path / "base", base_link)
    try:
        for data in sent[: at + 1]:
            live.take(stream_key(ROBOT), data)
        assert live.session.acked_upto(ROBOT) == at  # refused once: a forger's copy would look the same
        for data in sent[at + 1 :]:
            live.take(stream_key(ROBOT), data)
        assert live.session.acked_upto(ROBOT) == at  # the rest waits behind it
        assert live.take(stream_key(ROBOT), sent[at]) == ROBOT  # the robot's resend, byte for byte
        assert live.session.acked_upto(ROBOT) == len(items)
        live.feed.finish()
        lost = {n.key for n in items[at].increment.nodes}  # type: ignore[union-attr]
        assert set(live.base.graph.keys()) == nodes_of(items) - lost
        assert live.status()["robots"][ROBOT]["refused_items"] == 1
        assert live.status()["refused"]["conflict"] == 2
        merged = set(live.base.graph.keys())
    finally:
        live.close()
    again = live_base(tmp_path / "base", base_link)  # restarted on its session log
    try:
        again.feed.finish()
        assert set(again.base.graph.keys()) == merged and again.robots[ROBOT].refused_items == 1
    finally:
        again.close()


def test_settings_and_clock_refusals_never_fill_a_seq(
    items: list[Item], base_link: ZenohLink, tmp_path: Path
) -> None:
    wrong = GraphUpdate(ROBOT, 1.0, IncrementalGraph(0, 1, (Node(make_key("b", 0), gtsam.Pose3(), 1.0),), ()))
    live = live_base(tmp_path / "base", base_link)
    try:
        for _ in range(3):
            assert live.take(stream_key(ROBOT), wire.encode(wrong, ROBOT, 1)) is None
        assert live.session.acked_upto(ROBOT) == 0  # the item waits for settings that name its prefix
        assert live.status()["refused"]["wrong_prefix"] == 3
        assert live.take(stream_key(ROBOT), wire.encode(items[0], ROBOT, 1)) == ROBOT
        late = items[1].stamp + 1e6  # a clock jump: every later item would be as far ahead
        jumped = replace(items[1], stamp=late)
        for _ in range(3):
            live.take(stream_key(ROBOT), wire.encode(jumped, ROBOT, 2))
        assert live.session.acked_upto(ROBOT) == 1 and live.status()["refused"]["future"] == 3
    finally:
        live.close()


# ---- over the link, with a `lamp base` process ----------------------------------------------------


def _wait(condition: object, seconds: float, robot: LiveRobot) -> bool:
    until = time.monotonic() + seconds
    while time.monotonic() < until:
        if condition():  # type: ignore[operator]
            return True
        robot.service(0.05)
    return False


def _status(link: ZenohLink) -> dict[str, object]:
    """The next status the base publishes (once a second), after those already queued."""
    while link.receive() is not None:
        pass
    until = time.monotonic() + 10
    while time.monotonic() < until:
        got = link.receive(0.5)
        if got is not None and got[0] == STATUS_KEY:
            body = wire.decode(got[1]).body
            assert isinstance(body, dict)
            return body
    raise AssertionError("no status from the base")


def test_a_robot_with_bad_items_and_a_forger_get_everything_else_acked_and_merged(
    items: list[Item], lamp_base: Callable[..., Any], tmp_path: Path
) -> None:
    bad, scan_at, update_at = poisoned(items)
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    out = tmp_path / "live"
    args = ["--listen", endpoint, "-o", str(out), "--workers", "0", "--robots", ROBOT]
    with (
        lamp_base(args, tmp_path / "base.log"),
        Outbox(tmp_path / "outbox", ROBOT) as box,
        ZenohLink(ROBOT, connect=[endpoint]) as link,
        ZenohLink("forger", connect=[endpoint]) as forger,
    ):
        forger.subscribe(STATUS_KEY)
        robot = LiveRobot(ROBOT, link, box, resend_s=1.0)
        for item in bad[:10]:
            robot.send(item)
        assert _wait(lambda: box.acked_upto == 10, 60, robot), (tmp_path / "base.log").read_text()
        # The forger names alpha and the seqs the robot has not used yet: a node alpha sent, at
        # another stamp (refused for the base's state: a conflict) once, and a node of another
        # prefix (refused by its settings) again and again.
        sent = next(i for i in bad if isinstance(i, GraphUpdate) and i.increment.nodes).increment.nodes[0]
        moved = Node(sent.key, sent.estimate, (sent.stamp or 0.0) + 1.0)
        clash = GraphUpdate(ROBOT, bad[9].stamp, IncrementalGraph(0, 1, (moved,), ()))
        forger.publish(stream_key(ROBOT), wire.encode(clash, ROBOT, 11))
        here = bad[9].stamp
        other = GraphUpdate(
            ROBOT, here, IncrementalGraph(0, 1, (Node(make_key("b", 0), gtsam.Pose3(), here),), ())
        )
        for _ in range(3):
            forger.publish(stream_key(ROBOT), wire.encode(other, ROBOT, 12))
            robot.service(0.3)
        for item in bad[10:]:
            robot.send(item)
            robot.service(0.0)
        assert robot.drain(90), (tmp_path / "base.log").read_text()
        assert robot.stats.refused == {"non_finite": 2}
        assert robot.stats.made == len(items) - 1  # the scan got no seq; the update went emptied
        status = _status(forger)
        assert status["refused"].get("conflict") == 1 and status["refused"].get("wrong_prefix") == 3
        assert status["robots"][ROBOT]["refused_items"] == 0 and status["robots"][ROBOT]["backlog"] == 0
    session = json.loads(gzip.decompress((out / "session.json.gz").read_bytes()))
    lost = {n.key for n in items[update_at].increment.nodes}  # type: ignore[union-attr]
    assert {node[0] for node in session["nodes"]} == nodes_of(items) - lost
    scans = set(json.loads((out / "live_scans.json").read_text())["keyed_scans"])
    assert scans == scans_of(items) - {items[scan_at].key} - lost  # type: ignore[union-attr]


def test_a_robot_restarted_on_its_outbox_refuses_the_same_items_and_keeps_its_seqs(
    items: list[Item], tmp_path: Path
) -> None:
    bad, _, _ = poisoned(items)
    nowhere = f"tcp/127.0.0.1:{free_local_port()}"  # no base: every publish is dropped, the outbox keeps all
    with Outbox(tmp_path / "outbox", ROBOT) as box, ZenohLink(ROBOT, connect=[nowhere]) as link:
        first = LiveRobot(ROBOT, link, box)
        for item in bad[:40]:
            first.send(item)
        made = first.stats.made
        kept = box.unacked()
    assert first.stats.refused == {"non_finite": 2} and made == 39  # 40 items, a scan with no seq
    with Outbox(tmp_path / "outbox", ROBOT) as box, ZenohLink(ROBOT, connect=[nowhere]) as link:
        again = LiveRobot(ROBOT, link, box)
        for item in bad:
            again.send(item)  # made again from the start: the same refusals, the same seqs
        assert again.stats.skipped == made and box.unacked()[:made] == kept
        assert again.stats.made == len(items) - 1 == box.next_seq - 1


def test_a_steps_items_sent_together_go_as_sent_one_by_one_with_one_sync_a_batch(
    items: list[Item], tmp_path: Path
) -> None:
    bad, _, _ = poisoned(items)
    nowhere = f"tcp/127.0.0.1:{free_local_port()}"  # no base: the outboxes keep everything
    with Outbox(tmp_path / "one", ROBOT) as box, ZenohLink(ROBOT, connect=[nowhere]) as link:
        singly = LiveRobot(ROBOT, link, box)
        for item in bad:
            singly.send(item)
        expected = box.unacked()
    with Outbox(tmp_path / "batched", ROBOT) as box, ZenohLink(ROBOT, connect=[nowhere]) as link:
        before = LiveRobot(ROBOT, link, box)
        before.send_all(bad[:5])  # a restart's skip then ends inside the second batch of three
    with Outbox(tmp_path / "batched", ROBOT) as box, ZenohLink(ROBOT, connect=[nowhere]) as link:
        batched = LiveRobot(ROBOT, link, box)
        appended: list[int] = []
        append_many = box.append_many
        box.append_many = lambda payloads: appended.append(len(payloads)) or append_many(payloads)  # type: ignore[method-assign]
        kept = [batched.send_all(bad[i : i + 3]) for i in range(0, len(bad), 3)]
        assert box.unacked() == expected
    assert batched.stats.made == singly.stats.made and batched.stats.refused == singly.stats.refused
    assert batched.stats.skipped == before.stats.made > 0
    assert appended == [sum(flags) for flags in kept if any(flags)]  # one append (one sync) a batch
    assert sum(appended) == singly.stats.made - before.stats.made


def test_a_robot_behind_its_pace_makes_the_same_items_with_fewer_outbox_syncs(
    three_robots_50s_bag: Path, tmp_path: Path
) -> None:
    from openlamp.runtime.live_robot import robot_input

    nowhere = f"tcp/127.0.0.1:{free_local_port()}"  # no base: the outbox keeps everything
    kept: dict[float, list[tuple[int, bytes]]] = {}
    appends: dict[float, int] = {}
    for batch_s in (0.0, 1e9):  # each step's items at once; held (but for the end) while behind
        with (
            Outbox(tmp_path / f"outbox-{batch_s}", ROBOT) as box,
            ZenohLink(ROBOT, connect=[nowhere]) as link,
        ):
            # At a billion times real time the 50 s mission is due within 50 ns: always behind.
            robot = LiveRobot(ROBOT, link, box, rate=1e9, batch_s=batch_s)
            append_many = box.append_many
            calls: list[int] = []
            box.append_many = lambda p, calls=calls, f=append_many: calls.append(len(p)) or f(p)  # type: ignore[method-assign]
            robot.run(robot_input(three_robots_50s_bag, ROBOT))
            kept[batch_s], appends[batch_s] = box.unacked(), len(calls)
    assert kept[0.0] == kept[1e9] and len(kept[0.0]) > 50
    assert appends[1e9] < appends[0.0] / 10
