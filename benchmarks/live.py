"""The live base station under load: 8 robots publishing over Zenoh at real time and at 3x.

The robots publish recorded robot outputs, as they were produced (so the two cores measure the
base, not eight robot nodes): the mission is simulated once and each robot's node run over it
once (``replay_robots``), its graph updates and keyed scans encoded (``io.wire``) with the mission
time each was made at. Then, for each rate, a ``LiveBase`` runs in this process (listening on
loopback) and eight publisher processes (this file, ``publish``) send their robot's items at that
rate through a durable outbox (``LiveRobot.paced`` and ``LiveRobot.send``: the outbox, the resends
and the acks of ``lamp robot``).

Measured per rate: the latency of every pose node from the wall time its robot published it to
the first solve whose graph holds it (p50, p95, max); the base's peak memory (this process's
maximum resident set so far: a later rate's includes the earlier ones'); the backlog (items heard
but not yet acknowledged, all robots, sampled every second): its peak in the first and in the last
third of the run (bounded when the last third's is not above the first's); and whether every
robot's items were all acknowledged.

    .venv/bin/python benchmarks/live.py [--robots 8] [--duration 120] [--rates 1,3] [--solve-period 1]
        [--write-period S] [--inline-writes]

``--scenario outages`` (``benchmarks/live_outages.py``) runs instead a 3-robot mission through link
outages and hostile traffic and compares its final graph with ``lamp run``'s.

``--solve-period`` is the base's ``solve_period_s`` and ``min_solve_gap_s`` (mission seconds):
the default settings solve every 30 s, which alone would make the latency about 15 s. The base
verifies inline (``--workers 0``, as on a 2-core machine with the publishers beside it).

``--write-period S`` has the base write ``lamp run``'s outputs into its folder as ``lamp base`` does
(``lamp base --write-period S``; 0: after every solve), in a forked child as ``lamp base`` does
(``--inline-writes``: on the base's loop, for comparison), and reports the writes asked for and the
loop's seconds in them, then the writes made, those superseded by a newer one while a child
wrote, and the children's seconds; without it the base writes nothing, so the table measures
merging, verifying and solving alone.
"""

from __future__ import annotations

import json
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import console, option, table
from openlamp.core.keys import RobotRegistry, is_landmark
from openlamp.core.messages import GraphUpdate, KeyedScan
from openlamp.io import wire
from openlamp.nodes.base_station import BaseOutput, BaseStationLamp
from openlamp.nodes.config import BaseConfig
from openlamp.runtime.live_base import LiveBase
from openlamp.runtime.replay import read_messages, replay_robots
from openlamp.sim.lidar import LidarConfig
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.recording import write_mission
from openlamp.sim.world import TunnelConfig, procedural_tunnels


def free_port() -> int:
    """A TCP port nobody listens on now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


# ------------------------------------------------------------------------------ recording
def record(folder: Path, robots: int, duration: float) -> tuple[list[str], float]:
    """Simulate the mission, run its robots once and write each one's encoded items; their names and
    the mission's length in seconds."""
    config = MissionConfig(
        robots=robots,
        duration_s=duration,
        start_interval_s=5,
        seed=3,
        lidar=LidarConfig(azimuth_resolution_deg=2.0),
    )
    mission = simulate_mission(config, procedural_tunnels(TunnelConfig(), config.seed))
    write_mission(mission, folder / "mission", workers=0)
    names = sorted(mission.robots)
    registry = RobotRegistry()
    for name in names:
        registry.add_default(name)
    items: dict[str, list[bytes]] = {name: [] for name in names}

    def listen(name: str, out: Any) -> None:
        stamp = out.pose.stamp if out.pose is not None else 0.0
        made: list[GraphUpdate | KeyedScan] = [GraphUpdate(name, stamp, out.graph)] if len(out.graph) else []
        for item in [*made, *out.scans]:
            items[name].append(wire.encode(item, name, len(items[name]) + 1))

    replay_robots(read_messages(folder / "mission" / "bag"), names, listener=listen, registry=registry)
    for name, payloads in items.items():
        with (folder / f"{name}.items").open("wb") as out:
            for payload in payloads:
                out.write(len(payload).to_bytes(8, "little") + payload)
    span = mission.end_s - mission.start_s
    (folder / "recording.json").write_text(json.dumps([names, span]))
    return names, span


