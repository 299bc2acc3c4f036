"""``benchmarks/live.py --scenario outages``: a live 3-robot mission through link outages and hostile traffic.

A mission is simulated (``lamp simulate``) and run once with ``lamp run`` (the reference). Then
``lamp base`` listens on loopback, and each robot's ``lamp robot`` connects to a relay of its own (a
Zenoh router process that connects to the base's endpoint): killing a robot's relay and starting it
again 30 s later is that robot's link outage, three per robot at seeded random times. Meanwhile a
hostile process connects straight to the base and publishes ``--hostile N`` malformed or hostile
messages on the robots' stream and pose keys and the operator key. At the end the base's final graph
is compared with the reference (nodes, odometry and landmark edges, keyed scans), its accepted loop
closures scored against the mission's ground truth like ``lamp run`` scores them, and the base's
refusal counts (from its status, before and after the hostile traffic) set against N.

    .venv/bin/python benchmarks/live.py --scenario outages [--duration 150] [--seed 7] [--outage 30]
        [--outages 3] [--rate 1] [--hostile 10000] [--mission DIR [--reference RUN]]
"""

from __future__ import annotations

import gzip
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from common import console, option
from openlamp.core.keys import make_key
from openlamp.runtime.zenoh_router import free_local_port


def lamp(*args: str) -> list[str]:
    """The command line of ``lamp ARGS`` in this Python."""
    return [sys.executable, "-m", "openlamp", *args]


class Children:
    """The processes started, each with its log; whatever is left is killed at the end."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.started: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, command: list[str]) -> subprocess.Popen[bytes]:
        """Start ``command`` with its output appended to ``<name>.log``."""
        with (self.folder / f"{name}.log").open("ab") as out:
            env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
            child = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env)
        self.started.append(child)
        return child

    def close(self) -> None:
        """Kill whatever still runs."""
        for child in self.started:
            if child.poll() is None:
                child.kill()
                child.wait(timeout=10)


def schedule(rng: np.random.Generator, span_s: float, count: int, length_s: float) -> list[float]:
    """``count`` outage starts in [3, span_s], ``length_s`` long, at least 5 s apart, at random."""
    slack = span_s - 3.0 - count * (length_s + 5.0)
    if slack < 0:
        raise SystemExit(f"a {span_s:g} s mission has no room for {count} outages of {length_s:g} s")
    starts = np.sort(rng.uniform(0.0, slack, count))
    return [float(3.0 + s + i * (length_s + 5.0)) for i, s in enumerate(starts)]


# ------------------------------------------------------------------------------ graphs
def graph_of(folder: Path) -> tuple[list[int], list[tuple[Any, ...]], dict[str, Any]]:
    """A run's pose and landmark nodes, its odometry and landmark edges, and its whole session."""
    session = json.loads(gzip.decompress((folder / "session.json.gz").read_bytes()))
    nodes = sorted(node[0] for node in session["nodes"])
    edges = sorted(
        (e["kind"], tuple(e["keys"]), e["index"], tuple(round(v, 9) for v in e["measurement"]))
        for e in session["edges"]
        if e["kind"] in ("odometry", "landmark")
    )
    return nodes, edges, session


def live_closure_scores(run: Path, mission: Path) -> tuple[int, int, int]:
    """A run's accepted loop closures: how many, how many checked against the truth, how many false
    (``lamp run``'s test: more than 1 m or 5 degrees off the true relative pose)."""
    from openlamp.core.geometry import pose_to_matrix
    from openlamp.core.graph import EdgeKind
    from openlamp.core.keys import key_prefix
    from openlamp.eval.truth_scores import closure_errors
    from openlamp.io.ground_truth import read_ground_truth
    from openlamp.io.session import read_session

    truth = read_ground_truth(mission / "ground_truth")
    session = read_session(run / "session.json.gz")
    graph = session.graph
    closures = [
        (edge.keys[0], edge.keys[1], pose_to_matrix(edge.measurement))  # type: ignore[arg-type]
        for i, edge in enumerate(graph.edges)
        if edge.kind is EdgeKind.LOOP_CLOSURE and i not in session.rejected
    ]
    errors = closure_errors(
        closures,
        lambda key: float(graph.node(key).stamp or 0.0),
        lambda key: truth.trajectories.get(session.robots.get(key_prefix(key), "")),
    )
    checked = [e for e in errors if e is not None]
    return len(closures), len(checked), sum(e.is_false() for e in checked)


