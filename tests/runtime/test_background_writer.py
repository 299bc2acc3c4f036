"""The live base's background writer: a forked child writes the state of the moment it was asked."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from openlamp.io.files import write_text
from openlamp.runtime.background_writer import BackgroundWriter, can_fork_writers

pytestmark = pytest.mark.skipif(not can_fork_writers(), reason="forked writers need Linux")


def _writer(
    folder: Path, delay_s: float = 0.0, release: Path | None = None
) -> BackgroundWriter[dict[str, list[int]]]:
    """A writer of the state (a dict with a growing list) into folder/state.json, slowly if asked
    (``delay_s``, or until the file ``release`` exists)."""

    def write(state: dict[str, list[int]], final: bool) -> None:
        time.sleep(delay_s)
        until = time.monotonic() + 60
        while release is not None and not release.exists() and time.monotonic() < until:
            time.sleep(0.02)
        if state.get("fail"):
            raise OSError("the disk is full")
        write_text(folder / "state.json", json.dumps({"nodes": state["nodes"], "final": final}))

    return BackgroundWriter(write)


def _read(folder: Path) -> dict[str, object]:
    return json.loads((folder / "state.json").read_text())


def test_a_child_writes_the_state_as_it_was_when_asked_while_the_parent_goes_on(tmp_path: Path) -> None:
    release = tmp_path / "release"

    def write(state: dict[str, list[int]], final: bool) -> None:
        until = time.monotonic() + 60
        while not release.exists() and time.monotonic() < until:  # a write that takes its time
            time.sleep(0.02)
        write_text(tmp_path / "state.json", json.dumps({"nodes": state["nodes"], "final": final}))

    writer = BackgroundWriter(write)
    state = {"nodes": [1, 2, 3]}
    writer(state, False)
    assert writer.busy  # the parent is back while the child still writes
    state["nodes"].append(4)  # the base goes on changing its graph meanwhile
    release.touch()
    writer.wait()
    assert _read(tmp_path) == {"nodes": [1, 2, 3], "final": False}
    assert writer.stats.written == 1 and writer.stats.failed == 0


def test_writes_asked_while_busy_are_held_and_only_the_newest_is_written(tmp_path: Path) -> None:
    release = tmp_path / "release"
    writer = _writer(tmp_path, release=release)
    writer({"nodes": [1]}, False)
    writer({"nodes": [1, 2]}, False)  # held
    writer({"nodes": [1, 2, 3]}, False)  # supersedes the held one
    assert writer.busy
    release.touch()
    deadline = time.monotonic() + 10
    while writer.stats.written < 2 and time.monotonic() < deadline:
        writer.poll()  # the base's loop: starts the held write once the first child is done
        time.sleep(0.02)
    writer.wait()
    assert _read(tmp_path)["nodes"] == [1, 2, 3]
    assert (writer.stats.written, writer.stats.superseded) == (2, 1)


def test_the_final_write_waits_for_the_child_and_runs_inline_last(tmp_path: Path) -> None:
    writer = _writer(tmp_path, delay_s=0.3)
    writer({"nodes": [1]}, False)
    writer({"nodes": [1, 2]}, False)  # held: dropped by the final write, which is newer
    writer({"nodes": [1, 2, 3]}, True)
    assert _read(tmp_path) == {"nodes": [1, 2, 3], "final": True}
    assert not writer.busy and writer.stats.inline == 1


def test_a_failing_child_is_counted_and_the_parent_keeps_writing(tmp_path: Path) -> None:
    writer = _writer(tmp_path)
    writer({"nodes": [1], "fail": [1]}, False)
    writer.wait()
    assert writer.stats.failed == 1 and not (tmp_path / "state.json").exists()
    writer({"nodes": [1, 2]}, False)
    writer.wait()
    assert _read(tmp_path)["nodes"] == [1, 2] and writer.stats.written == 1


def test_a_child_past_its_timeout_is_killed(tmp_path: Path) -> None:
    writer = _writer(tmp_path, delay_s=30.0)
    writer.timeout_s = 0.3
    writer({"nodes": [1]}, False)
    started = time.monotonic()
    writer.wait()
    assert time.monotonic() - started < 10
    assert writer.stats.failed == 1 and writer.stats.written == 0


def test_without_fork_every_write_is_inline(tmp_path: Path) -> None:
    writer = BackgroundWriter(
        lambda state, final: write_text(tmp_path / "state.json", json.dumps(state)), fork=False
    )
    writer({"nodes": [1]}, False)
    assert _read(tmp_path) == {"nodes": [1]} and writer.stats.inline == 1


def test_a_child_dies_with_its_parent(tmp_path: Path) -> None:
    # A base killed with SIGKILL must leave no writer behind to overwrite its restarted self's outputs.
    script = textwrap.dedent(
        f"""
        import sys, time
        from pathlib import Path
        from openlamp.runtime.background_writer import BackgroundWriter
        def write(state, final):
            Path({str(tmp_path / "child.pid")!r}).write_text(str(__import__("os").getpid()))
            time.sleep(60)
        writer = BackgroundWriter(write)
        writer({{}}, False)
        print("forked", flush=True)
        time.sleep(60)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None and parent.stdout.readline().strip() == "forked"
        pid_file = tmp_path / "child.pid"
        deadline = time.monotonic() + 20
        # The file exists a moment before its number is in it: wait for the number.
        while not (pid_file.exists() and pid_file.read_text().strip()) and time.monotonic() < deadline:
            time.sleep(0.05)
        child = int(pid_file.read_text())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child)
    finally:
        parent.kill()


def _alive(pid: int) -> bool:
    """Whether a process runs (a zombie, dead but unreaped by init yet, counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"