def read_items(path: Path) -> list[bytes]:
    """The payloads a recording wrote, in order."""
    data, out, at = path.read_bytes(), [], 0
    while at < len(data):
        size = int.from_bytes(data[at : at + 8], "little")
        out.append(data[at + 8 : at + 8 + size])
        at += 8 + size
    return out


# ------------------------------------------------------------------------------ a publisher
def publish(argv: list[str]) -> None:
    """``publish ITEMS NAME ENDPOINT RATE OUTBOX TIMES``: send a recorded robot's items at RATE."""
    from openlamp.runtime.live_robot import LiveRobot
    from openlamp.runtime.outbox import Outbox
    from openlamp.runtime.zenoh_link import ZenohLink

    items_file, name, endpoint, rate, outbox, times_file = argv
    bodies = [wire.decode(p).body for p in read_items(Path(items_file))]
    items = [b for b in bodies if isinstance(b, GraphUpdate | KeyedScan)]
    published: dict[int, float] = {}
    with Outbox(Path(outbox), name) as box, ZenohLink(name, connect=[endpoint]) as link:
        robot = LiveRobot(name, link, box, float(rate), resend_s=2.0)
        for item in robot.paced(items):
            robot.send(item)
            if isinstance(item, GraphUpdate):
                now = time.time()
                for node in item.increment.nodes:
                    if not is_landmark(node.key):
                        published.setdefault(node.key, now)
        done = robot.drain(120.0)
    Path(times_file).write_text(json.dumps({"published": published, "acked": done}))


# ------------------------------------------------------------------------------ the base
class SolveLog:
    """When each pose node first was in a solved graph (wall time), and the backlog over time."""

    def __init__(self) -> None:
        self.solved: dict[int, float] = {}
        self.backlog: list[tuple[float, int]] = []

    def on_step(self, _stamp: float, base: BaseStationLamp, out: BaseOutput) -> None:
        """After a base step: the nodes of a solved graph, at the first solve that holds them."""
        if out.solved:
            now = time.time()
            for key in base.travel:
                self.solved.setdefault(key, now)


def run_rate(
    folder: Path,
    names: list[str],
    rate: float,
    solve_period: float,
    write_period: float | None,
    inline_writes: bool = False,
) -> dict[str, Any]:
    """One run: the base here, a publisher process per robot at ``rate``; what was measured."""
    from openlamp.cli.live_cmd import output_writer
    from openlamp.runtime.zenoh_link import ZenohLink

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = BaseConfig(solve_period_s=solve_period, min_solve_gap_s=solve_period)
    registry = RobotRegistry()
    for name in names:
        registry.add_default(name)
    work = Path(tempfile.mkdtemp(prefix=f"rate{rate:g}-", dir=folder))
    log = SolveLog()
    with ZenohLink("base", listen=[endpoint]) as link:
        if write_period is None:
            live = LiveBase(config, dict(registry), work / "base", link, lambda _run, _final: None)
        else:
            write = output_writer(work / "base")
            live = LiveBase(
                config,
                dict(registry),
                work / "base",
                link,
                write,
                write_period_s=write_period,
                background=False if inline_writes else None,
            )
        solved = live.feed.listener  # the live base's own (it writes after a solve) and the log's

        def both(stamp: float, base: BaseStationLamp, out: BaseOutput) -> None:
            if solved is not None:
                solved(stamp, base, out)
            log.on_step(stamp, base, out)

        live.feed.listener = both
        children = [
            subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "publish",
                    str(folder / f"{name}.items"),
                    name,
                    endpoint,
                    str(rate),
                    str(work / f"outbox-{name}"),
                    str(work / f"{name}.json"),
                ]
            )
            for name in names
        ]
        stop = threading.Event()

        def watch() -> None:
            for child in children:
                child.wait()
            stop.set()

        threading.Thread(target=watch, daemon=True).start()

        def sample() -> None:
            while not stop.wait(1.0):
                log.backlog.append((time.time(), sum(v["backlog"] for v in live.status()["robots"].values())))

        threading.Thread(target=sample, daemon=True).start()
        started = time.time()
        live.serve(stop)
        live.finish()
        live.close()
    wall = time.time() - started
    stats = live.write.stats
    return {
        **summarise(work, names, log, wall),
        "writes": live.writes,
        "write_s": live.write_s,
        "written": stats.written + stats.inline,
        "superseded": stats.superseded,
        "child_s": stats.seconds,
    }