# ------------------------------------------------------------------------------ hostile traffic
def hostile_messages(count: int, names: list[str], seed: int) -> list[tuple[str, bytes]]:
    """``count`` (key, bytes) messages, each refused by the base under one reason, of twelve kinds."""
    from openlamp.core.messages import KeyedScan, ManualLoopClosure, RobotPose
    from openlamp.io import wire
    from openlamp.runtime.zenoh_link import OPERATOR_KEY, pose_key, stream_key

    rng = np.random.default_rng(seed)
    far = 10**12  # a stream item's seq far past any ack: never logged, even if it passed the intake
    out: list[tuple[str, bytes]] = []
    for i in range(count):
        name = names[i % len(names)]
        prefix = chr(ord("a") + names.index(name))
        points = rng.normal(size=(20, 3))
        scan = KeyedScan(name, make_key(prefix, 0), 1.0 + i * 1e-6, points)
        kind = i % 12
        if kind == 0:  # bytes that are no message
            out.append((stream_key(name), rng.bytes(int(rng.integers(1, 200)))))
        elif kind == 1:  # a message cut short
            data = wire.encode(scan, name, far + i)
            out.append((stream_key(name), data[: int(rng.integers(1, len(data)))]))
        elif kind == 2:  # one flipped byte (the checksum)
            data = bytearray(wire.encode(scan, name, far + i))
            data[int(rng.integers(32, len(data)))] ^= 0xFF
            out.append((stream_key(name), bytes(data)))
        elif kind == 3:  # a layout version from the future
            data = bytearray(wire.encode(scan, name, far + i))
            data[4:6] = (99).to_bytes(2, "little")
            out.append((stream_key(name), bytes(data)))
        elif kind == 4:  # a robot the base does not know
            out.append(
                (
                    stream_key("intruder"),
                    wire.encode(KeyedScan("intruder", 0, 1.0, points), "intruder", i + 1),
                )
            )
        elif kind == 5:  # speaking on another robot's key
            other = names[(names.index(name) + 1) % len(names)]
            out.append((stream_key(other), wire.encode(scan, name, far + i)))
        elif kind == 6:  # NaN in a scan
            bad = points.copy()
            bad[0, 0] = np.nan
            out.append(
                (stream_key(name), wire.encode(KeyedScan(name, make_key(prefix, 0), 1.0, bad), name, far + i))
            )
        elif kind == 7:  # a key far in the future
            future = KeyedScan(name, make_key(prefix, 10**6 + i), 1.0, points)
            out.append((stream_key(name), wire.encode(future, name, far + i)))
        elif kind == 10:  # a scan whose points are not (N, 3)
            flat = KeyedScan(name, make_key(prefix, 0), 1.0, points[:, :2])
            out.append((stream_key(name), wire.encode(flat, name, far + i)))
        elif kind == 11:  # another robot's key prefix
            other = chr(ord("a") + (names.index(name) + 1) % len(names))
            out.append(
                (
                    stream_key(name),
                    wire.encode(KeyedScan(name, make_key(other, 0), 1.0, points), name, far + i),
                )
            )
        elif kind == 8:  # an infinite pose
            pose = np.eye(4)
            pose[0, 3] = np.inf
            out.append((pose_key(name), wire.encode(RobotPose(name, 1.0 + i, pose, np.eye(4)), name)))
        else:  # the operator's key: a NaN closure, or a robot's message
            if (i // 12) % 2:
                body = ManualLoopClosure(
                    float(i), make_key("a", 1), make_key("b", 1), np.full((4, 4), np.nan)
                )
                out.append((OPERATOR_KEY, wire.encode(body, "")))
            else:
                out.append((OPERATOR_KEY, wire.encode(RobotPose(name, float(i), np.eye(4), np.eye(4)), name)))
    return out


def hostile(argv: list[str]) -> None:
    """``hostile ENDPOINT COUNT NAMES SEED RATE``: publish COUNT hostile messages at RATE a second."""
    from openlamp.runtime.zenoh_link import ZenohLink

    endpoint, count, names, seed, rate = argv
    messages = hostile_messages(int(count), names.split(","), int(seed))
    with ZenohLink(f"hostile-{os.getpid()}", connect=[endpoint]) as link:
        while not link.is_open:
            time.sleep(0.1)
        time.sleep(1.0)  # the subscriptions' routes settle
        started = time.monotonic()
        for i, (key, data) in enumerate(messages):
            link.publish(key, data)
            time.sleep(max(started + (i + 1) / float(rate) - time.monotonic(), 0.0))
        time.sleep(1.0)
    print(f"hostile: {len(messages)} published", flush=True)


# ------------------------------------------------------------------------------ the scenario
def status_of(link: Any, timeout_s: float = 10.0) -> dict[str, Any]:
    """The base's next status (not one that waited in the link's queue)."""
    from openlamp.cli.live_ops_cmd import next_status

    while link.receive() is not None:
        pass
    return next_status(link, timeout_s)


def refusals(status: dict[str, Any]) -> Counter[str]:
    """The base's refusal counts but for the robots' own unused loop seeds (no hostile message)."""
    counts = Counter(status.get("refused", {}))
    counts.pop("loop_seed_unused", None)
    return counts


def mission_and_reference(folder: Path, argv: list[str]) -> tuple[Path, Path, float]:
    """The mission (``--mission`` or simulated here), ``lamp run`` on it and the seconds it took."""
    given = option(argv, "--mission", "")
    mission = Path(given) if given else folder / "mission"
    if not given:
        robots, duration, seed = (
            option(argv, "--robots", "3"),
            option(argv, "--duration", "150"),
            option(argv, "--seed", "7"),
        )
        console.print(f"lamp simulate: {robots} robots, {duration} s, seed {seed}")
        subprocess.run(
            lamp(
                "simulate",
                "-o",
                str(mission),
                "--robots",
                robots,
                "--duration",
                duration,
                "--seed",
                seed,
                "-q",
            ),
            check=True,
        )
    given_reference = option(argv, "--reference", "")
    if given_reference:  # lamp run's outputs on that mission, made before (its duration unknown here)
        return mission, Path(given_reference), float("nan")
    started = time.perf_counter()
    subprocess.run(lamp("run", str(mission), "-o", str(folder / "reference"), "-q"), check=True)
    return mission, folder / "reference", time.perf_counter() - started


def run_outages(argv: list[str]) -> None:
    """Simulate, run the reference, then the live run through outages and hostile traffic; compare."""
    from openlamp.runtime.zenoh_link import STATUS_KEY, ZenohLink

    folder = Path(tempfile.mkdtemp(prefix="lamp-live-outages-"))
    console.print(f"working in {folder}")
    mission, reference, run_s = mission_and_reference(folder, argv)
    summary = json.loads((reference / "summary.json").read_text())
    names = sorted(summary["robots"])
    rate = float(option(argv, "--rate", "1"))
    length, count = float(option(argv, "--outage", "30")), int(option(argv, "--outages", "3"))
    n_hostile = int(option(argv, "--hostile", "10000"))
    seed = int(option(argv, "--seed", "7"))
    span = (
        float(summary.get("mission_s") or summary.get("span_s") or option(argv, "--duration", "150")) / rate
    )
    rng = np.random.default_rng(seed)
    outages = {name: schedule(rng, span, count, length) for name in names}
    base_at = f"tcp/127.0.0.1:{free_local_port()}"
    relay_at = {name: f"tcp/127.0.0.1:{free_local_port()}" for name in names}
    children = Children(folder)
    live = folder / "live"
    try:
        base = children.start(
            "base",
            lamp("base", "--listen", base_at, "-o", str(live), "--workers", "0", "--robots", ",".join(names)),
        )
        relays = {
            name: children.start(
                f"relay-{name}",
                [sys.executable, "-m", "openlamp.runtime.zenoh_router", relay_at[name], base_at],
            )
            for name in names
        }
        with ZenohLink("bench", connect=[base_at]) as watcher:
            watcher.subscribe(STATUS_KEY)
            before = refusals(status_of(watcher, 60))
            started = time.monotonic()
            robots = {
                name: children.start(
                    name,
                    lamp(
                        "robot",
                        str(mission),
                        "--robot",
                        name,
                        "--connect",
                        relay_at[name],
                        "--rate",
                        f"{rate:g}",
                        "--outbox",
                        str(folder / f"outbox-{name}"),
                        "--timeout",
                        "300",
                    ),
                )
                for name in names
            }
            hostile_rate = max(n_hostile / max(span * 0.6, 1.0), 1.0)
            attacker = children.start(
                "hostile",
                [
                    sys.executable,
                    str(Path(__file__).with_name("live.py")),
                    "hostile",
                    base_at,
                    str(n_hostile),
                    ",".join(names),
                    str(seed),
                    f"{hostile_rate:g}",
                ],
            )
            events = sorted(
                [(s, "down", name) for name, starts in outages.items() for s in starts]
                + [(s + length, "up", name) for name, starts in outages.items() for s in starts]
            )
            for at, what, name in events:
                time.sleep(max(started + at - time.monotonic(), 0.0))
                if what == "down":
                    relays[name].kill()
                    relays[name].wait(timeout=10)
                else:
                    relays[name] = children.start(
                        f"relay-{name}",
                        [sys.executable, "-m", "openlamp.runtime.zenoh_router", relay_at[name], base_at],
                    )
                console.print(f"  {time.monotonic() - started:6.1f} s: {name}'s link {what}")
            codes = {name: robot.wait(timeout=900) for name, robot in robots.items()}
            robots_s = time.monotonic() - started
            attacker.wait(timeout=600)
            time.sleep(3.0)  # the last status counts the last of them
            after = refusals(status_of(watcher, 30))
        base.send_signal(signal.SIGTERM)
        base_code = base.wait(timeout=300)
        live_s = time.monotonic() - started
    finally:
        children.close()
    report(
        folder,
        mission,
        reference,
        live,
        names,
        outages,
        codes,
        base_code,
        after - before,
        n_hostile,
        run_s,
        robots_s,
        live_s,
        span,
    )


def report(
    folder: Path,
    mission: Path,
    reference: Path,
    live: Path,
    names: list[str],
    outages: dict[str, list[float]],
    codes: dict[str, int],
    base_code: int,
    refused: Counter[str],
    n_hostile: int,
    run_s: float,
    robots_s: float,
    live_s: float,
    span: float,
) -> None:
    """Print the comparison of the live run with ``lamp run``'s and the refusal counts."""
    nodes, edges, _ = graph_of(live)
    ref_nodes, ref_edges, _ = graph_of(reference)
    summary = json.loads((reference / "summary.json").read_text())
    made = sum(robot["keyed_scans"]["scans"] for robot in summary["robots"].values())
    scans = json.loads((live / "live_scans.json").read_text())["keyed_scans"]
    kinds = Counter(kind for kind, *_ in edges)
    ref_kinds = Counter(kind for kind, *_ in ref_edges)
    console.print(f"outages (start s of each): { {k: [round(t, 1) for t in v] for k, v in outages.items()} }")
    console.print(f"exit codes: robots {codes}, base {base_code}")
    console.print(
        f"nodes equal: {'yes' if nodes == ref_nodes else 'no'} (live {len(nodes)}, lamp run {len(ref_nodes)})"
    )
    console.print(
        f"odometry and landmark edges equal: {'yes' if edges == ref_edges else 'no'} "
        f"(live {dict(kinds)}, lamp run {dict(ref_kinds)})"
    )
    same_scans = len(scans) == len(set(scans)) == made
    console.print(
        f"keyed scans equal: {'yes' if same_scans else 'no'} "
        f"(live {len(scans)}, distinct {len(set(scans))}; lamp run {made})"
    )
    live_loops = live_closure_scores(live, mission)
    ref_loops = live_closure_scores(reference, mission)
    closures = summary.get("loop_closures", {})
    console.print(
        f"loop closures accepted / checked / false: live {live_loops}, lamp run {ref_loops} "
        f"(lamp run's summary.json: accepted {closures.get('accepted')}, "
        f"false_accepted {closures.get('false_accepted')})"
    )
    console.print(
        f"hostile: {n_hostile} sent; refused by reason {dict(sorted(refused.items()))}; "
        f"sum {sum(refused.values())} "
        f"({n_hostile - sum(refused.values())} not counted: lost by the transport)"
    )
    console.print(
        f"duration: lamp run {run_s:.1f} s; live robots done after {robots_s:.1f} s, "
        f"base done after {live_s:.1f} s "
        f"(mission {span:.1f} s at the rate)"
    )
    console.print(f"logs in {folder}")
