"""`lamp base --view FILE.rrd`: the robots' live poses and trails and the solved trajectories in rerun.

A `lamp base` process takes robot alpha's real items (the live tests' mission) and its poses over
Zenoh on loopback; after SIGTERM the .rrd file is read back with rerun's chunk reader.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from openlamp.core.keys import RobotRegistry
from openlamp.core.messages import GraphUpdate, KeyedScan, RobotPose
from openlamp.io import wire
from openlamp.nodes.outputs import StepOutput
from openlamp.runtime.live_robot import LiveRobot
from openlamp.runtime.outbox import Outbox
from openlamp.runtime.replay import read_messages, replay_robots
from openlamp.runtime.zenoh_link import ZenohLink, pose_key
from openlamp.runtime.zenoh_router import free_local_port

pytest.importorskip("rerun", reason="the live view is the optional extra (pip install 'openlamp[viz]')")
chunk = pytest.importorskip("rerun.chunk", reason="this rerun has no rerun.chunk to read .rrd files")

ROBOT = "alpha"


def alpha_steps(bag: Path) -> list[tuple[list[GraphUpdate | KeyedScan], RobotPose | None]]:
    """Robot alpha's sequenced items and its pose, step by step, as its live robot makes them."""
    out: list[tuple[list[GraphUpdate | KeyedScan], RobotPose | None]] = []

    def listen(name: str, step: StepOutput) -> None:
        stamp = step.pose.stamp if step.pose is not None else 0.0
        made: list[GraphUpdate | KeyedScan] = list(step.scans)
        if len(step.graph):
            made.insert(0, GraphUpdate(name, stamp, step.graph))
        out.append((made, step.pose))

    registry = RobotRegistry()
    for name in ("alpha", "bravo", "charlie"):
        registry.add_default(name)
    replay_robots(read_messages(bag, [ROBOT]), listener=listen, registry=registry)
    return out


def entities(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Entity path -> its logged rows (the archetype:component columns), in the order read."""
    found: dict[str, list[dict[str, Any]]] = {}
    for piece in chunk.RrdReader(path).stream():
        batch = piece.to_record_batch()
        for i in range(batch.num_rows):
            row = {n.split(":", 1)[1]: batch.column(n)[i].as_py() for n in batch.schema.names if ":" in n}
            found.setdefault(piece.entity_path, []).append(row)
    return found


def test_the_base_s_view_holds_each_robot_s_pose_its_trail_and_the_solved_trajectory(
    three_robots_50s_bag: Path, lamp_base: Callable[..., Any], tmp_path: Path
) -> None:
    steps = alpha_steps(three_robots_50s_bag)
    items = [item for made, _ in steps for item in made]
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    rrd = tmp_path / "view.rrd"
    args = ["--listen", endpoint, "-o", str(tmp_path / "out"), "--workers", "0", "--robots", ROBOT]
    with (
        lamp_base([*args, "--view", str(rrd)], tmp_path / "base.log"),
        Outbox(tmp_path / "outbox", ROBOT) as box,
        ZenohLink(ROBOT, connect=[endpoint]) as link,
    ):
        robot = LiveRobot(ROBOT, link, box, resend_s=1.0)
        until = time.monotonic() + 60
        while not link.alive("base") and time.monotonic() < until:  # poses are not sent again
            time.sleep(0.05)
        for made, pose in steps:
            for item in made:
                robot.send(item)
            if pose is not None:
                link.publish(pose_key(ROBOT), wire.encode(pose, ROBOT))
            robot.service(0.01)  # about 5 s for the mission: the base merges nodes meanwhile
        assert robot.drain(90), (tmp_path / "base.log").read_text()
    logged = entities(rrd)
    assert "/world/robots/alpha/now" in logged, sorted(logged)
    now, trail = logged["/world/robots/alpha/now"], logged["/world/robots/alpha/trail"]
    # Best effort, and only once the robot has a merged node: on a loaded machine most of them may come
    # first (then the newest is shown once the base merges one).
    assert len(now) >= 1
    assert now[-1]["labels"] == [f"{ROBOT} (now)"]
    last_trail = np.array(trail[-1]["strips"][0], dtype=float).reshape(-1, 3)
    assert len(last_trail) == len(now) and np.allclose(last_trail[-1], now[-1]["positions"][0])
    assert len(logged["/world/robots/alpha/now/heading"]) == len(now)
    trajectory = logged["/world/robots/alpha/trajectory"]
    nodes = {n.key for item in items if isinstance(item, GraphUpdate) for n in item.increment.nodes}
    path = np.array(trajectory[-1]["strips"][0], dtype=float).reshape(-1, 3)
    assert len(trajectory) >= 2 and len(path) >= len(nodes) // 2
    # Each place is the robot's pose carried from its latest node at the base: on the base's path.
    gaps = np.linalg.norm(last_trail[:, None] - path[None], axis=2).min(axis=1)
    assert np.all(gaps < 2.0), gaps.max()
    assert "/world/map" in logged


def test_a_view_address_rerun_refuses_is_one_line(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "openlamp", "base", "--listen", f"tcp/127.0.0.1:{free_local_port()}",
         "-o", str(tmp_path / "out"), "--robots", ROBOT, "--view", "ftp://viewer:9876"],
        capture_output=True, timeout=60, check=False,
    )  # fmt: skip
    lines = [line for line in done.stderr.decode().splitlines() if line.strip()]
    assert done.returncode == 1 and len(lines) == 1, done.stderr.decode()
    assert lines[0].startswith("error: --view ftp://viewer:9876") and "scheme" in lines[0]
    assert importlib.util.find_spec("rerun") is not None