def summarise(work: Path, names: list[str], log: SolveLog, wall: float) -> dict[str, Any]:
    """Latencies, backlog and acks of one run."""
    latency, acked = [], True
    for name in names:
        times = json.loads((work / f"{name}.json").read_text())
        acked = acked and times["acked"]
        for key, sent in times["published"].items():
            if int(key) in log.solved:
                latency.append(log.solved[int(key)] - sent)
    third = max(len(log.backlog) // 3, 1)
    first = max((b for _, b in log.backlog[:third]), default=0)
    last = max((b for _, b in log.backlog[-third:]), default=0)
    return {
        "nodes": len(latency),
        "p50": float(np.percentile(latency, 50)) if latency else float("nan"),
        "p95": float(np.percentile(latency, 95)) if latency else float("nan"),
        "max": max(latency, default=float("nan")),
        "memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "backlog_first": first,
        "backlog_last": last,
        "bounded": last <= max(first, 1),
        "acked": acked,
        "wall_s": wall,
    }


def main(argv: list[str]) -> None:
    """Record once, then run each rate and print the table."""
    robots = int(option(argv, "--robots", "8"))
    duration = float(option(argv, "--duration", "120"))
    rates = [float(r) for r in option(argv, "--rates", "1,3").split(",")]
    solve_period = float(option(argv, "--solve-period", "1"))
    write_text = option(argv, "--write-period", "")
    write_period = float(write_text) if write_text else None
    folder = Path(tempfile.mkdtemp(prefix="lamp-live-bench-"))
    console.print(f"recording {robots} robots over {duration:g} s in {folder}")
    # Recorded in a process of its own, so this one's peak memory is the base's.
    subprocess.run([sys.executable, __file__, "record", str(folder), str(robots), str(duration)], check=True)
    names, span = json.loads((folder / "recording.json").read_text())
    rows = []
    for rate in rates:
        result = run_rate(folder, names, rate, solve_period, write_period, "--inline-writes" in argv)
        console.print(f"{rate:g}x: {result}")
        rows.append(
            [
                f"{rate:g}x",
                str(result["nodes"]),
                f"{result['p50']:.2f}",
                f"{result['p95']:.2f}",
                f"{result['max']:.2f}",
                f"{result['memory_mb']:.0f}",
                f"{result['backlog_first']} / {result['backlog_last']}",
                "yes" if result["bounded"] else "no",
                "yes" if result["acked"] else "no",
                f"{result['wall_s']:.0f} (mission {span / rate:.0f})",
                f"{result['writes']} / {result['write_s']:.1f}" if write_period is not None else "-",
                f"{result['written']} / {result['superseded']} / {result['child_s']:.1f}"
                if write_period is not None
                else "-",
            ]
        )
    writes = "no writes" if write_period is None else f"write period {write_period:g} s"
    if write_period is not None:
        writes += ", inline" if "--inline-writes" in argv else ", in a forked child"
    table(
        f"lamp base under {len(names)} robots (solve period {solve_period:g} s, {writes})",
        ["rate", "nodes", "p50 s", "p95 s", "max s", "base MB (peak so far)", "backlog peak first/last third",
         "bounded", "all acked", "wall s", "writes asked / loop s", "written / superseded / child s"],
        rows,
    )  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "publish":
        publish(sys.argv[2:])
    elif len(sys.argv) > 1 and sys.argv[1] == "record":
        record(Path(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]))
    elif len(sys.argv) > 1 and sys.argv[1] == "hostile":
        from live_outages import hostile

        hostile(sys.argv[2:])
    elif option(sys.argv[1:], "--scenario", "load") == "outages":
        from live_outages import run_outages

        run_outages(sys.argv[1:])
    else:
        main(sys.argv[1:])
