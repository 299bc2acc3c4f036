"""LAMP's dataset format: bags of pose_graph_msgs graphs and keyed scans run the base station."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from openlamp.core.messages import GraphUpdate
from openlamp.io.lamp_format import (
    DEFINITIONS,
    GRAPH_TYPE,
    SCAN_TYPE,
    TYPE_OF_KIND,
    encode_graph,
    encode_scan,
    is_lamp_bag,
    lamp_typestore,
    read_lamp_bag,
)
from openlamp.io.ros import BagReport
from openlamp.nodes.base_station import BaseStationLamp
from openlamp.nodes.robot import StepOutput
from openlamp.runtime.replay import BaseFeed, replay_bag, replay_robots
from openlamp.sim.mission import Mission

Outputs = list[tuple[float, str, StepOutput]]


@pytest.fixture(scope="module")
def outputs(two_robots_40s: Mission) -> Outputs:
    """Every robot step's output of the two-robot mission, with the stamp it was delivered at."""
    got: Outputs = []
    stamps: dict[str, float] = {}

    def listen(name: str, out: StepOutput) -> None:
        stamps[name] = out.pose.stamp if out.pose is not None else stamps.get(name, 0.0)
        got.append((stamps[name], name, out))

    replay_robots(two_robots_40s.messages(workers=0), listener=listen)
    return [o for o in got if len(o[2].graph) or o[2].scans]


