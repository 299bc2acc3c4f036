"""`lamp base`, `lamp robot`, `lamp status` and `lamp operator` as real processes on loopback.

A 3-robot mission goes through `lamp base` and three `lamp robot` processes, once linked directly
and once through a Zenoh router that is killed and restarted while the base and one robot are
SIGKILLed and restarted: each time the base's final graph has exactly the nodes, odometry and
landmark edges and keyed scans of `lamp run` on the same mission. Every process is bounded in time
and killed at the end of its test if it is still there.
"""

from __future__ import annotations

import contextlib
import gzip
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from openlamp.cli.live_cmd import robot_registry
from openlamp.cli.live_ops_cmd import operator_message
from openlamp.cli.main import app
from openlamp.core.keys import make_key
from openlamp.core.messages import ManualLoopClosure, OperatorCommand, RobotPose
from openlamp.errors import ConfigError
from openlamp.io import wire
from openlamp.runtime.zenoh_link import ZenohLink, pose_key, stream_key
from openlamp.runtime.zenoh_router import free_local_port

ROBOTS = ("alpha", "bravo", "charlie")
NAMES = ",".join(ROBOTS)


class Processes:
    """The processes a test started, each with its log file; whatever is left is killed at the end."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.started: list[subprocess.Popen[bytes]] = []

    def lamp(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        """Start ``lamp ARGS`` with its output in ``<name>.log``."""
        return self.start(name, [sys.executable, "-m", "openlamp", *args])

    def router(self, name: str, endpoint: str) -> subprocess.Popen[bytes]:
        """Start a Zenoh router listening on ``endpoint``."""
        return self.start(name, [sys.executable, "-m", "openlamp.runtime.zenoh_router", endpoint])

    def start(self, name: str, command: list[str]) -> subprocess.Popen[bytes]:
        log = (self.folder / f"{name}.log").open("ab")
        env = {**os.environ, "COLUMNS": "200", "PYTHONUNBUFFERED": "1"}  # whole lines, kept when killed
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, cwd=self.folder, env=env)
        log.close()
        self.started.append(process)
        return process

    def log(self, name: str) -> str:
        """What the process ``name`` printed so far."""
        return (self.folder / f"{name}.log").read_text(errors="replace")

    def wait_for(self, name: str, text: str, timeout_s: float = 120.0) -> None:
        """Wait until the process ``name`` has printed ``text``."""
        until = time.monotonic() + timeout_s
        while text not in self.log(name):
            assert time.monotonic() < until, f"{name} never printed {text!r}: {self.log(name)}"
            time.sleep(0.1)

    def close(self) -> None:
        for process in self.started:
            if process.poll() is None:
                process.kill()
                process.wait(timeout=10)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Processes]:
    """Processes started by the test, killed at its end if still running."""
    started = Processes(tmp_path)
    try:
        yield started
    finally:
        started.close()


@pytest.fixture(scope="module")
def reference(three_robots_50s_bag: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`lamp run` on the live mission: the graph the live processes must end with."""
    out = tmp_path_factory.mktemp("live_reference") / "run"
    done = subprocess.run(
        [sys.executable, "-m", "openlamp", "run", str(three_robots_50s_bag), "-o", str(out), "-q"],
        capture_output=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr.decode()
    return out


def graph_of(folder: Path) -> tuple[list[int], list[tuple[Any, ...]]]:
    """The pose and landmark nodes of a run's session, and its odometry and landmark edges."""
    session = json.loads(gzip.decompress((folder / "session.json.gz").read_bytes()))
    nodes = sorted(node[0] for node in session["nodes"])
    edges = sorted(
        (e["kind"], tuple(e["keys"]), e["index"], tuple(round(v, 9) for v in e["measurement"]))
        for e in session["edges"]
        if e["kind"] in ("odometry", "landmark")
    )
    return nodes, edges


def assert_same_graph(live: Path, reference: Path) -> None:
    """The live base's final graph holds exactly the nodes, edges and keyed scans of `lamp run`'s."""
    nodes, edges = graph_of(live)
    ref_nodes, ref_edges = graph_of(reference)
    assert nodes == ref_nodes
    assert edges == ref_edges
    assert any(kind == "landmark" for kind, *_ in ref_edges)
    summary = json.loads((reference / "summary.json").read_text())
    made = sum(robot["keyed_scans"]["scans"] for robot in summary["robots"].values())
    scans = json.loads((live / "live_scans.json").read_text())["keyed_scans"]
    assert len(scans) == len(set(scans)) == made > 0


def robot_args(bag: Path, name: str, endpoint: str, outbox: Path, rate: float) -> list[str]:
    """The options of one `lamp robot` of the tests."""
    return [
        "robot", str(bag), "--robot", name, "--connect", endpoint, "--rate", str(rate),
        "--outbox", str(outbox), "--timeout", "120", "--resend", "1",
    ]  # fmt: skip


def wait_all(processes: list[subprocess.Popen[bytes]], timeout_s: float) -> list[int | None]:
    """Wait for every process to end, ``timeout_s`` in all; their exit codes (None: still running)."""
    until = time.monotonic() + timeout_s
    for process in processes:
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(timeout=max(until - time.monotonic(), 0.1))
    return [process.poll() for process in processes]


def stop_base(base: subprocess.Popen[bytes]) -> int:
    """SIGTERM the base and wait for its last solve and outputs."""
    base.send_signal(signal.SIGTERM)
    return base.wait(timeout=120)


def test_three_robots_through_a_live_base_give_lamp_run_s_graph(
    three_robots_50s_bag: Path, reference: Path, procs: Processes, tmp_path: Path
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    out = tmp_path / "live"
    view = tmp_path / "view.rrd"
    base = procs.lamp(
        "base", "base", "--listen", endpoint, "-o", str(out), "--workers", "0", "--robots", NAMES,
        "--view", str(view),
    )  # fmt: skip
    robots = [
        procs.lamp(name, *robot_args(three_robots_50s_bag, name, endpoint, tmp_path / f"outbox-{name}", 50))
        for name in ROBOTS
    ]
    codes = wait_all(robots, 240)
    assert codes == [0, 0, 0], [procs.log(name) for name in ROBOTS]
    assert "all acknowledged" in procs.log("alpha")
    with ZenohLink("intruder", connect=[endpoint]) as intruder:  # bytes that are no message, a stranger
        pose = RobotPose("delta", 1.0, np.eye(4), np.eye(4))
        for _ in range(20):
            intruder.publish(stream_key("alpha"), b"not a message")
            intruder.publish(pose_key("delta"), wire.encode(pose, "delta"))
            time.sleep(0.05)
    status = procs.lamp("status", "status", "--connect", endpoint, "--once")
    assert status.wait(timeout=30) == 0, procs.log("status")
    table = procs.log("status")
    assert all(name in table for name in ROBOTS) and "delta" not in table.split("refused:")[0]
    assert "bad_magic" in table and "unknown_robot" in table
    command = procs.lamp("operator", "operator", "ignore", "nobody", "--connect", endpoint)
    assert command.wait(timeout=30) == 0, procs.log("operator")
    snapshot = tmp_path / "snapshot"
    command = procs.lamp(
        "snap", "operator", "snapshot", str(snapshot), "--connect", endpoint, "--timeout", "60"
    )
    assert command.wait(timeout=90) == 0, procs.log("snap")
    assert f"into {snapshot}" in procs.log("snap")
    (nodes, edges), (ref_nodes, ref_edges) = graph_of(snapshot), graph_of(reference)
    assert nodes and set(nodes) <= set(ref_nodes) and set(edges) <= set(ref_edges)  # the base's graph of then
    assert (snapshot / "summary.json").is_file() and not list(tmp_path.glob(".snapshot.partial-*"))
    command = procs.lamp(
        "again", "operator", "snapshot", str(snapshot), "--connect", endpoint, "--timeout", "60"
    )
    assert command.wait(timeout=90) == 1  # not an empty folder: refused by the base, in one line
    errors = [line for line in procs.log("again").splitlines() if line.strip()]
    assert len(errors) == 1 and "not a new or empty folder" in errors[0], procs.log("again")
    assert stop_base(base) == 0, procs.log("base")
    assert_same_graph(out, reference)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rejected"].get("operator: unknown robot 'nobody'") == 1  # logged, applied, counted
    assert (out / "report").is_dir()  # the last write has the figures
    entities = logged_entities(view)  # the live view: where each robot was, and the base's estimates
    for name in ROBOTS:
        assert {f"/world/robots/{name}/now", f"/world/robots/{name}/trajectory"} <= entities
    assert "/world/loop_closures/accepted" in entities and "/world/map" in entities


def logged_entities(path: Path) -> set[str]:
    """The entity paths an .rrd file holds data for."""
    chunk = pytest.importorskip("rerun.chunk", reason="this rerun has no rerun.chunk to read .rrd files")
    return {piece.entity_path for piece in chunk.RrdReader(path).stream()}


@pytest.mark.slow
def test_router_outages_and_killed_processes_lose_nothing(
    three_robots_50s_bag: Path, reference: Path, procs: Processes, tmp_path: Path
) -> None:
    router_at = f"tcp/127.0.0.1:{free_local_port()}"
    out = tmp_path / "live"
    settings = tmp_path / "base.yaml"  # the robots named in the settings, not on the command line
    settings.write_text("base:\n  robots: [" + ", ".join(ROBOTS) + "]\n")
    base_args = ["base", "--connect", router_at, "-o", str(out), "--workers", "0"]
    base_args += ["--settings", str(settings)]
    router = procs.router("router", router_at)
    base = procs.lamp("base", *base_args)
    outbox = {name: tmp_path / f"outbox-{name}" for name in ROBOTS}
    robots = {
        name: procs.lamp(name, *robot_args(three_robots_50s_bag, name, router_at, outbox[name], 4))
        for name in ROBOTS
    }
    procs.wait_for("base", "lamp base: on")
    for name in ROBOTS:
        procs.wait_for(name, f"lamp robot {name}: outbox")
    started = time.monotonic()  # every process is up, the robots' data is flowing

    def at(second: float) -> None:
        time.sleep(max(started + second - time.monotonic(), 0.0))

    at(2)
    router.kill()  # the link is down for everyone
    at(4)
    router = procs.router("router", router_at)
    at(6)
    base.kill()  # SIGKILL: only what the session log holds survives
    base.wait(timeout=10)
    base = procs.lamp("base", *base_args)
    at(9)
    router.kill()
    robots["alpha"].kill()  # and a robot dies during the outage
    robots["alpha"].wait(timeout=10)
    at(11)
    router = procs.router("router", router_at)
    robots["alpha"] = procs.lamp(
        "alpha", *robot_args(three_robots_50s_bag, "alpha", router_at, outbox["alpha"], 4)
    )
    codes = wait_all(list(robots.values()), 300)
    assert codes == [0, 0, 0], [procs.log(name) for name in ROBOTS]
    restarted = procs.log("alpha").splitlines()[-1]
    assert "made before a restart" in restarted and "(0 made before" not in restarted, procs.log("alpha")
    assert stop_base(base) == 0, procs.log("base")
    assert "replayed" in procs.log("base")  # the restarted base rebuilt itself from its log
    assert_same_graph(out, reference)


def test_a_robot_with_no_base_exits_1_with_its_unacked_count(
    three_robots_50s_bag: Path, procs: Processes, tmp_path: Path
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    args = robot_args(three_robots_50s_bag, "charlie", endpoint, tmp_path / "outbox", 1000)
    args[args.index("--timeout") + 1] = "1"
    robot = procs.lamp("charlie", *args)
    assert robot.wait(timeout=120) == 1
    lines = [line for line in procs.log("charlie").splitlines() if line.startswith("error")]
    assert len(lines) == 1 and "items unacked by the base" in lines[0], procs.log("charlie")
    assert (tmp_path / "outbox").is_dir()


def test_base_refuses_a_finished_lamp_run(reference: Path) -> None:
    result = CliRunner().invoke(
        app, ["base", "--listen", "tcp/127.0.0.1:1", "--robots", NAMES, "-o", str(reference)]
    )
    assert result.exit_code == 1
    assert "holds a finished lamp run" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_base_refuses_a_folder_lamp_did_not_write(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine\n")
    result = CliRunner().invoke(
        app, ["base", "--listen", "tcp/127.0.0.1:1", "--robots", NAMES, "-o", str(tmp_path)]
    )
    assert result.exit_code == 1 and "not empty" in result.output


def test_operator_words_become_messages() -> None:
    a3, b7 = make_key("a", 3), make_key("b", 7)
    closure = operator_message("close", ["a3", "b7"], 1.0)
    assert isinstance(closure, ManualLoopClosure) and (closure.key, closure.other_key) == (a3, b7)
    for words in (["a3-b7"], ["a3", "b7"], ["a3,b7"]):
        reject = operator_message("reject", words, 2.0)
        assert isinstance(reject, OperatorCommand) and reject.action == "reject"
        assert (reject.key, reject.other_key) == (a3, b7)
    assert operator_message("restore", ["a3-b7"], 3.0).action == "restore"
    assert operator_message("ignore", ["bravo"], 4.0).robot == "bravo"
    assert operator_message("restore-robot", ["bravo"], 5.0).action == "restore_robot"
    with pytest.raises(ConfigError, match="two pose keys"):
        operator_message("reject", ["a3"], 0.0)
    with pytest.raises(ConfigError, match="unknown operator action"):
        operator_message("snapshot", ["x"], 0.0)


def test_an_operator_with_no_base_says_so_in_one_line() -> None:
    port = free_local_port()
    result = CliRunner().invoke(
        app, ["operator", "ignore", "bravo", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "1"]
    )
    assert result.exit_code == 1
    assert "did not confirm" in result.output and len(result.output.strip().splitlines()) == 1


def test_a_snapshot_needs_an_absolute_folder_in_one_line() -> None:
    result = CliRunner().invoke(
        app,
        ["operator", "snapshot", "here", "--connect", f"tcp/127.0.0.1:{free_local_port()}", "--timeout", "1"],
    )
    assert result.exit_code == 1
    assert "absolute path" in result.output and len(result.output.strip().splitlines()) == 1


def test_base_without_robots_says_how_to_name_them(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["base", "--listen", "tcp/127.0.0.1:1", "-o", str(tmp_path / "out")])
    assert result.exit_code == 1
    assert "--robots alpha,bravo, or base.robots in the settings" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_the_robots_of_the_settings_and_of_the_option(tmp_path: Path) -> None:
    named = robot_registry(None, ["alpha", "bravo=q", "charlie"])
    prefixes = [(r.name, r.pose_prefix) for r in named.values()]
    assert prefixes == [("alpha", "a"), ("bravo", "q"), ("charlie", "b")]
    given = robot_registry("x,y", ["alpha"])  # the option wins over the settings
    assert sorted(given) == ["x", "y"]
    with pytest.raises(ConfigError, match="--robots 'alpha,alpha'"):
        robot_registry("alpha,alpha")
    cases = ((["alpha=7"], "one ASCII letter"), ([], "at least one robot"), (["=a"], "without a name"))
    for bad, why in cases:
        settings = tmp_path / "bad.yaml"
        settings.write_text(f"base:\n  robots: {json.dumps(bad)}\n")
        args = ["base", "--listen", "tcp/127.0.0.1:1", "-o", str(tmp_path / "out")]
        result = CliRunner().invoke(app, [*args, "--settings", str(settings)])
        assert result.exit_code == 1 and why in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1, result.output