def _write_lamp(outputs: Outputs, path: Path, corrupt: dict[str, Any] | None = None) -> Counter[str]:
    """Write the outputs as LAMP's topics (its definitions stored in the bag); edges without a type."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = lamp_typestore()
    skipped: Counter[str] = Counter()
    labels: dict[int, str] = {}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections: dict[str, Any] = {}

        def put(topic: str, msgtype: str, stamp: float, msg: Any) -> None:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], round(stamp * 1e9), store.serialize_cdr(msg, msgtype))

        for stamp, name, out in outputs:
            if len(out.graph):
                update = GraphUpdate(name, stamp, out.graph)
                msg, lost = encode_graph(store, update, labels)
                skipped[name] += lost
                if corrupt is not None:
                    corrupt["graph"](msg)
                    corrupt = None
                put(f"/{name}/lamp/pose_graph_incremental", GRAPH_TYPE, stamp, msg)
            for scan in out.scans:
                put(f"/{name}/lamp/keyed_scans", SCAN_TYPE, stamp, encode_scan(store, scan))
    return skipped


def _reference(outputs: Outputs) -> BaseStationLamp:
    """The base station on openlamp's own messages of the same outputs, as the LAMP bag delivers them:
    the graph and each scan one message at a time, the base's clock ticking after each.

    (Ticked once per robot step instead, the base sometimes steps before a node's scan has come rather
    than after: over these 40 s that makes 63 candidates verified instead of 66, and 7 closures in the
    graph instead of 8. The bag is right to tick per message: LAMP's topics arrive one by one.)
    """
    feed = BaseFeed(None, 1.0, None, None, 0)
    for stamp, name, out in outputs:
        feed.stamps[name] = stamp
        if len(out.graph):
            inc = out.graph
            edges = tuple(e for e in inc.edges if e.kind in TYPE_OF_KIND)  # as a LAMP bag carries them
            feed.base.handle(GraphUpdate(name, stamp, replace(inc, edges=edges)))
            feed.tick(stamp)
        for scan in out.scans:  # LAMP's KeyedScan carries no match quality
            points = np.asarray(scan.points, dtype=np.float32).astype(float)  # a PointCloud2's float32
            feed.base.handle_scan(scan.robot, scan.key, scan.stamp, points, None)
            feed.tick(stamp)
    feed.finish()
    return feed.base


def _summary(base: BaseStationLamp) -> tuple[Any, ...]:
    graph = base.graph
    kinds = Counter(graph.edge(i).kind.value for i in graph.edge_ids())
    return (sorted(graph.keys()), sorted(kinds.items()), base.closure_counts(), len(base.scans))


@pytest.fixture(scope="module")
def lamp_bag(outputs: Outputs, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Counter[str]]:
    path = tmp_path_factory.mktemp("lamp") / "lamp_bag"
    return path, _write_lamp(outputs, path)


def test_lamp_bag_gives_the_same_fused_graph_as_openlamp_messages(
    outputs: Outputs, lamp_bag: tuple[Path, Counter[str]]
) -> None:
    path, lost = lamp_bag
    assert is_lamp_bag(path)
    report = BagReport()
    replay = replay_bag(path, processes=0, bag_report=report)
    want = _reference(outputs)
    got = replay.base
    assert not [k for k in report.skipped if "undecodable" in k or "edge" in k], report.skipped
    # Only total-station fixes have no LAMP type.
    no_type = Counter(
        n
        for _, n, o in outputs
        for e in o.graph.edges
        if e.kind not in TYPE_OF_KIND and e.kind == "position_fix"
    )
    assert lost == no_type
    assert _summary(got) == _summary(want)
    assert got.robots() == want.robots() == ["alpha", "bravo"]
    assert len(got.graph.keys()) > 20 and got.closure_counts()
    for robot in got.robots():
        _, poses = got.trajectory(robot)
        _, ref = want.trajectory(robot)
        np.testing.assert_allclose(poses, ref, atol=1e-6)
    assert report.decoded["/alpha/lamp/keyed_scans"] == sum(
        len(o.scans) for _, n, o in outputs if n == "alpha"
    )


def test_bag_definitions_are_what_is_read(lamp_bag: tuple[Path, Counter[str]]) -> None:
    from rosbags.highlevel import AnyReader

    path, _ = lamp_bag
    with AnyReader([path]) as reader:
        defs = {c.msgtype: c.msgdef for c in reader.connections}
    assert set(defs) == {GRAPH_TYPE, SCAN_TYPE}
    assert "PoseGraphEdge" in defs[GRAPH_TYPE].data and "range_error" in defs[GRAPH_TYPE].data
    assert DEFINITIONS[SCAN_TYPE].startswith("uint64 key")


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (lambda m: setattr(m.edges[0], "type", 8), "edge of type INTERROB_BETW not used"),
        (lambda m: setattr(m.edges[0], "type", 42), "edge of type 42 not used"),
        (lambda m: setattr(m.nodes[0].pose.position, "x", float("nan")), "is not finite"),
        (lambda m: setattr(m.nodes[0], "key", 7), "has no robot's prefix"),
        (lambda m: setattr(m.edges[0], "covariance", np.zeros(36)), "not positive definite"),
    ],
)
def test_bad_input_is_a_counted_rejection(outputs: Outputs, tmp_path: Path, damage: Any, reason: str) -> None:
    first = [o for o in outputs if sum(e.kind in TYPE_OF_KIND for e in o[2].graph.edges) >= 1][:1]
    path = tmp_path / "bad"
    _write_lamp(first, path, {"graph": damage})
    report = BagReport()
    items = list(read_lamp_bag(path, report))
    assert first and [k for k in report.skipped if reason in k], report.skipped
    inc = first[0][2].graph
    written = len(inc.nodes) + sum(e.kind in TYPE_OF_KIND for e in inc.edges)
    got = next(i for _, i in items if isinstance(i, GraphUpdate))
    assert len(got.increment) == written - 1


def test_truncated_message_is_counted_undecodable(outputs: Outputs, tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = lamp_typestore()
    _, name, out = next(o for o in outputs if len(o[2].graph))
    raw = store.serialize_cdr(encode_graph(store, GraphUpdate(name, 1.0, out.graph), {})[0], GRAPH_TYPE)
    path = tmp_path / "cut"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(f"/{name}/lamp/pose_graph_incremental", GRAPH_TYPE, typestore=store)
        writer.write(conn, 1, raw[: len(raw) // 2])
        writer.write(conn, 2, raw)
    report = BagReport()
    items = list(read_lamp_bag(path, report))
    assert len(items) == 1
    cut = [k for k in report.skipped if k.startswith(f"/{name}/lamp/") and "undecodable" in k]
    assert cut and sum(report.skipped[k] for k in cut) == 1


def test_lamp_run_on_a_lamp_bag_writes_the_base_stations_run(
    lamp_bag: tuple[Path, Counter[str]], tmp_path: Path
) -> None:
    import json

    from typer.testing import CliRunner

    from openlamp.cli.main import app

    path, _ = lamp_bag
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", str(path), "-o", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary and "error" not in result.output
